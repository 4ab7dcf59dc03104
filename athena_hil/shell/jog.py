"""``athena-hil jog``: one joint, or the tip a few millimetres, slowly, in CSP.

This module owns the jog's path (:class:`JogPath`: the joint positions along a distance s,
from :func:`joint_path` or :func:`tip_path`), its loop (:func:`run_jog`: s follows the
paper's S-curve smoother, :class:`athena_hil.core.smoothing.AxisSmoother`, at a bounded
speed, every setpoint checked before it is sent) and its outcome (:class:`JogOutcome`).
:func:`jog_main` is the command: the drives started as for a run (the homing check
included), the jog, the disable, a run directory with ``summary.json``, ``jog.csv`` and the
bus log ``can.log``.

The bounds: a joint jog at most :data:`JOG_SPEED_FRACTION` of the joint's
``limits.joints.max_velocity`` (ramped at that fraction of its max_acceleration), a tip
move at :data:`TIP_SPEED_MM_S` and at most :data:`MAX_TIP_MOVE_MM`.  The jog stops (the
smoother brakes to rest) at its duration or distance, before the joint limits (with
:data:`LIMIT_CLEARANCE_FRACTION` of the range as clearance) and before the tip leaves the
workspace (the watchdog's pose check along the path, planned before the start), on
Ctrl-C; it quick-stops on any drive event (a fault, an EMCY, a following error, a lost
heartbeat or feedback) and on a setpoint outside the joint limits.  A joint jog keeps the
other joints' setpoints where they were measured.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from athena_hil import config as config_mod
from athena_hil.config import AXIS_NAMES
from athena_hil.core.kinematics import Kinematics
from athena_hil.core.smoothing import AxisSmoother
from athena_hil.shell.timebase import FixedRateScheduler, MonotonicClock

JOG_SPEED_FRACTION = 0.1        # of limits.joints.max_velocity (and of max_acceleration)
TIP_SPEED_MM_S = 2.0
TIP_ACCEL_MM_S2 = 20.0
MAX_TIP_MOVE_MM = 10.0
LIMIT_CLEARANCE_FRACTION = 0.01  # of the joint's range: the jog comes to rest this far inside
#: Path samples of the workspace check (the watchdog's pose check, about 1 ms each): per joint
#: (mm, mm, rad, rad; the tip moves up to about 400 mm/rad x the q3 step), and along a tip move.
WORKSPACE_STEP = (0.05, 0.05, 0.0002, 0.001)
TIP_STEP_MM = 0.1
SETTLE_S = 0.3                  # held at rest before the disable
DEFAULT_DURATION_S = 2.0
EXIT_OK, EXIT_FAULT_STOP, EXIT_REFUSED = 0, 4, 5


class JogRefused(Exception):
    """The jog cannot start; ``str()`` is one line saying why and what is allowed."""


@dataclass(frozen=True, slots=True)
class JogPath:
    """Joint positions q(s) along a distance s >= 0 (axis units, or mm of the tip)."""
    label: str                                 # e.g. "q1 +1 mm/s for 2 s"
    q_at: Callable[[float], tuple[float, ...]]
    speed: float                               # of s, per second (> 0)
    accel: float                               # of s, per second^2
    s_end: float                               # the jog comes to rest at or before this s
    duration_s: float | None                   # ... or once this has passed
    end_reason: str = "distance"               # what s_end is: distance, joint/workspace limit


def joint_path(cfg, kin: Kinematics, q0: Sequence[float], axis: str, velocity: float,
               duration_s: float) -> JogPath:
    """One joint at ``velocity`` (axis units/s) for ``duration_s``, the others held at ``q0``;
    it comes to rest before its joint limit and before the tip leaves the workspace (unless
    the tip starts outside it: then the joint limits alone bound it, with a warning)."""
    if axis not in AXIS_NAMES:
        raise JogRefused(f"axis {axis!r}: expected one of {', '.join(AXIS_NAMES)}")
    i = AXIS_NAMES.index(axis)
    j = cfg.limits.joints
    bound = JOG_SPEED_FRACTION * j.max_velocity[i]
    unit = "mm/s" if i < 2 else "rad/s"
    if not (math.isfinite(velocity) and 0 < abs(velocity) <= bound):
        raise JogRefused(f"jog {axis} velocity {velocity:g} {unit}: expected 0 < |v| <= {bound:g} "
                         f"{unit} ({JOG_SPEED_FRACTION:g} x limits.joints.max_velocity)")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise JogRefused(f"--duration {duration_s:g}: expected a time > 0 s")
    lo, hi = j.position[i]
    clearance = LIMIT_CLEARANCE_FRACTION * (hi - lo)
    sign = 1.0 if velocity > 0 else -1.0
    room = (hi - clearance - q0[i]) if sign > 0 else (q0[i] - lo - clearance)
    if room <= 0:
        raise JogRefused(f"{axis} stands at {q0[i]:.6g}, within {clearance:g} of its "
                         f"{'upper' if sign > 0 else 'lower'} limit {hi if sign > 0 else lo:g}: "
                         "jog the other way")

    def q_at(s: float) -> tuple[float, ...]:
        q = list(q0)
        q[i] = q0[i] + sign * s
        return tuple(q)
    travel = min(room, abs(velocity) * (duration_s + cfg.timing.accel_time_s))
    free = _inside_for(cfg, kin, q_at, travel, WORKSPACE_STEP[i])
    if free is None:
        print(f"warning: the tip at {q0} is outside the workspace; only {axis}'s joint limits "
              "bound this jog", file=sys.stderr)
    elif free <= 0:
        raise JogRefused(f"jog {axis} {velocity:+g} {unit}: the tip would leave the workspace at once; "
                         "jog the other way")
    end, why = (room, "joint limit") if free is None or free >= travel else (free, "workspace limit")
    return JogPath(f"{axis} {velocity:+g} {unit} for {duration_s:g} s", q_at, abs(velocity),
                   JOG_SPEED_FRACTION * j.max_acceleration[i], end, duration_s, why)


def _inside_for(cfg, kin: Kinematics, q_at: Callable[[float], tuple[float, ...]], s_max: float,
                step: float) -> float | None:
    """How far along the path (0..``s_max``, sampled every ``step``) the tip stays inside the
    workspace and the joint limits (the watchdog's pose check), less one step; ``s_max`` if
    it never leaves; None if the start itself is outside."""
    from athena_hil.core.kinematics import FKError
    from athena_hil.core.watchdog import Watchdog

    watchdog = Watchdog(cfg, kin)
    n = max(1, math.ceil(s_max / step))
    for k in range(n + 1):
        s = min(k * step, s_max)
        q = q_at(s)
        try:
            tip = kin.fk([float(c) for c in q[:3]], tip_guess_mm=cfg.initial_tip_mm)
            outside = bool(watchdog.check_pose([float(c) for c in tip], float(q[3])))
        except FKError:
            outside = True
        if outside:
            return None if k == 0 else max(0.0, s - 2 * step)
    return s_max


def tip_path(cfg, kin: Kinematics, q0: Sequence[float], move_mm: Sequence[float]) -> JogPath:
    """The tip along a straight line by ``move_mm`` (mm), q4 held; the end pose is checked
    against the joint and workspace limits before anything moves."""
    from athena_hil.core.watchdog import Watchdog

    length = math.sqrt(sum(d * d for d in move_mm))
    if not (math.isfinite(length) and 0 < length <= MAX_TIP_MOVE_MM):
        raise JogRefused(f"--tip {' '.join(f'{d:g}' for d in move_mm)}: expected a move of more than "
                         f"0 and at most {MAX_TIP_MOVE_MM:g} mm, found {length:.3g} mm")
    tip0 = [float(c) for c in kin.fk([float(c) for c in q0[:3]], tip_guess_mm=cfg.initial_tip_mm)]
    unit = [d / length for d in move_mm]
    end = [t + length * u for t, u in zip(tip0, unit, strict=True)]
    problems = Watchdog(cfg, kin).check_pose(end, float(q0[3]))
    if problems:
        raise JogRefused(f"--tip: the end tip {[round(c, 3) for c in end]} mm is outside the limits: "
                         f"{problems[0]}")

    def q_at(s: float) -> tuple[float, ...]:
        q = kin.ik([t + s * u for t, u in zip(tip0, unit, strict=True)])
        return (*(float(c) for c in q), float(q0[3]))
    if _inside_for(cfg, kin, q_at, length, TIP_STEP_MM) != length:
        raise JogRefused(f"--tip: the line from {[round(c, 3) for c in tip0]} to "
                         f"{[round(c, 3) for c in end]} mm leaves the limits on the way")
    return JogPath(f"tip by {[round(d, 3) for d in move_mm]} mm", q_at, TIP_SPEED_MM_S,
                   TIP_ACCEL_MM_S2, length, None)


@dataclass(frozen=True, slots=True)
class JogSample:
    t_s: float
    s: float
    q_set: tuple[float, ...]
    q_meas: tuple[float, ...]


@dataclass(slots=True)
class JogOutcome:
    """How the jog ended: ``stopped`` is why it came to rest (or was quick-stopped)."""
    completed: bool
    stopped: str
    samples: list[JogSample] = field(default_factory=list)


def _within_limits(cfg, q: Sequence[float]) -> str | None:
    for name, v, (lo, hi) in zip(AXIS_NAMES, q, cfg.limits.joints.position, strict=True):
        if not (math.isfinite(v) and lo <= v <= hi):
            return f"setpoint {name} = {v:.6g} outside the joint limits [{lo:g}, {hi:g}]"
    return None


def run_jog(drives, cfg, path: JogPath, stop_requested: Callable[[], bool]) -> JogOutcome:
    """The enabled ``drives`` along ``path`` until it has come to rest, then held
    :data:`SETTLE_S`; a drive event or a setpoint outside the limits quick-stops them."""
    t_s = cfg.timing.setpoint_period_s
    accel_ticks = max(1, round(cfg.timing.accel_time_s / t_s))
    s_axis = AxisSmoother(0.0, accel_ticks, t_s)
    s_axis.set_target(path.speed, path.accel)
    period_ns = round(t_s * 1e9)
    clock = MonotonicClock()
    # The run's scheduler: a late cycle skips the deadlines it missed, never a burst of SYNCs.
    # No spin before a deadline (margin 0): a jog's SYNC may jitter by the sleep's
    # resolution, and the CPU (and the GIL, for drives simulated in this process) stays free.
    scheduler = FixedRateScheduler(clock, period_ns, 0, drives.hand_over(clock.now_ns() + period_ns))
    outcome = JogOutcome(False, "")
    stopping, rest_ticks, k = "", 0, 0
    while rest_ticks * t_s < SETTLE_S:
        k += 1
        scheduler.wait()
        if not stopping:
            stopping = _stop_reason(path, s_axis, k * t_s, t_s, stop_requested)
            if stopping:
                s_axis.set_target(0.0, path.accel)
        state = s_axis.step()
        q = path.q_at(state.p)
        problem = _within_limits(cfg, q)
        if problem is None:
            drives.write(k, q)
        events = drives.poll_events(k)
        feedback = drives.feedback()
        outcome.samples.append(JogSample(k * t_s, state.p, q, tuple(f.position for f in feedback)))
        if problem or events:
            drives.quick_stop()
            outcome.stopped = problem or "; ".join(e.detail for e in events)
            return outcome
        rest_ticks = rest_ticks + 1 if s_axis.at_rest else 0
        scheduler.end_cycle()
    outcome.completed = stopping in ("duration", "distance", "joint limit", "workspace limit", "Ctrl-C")
    outcome.stopped = stopping
    return outcome


def _stop_reason(path: JogPath, s_axis: AxisSmoother, t: float, t_s: float,
                 stop_requested: Callable[[], bool]) -> str:
    """Why the jog should brake now ('' to go on): Ctrl-C, its duration, or its end coming
    within the smoother's stopping distance (plus one tick of travel)."""
    if stop_requested():
        return "Ctrl-C"
    if path.duration_s is not None and t + 1e-9 >= path.duration_s:
        return "duration"
    if path.s_end - s_axis.p <= s_axis.stopping_distance(path.accel) + abs(s_axis.v) * t_s:
        return path.end_reason
    return ""


# --------------------------------------------------------------------------- the command
def add_jog_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("axis", nargs="?", metavar="AXIS", help="the joint: q1, q2, q3 or q4")
    p.add_argument("velocity", nargs="?", type=float, metavar="VELOCITY",
                   help=f"mm/s (q1, q2) or rad/s (q3, q4), at most {JOG_SPEED_FRACTION:g} x "
                        "limits.joints.max_velocity")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
                   help=f"how long the joint moves (default {DEFAULT_DURATION_S:g} s)")
    p.add_argument("--tip", type=float, nargs=3, metavar=("DX", "DY", "DZ"),
                   help=f"move the tip by this much (mm, at most {MAX_TIP_MOVE_MM:g} mm) at "
                        f"{TIP_SPEED_MM_S:g} mm/s instead of a joint")
    p.add_argument("--config", default=str(config_mod.DEFAULT_CONFIG_PATH), help="robot.yaml")
    p.add_argument("--out", metavar="DIR", help="the run directory (default: a new one under runs/)")


