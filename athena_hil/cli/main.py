"""The ``athena-hil`` command line.

Each subcommand is registered by a ``_add_*`` function that sets ``func`` on its
parser; ``func(args)`` returns the exit code.  Errors a person can act on
(bad config, unreachable tip, missing device) are printed as one line on stderr,
never as a traceback: exit 2 for a bad argument, config or input file; ``run``
has its own codes for a refused start, a fault stop and a recorder failure
(:mod:`athena_hil.shell.outcome`).  A reader that closes the output pipe early
(``athena-hil fk ... --json | head``) does not change the exit status.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import signal
import sys
import textwrap
import threading

from athena_hil import config as config_mod
from athena_hil.cli import bringup
from athena_hil.cli.busargs import add_bus_arguments, apply_bus_arguments
from athena_hil.config import ConfigError
from athena_hil.shell.outcome import (
    EXIT_FAULT_STOP,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_RECORDER_FAILURE,
    EXIT_REFUSED,
    EXIT_USAGE_ERROR,
    RUN_EXIT_CODES,
)


class UserError(Exception):
    """An error the user can act on; printed without a traceback."""


def _add_check_config(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check-config", help="validate a robot.yaml and print it with derived values")
    p.add_argument("path", nargs="?", default=str(config_mod.DEFAULT_CONFIG_PATH))
    p.add_argument("--json", action="store_true", help="print as JSON")
    add_bus_arguments(p)
    p.set_defaults(func=_cmd_check_config)


def _cmd_check_config(args: argparse.Namespace) -> int:
    cfg = config_mod.load_config(args.path)
    cfg = apply_bus_arguments(cfg, args)
    from athena_hil.derived import derived_values

    report = {"config": config_mod.config_as_dict(cfg), "derived": derived_values(cfg)}
    if args.json:
        print(json.dumps(report, indent=2, default=list))
    else:
        _print_tree(report["config"])
        print("derived:")
        _print_tree(report["derived"], indent=1)
    for w in (*cfg.warnings, *_simulator_homing_notes(cfg)):
        print(f"warning: {w}", file=sys.stderr)
    print(f"{args.path}: OK", file=sys.stderr)
    return 0


def _simulator_homing_notes(cfg) -> list[str]:
    """The axes whose homing method the drive simulator does not implement: legal on real
    drives, refused by ``run --sim --home``, ``home`` against ``sim-drives`` and the like."""
    from athena_hil.drivers.simhoming import SIM_HOMING_METHODS

    methods = ", ".join(str(m) for m in sorted(SIM_HOMING_METHODS))
    return [f"{cfg.source}: drives.axes[{i}] ({axis.name}): homing method {axis.homing.method} is not one "
            f"the drive simulator implements ({methods}); homing it on the simulator is refused "
            "(SDO abort 0x06090030), real drives may do it"
            for i, axis in enumerate(cfg.drives.axes)
            if axis.homing is not None and axis.homing.method not in SIM_HOMING_METHODS]


def _print_tree(node, indent: int = 0) -> None:
    pad = "  " * indent
    for key, value in node.items():
        if isinstance(value, dict):
            print(f"{pad}{key}:")
            _print_tree(value, indent + 1)
        elif isinstance(value, (list, tuple)) and value and isinstance(value[0], dict):
            print(f"{pad}{key}:")
            for item in value:
                print(f"{pad}  - " + ", ".join(f"{k}: {v}" for k, v in item.items()))
        else:
            print(f"{pad}{key}: {value}")


def _add_run(sub: argparse._SubParsersAction) -> None:
    from athena_hil.shell.run import add_run_arguments

    p = sub.add_parser("run", help="run the bridge: --sim for simulated drives on a virtual CAN bus",
                       description="Run the control loop. With --sim: the in-process drive "
                                   "simulator and, by default, the paper-table1 scenario.",
                       epilog=_exit_status_table(
                           (*RUN_EXIT_CODES, (EXIT_INTERRUPTED, "interrupted by Ctrl-C or SIGTERM before the "
                                                                "loop began, every enabled drive confirmed "
                                                                "disabled")),
                           "summary.json says how the run ended: outcome (completed, operator_stop, "
                           "fault_stop, refused), stop_category and first_fault."),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(p)
    p.set_defaults(func=_cmd_run)


def _exit_status_table(rows, note: str) -> str:
    """An epilog: one wrapped entry per (exit status, meaning), then ``note``."""
    lines = ["exit status:"]
    for code, text in rows:
        lines.append(textwrap.fill(text, width=79, initial_indent=f"  {code:<4} ",
                                   subsequent_indent=" " * 7))
    return "\n".join(lines + ["", textwrap.fill(note, width=79)])


def _cmd_run(args: argparse.Namespace) -> int:
    from athena_hil.shell.run import RunError, StartRefused, run_main

    try:
        return run_main(args)
    except StartRefused as exc:
        print(f"athena-hil run: error: start refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except RunError as exc:
        raise UserError(str(exc)) from None


# --------------------------------------------------------------------------- ik / fk
EXIT_UNREACHABLE = 3   # ik: the tip is outside the workspace; fk: no tip for the joint values


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number (NaN and inf are refused)")
    return value


def _accept_negative_numbers(p: argparse.ArgumentParser) -> None:
    # argparse (before 3.13) takes "-1e2" or "-inf" for an option; these parsers have no
    # option that looks like a number, so let them through to the positionals (and
    # _finite_float refuses -inf/-nan by name instead of a puzzling "arguments are required").
    p._negative_number_matcher = re.compile(r"^-(\d|\.\d|inf|nan)", re.IGNORECASE)


def _json_number(value):
    """None for a value JSON cannot hold (an undefined margin is -inf)."""
    return value if value is not None and math.isfinite(value) else None


# The ik output's names for the kinematic margins: the two insertion margins say what they
# measure, so that they are not read as the configured workspace limits (limits.workspace.
# l_ins_mm, the watchdog's l_ins_min / l_ins_max boundaries).
IK_MARGIN_NAMES = {"l_ins_min": "l_ins_above_rcm", "l_ins_max": "l_ins_below_L",
                   "E2": "E2", "E2_low": "E2_low", "h": "h", "E3": "E3"}


def configured_limit_margins(cfg, tip_mm, q, det_a_normalised) -> dict[str, float | None]:
    """Margin (> 0 inside) to every configured limit that a pose at rest must respect, keyed
    by the config key (``_min`` / ``_max`` for the ends of an interval), in that key's unit.

    ``tip_mm`` or ``q`` (q1_mm, q2_mm, q3_rad) may be None: their limits are then None.
    watchdog.det_stop is the threshold on |det_A_normalised| below which the robot stops.
    """
    ws, joints = cfg.limits.workspace, cfg.limits.joints
    out: dict[str, float | None] = {}
    l_ins = None if tip_mm is None else math.sqrt(sum(c * c for c in tip_mm))
    out["limits.workspace.l_ins_mm_min"] = None if l_ins is None else l_ins - ws.l_ins_mm[0]
    out["limits.workspace.l_ins_mm_max"] = None if l_ins is None else ws.l_ins_mm[1] - l_ins
    angle = None
    if tip_mm is not None and l_ins > 0:
        cos_angle = sum(a * c for a, c in zip(ws.cone_axis, tip_mm, strict=True)) / l_ins
        angle = math.degrees(math.acos(max(-1.0, min(1.0, cos_angle))))
    out["limits.workspace.cone_half_angle_deg"] = (
        None if angle is None else math.degrees(ws.cone_half_angle_rad) - angle)
    if ws.box_mm is not None:
        for axis, (lo, hi), i in zip("xyz", ws.box_mm, range(3), strict=True):
            out[f"limits.workspace.box_mm.{axis}_min"] = None if tip_mm is None else tip_mm[i] - lo
            out[f"limits.workspace.box_mm.{axis}_max"] = None if tip_mm is None else hi - tip_mm[i]
    for key, (lo, hi), i in zip(("q1_mm", "q2_mm", "q3_rad"), joints.position[:3], range(3), strict=True):
        out[f"limits.joints.{key}_min"] = None if q is None else q[i] - lo
        out[f"limits.joints.{key}_max"] = None if q is None else hi - q[i]
    out["watchdog.det_stop"] = (None if det_a_normalised is None
                                else abs(det_a_normalised) - cfg.watchdog.det_stop)
    return out


def _limits_report(cfg, tip_mm, q, det_a_normalised, reachable: bool) -> dict:
    """``allowed`` (reachable and inside every configured limit), the limits it is outside
    of (config keys) and every limit's margin."""
    margins = configured_limit_margins(cfg, tip_mm, q, det_a_normalised)
    outside = [key for key, m in margins.items() if m is not None and not m > 0]
    return {"allowed": reachable and not outside, "outside_limits": outside,
            "limit_margins": margins}


