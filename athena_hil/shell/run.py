"""``athena-hil run``: the main job, on the simulated drives or the real robot.

It wires the shell around the loop, in named steps: :func:`plan_run` checks every
argument before anything starts (a bad one is :class:`RunError`, exit 2, and leaves
no run directory); :func:`create_run_dir` makes the run's own directory, never
shared; :func:`start_run` opens the input, starts and enables the drives (the
in-process simulator on a virtual bus with ``--sim``, else the configured bus) and
makes the bumpless start (a refusal is :class:`StartRefused`, exit 5); the loop
runs with the recorder and the signal handling; the end writes ``summary.json``
with the run's outcome (:mod:`athena_hil.shell.outcome`) and returns its exit
status.  A run leaves ``trajectory.csv``, ``timing.csv``, ``events.csv``,
``can.log`` and ``summary.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import math
import os
import secrets
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from athena_hil import config as config_mod
from athena_hil.cli.busargs import add_bus_arguments, apply_bus_arguments
from athena_hil.config import RobotConfig
from athena_hil.core.kinematics import FKError, Kinematics
from athena_hil.inputs.scenario import ScenarioError
from athena_hil.inputs.sources import INPUT_KINDS, InputError, InputSource, make_input
from athena_hil.shell import outcome as outcome_mod
from athena_hil.shell.homing import add_homing_arguments, homing_gate
from athena_hil.shell.realtime import apply_realtime
from athena_hil.shell.recorder import Recorder, RecorderError
from athena_hil.shell.timebase import FixedRateScheduler, MonotonicClock, SteppedClock

if TYPE_CHECKING:
    from athena_hil.drivers.base import Drives
    from athena_hil.shell.loop import ControlLoop, RunResult

LOOP_FAULT_KINDS = ("overrun",)
DEFAULT_RUNS_DIR = Path("runs")
SUMMARY_FILE = "summary.json"
# A --fast run past either bound needs --yes-long: simulated time and disk go fast.
FAST_RUN_LIMIT_S = 3600.0
RECORD_LIMIT_BYTES = 1_000_000_000
# The record size estimate: a CSV value with its comma (about 9.5 bytes on the moving rows
# of the paper run's trajectory.csv, repr floats reach 24), a can.log line (about 61 bytes).
BYTES_PER_VALUE = 12
BYTES_PER_CAN_FRAME = 64


class RunError(Exception):
    """The run cannot start: an argument, the config, a scenario, a replay record or a
    fault spec is wrong (exit 2); the message says what and what is expected."""


class StartRefused(RunError):
    """The start was refused before the first cycle (exit 5): no input device, drives that
    do not answer or enable, a measured pose outside the limits, no recorder.
    ``category`` names what refused (input, drive, pose, recorder)."""

    def __init__(self, message: str, category: str):
        super().__init__(message)
        self.category = category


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
    p.add_argument("--fault-reset", action="store_true",
                   help="reset a drive found in FAULT at start (controlword bit 7, rising edge) "
                        "and go on; without it such a drive refuses the start, naming its 0x603F "
                        "error code (also drives.fault_reset_on_start)")
    p.add_argument("--out", metavar="DIR",
                   help="run directory, created new (an existing one is refused); default "
                        "runs/<date>-<time>.<microseconds>-<suffix>/")
    p.add_argument("--fast", action="store_true",
                   help="stepped clock: run as fast as the CPU allows (same code, simulated time)")
    p.add_argument("--yes-long", action="store_true",
                   help=f"with --fast: run even past {FAST_RUN_LIMIT_S:g} s of simulated time, "
                        f"{RECORD_LIMIT_BYTES / 1e9:g} GB of estimated records, or without a "
                        "duration")
    add_bus_arguments(p)
    add_homing_arguments(p)


# --------------------------------------------------------------------------- the plan
@dataclasses.dataclass(frozen=True, slots=True)
class TimedFault:
    """A ``--fault`` as given, with the tick it acts at."""
    text: str
    at_tick: int


@dataclasses.dataclass(frozen=True, slots=True)
class Faults:
    """The ``--fault`` options, by who injects them."""
    drive: tuple            # drivers FaultSpec: the simulator's
    loop: tuple             # loop LoopFault: stalls of the loop itself
    hid: tuple              # sim.hid HidFault: the simulated space mouse's
    timed: tuple[TimedFault, ...]


@dataclasses.dataclass(frozen=True, slots=True)
class RunPlan:
    """Everything a run needs, checked before anything starts."""
    cfg: RobotConfig
    kin: Kinematics
    inputs: InputSource                         # made, not opened
    faults: Faults
    duration_ticks: int | None                  # None: until stopped
    sim_tip_mm: tuple[float, float, float] | None   # where the simulated drives stand
    mode: str                                   # "sim stepped", "hardware real-time", ...


def plan_run(args: argparse.Namespace) -> RunPlan:
    """Check every argument, the config and the input files; nothing is started or created.
    Raises :class:`RunError` naming what is wrong."""
    cfg = config_mod.load_config(args.config)
    if args.rate_hz is not None:
        cfg = cfg.with_rate(args.rate_hz)
    if args.sim_initial_tip and not args.sim:
        raise RunError("--sim-initial-tip needs --sim")
    if args.sim and any(getattr(args, k, None) is not None for k in ("interface", "channel", "bitrate")):
        raise RunError("-i/--interface, -c/--channel, -b/--bitrate name the bus of real drives; "
                       "--sim runs on an in-process virtual bus (for simulated drives on a real "
                       "or virtual CAN bus: athena-hil sim-drives, then run without --sim)")
    cfg = apply_bus_arguments(cfg, args)
    kin = Kinematics.from_config(cfg)
    faults = _parse_faults(args.fault, cfg, args.sim)
    inputs = _make_input(args, cfg, faults.hid)
    duration_s = args.duration if args.duration is not None else inputs.duration_s
    duration_ticks = _duration_ticks(duration_s, cfg)
    sim_tip = _sim_start_tip(args, cfg, kin, getattr(inputs, "scenario", None)) if args.sim else None
    if args.fast and not args.yes_long:
        _check_fast_run_size(cfg, duration_ticks, args.sim)
    for w in cfg.warnings:
        if "placeholder" in w:
            print(f"warning: {w}", file=sys.stderr)
    for line in _fault_time_warnings(faults, duration_ticks, cfg):
        print(f"warning: {line}", file=sys.stderr)
    mode = ("sim" if args.sim else "hardware") + (" stepped" if args.fast else " real-time")
    return RunPlan(cfg, kin, inputs, faults, duration_ticks, sim_tip, mode)


def _duration_ticks(duration_s: float | None, cfg: RobotConfig) -> int | None:
    if duration_s is None:
        return None
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise RunError(f"--duration: found {duration_s!r}, expected a number of seconds > 0")
    return round(duration_s / cfg.timing.setpoint_period_s)


def _parse_faults(specs: list[str], cfg: RobotConfig, sim: bool) -> Faults:
    """Split --fault strings into simulator faults, faults of the loop itself and faults
    of the simulated space mouse."""
    from athena_hil.drivers.faults import parse_fault_for_config

    drive, loop, hid, timed = [], [], [], []
    for text in specs:
        kind = text.split("@", 1)[0]
        try:
            if kind in LOOP_FAULT_KINDS:
                fault = _parse_loop_fault(text, cfg)
                loop.append(fault)
            elif kind.startswith("hid_"):
                from athena_hil.sim.hid import parse_hid_fault

                fault = parse_hid_fault(text, cfg.timing.setpoint_period_s)
                hid.append(fault)
            elif not sim:
                raise RunError(f"--fault {text!r}: simulator faults need --sim")
            else:
                fault = parse_fault_for_config(text, cfg)
                drive.append(fault)
        except ValueError as exc:
            raise RunError(f"--fault {text!r}: {exc}") from None
        timed.append(TimedFault(text, fault.at_tick))
    return Faults(tuple(drive), tuple(loop), tuple(hid), tuple(timed))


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


def _fault_time_warnings(faults: Faults, duration_ticks: int | None, cfg: RobotConfig) -> list[str]:
    """A line for each fault that comes at or after the end of the run (it acts at most on
    the final stop); the simulator's faults say so in their own words."""
    from athena_hil.drivers.faults import fault_time_warning

    if duration_ticks is None:
        return []
    t_s = cfg.timing.setpoint_period_s
    lines = [w for w in (fault_time_warning(f, duration_ticks, t_s) for f in faults.drive) if w]
    for timed in faults.timed:
        kind = timed.text.split("@", 1)[0]
        if (kind in LOOP_FAULT_KINDS or kind.startswith("hid_")) and timed.at_tick >= duration_ticks:
            lines.append(f"fault {timed.text} comes at {timed.at_tick * t_s:g} s, not before the "
                         f"end of the run at {duration_ticks * t_s:g} s: it acts at most on the "
                         "stop, if at all")
    return lines


