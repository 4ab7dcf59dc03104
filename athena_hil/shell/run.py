"""``athena-hil run``: the main job, on the simulated drives or the real robot.

It wires the shell around the loop: configuration, input source, drives (the
in-process simulator on a virtual bus with ``--sim``, else the configured bus),
the bumpless start, the recorder, signal handling and the files a run leaves
(``trajectory.csv``, ``timing.csv``, ``events.csv``, ``can.log``,
``summary.json``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from athena_hil import config as config_mod
from athena_hil.config import RobotConfig
from athena_hil.inputs.sources import INPUT_KINDS, InputError, InputSource, make_input
from athena_hil.core.kinematics import FKError, Kinematics
from athena_hil.shell.realtime import apply_realtime, restore_gc
from athena_hil.shell.recorder import Recorder, RecorderError, prepare_run_dir
from athena_hil.inputs.scenario import ScenarioError
from athena_hil.shell.timebase import FixedRateScheduler, MonotonicClock, SteppedClock

LOOP_FAULT_KINDS = ("overrun",)
DEFAULT_RUNS_DIR = Path("runs")
SUMMARY_FILE = "summary.json"
# The run ended (robot stopped, drives disabled) but its record is incomplete: rows lost
# (e.g. a full disk: the recorder's failure also stopped the robot) or no final summary.
EXIT_RECORD_INCOMPLETE = 1


class RunError(Exception):
    """The run cannot start; the message says why and what to do."""


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``athena-hil run``."""
    p.add_argument("--sim", action="store_true",
                   help="simulated drives on an in-process virtual CAN bus (no hardware)")
    p.add_argument("--config", default=str(config_mod.DEFAULT_CONFIG_PATH), help="robot.yaml")
    p.add_argument("--input", choices=INPUT_KINDS,
                   help="input source (default: scenario with --sim, spacemouse without); "
                        "sim-spacemouse (with --sim): the scenario as the HID reports of a "
                        "simulated space mouse, read through the real space-mouse path")
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="scripted input (a name under config/scenarios/, or a path); "
                        "default paper-table1")
    p.add_argument("--replay", metavar="RUN_DIR", help="replay the inputs of a recorded run")
    p.add_argument("--duration", type=float, metavar="S",
                   help="run length in s (default: the scenario's duration; a space mouse "
                        "run goes on until Ctrl-C)")
    p.add_argument("--rate-hz", type=float, metavar="N",
                   help="setpoint rate: sets t_s, keeps T_S and dt; the config is validated again")
    p.add_argument("--sim-initial-tip", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="with --sim: the simulated drives start at this tip (mm)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@TIME[:NODE]",
                   help="with --sim: inject a simulator fault (repeatable); also "
                        "overrun@TIME[=COUNT] (loop stalls, with or without --sim) and, with "
                        "--input sim-spacemouse, hid_*@TIME[=PARAM] (space-mouse faults)")
    p.add_argument("--out", metavar="DIR", help="run directory (default runs/<timestamp>/)")
    p.add_argument("--fast", action="store_true",
                   help="stepped clock: run as fast as the CPU allows (same code, simulated time)")


def _duration_ticks(duration_s: float | None, cfg: RobotConfig) -> int | None:
    if duration_s is None:
        return None
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise RunError(f"--duration: found {duration_s!r}, expected a number of seconds > 0")
    return round(duration_s / cfg.timing.setpoint_period_s)


def _parse_faults(specs: list[str], cfg: RobotConfig, sim: bool):
    """Split --fault strings into simulator faults, faults of the loop itself and faults
    of the simulated space mouse."""
    from athena_hil.drivers.base import parse_fault

    drive_faults, loop_faults, hid_faults = [], [], []
    t_s = cfg.timing.setpoint_period_s
    for text in specs:
        kind = text.split("@", 1)[0]
        if kind in LOOP_FAULT_KINDS:
            loop_faults.append(_parse_loop_fault(text, cfg))
            continue
        if kind.startswith("hid_"):
            from athena_hil.sim.hid import parse_hid_fault

            try:
                hid_faults.append(parse_hid_fault(text, t_s))
            except ValueError as exc:
                raise RunError(f"--fault {text!r}: {exc}") from None
            continue
        if not sim:
            raise RunError(f"--fault {text!r}: simulator faults need --sim")
        try:
            drive_faults.append(parse_fault(text, t_s))
        except ValueError as exc:
            raise RunError(f"--fault {text!r}: {exc}") from None
    return drive_faults, loop_faults, tuple(hid_faults)