def _print_limits(report: dict) -> None:
    if report["allowed"]:
        print("allowed: yes (inside every configured limit)")
    elif report["outside_limits"]:
        print("allowed: NO, outside " + "; ".join(
            f"{key} (margin {report['limit_margins'][key]:.6g})" for key in report["outside_limits"]))
    else:
        print("allowed: NO (not reachable)")
    print("limit_margins (> 0 inside, in the unit of the key; - not evaluable):")
    for key, m in report["limit_margins"].items():
        print(f"  {key}: {'-' if m is None else format(m, '.6g')}")


def _add_ik(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ik", help="inverse kinematics of one tip: q1..q3, det(A), reachability, configured limits",
        description="Closed-form IKM of the tip X Y Z (mm, RCM at the origin), docs/kinematics.md; "
                    "whether the tip is reachable (the kinematics) and allowed (inside every "
                    "workspace and joint limit of the config, named by its config key).",
        epilog=f"exit status: 0 reachable (allowed or not: see 'allowed'); {EXIT_UNREACHABLE} "
               f"unreachable (q is null, the failing conditions are named); {EXIT_USAGE_ERROR} bad "
               "arguments or config")
    for axis in "XYZ":
        p.add_argument(axis.lower(), type=_finite_float, metavar=axis, help=f"tip {axis} in mm")
    p.add_argument("--config", default=str(config_mod.DEFAULT_CONFIG_PATH), help="robot.yaml")
    p.add_argument("--json", action="store_true", help="print as JSON")
    _accept_negative_numbers(p)
    p.set_defaults(func=_cmd_ik)


