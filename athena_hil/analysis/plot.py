"""``athena-hil plot RUN_DIR``: one figure of a recorded run.

Drawn from the run's files (``trajectory.csv``, ``events.csv``, ``timing.csv``,
``summary.json``) and the robot config the run used (``summary.json``'s
``config``, or ``--config``):

- the tip path in three projections (x-y, x-z, y-z), each a slice through the
  path's median third coordinate, the commanded tip and the drives' measured
  one (FK of their feedback) beside it, with the configured workspace limits
  (l_ins range, cone, box), the clearance band (``watchdog.limit_clearance_mm``)
  and the slowdown zone: where the watchdog limits the top level's approach
  speed, clearance + v_top x ``watchdog.slowdown_time_s`` from a limit; the
  kinematic reachability boundary dashed;
- q1, q2, q3 against their position limits, the measured joints beside them;
- the tip velocity and acceleration against the top level and a_max;
- the joint speeds and accelerations as fractions of their limits;
- det(A) normalised against det_warn and det_stop;
- the watchdog state and the events on the time axis (every time panel marks
  the events);
- wake latency and compute time per cycle of a real-time run; a stepped run
  has no wall clock, so those are left out with a note.

``--out F.png`` writes a PNG, ``--out F.html`` a self-contained page with the
PNG embedded (base64).  The plot needs matplotlib (``pip install 'athena-hil[plot]'``).
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import math
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from athena_hil import config as config_mod
from athena_hil.config import ConfigError, RobotConfig
from athena_hil.shell.recorder import RecorderError, read_csv_rows

PLOT_COLUMNS = ("time_s", "x_mm", "y_mm", "z_mm", "vx_mm_s", "vy_mm_s", "vz_mm_s",
                "ax_mm_s2", "ay_mm_s2", "az_mm_s2", "q1_mm", "q2_mm", "q3_rad", "q4_rad",
                "dq1_mm_s", "dq2_mm_s", "dq3_rad_s", "dq4_rad_s", "ddq1_mm_s2", "ddq2_mm_s2",
                "ddq3_rad_s2", "ddq4_rad_s2", "det_A_normalised", "state", "tick")
#: The drives' feedback and its tip, drawn when the run recorded them.
MEASURED_COLUMNS = ("mq1_mm", "mq2_mm", "mq3_rad", "mq4_rad", "mx_mm", "my_mm", "mz_mm",
                    "tip_deviation_mm")
NO_MEASURED = "the run recorded no measured joints (trajectory.csv without mq*, mx_mm ...)"
JOINTS = (("q1_mm", "dq1_mm_s", "ddq1_mm_s2", "mm"), ("q2_mm", "dq2_mm_s", "ddq2_mm_s2", "mm"),
          ("q3_rad", "dq3_rad_s", "ddq3_rad_s2", "rad"), ("q4_rad", "dq4_rad_s", "ddq4_rad_s2", "rad"))
TIMING_NOT_MEASURED = ("wake latency and compute time: not measured (stepped clock), "
                       "their panel is left out")
# Events marked on the time axes; the rest are counted in the summary panel.
MAX_EVENT_MARKS = 40
GRID_POINTS = 181


class PlotError(Exception):
    """The plot cannot be drawn or written; the message says why (one line)."""


class EventMark(NamedTuple):
    """One row of events.csv."""
    time_s: float
    kind: str
    detail: str


@dataclass(frozen=True, slots=True)
class RunData:
    """What the plot draws: trajectory columns (floats), states, events, the summary, the
    config (None if unknown), per-cycle timing (None for a stepped run) and notes."""
    run_dir: Path
    columns: dict[str, np.ndarray]
    states: tuple[str, ...]
    events: tuple[EventMark, ...]
    summary: dict
    cfg: RobotConfig | None
    timing_us: dict[str, np.ndarray] | None
    notes: tuple[str, ...]


# --------------------------------------------------------------------------- reading
def load_run(run_dir: Path, config_path: str | None = None) -> RunData:
    """Read a run directory; a missing or malformed trajectory raises PlotError, anything
    else missing becomes a note on the plot."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise PlotError(f"{run_dir}: not a run directory (not found or not a directory)")
    notes: list[str] = []
    try:
        header, rows = read_csv_rows(run_dir / "trajectory.csv", PLOT_COLUMNS)
    except RecorderError as exc:
        raise PlotError(str(exc)) from None
    if not rows:
        raise PlotError(f"{run_dir / 'trajectory.csv'}: no cycles recorded (an empty run)")
    columns = {}
    measured = tuple(MEASURED_COLUMNS) if all(c in header for c in MEASURED_COLUMNS) else ()
    if not measured:
        notes.append(NO_MEASURED)
    for name in PLOT_COLUMNS + measured:
        if name == "state":
            continue
        try:
            columns[name] = np.array([r[name] for r in rows], dtype=float)
        except ValueError:
            raise PlotError(f"{run_dir / 'trajectory.csv'}: column {name}: expected numbers") from None
    summary = _load_summary(run_dir, notes)
    cfg = _load_config(summary, config_path, notes)
    events = _load_events(run_dir, notes)
    timing = None
    if str(summary.get("mode", "")).endswith(" real-time"):
        timing = _load_timing(run_dir, notes)
    else:
        notes.append(TIMING_NOT_MEASURED)
    return RunData(run_dir, columns, tuple(r["state"] for r in rows), events, summary, cfg,
                   timing, tuple(notes))