def _make_input(args, cfg: RobotConfig, hid_faults=()) -> InputSource:
    kind = args.input or ("replay" if args.replay else "scenario" if args.sim else "spacemouse")
    if kind == "sim-spacemouse" and not args.sim:
        raise RunError("--input sim-spacemouse needs --sim: a simulated hand drives only "
                       "simulated drives")
    simulated = None
    if kind == "sim-spacemouse":
        from athena_hil.sim.hid import SimulatedSpaceMouseInput  # lazily: needs pyspacemouse
        simulated = SimulatedSpaceMouseInput
    try:
        return make_input(kind, scenario=args.scenario, cfg=cfg,
                          replay=Path(args.replay) if args.replay else None, hid_faults=hid_faults,
                          simulated_source=simulated)
    except (InputError, ScenarioError) as exc:
        raise RunError(str(exc)) from None


def _sim_start_tip(args, cfg: RobotConfig, kin: Kinematics, scenario) -> tuple[float, float, float]:
    """Where the simulated drives stand: --sim-initial-tip, the scenario's or the config's
    initial tip; refused if not finite or unreachable, and a scenario's also outside the
    limits (a scripting error; --sim-initial-tip stands for drives found elsewhere: the
    bumpless start refuses those)."""
    scenario_tip = scenario.initial_tip_mm if scenario is not None else None
    tip = args.sim_initial_tip or scenario_tip or cfg.initial_tip_mm
    source = ("--sim-initial-tip" if args.sim_initial_tip else
              f"{args.scenario}: key 'initial_tip_mm'" if scenario_tip else
              f"{cfg.source}: key 'initial_tip_mm'")
    if not all(math.isfinite(c) for c in tip):
        raise RunError(f"{source}: found {list(tip)} mm, expected three finite numbers (mm)")
    diag = kin.diagnose(tip)
    if not diag.reachable:
        raise RunError(f"{source}: {list(tip)} mm is unreachable: "
                       f"{', '.join(diag.conditions) or 'on a boundary'}")
    if scenario_tip and not args.sim_initial_tip:
        from athena_hil.core.watchdog import Watchdog

        problems = Watchdog(cfg, kin).check_pose(tip, 0.0)
        if problems:
            raise RunError(f"{source}: {list(tip)} mm is outside the limits: "
                           f"{'; '.join(problems)}; expected a start tip inside them")
    return tuple(float(c) for c in tip)