def _check_request(args: argparse.Namespace) -> None:
    if args.tip is not None and (args.axis is not None or args.velocity is not None):
        raise JogRefused("give either AXIS VELOCITY or --tip DX DY DZ, not both")
    if args.tip is None and (args.axis is None or args.velocity is None):
        raise JogRefused("expected AXIS VELOCITY (e.g. jog q1 1.0) or --tip DX DY DZ")


def jog_main(args: argparse.Namespace, cfg) -> int:
    """The jog command on the configured bus; returns the exit status (0 done, 4 a fault or
    a limit quick-stopped it, 5 refused before it moved)."""
    from athena_hil.drivers.base import DriveError
    from athena_hil.drivers.master import CiA402Drives
    from athena_hil.shell.homing import homing_gate
    from athena_hil.shell.run import create_run_dir

    _check_request(args)
    kin = Kinematics.from_config(cfg)
    out = create_run_dir(args.out)
    stop = StopFlag("jog: stop requested, braking to rest")
    try:
        drives = CiA402Drives.from_config(cfg, bus_log=out / "can.log")
    except DriveError as exc:
        raise JogRefused(str(exc)) from None
    summary: dict = {"command": "jog", "config": str(cfg.source)}
    try:
        with stop:
            drives.before_configure = homing_gate(cfg, args)
            drives.configure()
            q0 = drives.measure(0)
            path = (tip_path(cfg, kin, q0, args.tip) if args.tip is not None
                    else joint_path(cfg, kin, q0, args.axis, args.velocity, args.duration))
            summary.update(jog=path.label, start_q=list(q0))
            if stop():
                raise JogRefused("interrupted (Ctrl-C) during the start; nothing moved")
            drives.enable(0)
            print(f"jog: {path.label} (Ctrl-C stops)", flush=True)
            outcome = run_jog(drives, cfg, path, stop)
            drives.disable()
            summary["start_tip_mm"] = _tip_of(cfg, kin, q0)
            summary["final_tip_mm"] = _tip_of(cfg, kin, outcome.samples[-1].q_meas) if outcome.samples else None
    except DriveError as exc:
        raise JogRefused(f"drive start-up failed: {exc}") from None
    finally:
        drives.close()
    return _finish(out, summary, outcome)