def _cmd_ik(args: argparse.Namespace) -> int:
    from athena_hil.core.kinematics import CONDITIONS, Kinematics

    cfg = config_mod.load_config(args.config)
    kin = Kinematics.from_config(cfg)
    tip = (args.x, args.y, args.z)
    d = kin.diagnose(tip)
    q = [float(v) for v in kin.ik(tip)] if d.reachable else None
    conditions = [CONDITIONS[n] for n in d.failing] or ([] if d.reachable else ["on a boundary to float precision"])
    report = {"tip_mm": list(tip), "reachable": d.reachable, "q": q,
              "det_A": d.det_A, "det_A_normalised": d.det_A_normalised,
              "condition_number": d.condition_number,
              "failing": [IK_MARGIN_NAMES[n] for n in d.failing], "conditions": conditions,
              "margins": {IK_MARGIN_NAMES[name]: _json_number(m) for name, m in d.margins_mm.items()},
              **_limits_report(cfg, tip, q, d.det_A_normalised, d.reachable)}
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print(f"tip_mm: {tip[0]:g} {tip[1]:g} {tip[2]:g}")
        if q is not None:
            print(f"q1_mm: {q[0]:.6f}  q2_mm: {q[1]:.6f}  q3_rad: {q[2]:.8f}")
            print(f"det_A: {d.det_A:.6g} (mm/rad units)  det_A_normalised: {d.det_A_normalised:.6g}  "
                  f"condition_number: {d.condition_number:.6g}")
            print("reachable: yes")
        else:
            print("reachable: NO, fails " + "; ".join(conditions))
        print("margins_mm (> 0 inside): " + "  ".join(
            f"{name} {'undefined' if m is None else format(m, '.6g')}" for name, m in report["margins"].items()))
        _print_limits(report)
    return 0 if d.reachable else EXIT_UNREACHABLE