def _parse_loop_fault(text: str, cfg: RobotConfig):
    """``overrun@TIME[=COUNT]``: COUNT cycles in a row (default: the watchdog's limit) each
    stall the loop for 3 periods."""
    from athena_hil.shell.loop import LoopFault

    rest = text.split("@", 1)[1] if "@" in text else ""
    at, _, count = rest.partition("=")
    try:
        at_s = float(at)
        n = int(count) if count else cfg.watchdog.max_consecutive_overruns
    except ValueError:
        raise RunError(f"--fault {text!r}: expected overrun@TIME[=COUNT], TIME in s, "
                       "COUNT a whole number") from None
    if not (math.isfinite(at_s) and at_s >= 0 and n >= 1):
        raise RunError(f"--fault {text!r}: TIME must be >= 0 s and COUNT >= 1")
    return LoopFault("overrun", round(at_s / cfg.timing.setpoint_period_s), count=n)


def _make_input(args, cfg: RobotConfig, hid_faults=()) -> InputSource:
    kind = args.input or ("replay" if args.replay else "scenario" if args.sim else "spacemouse")
    if kind == "sim-spacemouse" and not args.sim:
        raise RunError("--input sim-spacemouse needs --sim: a simulated hand drives only "
                       "simulated drives")
    try:
        return make_input(kind, scenario=args.scenario, cfg=cfg,
                          replay=Path(args.replay) if args.replay else None, hid_faults=hid_faults)
    except (InputError, ScenarioError) as exc:
        raise RunError(str(exc)) from None


def _out_dir(args) -> Path:
    if args.out:
        return Path(args.out)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return DEFAULT_RUNS_DIR / stamp


class _Signals:
    """SIGINT/SIGTERM become a stop request named after the signal."""

    def __init__(self):
        self.received: str | None = None
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        self.received = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def __call__(self) -> str | None:
        return self.received


class _StatusLine:
    """One live line on a terminal; silent when stdout is not a TTY."""

    def __init__(self, cfg: RobotConfig):
        self.every = max(1, round(0.1 / cfg.timing.setpoint_period_s))
        self.t_s = cfg.timing.setpoint_period_s

    def __call__(self, k: int, loop) -> None:
        if k % self.every:
            return
        x, y, z = loop.result.final_tip_mm
        sys.stdout.write(f"\r t={k * self.t_s:7.2f} s  tip=[{x:8.3f} {y:8.3f} {z:8.3f}] mm  "
                         f"scale={loop.scale:4.2f}  {loop.state_name:<10}")
        sys.stdout.flush()

    @staticmethod
    def end() -> None:
        sys.stdout.write("\n")


def _start_drives(args, cfg: RobotConfig, kin: Kinematics, scenario_tip, drive_faults, out: Path):
    """The drive system, configured and enabled; returns (drives, closer, measured q, the
    simulator's can.log writer or None)."""
    from athena_hil.drivers.base import DriveError

    if args.sim:
        from athena_hil.drivers.simulator import start_simulated_system

        tip = args.sim_initial_tip or scenario_tip or cfg.initial_tip_mm
        source = ("--sim-initial-tip" if args.sim_initial_tip else
                  f"{args.scenario}: key 'initial_tip_mm'" if scenario_tip else
                  f"{cfg.source}: key 'initial_tip_mm'")
        diag = kin.diagnose(tip)
        if not diag.reachable:
            raise RunError(f"{source}: {list(tip)} mm is unreachable: "
                           f"{', '.join(diag.conditions) or 'on a boundary'}")
        if scenario_tip and not args.sim_initial_tip:
            # A scenario's start tip is checked before any drive starts (a scripting error);
            # --sim-initial-tip stands for drives found elsewhere: the bumpless start refuses.
            from athena_hil.core.watchdog import Watchdog

            problems = Watchdog(cfg, kin).check_pose(tip, 0.0)
            if problems:
                raise RunError(f"{source}: {list(tip)} mm is outside the limits: "
                               f"{'; '.join(problems)}; expected a start tip inside them")
        q123 = kin.ik(tip)
        drives, handle = start_simulated_system(
            cfg, initial_q=(*map(float, q123), 0.0), faults=drive_faults,
            log_path=out / "can.log", stepped=args.fast)
        closer, can_log = handle.close, handle.log
    else:
        from athena_hil.drivers.cia402 import CiA402Drives

        try:
            drives = CiA402Drives.from_config(cfg)
        except DriveError as exc:
            raise RunError(str(exc)) from None
        closer, can_log = drives.close, None
    try:
        drives.configure()
        q_meas = drives.enable(0)
    except DriveError as exc:
        closer()
        raise RunError(f"drive start-up failed: {exc}") from None
    return drives, closer, q_meas, can_log