def _load_summary(run_dir: Path, notes: list[str]) -> dict:
    path = run_dir / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        notes.append(f"{path}: not read ({exc.__class__.__name__}): no summary")
        return {}
    if not isinstance(summary, dict):
        notes.append(f"{path}: not a JSON object: no summary")
        return {}
    if summary.get("ended") is False:
        notes.append("the run did not end (killed?): the cycles on record are drawn")
    return summary


def _load_config(summary: dict, config_path: str | None, notes: list[str]) -> RobotConfig | None:
    if config_path is not None:
        return config_mod.load_config(config_path)      # asked for: a bad one is an error
    recorded = summary.get("config")
    if not isinstance(recorded, str):
        notes.append("limits not drawn: summary.json names no config (give --config)")
        return None
    try:
        return config_mod.load_config(recorded)
    except ConfigError as exc:
        notes.append(f"limits not drawn: {exc} (give --config)")
        return None


def _load_events(run_dir: Path, notes: list[str]) -> tuple[EventMark, ...]:
    try:
        _, rows = read_csv_rows(run_dir / "events.csv", ("time_s", "kind", "detail"))
        return tuple(EventMark(float(r["time_s"]), r["kind"], r["detail"]) for r in rows)
    except (RecorderError, ValueError) as exc:
        notes.append(f"events not drawn: {exc}")
        return ()


def _load_timing(run_dir: Path, notes: list[str]) -> dict[str, np.ndarray] | None:
    try:
        columns = ("tick", "deadline_ns", "wake_ns", "compute_done_ns")
        _, rows = read_csv_rows(run_dir / "timing.csv", columns)
        tick, deadline, wake, done = (np.array([int(r[c]) for r in rows], dtype=np.int64) for c in columns)
    except (RecorderError, ValueError) as exc:
        notes.append(f"timing not drawn: {exc}")
        return None
    # The compute is wake-up to compute done under either send policy (on the deadline a
    # cycle's frames go out at the next wake-up, so its send time is a period later).
    return {"tick": tick, "wake_latency_us": (wake - deadline) / 1e3, "compute_us": (done - wake) / 1e3}


# --------------------------------------------------------------------------- geometry of the limits
def workspace_margin_mm(cfg: RobotConfig, x, y, z) -> np.ndarray:
    """The smallest distance (mm, > 0 inside) to the configured workspace limits: the l_ins
    range, the cone around the RCM and the box, as the watchdog measures them."""
    ws = cfg.limits.workspace
    x, y, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(z, float))
    l_ins = np.sqrt(x * x + y * y + z * z)
    m = np.minimum(l_ins - ws.l_ins_mm[0], ws.l_ins_mm[1] - l_ins)
    along = x * ws.cone_axis[0] + y * ws.cone_axis[1] + z * ws.cone_axis[2]
    perp = np.sqrt(np.maximum(0.0, l_ins * l_ins - along * along))
    half = ws.cone_half_angle_rad
    m = np.minimum(m, math.sin(half) * along - math.cos(half) * perp)
    if ws.box_mm is not None:
        for value, (lo, hi) in zip((x, y, z), ws.box_mm, strict=True):
            m = np.minimum(m, np.minimum(value - lo, hi - value))
    return m