def _add_fk(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fk", help="forward kinematics: the tip for joint values q1 q2 q3, and the configured limits",
        description="Tip (mm) whose IKM is Q1 (mm) Q2 (mm) Q3 (rad), solved from E1-E3 "
                    "(docs/kinematics.md). Where two tips have these joint values (one each side "
                    "of a det(A) = 0 surface) the one with det(A)'s sign at --guess is given, and "
                    "the other is shown. Also: whether the pose is allowed (inside every "
                    "configured workspace and joint limit, named by its config key).",
        epilog=f"exit status: 0 solved (allowed or not: see 'allowed'); {EXIT_UNREACHABLE} no tip "
               f"for these joint values (the failing conditions are named); {EXIT_USAGE_ERROR} bad "
               "arguments or config")
    for name, unit in (("Q1", "mm"), ("Q2", "mm"), ("Q3", "rad")):
        p.add_argument(name.lower(), type=_finite_float, metavar=name, help=f"{name} in {unit}")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--guess", type=_finite_float, nargs=3, metavar=("X", "Y", "Z"),
                      help="a reachable tip whose sign of det(A) chooses between two tips "
                           "(default: initial_tip_mm of the config)")
    mode.add_argument("--det-sign", type=int, choices=(-1, 1), help="choose the tip with this sign of det(A)")
    p.add_argument("--config", default=str(config_mod.DEFAULT_CONFIG_PATH), help="robot.yaml")
    p.add_argument("--json", action="store_true", help="print as JSON")
    _accept_negative_numbers(p)
    p.set_defaults(func=_cmd_fk)