def bumpless_start(cfg: RobotConfig, kin: Kinematics, q_meas) -> tuple[float, float, float]:
    """The tip of the measured joint positions (FK); refuses poses outside reach or limits."""
    from athena_hil.core.watchdog import Watchdog

    q123 = [float(c) for c in q_meas[:3]]
    if not all(math.isfinite(c) for c in q_meas):
        raise RunError(f"the drives report non-finite positions {list(q_meas)}; refusing to enable")
    try:
        tip = tuple(float(c) for c in kin.fk(q123, tip_guess_mm=cfg.initial_tip_mm))
    except FKError as exc:
        raise RunError(f"measured pose q = {q123} has no reachable tip: {exc}; refusing to enable") from None
    problems = Watchdog(cfg, kin).check_pose(tip, float(q_meas[3]))
    if problems:
        raise RunError(f"measured pose q = {[round(c, 6) for c in q_meas]} (tip "
                       f"{[round(c, 3) for c in tip]} mm) is outside the limits: "
                       f"{'; '.join(problems)}; refusing to enable")
    return tip


def run_main(args: argparse.Namespace) -> int:
    """Run the main job; returns the exit code.

    0: the run ended and its record is complete.  1 (:data:`EXIT_RECORD_INCOMPLETE`): the
    run ended (robot stopped, drives disabled) but rows or can.log frames were lost or the
    final summary.json could not be written, e.g. a full disk (whose recorder failure is a
    stop request: the robot makes a controlled stop).  A run that cannot start raises
    :class:`RunError` (exit 2 from the command line).
    """
    # The loop pulls in every stage; imported here so other subcommands start fast.
    from athena_hil.shell.loop import STREAMS, ControlLoop

    cfg = config_mod.load_config(args.config)
    if args.rate_hz is not None:
        cfg = cfg.with_rate(args.rate_hz)
    if args.sim_initial_tip and not args.sim:
        raise RunError("--sim-initial-tip needs --sim")
    kin = Kinematics.from_config(cfg)
    drive_faults, loop_faults, hid_faults = _parse_faults(args.fault, cfg, args.sim)
    inputs = _make_input(args, cfg, hid_faults)
    scenario = getattr(inputs, "scenario", None)
    duration_s = args.duration if args.duration is not None else inputs.duration_s
    duration_ticks = _duration_ticks(duration_s, cfg)
    out = _out_dir(args)
    try:
        prepare_run_dir(out)
    except RecorderError as exc:
        raise RunError(str(exc)) from None
    for w in cfg.warnings:
        if "placeholder" in w:
            print(f"warning: {w}", file=sys.stderr)

    try:
        inputs.open(0.0)    # a missing space mouse refuses the run before the drives are enabled
    except InputError as exc:
        _remove_if_empty(out)
        raise RunError(str(exc)) from None
    try:
        drives, close_drives, q_meas, can_log = _start_drives(
            args, cfg, kin, scenario.initial_tip_mm if scenario else None, drive_faults, out)
    except BaseException:
        inputs.close()
        _remove_if_empty(out)
        raise
    recorder = None
    try:
        tip0 = bumpless_start(cfg, kin, q_meas)
        clock = SteppedClock() if args.fast else MonotonicClock()
        recorder = Recorder(out, STREAMS)
        applied, problems = apply_realtime(cfg.loop.realtime)
        for line in problems:
            print(f"warning: real-time: {line}", file=sys.stderr)
        period_ns = round(cfg.timing.setpoint_period_s * 1e9)
        start_ns = clock.now_ns() + period_ns
        scheduler = FixedRateScheduler(clock, period_ns, round(cfg.loop.spin_margin_s * 1e9), start_ns)
        inputs.set_start_time(start_ns * 1e-9)
        status = _StatusLine(cfg) if sys.stdout.isatty() else None
        offset_ns = time.time_ns() - time.monotonic_ns()
        # What the tools need to read the records, on disk before the first cycle: a run
        # killed outright (SIGKILL, power) keeps this one, marked "ended": false.
        static = {
            "ended": False, "start_tip_mm": list(tip0), "start_q": list(q_meas),
            "input": inputs.name,
            "mode": ("sim" if args.sim else "hardware") + (" stepped" if args.fast else " real-time"),
            "config": str(cfg.source), "rate_hz": cfg.timing.rate_hz,
            "setpoint_period_s": cfg.timing.setpoint_period_s,
            "input_period_s": cfg.timing.input_period_s, "accel_time_s": cfg.timing.accel_time_s,
            "faults": list(args.fault), "realtime_applied": applied,
            "realtime_problems": problems, "monotonic_to_wall_offset_ns": offset_ns,
        }
        try:
            write_summary(out, static)
        except OSError as exc:
            raise RunError(f"cannot write {out / SUMMARY_FILE}: {exc.strerror or exc}") from None
        with _Signals() as signals:
            loop = ControlLoop(cfg, kin, inputs, drives, recorder, scheduler,
                               start_tip_mm=tip0, start_q=q_meas, duration_ticks=duration_ticks,
                               stop_request=signals, status=status, loop_faults=loop_faults)
            result = loop.run()
        if status is not None:
            status.end()
    finally:
        restore_gc(cfg.loop.realtime)
        inputs.close()
        close_drives()
        record_report = recorder.close() if recorder is not None else None

    summary = {
        "final_tip_mm": list(result.final_tip_mm),
        "start_tip_mm": list(tip0),
        "start_q": list(q_meas),
        "final_q": list(result.final_q),
        "cycles": result.cycles,
        "overruns": result.overruns,
        "skipped_deadlines": result.skipped_deadlines,
        "max_abs_accel_mm_s2": max(result.max_abs_accel_mm_s2),
        "max_abs_accel_per_axis_mm_s2": list(result.max_abs_accel_mm_s2),
        "watchdog_events": [{"time_s": ev.tick * cfg.timing.setpoint_period_s, "tick": ev.tick,
                             "kind": ev.kind, "detail": ev.detail} for ev in result.events],
        "stop_reason": result.stop_reason,
        "standstill_time_s": (None if result.standstill_tick is None
                              else result.standstill_tick * cfg.timing.setpoint_period_s),
        "setpoints_sent": result.setpoints_sent,
        "setpoints_held": result.setpoints_held,
        "records": record_report,
        "drive_counters": dict(drives.counters),
        "can_log": None if can_log is None else {
            "frames": can_log.frames, "frames_lost": can_log.frames_lost, "error": can_log.error},
        "input": inputs.name,
        # Deflection values outside [-1, 1] (clamped) and NaN/inf (zeroed), by the mapper.
        "input_clamped": loop.mapper.clamped_count,
        "input_non_finite": loop.mapper.nan_count,
        "mode": ("sim" if args.sim else "hardware") + (" stepped" if args.fast else " real-time"),
        "config": str(cfg.source),
        "rate_hz": cfg.timing.rate_hz,
        "setpoint_period_s": cfg.timing.setpoint_period_s,
        "input_period_s": cfg.timing.input_period_s,
        "accel_time_s": cfg.timing.accel_time_s,
        "faults": list(args.fault),
        "realtime_applied": applied,
        "realtime_problems": problems,
        "monotonic_to_wall_offset_ns": offset_ns,
    }
    summary["ended"] = True
    _print_summary(out, summary)
    if can_log is not None and can_log.error:
        print(f"athena-hil run: error: {can_log.error}: {can_log.frames_lost} frames not logged",
              file=sys.stderr)
    try:
        write_summary(out, summary)
    except OSError as exc:   # e.g. the disk that filled up during the run
        print(f"athena-hil run: error: cannot write {out / SUMMARY_FILE}: "
              f"{exc.strerror or exc}; the one written at start remains", file=sys.stderr)
        return EXIT_RECORD_INCOMPLETE
    lost = record_report["records_lost"] if record_report else 0
    return 0 if lost == 0 and not (can_log and can_log.error) else EXIT_RECORD_INCOMPLETE