def slowdown_zone_mm(cfg: RobotConfig) -> tuple[float, float]:
    """(clearance, outer edge) from a limit: the tip rests at least ``clearance`` inside, and
    within the outer edge the watchdog limits the top level's approach speed."""
    wd = cfg.watchdog
    clearance = wd.limit_clearance_mm
    return clearance, clearance + cfg.command.staircase.levels[-1] * wd.slowdown_time_s


# --------------------------------------------------------------------------- drawing
_PROJECTIONS = ((0, 1), (0, 2), (1, 2))
_AXES = ("x", "y", "z")
_LIMIT = "#b2182b"
_ZONE = "#fdb863"
_CLEAR = "#f4a582"
_OUTSIDE = "#d9d9d9"
_MEASURED = "#1b7837"     # the drives' measured joints and tip


def draw(run: RunData):
    """The figure of one run (a matplotlib Figure, no display needed)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(17, 22), layout="constrained")
    grid = fig.add_gridspec(5, 3, height_ratios=(1.3, 1.0, 1.0, 1.0, 0.7))
    tip = np.stack([run.columns["x_mm"], run.columns["y_mm"], run.columns["z_mm"]], axis=1)
    for col, (i, j) in enumerate(_PROJECTIONS):
        _draw_projection(fig.add_subplot(grid[0, col]), run, tip, i, j)
    t = run.columns["time_s"]
    time_axes = []
    for col in range(3):
        ax = fig.add_subplot(grid[1, col])
        _draw_joint(ax, run, col)
        time_axes.append(ax)
    for col, draw_panel in enumerate((_draw_tip_velocity, _draw_tip_acceleration, _draw_det)):
        ax = fig.add_subplot(grid[2, col])
        draw_panel(ax, run)
        time_axes.append(ax)
    for col, (which, title) in enumerate(((1, "joint speed |dq| / max_velocity"),
                                          (2, "joint acceleration |ddq| / max_acceleration"))):
        ax = fig.add_subplot(grid[3, col])
        _draw_joint_rates(ax, run, which, title)
        time_axes.append(ax)
    ax = fig.add_subplot(grid[3, 2])
    _draw_states(ax, run)
    time_axes.append(ax)
    if run.timing_us is not None:
        ax = fig.add_subplot(grid[4, 0:2])
        _draw_timing(ax, run)
        time_axes.append(ax)
        _draw_summary(fig.add_subplot(grid[4, 2]), run, width=90)
    else:
        _draw_summary(fig.add_subplot(grid[4, :]), run, width=250)
    for ax in time_axes:
        _mark_events(ax, run)
        ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
        ax.grid(True, alpha=0.3)
    s = run.summary
    fig.suptitle(f"{run.run_dir}: {s.get('mode', 'mode unknown')}, input {s.get('input', '?')}, "
                 f"{len(t)} cycles" + (f"; stop: {s['stop_reason']}" if s.get("stop_reason") else ""),
                 fontsize=12)
    return fig


def _view(tip: np.ndarray, cfg: RobotConfig | None, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """The panel's range: the path, and the box if configured, with some room around."""
    lo = np.nanmin(tip[:, [i, j]], axis=0)
    hi = np.nanmax(tip[:, [i, j]], axis=0)
    if cfg is not None and cfg.limits.workspace.box_mm is not None:
        box = cfg.limits.workspace.box_mm
        lo = np.minimum(lo, [box[i][0], box[j][0]])
        hi = np.maximum(hi, [box[i][1], box[j][1]])
    pad = 0.12 * np.max(hi - lo) + 3.0
    return lo - pad, hi + pad


