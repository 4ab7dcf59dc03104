#!/usr/bin/env python3
"""Reproduce the seed's case study (Section 4, Table 1, Fig. 3 and 4) without CAN.

    python tools/paper_figures.py --out DIR [--config robot.yaml] [--scenario paper-table1] [--no-plots]

Chain: scenario deflections -> CommandMapper -> Smoother -> Kinematics.joint_state,
exactly as the real loop composes them, with the input read only at ticks that
are multiples of u = T_S / t_s.  Writes DIR/trajectory.csv (DESIGN.md columns,
one row per tick, time_s = tick * t_s) and, with matplotlib (the ``plot``
extra), DIR/fig3_tip.png and DIR/fig4_joints.png.  Prints the end tip, the
peak |a| per axis and the peak joint velocities and accelerations.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from athena_hil.core.command import CommandMapper
from athena_hil.config import ConfigError, load_config
from athena_hil.core.kinematics import Kinematics
from athena_hil.inputs.scenario import ScenarioError, deflection_at_tick, load_scenario
from athena_hil.core.smoothing import Smoother

COLUMNS = ("time_s", "x_mm", "y_mm", "z_mm", "vx_mm_s", "vy_mm_s", "vz_mm_s",
           "ax_mm_s2", "ay_mm_s2", "az_mm_s2", "q1_mm", "q2_mm", "q3_rad", "q4_rad",
           "dq1_mm_s", "dq2_mm_s", "dq3_rad_s", "ddq1_mm_s2", "ddq2_mm_s2", "ddq3_rad_s2",
           "det_A", "scale", "state", "tick")


def simulate(cfg, scenario) -> list[dict]:
    """One row per tick 0..round(duration / t_s): the tip, the joints, det(A)."""
    timing = cfg.timing
    t_s, u = timing.setpoint_period_s, timing.ticks_per_input
    tip0 = scenario.initial_tip_mm or cfg.initial_tip_mm
    mapper = CommandMapper(cfg.command)
    smoother = Smoother(timing, tip0, q4_channel=cfg.command.twist_enabled)
    kin = Kinematics.from_config(cfg)
    n_ticks = round(scenario.duration_s / t_s)
    rows = []
    out = smoother.state()
    for k in range(n_ticks + 1):
        js = kin.joint_state(*out[:9])
        rows.append({
            "time_s": k * t_s, "x_mm": out.x_mm, "y_mm": out.y_mm, "z_mm": out.z_mm,
            "vx_mm_s": out.vx_mm_s, "vy_mm_s": out.vy_mm_s, "vz_mm_s": out.vz_mm_s,
            "ax_mm_s2": out.ax_mm_s2, "ay_mm_s2": out.ay_mm_s2, "az_mm_s2": out.az_mm_s2,
            "q1_mm": js.q1_mm, "q2_mm": js.q2_mm, "q3_rad": js.q3_rad, "q4_rad": out.q4_rad,
            "dq1_mm_s": js.dq1_mm_s, "dq2_mm_s": js.dq2_mm_s, "dq3_rad_s": js.dq3_rad_s,
            "ddq1_mm_s2": js.ddq1_mm_s2, "ddq2_mm_s2": js.ddq2_mm_s2, "ddq3_rad_s2": js.ddq3_rad_s2,
            "det_A": js.det_A, "scale": 1.0, "state": "running", "tick": k})
        if k == n_ticks:
            break
        if k % u == 0:      # the space mouse is read every T_S only
            smoother.set_targets(mapper.map(deflection_at_tick(scenario, k, t_s)))
        out = smoother.step()
    return rows


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        # repr of a float round-trips exactly: the CSV is the trajectory, not a rounding of it.
        w.writerows([repr(r[c]) if isinstance(r[c], float) else r[c] for c in COLUMNS] for r in rows)


def plot(rows: list[dict], out_dir: Path) -> list[Path] | None:
    """Fig. 3 (tip) and Fig. 4 (joints); None without matplotlib."""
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
        fig.suptitle(title + " (displacement relative to t = 0)")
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
    ap.add_argument("--out", required=True, type=Path, help="output directory (created)")
    ap.add_argument("--config", default=None, help="robot.yaml (default config/robot.yaml)")
    ap.add_argument("--scenario", default="paper-table1", help="scenario name or path")
    ap.add_argument("--no-plots", action="store_true", help="write the CSV only")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        scenario = load_scenario(args.scenario)
    except (ConfigError, ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    rows = simulate(cfg, scenario)
    csv_path = args.out / "trajectory.csv"
    write_csv(rows, csv_path)
    print(f"wrote {csv_path} ({len(rows)} rows, {rows[-1]['time_s']:g} s at {cfg.timing.rate_hz:g} Hz)")
    if not args.no_plots:
        paths = plot(rows, args.out)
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