def estimated_record_bytes(cfg: RobotConfig, cycles: int, *, can_log: bool) -> int:
    """About how many bytes a run of ``cycles`` cycles records: every value of the per-cycle
    streams (trajectory.csv, timing.csv) and, with ``can_log``, the frames of a cycle (SYNC,
    an RPDO and a TPDO per drive, one more for heartbeats and the rest)."""
    from athena_hil.shell.records import EVENTS, STREAMS

    values = sum(len(s.columns) for s in STREAMS if s is not EVENTS)
    frames = 2 + 2 * len(cfg.drives.axes) if can_log else 0
    return cycles * (values * BYTES_PER_VALUE + frames * BYTES_PER_CAN_FRAME)


def _check_fast_run_size(cfg: RobotConfig, duration_ticks: int | None, sim: bool) -> None:
    """A --fast run past an hour of simulated time or a gigabyte of records needs --yes-long."""
    if duration_ticks is None:
        raise RunError("--fast without a duration (a space-mouse run) goes on at CPU speed "
                       "until Ctrl-C; give --duration S, or add --yes-long")
    sim_s = duration_ticks * cfg.timing.setpoint_period_s
    size = estimated_record_bytes(cfg, duration_ticks + 1, can_log=sim)
    if sim_s > FAST_RUN_LIMIT_S or size > RECORD_LIMIT_BYTES:
        raise RunError(f"--fast: {sim_s:g} s of simulated time ({duration_ticks} cycles, about "
                       f"{size / 1e9:.2g} GB of records), expected at most {FAST_RUN_LIMIT_S:g} s "
                       f"and {RECORD_LIMIT_BYTES / 1e9:g} GB; add --yes-long to run it")


