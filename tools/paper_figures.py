#!/usr/bin/env python3
"""Reproduce the paper's case study (Section 4, Table 1, Fig. 3 and 4) without CAN.

    python tools/paper_figures.py --out DIR [--config robot.yaml] [--scenario paper-table1] [--no-plots]
    python tools/paper_figures.py --run RUN_DIR [--out DIR]      # the same figures of a recorded run

The paper: Birlescu et al., "Towards AI-enhanced control: a numerical technique
for trajectory smoothing of a parallel robot for pancreatic surgery".  The chain is the
core's :class:`athena_hil.core.cycle.Cycle`, the same object the loop steps: the
scenario's deflections, read only at ticks that are multiples of u = T_S / t_s,
through command mapping, the watchdog, smoothing and the IKM.  Row k is the state
at t = k * t_s (row 0 the start, at rest).  Writes DIR/trajectory.csv (the
trajectory's contract columns, floats by repr) and, with matplotlib (the ``plot``
extra), DIR/fig3_tip.png and DIR/fig4_joints.png, titled by scenario.  Prints
the end tip, the peak |a| per axis and the peak joint velocities and accelerations.
With ``--run`` the figures are drawn from a run directory's trajectory.csv instead.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from athena_hil.config import ConfigError, load_config
from athena_hil.core.cycle import Cycle, CycleInput
from athena_hil.core.kinematics import Kinematics
from athena_hil.inputs.scenario import ScenarioError, deflection_at_tick, load_scenario
from athena_hil.shell.recorder import RecorderError, read_csv_rows
from athena_hil.shell.records import TrajectoryRow

#: The trajectory's contract columns and the tick (the prefix of a run's trajectory.csv).
COLUMNS = TrajectoryRow._fields[:TrajectoryRow._fields.index("tick") + 1]


def _row(k: int, t_s: float, out, js, scale: float, state: str) -> dict:
    return {
        "time_s": k * t_s, "x_mm": out.x_mm, "y_mm": out.y_mm, "z_mm": out.z_mm,
        "vx_mm_s": out.vx_mm_s, "vy_mm_s": out.vy_mm_s, "vz_mm_s": out.vz_mm_s,
        "ax_mm_s2": out.ax_mm_s2, "ay_mm_s2": out.ay_mm_s2, "az_mm_s2": out.az_mm_s2,
        "q1_mm": js.q1_mm, "q2_mm": js.q2_mm, "q3_rad": js.q3_rad, "q4_rad": out.q4_rad,
        "dq1_mm_s": js.dq1_mm_s, "dq2_mm_s": js.dq2_mm_s, "dq3_rad_s": js.dq3_rad_s,
        "ddq1_mm_s2": js.ddq1_mm_s2, "ddq2_mm_s2": js.ddq2_mm_s2, "ddq3_rad_s2": js.ddq3_rad_s2,
        "det_A": js.det_A, "scale": scale, "state": state, "tick": k}


def simulate(cfg, scenario) -> list[dict]:
    """One row per tick 0..round(duration / t_s): the tip, the joints, det(A), the watchdog."""
    t_s, u = cfg.timing.setpoint_period_s, cfg.timing.ticks_per_input
    tip0 = scenario.initial_tip_mm or cfg.initial_tip_mm
    kin = Kinematics.from_config(cfg)
    cycle = Cycle(cfg, kin, tip0)
    start = cycle.smoother.state()
    rows = [_row(0, t_s, start, kin.joint_state(*start[:9]), 1.0, cycle.watchdog.state.name)]
    for k in range(round(scenario.duration_s / t_s)):
        sample = deflection_at_tick(scenario, k, t_s) if k % u == 0 else None
        res = cycle.step(CycleInput(k, sample))
        if res.joint_state is None:
            raise RuntimeError(f"tick {k}: no joint state ({res.joints.events})")
        rows.append(_row(k + 1, t_s, res.output, res.joint_state, res.targets.scale, res.state.name))
    return rows


def read_run(run_dir: Path) -> tuple[list[dict], str]:
    """A run directory's trajectory (numbers as floats) and its scenario's name."""
    _, raw = read_csv_rows(run_dir / "trajectory.csv", COLUMNS)
    rows = [{c: (r[c] if c == "state" else float(r[c])) for c in COLUMNS} for r in raw]
    if not rows:
        raise RecorderError(f"{run_dir / 'trajectory.csv'}: no rows")
    try:
        summary_json = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        name = str(summary_json.get("scenario") or summary_json.get("input") or run_dir.name)
    except (OSError, ValueError, AttributeError):
        name = run_dir.name
    return rows, name


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        # repr of a float round-trips exactly: the CSV is the trajectory, not a rounding of it.
        w.writerows([repr(r[c]) if isinstance(r[c], float) else r[c] for c in COLUMNS] for r in rows)


def plot(rows: list[dict], out_dir: Path, scenario_name: str = "") -> list[Path] | None:
    """Fig. 3 (tip) and Fig. 4 (joints), titled by scenario; None without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    t = [r["time_s"] for r in rows]
    specs = [
        ("fig3_tip.png", "Fig. 3: end-effector (tip) parameters",
         [("x", "x_mm", "vx_mm_s", "ax_mm_s2", "mm"), ("y", "y_mm", "vy_mm_s", "ay_mm_s2", "mm"),
          ("z", "z_mm", "vz_mm_s", "az_mm_s2", "mm")]),
        ("fig4_joints.png", "Fig. 4: active joint parameters",
         [("q1", "q1_mm", "dq1_mm_s", "ddq1_mm_s2", "mm"), ("q2", "q2_mm", "dq2_mm_s", "ddq2_mm_s2", "mm"),
          ("q3", "q3_rad", "dq3_rad_s", "ddq3_rad_s2", "rad")]),
    ]
    paths = []
    for name, title, axes in specs:
        fig, grid = plt.subplots(3, 3, figsize=(13, 8.5), sharex=True)
        for row, (label, pk, vk, ak, unit) in enumerate(axes):
            for col, (key, what, u, color) in enumerate(
                    ((pk, "displacement", unit, "green"), (vk, "velocity", f"{unit}/s", "blue"),
                     (ak, "acceleration", f"{unit}/s²", "red"))):
                y = [r[key] - rows[0][key] for r in rows] if col == 0 else [r[key] for r in rows]
                ax = grid[row][col]
                ax.plot(t, y, color=color, lw=1.2, marker=".", ms=2)
                ax.set_ylabel(f"{label} {what}" + (" Δ" if col == 0 else "") + f" [{u}]")
                ax.grid(alpha=0.3)
        for ax in grid[-1]:
            ax.set_xlabel("time [s]")
        of = f" - {scenario_name}" if scenario_name else ""
        fig.suptitle(f"{title}{of} (displacement relative to t = 0)")
        fig.tight_layout()
        path = out_dir / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def summary(rows: list[dict]) -> list[str]:
    first, last = rows[0], rows[-1]
    peak = lambda key: max(abs(r[key]) for r in rows)
    return [
        f"end tip: x = {last['x_mm']:.6f}, y = {last['y_mm']:.6f}, z = {last['z_mm']:.6f} mm "
        f"(displacement {last['x_mm'] - first['x_mm']:+.6f}, {last['y_mm'] - first['y_mm']:+.6f}, "
        f"{last['z_mm'] - first['z_mm']:+.6f} mm)",
        "peak |a|: " + ", ".join(f"{k[1]} {peak(k):.4f}" for k in ("ax_mm_s2", "ay_mm_s2", "az_mm_s2"))
        + " mm/s^2",
        "peak |v|: " + ", ".join(f"{k[1]} {peak(k):.4f}" for k in ("vx_mm_s", "vy_mm_s", "vz_mm_s"))
        + " mm/s",
        f"peak joint |dq|: q1 {peak('dq1_mm_s'):.4f} mm/s, q2 {peak('dq2_mm_s'):.4f} mm/s, "
        f"q3 {peak('dq3_rad_s'):.6f} rad/s",
        f"peak joint |ddq|: q1 {peak('ddq1_mm_s2'):.4f} mm/s^2, q2 {peak('ddq2_mm_s2'):.4f} mm/s^2, "
        f"q3 {peak('ddq3_rad_s2'):.6f} rad/s^2",
        f"det(A): {min(r['det_A'] for r in rows):.6g} .. {max(r['det_A'] for r in rows):.6g} "
        "(sign constant)" if len({r['det_A'] > 0 for r in rows}) == 1 else "det(A) CHANGES SIGN",
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="output directory (created; default: --run's directory)")
    ap.add_argument("--config", default=None, help="robot.yaml (default: the shipped robot.yaml)")
    ap.add_argument("--scenario", default="paper-table1", help="scenario name or path")
    ap.add_argument("--run", type=Path, help="draw a recorded run directory instead of simulating")
    ap.add_argument("--no-plots", action="store_true", help="write the CSV only")
    args = ap.parse_args(argv)
    if args.out is None and args.run is None:
        ap.error("give --out DIR, or --run RUN_DIR")
    out_dir = args.out or args.run
    try:
        if args.run is not None:
            rows, name = read_run(args.run)
        else:
            cfg = load_config(args.config)
            scenario = load_scenario(args.scenario)
            rows, name = simulate(cfg, scenario), scenario.name
    except (ConfigError, ScenarioError, RecorderError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.run is None:
        csv_path = out_dir / "trajectory.csv"
        write_csv(rows, csv_path)
        print(f"wrote {csv_path} ({len(rows)} rows, {rows[-1]['time_s']:g} s at {cfg.timing.rate_hz:g} Hz)")
    if not args.no_plots:
        paths = plot(rows, out_dir, name)
        if paths is None:
            print("matplotlib is not installed: no figures. Install the plot extra: "
                  "pip install -e '.[plot]'", file=sys.stderr)
        else:
            print("wrote " + ", ".join(str(p) for p in paths))
    for line in summary(rows):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