def _draw_projection(ax, run: RunData, tip: np.ndarray, i: int, j: int) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    k = 3 - i - j
    depth = float(np.nanmedian(tip[:, k]))
    lo, hi = _view(tip, run.cfg, i, j)
    handles = []
    if run.cfg is not None:
        u, v = np.meshgrid(np.linspace(lo[0], hi[0], GRID_POINTS), np.linspace(lo[1], hi[1], GRID_POINTS))
        point = [None, None, None]
        point[i], point[j], point[k] = u, v, np.full_like(u, depth)
        m = workspace_margin_mm(run.cfg, *point)
        clearance, zone = slowdown_zone_mm(run.cfg)
        ax.contourf(u, v, m, levels=[-np.inf, 0.0, clearance, zone],
                    colors=[_OUTSIDE, _CLEAR, _ZONE], alpha=0.6)
        ax.contour(u, v, m, levels=[0.0], colors=[_LIMIT], linewidths=1.5)
        from athena_hil.core.kinematics import Kinematics

        reach = Kinematics.from_config(run.cfg).reachable(np.stack(point, axis=-1))
        if reach.any() and not reach.all():
            ax.contour(u, v, reach.astype(float), levels=[0.5], colors=["#2166ac"],
                       linestyles="dashed", linewidths=1.0)
        handles += [Line2D([], [], color=_LIMIT, label="workspace limit"),
                    Patch(color=_CLEAR, alpha=0.6, label=f"clearance ({clearance:g} mm)"),
                    Patch(color=_ZONE, alpha=0.6, label=f"slowdown zone (to {zone:g} mm)"),
                    Patch(color=_OUTSIDE, alpha=0.6, label="outside the limits"),
                    Line2D([], [], color="#2166ac", linestyle="dashed", label="reachable (kinematics)")]
    ax.plot(tip[:, i], tip[:, j], color="black", linewidth=1.2)
    ax.plot(tip[0, i], tip[0, j], "o", color="green")
    ax.plot(tip[-1, i], tip[-1, j], "X", color="black")
    handles += [Line2D([], [], color="black", label="tip path (commanded)"),
                Line2D([], [], marker="o", color="green", linestyle="", label="start"),
                Line2D([], [], marker="X", color="black", linestyle="", label="end")]
    measured = _measured_tip(run)
    if measured is not None:
        ax.plot(measured[:, i], measured[:, j], color=_MEASURED, linewidth=1.0, linestyle="dashed")
        handles.append(Line2D([], [], color=_MEASURED, linestyle="dashed",
                              label="measured tip (drives' feedback)"))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(f"{_AXES[i]} (mm)")
    ax.set_ylabel(f"{_AXES[j]} (mm)")
    ax.set_title(f"tip {_AXES[i]}-{_AXES[j]}, slice at {_AXES[k]} = {depth:.1f} mm")
    ax.legend(handles=handles, fontsize=7, loc="best")


def _measured_tip(run: RunData) -> np.ndarray | None:
    """The measured tip per cycle (NaN before the first feedback); None if not recorded."""
    c = run.columns
    if "mx_mm" not in c:
        return None
    return np.stack([c["mx_mm"], c["my_mm"], c["mz_mm"]], axis=1)


def _draw_joint(ax, run: RunData, index: int) -> None:
    name, _, _, unit = JOINTS[index]
    t = run.columns["time_s"]
    ax.plot(t, run.columns[name], color="black", linewidth=1.2, label=f"{name} (setpoint held)")
    if f"m{name}" in run.columns:
        ax.plot(t, run.columns[f"m{name}"], color=_MEASURED, linewidth=1.0, linestyle="dashed",
                label=f"m{name} (measured)")
    if run.cfg is not None:
        lo, hi = run.cfg.limits.joints.position[index]
        key = f"limits.joints.{name}"
        ax.axhline(lo, color=_LIMIT, linewidth=1.2, label=f"{key} [{lo:g}, {hi:g}]")
        ax.axhline(hi, color=_LIMIT, linewidth=1.2)
        q = run.columns[name]
        span = max(np.nanmax(q), hi) - min(np.nanmin(q), lo)
        ax.axhspan(hi, hi + 0.05 * span, color=_OUTSIDE, alpha=0.6)
        ax.axhspan(lo - 0.05 * span, lo, color=_OUTSIDE, alpha=0.6)
    ax.set_title(f"{name} against its limits")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{name[:2]} ({unit})")
    ax.legend(fontsize=7, loc="best")


def _draw_tip_rates(ax, run: RunData, column: str, title: str, unit: str,
                    limit: float | None, limit_label: str) -> None:
    """One rate of the tip per axis (``column`` with {axis}), and ±``limit`` dashed."""
    t = run.columns["time_s"]
    for axis in _AXES:
        ax.plot(t, run.columns[column.format(axis=axis)], label=column.format(axis=axis).split("_")[0])
    if limit is not None:
        for sign in (-1, 1):
            ax.axhline(sign * limit, color="grey", linestyle="dashed", linewidth=1.0)
        ax.plot([], [], color="grey", linestyle="dashed", label=f"{limit_label} {limit:g} {unit}")
    ax.set_title(title)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(unit)
    ax.legend(fontsize=7, loc="best")