# --------------------------------------------------------------------------- the run directory
def default_run_name(now: _dt.datetime, suffix: str) -> str:
    """``YYYYmmdd-HHMMSS.ffffff-SUFFIX``: sorts by start time; the suffix tells apart runs
    started in the same microsecond."""
    return f"{now:%Y%m%d-%H%M%S.%f}-{suffix}"


def create_run_dir(out: str | None) -> Path:
    """The run's own new directory, created exclusively (mkdir, never exist_ok): ``--out``
    if given (refused if it exists), else a unique name under runs/ (retried on a clash)."""
    if out:
        path = Path(out)
        _make_parent(path)
        try:
            path.mkdir()
        except FileExistsError:
            raise RunError(_existing_out_message(path)) from None
        except OSError as exc:
            raise RunError(f"--out {path}: cannot create the run directory: "
                           f"{exc.strerror or exc}") from None
        return path
    for _ in range(100):
        path = DEFAULT_RUNS_DIR / default_run_name(_dt.datetime.now(), secrets.token_hex(3))
        _make_parent(path)
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
        except OSError as exc:
            raise RunError(f"cannot create the run directory {path}: {exc.strerror or exc}") from None
    raise RunError(f"cannot find a new run directory name under {DEFAULT_RUNS_DIR}/; give --out DIR")


def _make_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot create {path.parent}/ for the run directory {path.name}: "
                       f"{exc.strerror or exc}") from None


def _existing_out_message(path: Path) -> str:
    if not path.is_dir():
        return f"--out {path}: exists and is not a directory; expected a new directory"
    if any(path.iterdir()):
        return (f"run directory {path} already holds a run; choose another --out "
                "(runs are never overwritten)")
    return (f"--out {path}: the directory exists already; expected a new path (a run creates "
            "its own directory, never shared)")


def _remove_if_empty(path: Path) -> bool:
    """True if ``path`` is gone: a run that could not start leaves no empty directory."""
    try:
        path.rmdir()
        return True
    except OSError:
        return not path.exists()


# --------------------------------------------------------------------------- the start
@dataclasses.dataclass(frozen=True, slots=True)
class StartedRun:
    """Input open, drives at ``q_meas`` (configured and measured by :func:`start_run`,
    enabled there by :func:`enable_drives`), the bumpless start tip."""
    drives: Drives
    close_drives: Callable[[], None]
    q_meas: tuple[float, ...]
    can_log: object | None      # the can.log writer (frames, frames_lost, error)
    tip0_mm: tuple[float, float, float]


def start_run(args, plan: RunPlan, out: Path) -> StartedRun:
    """Open the input, start the drives and measure where they stand (not yet enabled),
    check the measured pose; on a refusal everything opened is closed again and
    :class:`StartRefused` says why."""
    try:
        plan.inputs.open(0.0)    # a missing space mouse refuses the run before the drives are enabled
    except InputError as exc:
        raise StartRefused(str(exc), "input") from None
    try:
        drives, close_drives, q_meas, can_log = _start_drives(args, plan, out)
    except BaseException:
        plan.inputs.close()
        raise
    try:
        tip0 = bumpless_start(plan.cfg, plan.kin, q_meas)
    except BaseException:
        close_drives()
        plan.inputs.close()
        raise
    return StartedRun(drives, close_drives, tuple(q_meas), can_log, tip0)