def _tip_of(cfg, kin: Kinematics, q: Sequence[float]) -> list[float] | None:
    """The tip (FK, mm) of measured joint positions, or None where it has none."""
    from athena_hil.core.kinematics import FKError

    try:
        return [float(c) for c in kin.fk([float(c) for c in q[:3]], tip_guess_mm=cfg.initial_tip_mm)]
    except FKError:
        return None


def _finish(out: Path, summary: dict, outcome: JogOutcome) -> int:
    last = outcome.samples[-1] if outcome.samples else None
    q_end = list(last.q_meas) if last else None
    moved = [e - s for e, s in zip(q_end, summary["start_q"], strict=True)] if q_end else None
    summary.update(ended=True, outcome="completed" if outcome.completed else "fault_stop",
                   stopped=outcome.stopped, final_q=q_end, moved=moved)
    with open(out / "jog.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "s", *(f"{n}_set" for n in AXIS_NAMES), *(f"{n}_meas" for n in AXIS_NAMES)])
        for smp in outcome.samples:
            w.writerow([f"{smp.t_s:.3f}", repr(smp.s), *map(repr, smp.q_set), *map(repr, smp.q_meas)])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    moved_text = ", ".join(f"{n} {m:+.4g}" for n, m in zip(AXIS_NAMES, moved or (), strict=False))
    print(f"jog: stopped ({outcome.stopped}); moved {moved_text}; files in {out}/")
    return EXIT_OK if outcome.completed else EXIT_FAULT_STOP


class StopFlag:
    """Ctrl-C (SIGINT) and SIGTERM while it is entered: a request for a controlled stop (the
    flag, read by calling it), not an exception; ``message`` is printed on stderr at the signal."""

    def __init__(self, message: str = ""):
        self.requested = False
        self.message = message
        self._saved: dict = {}

    def __enter__(self) -> "StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._saved[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.requested = True
        if self.message:
            print(self.message, file=sys.stderr, flush=True)

    def __exit__(self, *exc) -> None:
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)

    def __call__(self) -> bool:
        return self.requested