def _draw_tip_velocity(ax, run: RunData) -> None:
    top = run.cfg.command.staircase.levels[-1] if run.cfg is not None else None
    _draw_tip_rates(ax, run, "v{axis}_mm_s", "tip velocity", "mm/s", top, "top level")


def _draw_tip_acceleration(ax, run: RunData) -> None:
    top = max(run.cfg.command.staircase.a_max) if run.cfg is not None else None
    _draw_tip_rates(ax, run, "a{axis}_mm_s2", "tip acceleration", "mm/s^2", top, "largest a_max")


def _draw_det(ax, run: RunData) -> None:
    t = run.columns["time_s"]
    ax.plot(t, run.columns["det_A_normalised"], color="black", label="det(A) normalised")
    if run.cfg is not None:
        wd = run.cfg.watchdog
        for sign in (-1, 1):
            ax.axhline(sign * wd.det_warn, color=_ZONE, linestyle="dashed", linewidth=1.2)
            ax.axhline(sign * wd.det_stop, color=_LIMIT, linewidth=1.2)
        ax.plot([], [], color=_ZONE, linestyle="dashed", label=f"watchdog.det_warn {wd.det_warn:g}")
        ax.plot([], [], color=_LIMIT, label=f"watchdog.det_stop {wd.det_stop:g}")
    ax.set_title("det(A) normalised (q3 row x q3_row_length_mm)")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, loc="best")


def _draw_joint_rates(ax, run: RunData, which: int, title: str) -> None:
    t = run.columns["time_s"]
    for index, names in enumerate(JOINTS):
        values = np.abs(run.columns[names[which]])
        if run.cfg is not None:
            limits = (run.cfg.limits.joints.max_velocity if which == 1
                      else run.cfg.limits.joints.max_acceleration)
            values = values / limits[index]
        ax.plot(t, values, label=names[which])
    if run.cfg is not None:
        ax.axhline(1.0, color=_LIMIT, linewidth=1.2, label="limit")
        ax.set_ylabel("fraction of the limit")
    else:
        ax.set_ylabel("|value| (no config: not scaled)")
    ax.set_title(title)
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, loc="best")


def _state_order(states: tuple[str, ...]) -> list[str]:
    from athena_hil.core.watchdog import WatchdogState

    order = [s.name for s in WatchdogState]
    return order + sorted(set(states) - set(order))


def _draw_states(ax, run: RunData) -> None:
    order = _state_order(run.states)
    level = {name: k for k, name in enumerate(order)}
    ax.step(run.columns["time_s"], [level[s] for s in run.states], where="post", color="black")
    ax.set_yticks(range(len(order)))
    ax.set_yticklabels(order, fontsize=8)
    ax.set_ylim(-0.5, len(order) - 0.5)
    for ev in run.events[:MAX_EVENT_MARKS]:
        ax.annotate(ev.kind, (ev.time_s, len(order) - 0.6), rotation=90, fontsize=7,
                    va="top", ha="right", color=_LIMIT)
    ax.set_title(f"watchdog state and events ({len(run.events)})")
    ax.set_xlabel("time (s)")