def _start_drives(args, plan: RunPlan, out: Path):
    """The drive system, configured and its position measured (not enabled); returns
    (drives, closer, measured q, the can.log writer: the simulator's, or the master's
    bus log on real drives)."""
    from athena_hil.drivers.base import DriveError

    cfg = plan.cfg
    homing = homing_gate(cfg, args)
    if args.sim:
        from athena_hil.drivers.simsystem import start_simulated_system

        q123 = plan.kin.ik(plan.sim_tip_mm)
        drives, handle = start_simulated_system(
            cfg, initial_q=(*map(float, q123), 0.0), faults=plan.faults.drive,
            log_path=out / "can.log", stepped=args.fast)
        closer, can_log = handle.close, handle.log
    else:
        from athena_hil.drivers.master import CiA402Drives

        try:
            drives = CiA402Drives.from_config(cfg, bus_log=out / "can.log")
        except DriveError as exc:
            raise StartRefused(str(exc), "drive") from None
        closer, can_log = drives.close, drives.bus.log
    drives.before_configure = homing
    try:
        drives.configure()
        q_meas = drives.measure(0)
    except DriveError as exc:
        closer()
        raise StartRefused(f"drive start-up failed: {exc}", "drive") from None
    except BaseException:       # a signal during the start: the drives disabled, the bus closed
        closer()
        raise
    return drives, closer, q_meas, can_log


def enable_drives(args, plan: RunPlan, started: StartedRun) -> None:
    """Enable the drives, the last step before the loop runs: the recorder, the real-time
    settings, the loop itself and every other slow step of the start come before it, so the
    SYNC the master keeps going from the first enable command to the loop's first cycle has
    no gap (a drive with a SYNC watchdog faults on one).  The loop starts from the measured
    pose (``started``): a drive that the enable finds moved by more than a tenth of its
    following-error window since is refused.  A refusal is :class:`StartRefused`, with the
    drives disabled (confirmed by statusword)."""
    from athena_hil.drivers.base import DriveError

    cfg = plan.cfg
    try:
        q = started.drives.enable(0, fault_reset=args.fault_reset or cfg.drives.fault_reset_on_start)
    except DriveError as exc:
        raise StartRefused(f"drive start-up failed: {exc}", "drive") from None
    for ax, was, now, window in zip(cfg.drives.axes, started.q_meas, q,
                                    cfg.drives.following_error_window, strict=True):
        if not abs(now - was) <= 0.1 * window:
            raise StartRefused(f"{ax.name} (node {ax.node_id}) moved from {was:.6g} to {now:.6g} "
                               f"between the measurement and the enable, expected it at rest "
                               f"(within {0.1 * window:g}, a tenth of its following-error "
                               "window); refusing to start", "pose")


def bumpless_start(cfg: RobotConfig, kin: Kinematics, q_meas) -> tuple[float, float, float]:
    """The tip of the measured joint positions (FK); refuses poses outside reach or limits."""
    from athena_hil.core.watchdog import Watchdog

    q123 = [float(c) for c in q_meas[:3]]
    if not all(math.isfinite(c) for c in q_meas):
        raise StartRefused(f"the drives report non-finite positions {list(q_meas)}; "
                           "refusing to enable", "pose")
    try:
        tip = tuple(float(c) for c in kin.fk(q123, tip_guess_mm=cfg.initial_tip_mm))
    except FKError as exc:
        raise StartRefused(f"measured pose q = {q123} has no reachable tip: {exc}; "
                           "refusing to enable", "pose") from None
    problems = Watchdog(cfg, kin).check_pose(tip, float(q_meas[3]))
    if problems:
        raise StartRefused(f"measured pose q = {[round(c, 6) for c in q_meas]} (tip "
                           f"{[round(c, 3) for c in tip]} mm) is outside the limits: "
                           f"{'; '.join(problems)}; refusing to enable", "pose")
    return tip