def _cmd_fk(args: argparse.Namespace) -> int:
    from athena_hil.core.kinematics import FKError, Kinematics

    cfg = config_mod.load_config(args.config)
    kin = Kinematics.from_config(cfg)
    q = [args.q1, args.q2, args.q3]
    try:
        tip = [float(v) for v in kin.fk(q, tip_guess_mm=args.guess, det_sign=args.det_sign)]
    except FKError as exc:
        if args.json:
            print(json.dumps({"q": q, "tip_mm": None, "reachable": False, "error": str(exc),
                              "failing": list(exc.failing),
                              **_limits_report(cfg, None, q, None, False)}, indent=2, allow_nan=False))
        print(f"athena-hil fk: error: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    residual = max(abs(a - b) for a, b in zip(kin.ik(tip), q, strict=True))
    det_n = float(kin.det_a(tip)) * cfg.kinematics.q3_row_length_mm
    others = [[float(c) for c in t] for t in kin.fk_tips(q)
              if max(abs(a - b) for a, b in zip(t, tip, strict=True)) > 1e-6]
    report = {"q": q, "tip_mm": tip, "ik_residual": residual, "det_A_normalised": det_n,
              "other_tip_mm": others[0] if others else None, "reachable": True,
              **_limits_report(cfg, tip, q, det_n, True)}
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print(f"tip_mm: {tip[0]:.9f} {tip[1]:.9f} {tip[2]:.9f}")
        print(f"ik_residual: {residual:.3g} (max |ik(tip) - q|, mm or rad)")
        print(f"det_A_normalised: {det_n:.6g}" + (
            "" if not others else "  (the other tip of these joint values, det(A) of the other "
            "sign: " + " ".join(f"{c:.9f}" for c in others[0]) + ")"))
        _print_limits(report)
    return 0


# --------------------------------------------------------------------------- sim-drives
def _add_sim_drives(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim-drives", help="run the four simulated CiA 402 drives on a CAN bus (e.g. SocketCAN vcan0)",
        description="The virtual-CAN drive simulator as its own process: nodes q1..q4 of the "
                    "config answer SDO, NMT, SYNC and PDOs like the real drives. Runs until "
                    "Ctrl-C, SIGTERM or the end of --duration-s. Set-up of vcan0: see docs/drives.md.",
        epilog=f"exit status: {EXIT_OK} stopped by Ctrl-C, SIGTERM or at the end of --duration-s; "
               f"{EXIT_USAGE_ERROR} bad arguments or config, or the bus cannot be opened")
    p.add_argument("--config", default=str(config_mod.DEFAULT_CONFIG_PATH), help="robot.yaml")
    add_bus_arguments(p)
    p.add_argument("--rate-hz", type=_finite_float, help="setpoint rate for fault times (default: config)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@TIME[:NODE][=PARAM]",
                   help="inject a fault; TIME counts from the first SYNC (repeatable)")
    p.add_argument("--personality", action="append", default=[], metavar="NAME[:NODE][=PARAM]",
                   help="make the drives (or NODE) behave as some real drives do; repeatable, "
                        "combinable per node; without one they are strict CiA 301/402 drives. "
                        f"NAME: {', '.join(_personality_names())} (docs/drives.md)")
    p.add_argument("--initial-q", nargs=4, type=_finite_float,
                   metavar=("Q1_MM", "Q2_MM", "Q3_RAD", "Q4_RAD"),
                   help="where the drives stand at start (default: middle of the joint limits)")
    p.add_argument("--duration-s", type=_finite_float, help="stop after this long (default: Ctrl-C)")
    p.set_defaults(func=_cmd_sim_drives)


def _personality_names() -> list[str]:
    from athena_hil.drivers.faults import PERSONALITIES

    return list(PERSONALITIES)


def _cmd_sim_drives(args: argparse.Namespace) -> int:
    import can

    from athena_hil.drivers.busopen import BusOpenError, open_bus
    from athena_hil.drivers.faults import drive_traits, parse_fault, parse_personality
    from athena_hil.drivers.simulator import run_simulator

    cfg = config_mod.load_config(args.config)
    if args.rate_hz is not None:
        cfg = cfg.with_rate(args.rate_hz)
    nodes = [a.node_id for a in cfg.drives.axes]
    try:
        faults = [parse_fault(text, cfg.timing.setpoint_period_s, nodes) for text in args.fault]
    except ValueError as exc:
        raise UserError(f"--fault: {exc}") from None
    try:
        personalities = [parse_personality(text, nodes) for text in args.personality]
        for node in nodes:
            drive_traits(node, personalities)       # each personality once per drive
    except ValueError as exc:
        raise UserError(f"--personality: {exc}") from None
    _check_sim_drives_arguments(args, cfg)
    cfg = apply_bus_arguments(cfg, args)
    try:
        bus = open_bus(cfg.bus)
    except BusOpenError as exc:
        raise UserError(str(exc)) from None
    print(f"athena-hil sim-drives: nodes {nodes} on {cfg.bus.description}; Ctrl-C stops",
          file=sys.stderr)
    stop = threading.Event()
    with _stop_on_sigterm(stop):
        try:
            sim = run_simulator(cfg, interface=cfg.bus.interface, channel=cfg.bus.channel,
                                faults=faults, personalities=personalities,
                                initial_q=args.initial_q, duration_s=args.duration_s, stop=stop,
                                bus=bus)
        except KeyboardInterrupt:
            return 0
        except (can.CanError, OSError, ValueError) as exc:
            raise UserError(f"the simulator stopped on {cfg.bus.description}: {exc}") from None
    print(f"athena-hil sim-drives: {sim.sync_count} SYNCs served", file=sys.stderr)
    return 0


@contextlib.contextmanager
def _stop_on_sigterm(stop: threading.Event):
    """SIGTERM sets ``stop`` while the context is open (the simulator then ends as on Ctrl-C,
    bus closed); only on the main thread, where Python lets a handler be installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda _signum, _frame: stop.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _check_sim_drives_arguments(args: argparse.Namespace, cfg) -> None:
    """--duration-s > 0, --initial-q inside the configured joint limits (-b/--bitrate > 0:
    :func:`.busargs.apply_bus_arguments`)."""
    if args.duration_s is not None and args.duration_s <= 0:
        raise UserError(f"--duration-s: found {args.duration_s:g}, expected a number of seconds > 0")
    if args.initial_q is None:
        return
    keys = ("q1_mm", "q2_mm", "q3_rad", "q4_rad")
    for key, q, (lo, hi) in zip(keys, args.initial_q, cfg.limits.joints.position, strict=True):
        name, unit = key.split("_")
        if not lo <= q <= hi:
            raise UserError(f"--initial-q: {name} = {q:g} {unit} is outside the joint limit "
                            f"limits.joints.{key} = [{lo:g}, {hi:g}] of {cfg.source}; expected a "
                            "value inside it")


# --------------------------------------------------------------------------- stats
def _add_stats(sub: argparse._SubParsersAction) -> None:
    from athena_hil.analysis import stats

    p = sub.add_parser(
        "stats", help="timing-jitter and input-delay statistics of a recorded run",
        description="Wake latency, period jitter, compute time, SYNC jitter on the bus and input "
                    "delay of a run directory (timing.csv, summary.json, can.log), as a "
                    "cyclictest-like table. Same as tools/timing_stats.py.")
    stats.add_arguments(p)
    p.set_defaults(func=_cmd_stats)


def _cmd_stats(args: argparse.Namespace) -> int:
    from athena_hil.analysis.stats import StatsError, run_stats

    try:
        return run_stats(args)
    except StatsError as exc:
        raise UserError(str(exc)) from None


# --------------------------------------------------------------------------- plot
def _add_plot(sub: argparse._SubParsersAction) -> None:
    from athena_hil.analysis import plot

    p = sub.add_parser(
        "plot", help="draw a recorded run: tip path with limits, joints, rates, det(A), events",
        description="One figure of a run directory: the tip path in three projections with the "
                    "workspace limits and slowdown zones, joint positions against their limits, "
                    "velocities and accelerations, det(A), the watchdog state and events on the "
                    "time axis. Needs matplotlib (pip install 'athena-hil[plot]').")
    plot.add_arguments(p)
    p.set_defaults(func=_cmd_plot)


def _cmd_plot(args: argparse.Namespace) -> int:
    from athena_hil.analysis.plot import PlotError, run_plot

    try:
        return run_plot(args)
    except PlotError as exc:
        raise UserError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="athena-hil",
        description="ATHENA hardware-in-the-loop motor bridge (space mouse -> S-curves -> IKM -> CiA 402)",
        epilog=f"exit status: {EXIT_OK} success (run: ended as asked); {EXIT_USAGE_ERROR} bad "
               f"arguments, config or input file; {EXIT_UNREACHABLE} ik/fk: unreachable, no tip; "
               f"run: {EXIT_FAULT_STOP} a fault stopped the robot, {EXIT_REFUSED} start refused, "
               f"{EXIT_RECORDER_FAILURE} record incomplete (athena-hil run --help); "
               f"{EXIT_INTERRUPTED} interrupted. A reader that closes the output pipe early "
               "(| head) does not change the exit status.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


_SUBCOMMANDS = [_add_check_config, _add_ik, _add_fk, _add_run, _add_sim_drives, _add_stats,
                _add_plot, bringup.register]


class _PipeGuard(io.TextIOBase):
    """stdout or stderr whose reader may go away early (`athena-hil fk ... --json | head`).

    The first BrokenPipeError points the file descriptor at /dev/null (so the
    interpreter's final flush stays quiet) and drops the output from then on: the
    command runs to its end and keeps its own exit status.
    """

    def __init__(self, stream):
        self.stream = stream
        self.reader_gone = False

    def write(self, text: str) -> int:
        if not self.reader_gone:
            try:
                return self.stream.write(text)
            except BrokenPipeError:
                self._drop()
        return len(text)

    def flush(self) -> None:
        if not self.reader_gone:
            try:
                self.stream.flush()
            except BrokenPipeError:
                self._drop()

    def _drop(self) -> None:
        self.reader_gone = True
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self.stream.fileno())
            os.close(devnull)
        except (OSError, ValueError, io.UnsupportedOperation):   # no file descriptor (captured)
            pass

    def writable(self) -> bool:
        return True

    def isatty(self) -> bool:
        return self.stream.isatty()

    def fileno(self) -> int:
        return self.stream.fileno()

    @property
    def encoding(self) -> str:
        return getattr(self.stream, "encoding", "utf-8")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = _PipeGuard(sys.stdout), _PipeGuard(sys.stderr)
    try:
        return _dispatch(build_parser().parse_args(argv))
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        sys.stdout, sys.stderr = saved


def _dispatch(args: argparse.Namespace) -> int:
    try:
        return args.func(args)
    except (ConfigError, UserError) as exc:
        print(f"athena-hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE_ERROR
    except KeyboardInterrupt:
        print(f"athena-hil {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