def _draw_timing(ax, run: RunData) -> None:
    timing = run.timing_us
    period = run.summary.get("setpoint_period_s")
    t = timing["tick"] * period if isinstance(period, (int, float)) else timing["tick"]
    ax.plot(t, timing["wake_latency_us"], linewidth=0.8, label="wake latency (wake - deadline)")
    ax.plot(t, timing["compute_us"], linewidth=0.8, label="compute (wake -> SYNC sent)")
    ax.set_title("per-cycle timing (wall clock)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("us")
    ax.legend(fontsize=7, loc="best")


def _mark_events(ax, run: RunData) -> None:
    for ev in run.events[:MAX_EVENT_MARKS]:
        ax.axvline(ev.time_s, color=_LIMIT, linestyle="dotted", linewidth=0.8, alpha=0.7)


def summary_lines(run: RunData) -> list[str]:
    """The text of the summary panel: what the run was, how it ended, the events, the notes."""
    s = run.summary
    records = s.get("records") if isinstance(s.get("records"), dict) else {}
    lines = [f"run: {run.run_dir}",
             f"mode: {s.get('mode', '?')}   input: {s.get('input', '?')}   config: {s.get('config', '?')}",
             f"cycles: {len(run.columns['time_s'])}   overruns: {s.get('overruns', '?')}   "
             f"records lost: {records.get('records_lost', '?')}",
             f"stop: {s.get('stop_reason') or 'none'}",
             _tip_line(run)]
    shown = run.events[:MAX_EVENT_MARKS]
    lines += [f"  {ev.time_s:8.3f} s  {ev.kind}: {ev.detail}" for ev in shown[:12]]
    if len(run.events) > 12:
        lines.append(f"  ... {len(run.events) - 12} more events"
                     + (f" ({MAX_EVENT_MARKS} marked on the time axes)"
                        if len(run.events) > MAX_EVENT_MARKS else ""))
    lines += [f"note: {n}" for n in run.notes]
    return lines


def _tip_line(run: RunData) -> str:
    """Where the drives ended beside where they were sent, and their largest deviation."""
    s = run.summary

    def fmt(tip) -> str:
        if not isinstance(tip, list) or len(tip) != 3:
            return "unknown"
        return "[" + ", ".join(f"{float(c):.3f}" for c in tip) + "] mm"

    line = (f"final tip: measured {fmt(s.get('final_tip_mm'))}, commanded "
            f"{fmt(s.get('final_commanded_tip_mm'))}")
    dev = run.columns.get("tip_deviation_mm")
    if dev is not None and np.isfinite(dev).any():
        k = int(np.nanargmax(dev))
        line += (f"; largest measured tip deviation {dev[k]:.3f} mm at "
                 f"{run.columns['time_s'][k]:.3f} s")
    return line


def _draw_summary(ax, run: RunData, width: int) -> None:
    ax.axis("off")
    lines = [wrapped for line in summary_lines(run)
             for wrapped in textwrap.wrap(line, width, subsequent_indent="      ")]
    ax.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=8,
            transform=ax.transAxes)


# --------------------------------------------------------------------------- writing
def render_png(fig, dpi: int = 90) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def html_page(png: bytes, run: RunData) -> str:
    """A self-contained page: the PNG embedded as base64, the summary as text."""
    title = html.escape(f"athena-hil run {run.run_dir}")
    text = html.escape("\n".join(summary_lines(run)))
    data = base64.b64encode(png).decode("ascii")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{title}</title>\n</head>\n<body>\n<h1>{title}</h1>\n"
            f"<img alt=\"plot of the run\" style=\"max-width: 100%\" src=\"data:image/png;base64,{data}\">\n"
            f"<pre>{text}</pre>\n</body>\n</html>\n")


def write_plot(run: RunData, out: Path) -> None:
    """Draw ``run`` and write it to ``out`` (.png, or .html with the PNG embedded)."""
    suffix = out.suffix.lower()
    if suffix not in (".png", ".html"):
        raise PlotError(f"--out {out}: expected a file name ending in .png or .html")
    try:
        import matplotlib  # noqa: F401  (the plot extra)
        from matplotlib.figure import Figure  # noqa: F401
    except ImportError:
        raise PlotError("plot needs matplotlib: pip install 'athena-hil[plot]'") from None
    png = render_png(draw(run))
    try:
        if suffix == ".png":
            out.write_bytes(png)
        else:
            out.write_text(html_page(png, run), encoding="utf-8")
    except OSError as exc:
        raise PlotError(f"{out}: cannot write the plot: {exc.strerror or exc}") from None


# --------------------------------------------------------------------------- command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory of `athena-hil run --out`")
    p.add_argument("--out", metavar="F.png|F.html",
                   help="the file to write (default: RUN_DIR/plot.png); .html embeds the PNG")
    p.add_argument("--config", help="the robot.yaml for the limits (default: the one in summary.json)")


def run_plot(args: argparse.Namespace) -> int:
    """Write the plot and say where; raises PlotError (one line) or ConfigError."""
    run = load_run(Path(args.run_dir), args.config)
    out = Path(args.out) if args.out else Path(args.run_dir) / "plot.png"
    write_plot(run, out)
    print(f"{out}: plot of {run.run_dir} ({len(run.columns['time_s'])} cycles, "
          f"{len(run.events)} events)")
    for note in run.notes:
        print(f"note: {note}")
    return 0