def _leave_refused(out: Path, args, plan: RunPlan, exc: StartRefused) -> StartRefused:
    """The run directory after a refused start: removed if the start wrote nothing, else
    kept with a summary.json whose outcome is ``refused``; returns the error to raise."""
    if _remove_if_empty(out):
        return exc
    summary = {"ended": True, **outcome_mod.refused(exc.category).as_json(),
               "refused": str(exc), **_plan_facts(args, plan)}
    try:
        write_summary(out, summary)
    except OSError:
        return exc
    return StartRefused(f"{exc}; {out}/ keeps what the start wrote (summary.json: refused)",
                        exc.category)


def _leave_interrupted(out: Path, args, plan: RunPlan, exc: KeyboardInterrupt,
                      started: "StartedRun | None") -> int:
    """The run directory after a start interrupted by SIGINT/SIGTERM: removed if the start
    wrote nothing, else its summary.json is the start's, ended, with the outcome and the
    drives' stop report (where the drives were started); returns the exit status."""
    outcome = outcome_mod.interrupted_start()
    stop = None if started is None else getattr(started.drives, "stop_report", None)
    if stop is not None and not stop.all_confirmed:
        outcome = outcome.with_disable_unconfirmed(stop.describe())
    if _remove_if_empty(out):
        return outcome.exit_code
    try:
        facts = json.loads((out / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        facts = {}
    summary = {**facts, **_plan_facts(args, plan), **outcome.as_json(), "ended": True,
               "interrupted": str(exc) or "interrupted during the start",
               "drives_stop": None if stop is None else stop.as_json()}
    try:
        write_summary(out, summary)
    except OSError:
        return outcome.with_record_incomplete().exit_code
    return outcome.exit_code


# --------------------------------------------------------------------------- the loop
@dataclasses.dataclass(frozen=True, slots=True)
class EndedRun:
    """What the loop left: its result, the loop (its mapper's counters), the recorder's
    report and the facts written at the start."""
    result: RunResult
    loop: ControlLoop           # its mapper's counters go to the summary
    record_report: dict
    facts: dict


def run_main(args: argparse.Namespace) -> int:
    """Run the main job; returns the exit status (:mod:`athena_hil.shell.outcome`: 0 the
    run ended as asked, 4 a fault stopped it, 6 its record is incomplete).

    An argument, the config or an input file that is wrong raises :class:`RunError`
    before anything starts (exit 2, no run directory).  A refused start raises
    :class:`StartRefused` (exit 5); its run directory is removed, or kept with a
    summary.json saying ``refused`` if the start wrote something (the simulator's can.log).
    A full disk during the run is a recorder failure: the robot makes a controlled stop.
    """
    plan = plan_run(args)
    out = create_run_dir(args.out)
    # From before the first enable command: a signal during the start interrupts it (the
    # drives end disabled on the way out, exit 130); in the loop it is a stop request.
    with _Signals() as signals:
        started = None
        try:
            started = start_run(args, plan, out)
            ended = _run_loop(args, plan, started, out, signals)
        except StartRefused as exc:
            raise _leave_refused(out, args, plan, exc) from None
        except KeyboardInterrupt as exc:
            code = _leave_interrupted(out, args, plan, exc, started)
            if code == outcome_mod.EXIT_INTERRUPTED:
                raise
            print(f"athena-hil run: interrupted during the start ({exc}), and a drive was not "
                  f"confirmed disabled: see {out / SUMMARY_FILE}", file=sys.stderr)
            return code
        except BaseException:
            _remove_if_empty(out)
            raise
        return _finish(out, started, ended)


def _run_loop(args, plan: RunPlan, started: StartedRun, out: Path, signals: "_Signals") -> EndedRun:
    """The recorder, the real-time settings, the start summary, then the loop until it has
    stopped the robot; the input, the drives and the recorder are closed on every way out."""
    # The loop pulls in every stage; imported here so other subcommands start fast.
    from athena_hil.shell.loop import ControlLoop
    from athena_hil.shell.records import STREAMS

    cfg = plan.cfg
    recorder = realtime = None
    try:
        try:
            recorder = Recorder(out, STREAMS)
        except RecorderError as exc:
            raise StartRefused(f"the recorder cannot start: {exc}", "recorder") from None
        # Once the simulator's thread and the recorder's writer exist.
        realtime = apply_realtime(cfg.loop.realtime, recorder_pid=recorder.writer_pid,
                                  stepped=args.fast)
        for line in realtime.report.stderr_lines():
            print(line, file=sys.stderr)
        clock = SteppedClock() if args.fast else MonotonicClock()
        period_ns = round(cfg.timing.setpoint_period_s * 1e9)
        start_ns = clock.now_ns() + period_ns
        scheduler = FixedRateScheduler(clock, period_ns, round(cfg.loop.spin_margin_s * 1e9), start_ns)
        plan.inputs.set_start_time(start_ns * 1e-9)
        facts = {"ended": False, "outcome": None, **_plan_facts(args, plan),
                 "start_tip_mm": list(started.tip0_mm), "start_q": list(started.q_meas),
                 **realtime.report.summary_fields(),
                 "monotonic_to_wall_offset_ns": time.time_ns() - time.monotonic_ns()}
        # What the tools need to read the records, on disk before the first cycle: a run
        # killed outright (SIGKILL, power) keeps this one, marked "ended": false.
        try:
            write_summary(out, facts)
        except OSError as exc:
            raise StartRefused(f"cannot write {out / SUMMARY_FILE}: {exc.strerror or exc}",
                               "recorder") from None
        status = _StatusLine(cfg) if sys.stdout.isatty() else None
        loop = ControlLoop(cfg, plan.kin, plan.inputs, started.drives, recorder, scheduler,
                           start_tip_mm=started.tip0_mm, start_q=started.q_meas,
                           duration_ticks=plan.duration_ticks, stop_request=signals,
                           status=status, loop_faults=plan.faults.loop)
        enable_drives(args, plan, started)
        print(f"run: started, recording to {out}/ (Ctrl-C stops)", flush=True)
        if not args.fast:
            # The first deadline on the drives' SYNC grid: the master keeps SYNC going until
            # the loop's first cycle sends it, so the drives see no gap.
            scheduler.next_deadline_ns = started.drives.hand_over(clock.now_ns() + period_ns)
            plan.inputs.set_start_time(scheduler.next_deadline_ns * 1e-9)
        signals.raising = False        # from here a signal is the loop's stop request
        result = loop.run()
        if status is not None:
            status.end()
    finally:
        if realtime is not None:
            realtime.restore()
        plan.inputs.close()
        started.close_drives()
        record_report = recorder.close() if recorder is not None else None
    return EndedRun(result, loop, record_report, facts)


def _plan_facts(args, plan: RunPlan) -> dict:
    """The summary.json keys known before the start (what the tools need to read a record)."""
    t = plan.cfg.timing
    return {"input": plan.inputs.name, "mode": plan.mode, "config": str(plan.cfg.source),
            "rate_hz": t.rate_hz, "setpoint_period_s": t.setpoint_period_s,
            "input_period_s": t.input_period_s, "accel_time_s": t.accel_time_s,
            "send_policy": plan.cfg.loop.send_policy.value, "faults": list(args.fault)}


# --------------------------------------------------------------------------- the end
def _finish(out: Path, started: StartedRun, ended: EndedRun) -> int:
    """Classify the run, print and write its summary; returns the exit status."""
    report, can_log = ended.record_report, started.can_log
    complete = report["records_lost"] == 0 and not (can_log is not None and can_log.error)
    outcome = outcome_mod.classify(ended.result, record_complete=complete)
    stop = getattr(started.drives, "stop_report", None)     # the CiA 402 master's
    if stop is not None and not stop.all_confirmed:
        outcome = outcome.with_disable_unconfirmed(stop.describe())
    summary = {**ended.facts, **_result_facts(ended, started), **outcome.as_json(), "ended": True,
               "drives_stop": None if stop is None else stop.as_json()}
    _print_summary(out, summary, outcome)
    if can_log is not None and can_log.error:
        print(f"athena-hil run: error: {can_log.error}: {can_log.frames_lost} frames not logged",
              file=sys.stderr)
    try:
        write_summary(out, summary)
    except OSError as exc:   # e.g. the disk that filled up during the run
        print(f"athena-hil run: error: cannot write {out / SUMMARY_FILE}: "
              f"{exc.strerror or exc}; the one written at start remains", file=sys.stderr)
        return outcome.with_record_incomplete().exit_code
    return outcome.exit_code


def _result_facts(ended: EndedRun, started: StartedRun) -> dict:
    """The summary.json keys of what the loop did."""
    r, t_s = ended.result, ended.loop.cfg.timing.setpoint_period_s
    can_log = started.can_log
    return {
        # Where the drives are (the tip of their last feedback; None without feedback), and
        # the setpoint they were told to hold with its tip.
        "final_tip_mm": None if r.final_measured_tip_mm is None else list(r.final_measured_tip_mm),
        "final_q": list(r.final_measured_q),
        "final_commanded_tip_mm": list(r.final_commanded_tip_mm),
        "final_commanded_q": list(r.final_q),
        "cycles": r.cycles,
        "overruns": r.overruns,
        "skipped_deadlines": r.skipped_deadlines,
        "max_abs_accel_mm_s2": max(r.max_abs_accel_mm_s2),
        "max_abs_accel_per_axis_mm_s2": list(r.max_abs_accel_mm_s2),
        "watchdog_events": [{"time_s": ev.tick * t_s, "tick": ev.tick, "kind": ev.kind,
                             "detail": ev.detail, "node_id": ev.node_id} for ev in r.events],
        "stop_reason": r.stop_reason,
        "standstill_time_s": None if r.standstill_tick is None else r.standstill_tick * t_s,
        "setpoints_sent": r.setpoints_sent,
        "setpoints_held": r.setpoints_held,
        "records": ended.record_report,
        "drive_counters": dict(started.drives.counters),
        "can_log": None if can_log is None else {
            "frames": can_log.frames, "frames_lost": can_log.frames_lost, "error": can_log.error},
        # Deflection values outside [-1, 1] (clamped) and NaN/inf (zeroed), by the mapper.
        "input_clamped": ended.loop.mapper.clamped_count,
        "input_non_finite": ended.loop.mapper.nan_count,
    }


def write_summary(out: Path, summary: dict) -> None:
    """Replace ``out/summary.json`` atomically: a reader (or a kill) never sees half a file."""
    tmp = out / (SUMMARY_FILE + ".tmp")
    try:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, out / SUMMARY_FILE)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def _print_summary(out: Path, s: dict, outcome: outcome_mod.Outcome) -> None:
    def fmt(tip) -> str:
        return "no feedback" if tip is None else "[" + ", ".join(f"{c:.3f}" for c in tip) + "] mm"

    print(f"run: {s['mode']}, input {s['input']}, {s['cycles']} cycles at {s['rate_hz']:g} Hz, "
          f"{s['overruns']} overruns")
    print(f"final tip: {fmt(s['final_tip_mm'])} measured, {fmt(s['final_commanded_tip_mm'])} "
          f"commanded; max |a| = {s['max_abs_accel_mm_s2']:.3f} mm/s^2")
    still = s["standstill_time_s"]
    print(f"stop: {s['stop_reason']}; "
          + (f"at standstill at {still:.3f} s" if still is not None else "no controlled standstill")
          + f"; watchdog events: {len(s['watchdog_events'])}")
    for ev in s["watchdog_events"][:10]:
        print(f"  {ev['time_s']:8.3f} s  {ev['kind']}: {ev['detail']}")
    rec = s["records"] or {}
    print(f"records lost: {rec.get('records_lost')}; files in {out}/")
    print(f"outcome: {outcome.describe()}")


# --------------------------------------------------------------------------- helpers of the loop
class _Signals:
    """SIGINT/SIGTERM become a stop request named after the signal.  While ``raising``
    (the start, before the loop runs) the first one also raises KeyboardInterrupt, so the
    start unwinds through its clean-up (the drives end disabled); a later one only records."""

    def __init__(self):
        self.received: str | None = None
        self.raising = True
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        first = self.received is None
        self.received = signal.Signals(signum).name
        if self.raising and first:
            raise KeyboardInterrupt(f"{self.received} during the start")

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