def write_summary(out: Path, summary: dict) -> None:
    """Replace ``out/summary.json`` atomically: a reader (or a kill) never sees half a file."""
    tmp = out / (SUMMARY_FILE + ".tmp")
    try:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, out / SUMMARY_FILE)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def _remove_if_empty(path: Path) -> None:
    """A run that could not start leaves no empty run directory behind."""
    try:
        path.rmdir()
    except OSError:
        pass


def _print_summary(out: Path, s: dict) -> None:
    tip = ", ".join(f"{c:.3f}" for c in s["final_tip_mm"])
    print(f"run: {s['mode']}, input {s['input']}, {s['cycles']} cycles at {s['rate_hz']:g} Hz, "
          f"{s['overruns']} overruns")
    print(f"final tip: [{tip}] mm; max |a| = {s['max_abs_accel_mm_s2']:.3f} mm/s^2")
    still = s["standstill_time_s"]
    print(f"stop: {s['stop_reason']}; "
          + (f"at standstill at {still:.3f} s" if still is not None else "no controlled standstill")
          + f"; watchdog events: {len(s['watchdog_events'])}")
    for ev in s["watchdog_events"][:10]:
        print(f"  {ev['time_s']:8.3f} s  {ev['kind']}: {ev['detail']}")
    rec = s["records"] or {}
    print(f"records lost: {rec.get('records_lost')}; files in {out}/")
