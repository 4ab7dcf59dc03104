"""Typed, validated robot configuration (``config/robot.yaml``).

Every value is checked on load: type, finiteness, sign, list length and the
relations between keys (the paper's Note 1: dt > T_S; T_S = u * t_s).  A bad file
raises :class:`ConfigError` naming the file, the key, what was found and what
was expected.  Conditions that are legal but worth knowing (a level change
that a_max cannot make within dt) are returned as warnings.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import importlib.resources
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

# The shipped robot files (the repository's config/, installed as athena_hil.defaults).
CONFIG_DIR = Path(str(importlib.resources.files("athena_hil.defaults")))
DEFAULT_CONFIG_PATH = CONFIG_DIR / "robot.yaml"

# Integer-multiple checks tolerate this relative float error (0.1 / 0.01 = 9.999...).
_RATIO_TOLERANCE = 1e-9


class ConfigError(ValueError):
    """A configuration file or value is unusable.  The message names file and key."""


# --------------------------------------------------------------------------- readers
def _line_column(text: str, index: int) -> str:
    line = text.count("\n", 0, index) + 1
    column = index - (text.rfind("\n", 0, index) + 1) + 1
    return f"line {line}, column {column}"


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping (PyYAML keeps the last one
    silently: a second ``det_stop`` would quietly replace the first)."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.setdefault(key, key_node.start_mark)
            except TypeError:
                continue    # an unhashable key: the base class reports it
            if first is not key_node.start_mark:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice (first at line {first.line + 1}); "
                    "expected each key once", key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


def load_yaml_file(path: Path) -> Any:
    """Read a YAML file; syntax errors become a one-line ConfigError with line and column.

    The file must be UTF-8 text and must not give a key twice in one mapping.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        where = _line_column(data[:exc.start].decode("utf-8", errors="replace"), exc.start)
        raise ConfigError(f"{path}: not UTF-8 text: byte 0x{data[exc.start]:02x} at {where}; "
                          "expected a UTF-8 encoded YAML file") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.reader.ReaderError as exc:
        raise ConfigError(f"{path}: YAML syntax error at {_line_column(text, exc.position)}: "
                          f"unacceptable character #x{exc.character:04x} (control characters "
                          "are not allowed), expected printable text") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        if "'\\t'" in problem:
            problem += " (YAML indents with spaces, not tabs)"
        context, cmark = getattr(exc, "context", None), getattr(exc, "context_mark", None)
        if context and cmark is not None and cmark is not mark:
            problem += f" ({context} started at line {cmark.line + 1}, column {cmark.column + 1})"
        raise ConfigError(f"{path}: YAML syntax error{where}: {problem}") from None


class Section:
    """A mapping in the YAML with its dotted key path, for precise errors.

    ``known`` keys are declared by the readers; :meth:`finish` rejects the rest,
    so a misspelt key is an error instead of a silently ignored default.
    """

    def __init__(self, source: str, key: str, data: Any):
        self.source = source
        self.key = key
        if not isinstance(data, Mapping):
            raise self.error_for(key, data, "a mapping (section)")
        self.data = data
        self._used: set[str] = set()

    def path(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def error_for(self, key: str, found: Any, expected: str) -> ConfigError:
        return ConfigError(
            f"{self.source}: key '{key}': found {describe_value(found)}, expected {expected}"
        )

    def error(self, name: str, found: Any, expected: str) -> ConfigError:
        return self.error_for(self.path(name), found, expected)

    def raw(self, name: str, default: Any = ...) -> Any:
        self._used.add(name)
        if name not in self.data:
            if default is ...:
                raise ConfigError(f"{self.source}: key '{self.path(name)}' is missing")
            return default
        return self.data[name]

    def has(self, name: str) -> bool:
        return name in self.data

    def section(self, name: str) -> "Section":
        return Section(self.source, self.path(name), self.raw(name))

    def number(self, name: str, *, positive: bool = False, non_negative: bool = False,
               default: Any = ...) -> float:
        return _as_number(self, name, self.raw(name, default), positive, non_negative)

    def integer(self, name: str, *, choices: Sequence[int] | None = None,
                minimum: int | None = None, default: Any = ...) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, value, "an integer")
        if choices is not None and value not in choices:
            raise self.error(name, value, f"one of {list(choices)}")
        if minimum is not None and value < minimum:
            raise self.error(name, value, f"an integer >= {minimum}")
        return value

    def boolean(self, name: str, default: Any = ...) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, value, "true or false")
        return value

    def string(self, name: str, default: Any = ...) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str) or not value:
            raise self.error(name, value, "a non-empty string")
        return value

    def numbers(self, name: str, length: int | None = None, *, positive: bool = False,
                increasing: bool = False, default: Any = ...) -> tuple[float, ...]:
        value = self.raw(name, default)
        if not isinstance(value, (list, tuple)):
            raise self.error(name, value, f"a list of {length or 'some'} numbers")
        if length is not None and len(value) != length:
            raise self.error(name, value, f"a list of exactly {length} numbers")
        out = tuple(_as_number(self, f"{name}[{i}]", v, positive, False)
                    for i, v in enumerate(value))
        if increasing and any(b <= a for a, b in zip(out, out[1:], strict=False)):
            raise self.error(name, value, "strictly increasing values")
        return out

    def interval(self, name: str, default: Any = ...) -> tuple[float, float]:
        lo, hi = self.numbers(name, 2, default=default)
        if not lo < hi:
            raise self.error(name, [lo, hi], "[min, max] with min < max")
        return lo, hi

    def finish(self) -> None:
        unknown = sorted(set(map(str, self.data)) - self._used)
        if unknown:
            raise ConfigError(
                f"{self.source}: unknown key '{self.path(unknown[0])}'"
                f", expected one of the known keys here: {', '.join(sorted(self._used))}"
            )


# The drives and the bus live in their own module; their names are re-exported here.
from athena_hil.drives_config import (  # noqa: E402  (it imports ConfigError and Section above)
    AXIS_NAMES,  # noqa: F401
    HOMING_AT_CURRENT_POSITION,  # noqa: F401
    HOMING_METHODS,  # noqa: F401
    AxisDrive,  # noqa: F401
    BusConfig,
    DriveIdentity,  # noqa: F401
    DrivesConfig,
    HomingConfig,  # noqa: F401
    PdoMap,  # noqa: F401
    PdoObject,  # noqa: F401
    SdoSetting,  # noqa: F401
    axis_as_dict,
    bus_warnings,
    parse_bus,
    parse_drives,
)


def describe_value(value: Any) -> str:
    """A found value as an error message shows it (type and value)."""
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return f"boolean {value}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)} item(s) {list(value)!r}"
    return f"{type(value).__name__} {value!r}"


def _as_number(sec: Section, name: str, value: Any, positive: bool, non_negative: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise sec.error(name, value, "a number" + _text_number_hint(value))
    x = float(value)
    if not math.isfinite(x):
        raise sec.error(name, value, "a finite number (not NaN or inf)")
    if positive and x <= 0:
        raise sec.error(name, value, "a number > 0")
    if non_negative and x < 0:
        raise sec.error(name, value, "a number >= 0")
    return x


def _text_number_hint(value: Any) -> str:
    """For text that reads as a number: why YAML took it for text (quotes, or 1e-3 with no dot)."""
    try:
        float(value)
    except (TypeError, ValueError):
        return ""
    return (" (YAML reads this as text: write it without quotes, and an exponent with a "
            "dot, 1.0e-3 not 1e-3)")


def integer_ratio(numerator: float, denominator: float) -> int | None:
    """``numerator / denominator`` if it is a whole number (to float precision), else None."""
    ratio = numerator / denominator
    n = round(ratio)
    return n if n >= 1 and abs(ratio - n) <= _RATIO_TOLERANCE * max(1.0, ratio) else None


# --------------------------------------------------------------------------- dataclasses
@dataclass(frozen=True)
class Geometry:
    l0_mm: float
    l1_mm: float
    l2_mm: float
    l3_mm: float
    l4_mm: float
    L_mm: float


@dataclass(frozen=True)
class KinematicsConfig:
    s1: int                     # working mode sign of h = (q1 - q2) / 2
    s3: int                     # working mode branch of q3
    q3_row_length_mm: float     # normalisation of det(A)
    fk_max_iterations: int
    fk_tolerance_mm: float


@dataclass(frozen=True)
class Timing:
    setpoint_period_s: float    # t_s
    input_period_s: float       # T_S
    accel_time_s: float         # dt
    ticks_per_input: int        # u = T_S / t_s
    ticks_per_accel: int        # dt / t_s

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.setpoint_period_s


@dataclass(frozen=True)
class Staircase:
    """Deflection breakpoints, velocity levels and their a_max (one channel)."""
    breakpoints: tuple[float, ...]
    levels: tuple[float, ...]
    a_max: tuple[float, ...]


@dataclass(frozen=True)
class CommandConfig:
    staircase: Staircase        # Cartesian axes, mm/s and mm/s^2
    hysteresis: float
    twist_enabled: bool
    twist: Staircase            # q4 channel, rad/s and rad/s^2


@dataclass(frozen=True)
class JointLimits:
    position: tuple[tuple[float, float], ...]   # per axis q1..q4 (mm, mm, rad, rad)
    max_velocity: tuple[float, ...]
    max_acceleration: tuple[float, ...]


@dataclass(frozen=True)
class WorkspaceLimits:
    l_ins_mm: tuple[float, float]
    cone_axis: tuple[float, float, float]       # unit vector
    cone_half_angle_rad: float
    box_mm: tuple[tuple[float, float], ...] | None  # x, y, z intervals


@dataclass(frozen=True)
class Limits:
    placeholder: bool
    joints: JointLimits
    workspace: WorkspaceLimits


@dataclass(frozen=True)
class WatchdogConfig:
    det_warn: float
    det_stop: float
    kinematic_margin_mm: float
    input_timeout_s: float
    max_consecutive_overruns: int
    limit_clearance_mm: float   # rest this far inside workspace/joint limits (tip distance)
    slowdown_time_s: float      # approach speed toward a boundary <= distance / this
    tip_deviation_mm: float = 0.15   # the drives' measured tip may lag the commanded one by this


class RealtimeMode(str, enum.Enum):
    """``loop.realtime.enabled``: ``auto`` tries every setting and says in one line which ones
    this user may not make; ``true`` reports each setting that fails as a problem; ``false``
    tries none.  A setting that fails never stops a run."""
    AUTO = "auto"
    ON = "true"
    OFF = "false"

    def __str__(self) -> str:
        return self.value


class SendPolicy(str, enum.Enum):
    """``loop.send_policy``: when a cycle's setpoints (RPDOs) and its SYNC go out."""
    DEADLINE = "deadline"              # at the next wake-up, before that cycle's compute
    AFTER_COMPUTE = "after_compute"    # as soon as the cycle's compute is done

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class RealtimeConfig:
    """``loop.realtime``: SCHED_FIFO priorities of everything the cycle depends on
    (docs/performance.md says why each is where it is), CPU affinity of the loop's thread,
    memory locking and the garbage collector."""
    mode: RealtimeMode
    fifo_priority: int              # the loop's thread
    cpu_affinity: tuple[int, ...]   # the loop's thread; empty: every CPU
    lock_memory: bool
    freeze_gc: bool
    simulator_priority: int         # the in-process drive simulator's receive thread
    bus_receive_priority: int       # python-can receive (Notifier) threads
    recorder_priority: int          # the recorder's writer process
    simulator_on_loop_cpu: bool = True   # the simulator's thread and the loop on one CPU

    @property
    def enabled(self) -> bool:
        """Whether the settings are tried at all (``auto`` or ``true``)."""
        return self.mode is not RealtimeMode.OFF


@dataclass(frozen=True)
class LoopConfig:
    spin_margin_s: float
    realtime: RealtimeConfig
    send_policy: SendPolicy = SendPolicy.DEADLINE


@dataclass(frozen=True)
class SimulatorConfig:
    max_velocity: tuple[float, ...]
    max_acceleration: tuple[float, ...]
    bandwidth_hz: float
    home_switch: tuple[float, ...] | None = None    # per axis, axis units; None: at 0


@dataclass(frozen=True)
class RobotConfig:
    source: str
    geometry: Geometry
    kinematics: KinematicsConfig
    timing: Timing
    command: CommandConfig
    initial_tip_mm: tuple[float, float, float]
    limits: Limits
    watchdog: WatchdogConfig
    loop: LoopConfig
    drives: DrivesConfig
    bus: BusConfig
    simulator: SimulatorConfig
    warnings: tuple[str, ...] = ()

    def with_rate(self, rate_hz: float) -> "RobotConfig":
        """The same robot at another setpoint rate, T_S and dt kept; validated again."""
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"--rate-hz: found {rate_hz!r}, expected a number > 0")
        timing = _timing_from(
            self.source, 1.0 / rate_hz, self.timing.input_period_s, self.timing.accel_time_s,
            key="timing.setpoint_period_s (from --rate-hz)")
        cfg = dataclasses.replace(self, timing=timing)
        check_bus_load(cfg, key="bus.bitrate (at --rate-hz)")
        return dataclasses.replace(cfg, warnings=tuple(config_warnings(cfg)))


# --------------------------------------------------------------------------- parsing
def _timing_from(source: str, t_s: float, T_S: float, dt: float, key: str) -> Timing:
    u = integer_ratio(T_S, t_s)
    if u is None:
        raise ConfigError(
            f"{source}: key 'timing.input_period_s': found T_S = {T_S} s with t_s = {t_s} s "
            f"(ratio {T_S / t_s:.6g}), expected an integer multiple of {key}")
    if not dt > T_S:
        raise ConfigError(
            f"{source}: key 'timing.accel_time_s': found dt = {dt} s, expected dt > T_S = {T_S} s "
            "(the paper's Note 1)")
    n_accel = integer_ratio(dt, t_s)
    if n_accel is None:
        raise ConfigError(
            f"{source}: key 'timing.accel_time_s': found dt = {dt} s with t_s = {t_s} s, "
            "expected an integer multiple of t_s (transitions end on a tick)")
    return Timing(t_s, T_S, dt, u, n_accel)


def _staircase(sec: Section, levels_key: str, a_key: str,
               breakpoints: tuple[float, ...]) -> Staircase:
    n = len(breakpoints)
    for key in (levels_key, a_key):
        value = sec.raw(key)
        if isinstance(value, (list, tuple)) and len(value) != n:
            raise sec.error(key, value, f"a list of exactly {n} numbers, one per entry of "
                                        f"command.breakpoints")
    levels = sec.numbers(levels_key, n, positive=True, increasing=True)
    a_max = sec.numbers(a_key, n, positive=True)
    return Staircase(breakpoints, levels, a_max)


def _parse_command(root: Section) -> CommandConfig:
    sec = root.section("command")
    breakpoints = sec.numbers("breakpoints", positive=True, increasing=True)
    if not breakpoints:
        raise sec.error("breakpoints", [], "at least one breakpoint")
    if breakpoints[-1] > 1.0:
        raise sec.error("breakpoints", list(breakpoints), "values in (0, 1]")
    staircase = _staircase(sec, "levels_mm_s", "a_max_mm_s2", breakpoints)
    hysteresis = sec.number("hysteresis", non_negative=True)
    gaps = [b - a for a, b in zip((0.0,) + breakpoints, breakpoints, strict=False)]
    # A level is left downwards at |d| < breakpoint - hysteresis: that must stay above
    # the breakpoint below, or two levels would overlap.
    if hysteresis >= min(gaps):
        raise sec.error("hysteresis", hysteresis,
                        f"less than the smallest breakpoint gap ({min(gaps):g})")
    tw = sec.section("twist")
    twist = _staircase(tw, "levels_rad_s", "a_max_rad_s2", breakpoints)
    enabled = tw.boolean("enabled")
    tw.finish()
    sec.finish()
    return CommandConfig(staircase, hysteresis, enabled, twist)


def _parse_limits(root: Section) -> Limits:
    sec = root.section("limits")
    placeholder = sec.boolean("placeholder")
    j = sec.section("joints")
    position = tuple(j.interval(k) for k in ("q1_mm", "q2_mm", "q3_rad", "q4_rad"))
    joints = JointLimits(position, j.numbers("max_velocity", 4, positive=True),
                         j.numbers("max_acceleration", 4, positive=True))
    j.finish()
    w = sec.section("workspace")
    l_ins = w.interval("l_ins_mm")
    if l_ins[0] <= 0:
        raise w.error("l_ins_mm", list(l_ins), "0 < min < max")
    axis = w.numbers("cone_axis", 3)
    norm = math.sqrt(sum(c * c for c in axis))
    if norm == 0:
        raise w.error("cone_axis", list(axis), "a non-zero direction")
    half = w.number("cone_half_angle_deg", positive=True)
    if half >= 90:
        raise w.error("cone_half_angle_deg", half, "an angle in (0, 90) degrees")
    box = None
    if w.has("box_mm"):
        b = w.section("box_mm")
        box = tuple(b.interval(k) for k in ("x", "y", "z"))
        b.finish()
    else:
        w.raw("box_mm", None)
    w.finish()
    sec.finish()
    workspace = WorkspaceLimits(l_ins, tuple(c / norm for c in axis), math.radians(half), box)
    return Limits(placeholder, joints, workspace)


_REALTIME_MODES = {"auto": RealtimeMode.AUTO, True: RealtimeMode.ON, False: RealtimeMode.OFF,
                   "true": RealtimeMode.ON, "false": RealtimeMode.OFF}


def _fifo_priority(rt: Section, name: str, default: Any = ...) -> int:
    value = rt.integer(name, default=default)
    if not 1 <= value <= 99:
        raise rt.error(name, value, "a SCHED_FIFO priority in 1..99")
    return value


def _parse_realtime(rt: Section) -> RealtimeConfig:
    """``loop.realtime``; the priorities beside the loop's default to places relative to it."""
    found = rt.raw("enabled")
    mode = found.lower() if isinstance(found, str) else found
    if not isinstance(mode, (str, bool)) or mode not in _REALTIME_MODES:
        raise rt.error("enabled", found, "auto, true or false")
    cpus = rt.raw("cpu_affinity")
    if not isinstance(cpus, list) or any(isinstance(c, bool) or not isinstance(c, int) or c < 0
                                         for c in cpus):
        raise rt.error("cpu_affinity", cpus, "a list of CPU numbers (integers >= 0)")
    loop_priority = _fifo_priority(rt, "fifo_priority")
    realtime = RealtimeConfig(
        _REALTIME_MODES[mode], loop_priority, tuple(cpus), rt.boolean("lock_memory"),
        rt.boolean("freeze_gc"),
        simulator_priority=_fifo_priority(rt, "simulator_priority", max(1, loop_priority - 1)),
        bus_receive_priority=_fifo_priority(rt, "bus_receive_priority", min(99, loop_priority + 1)),
        recorder_priority=_fifo_priority(rt, "recorder_priority", max(1, loop_priority // 2)),
        simulator_on_loop_cpu=rt.boolean("simulator_on_loop_cpu", default=True))
    for name in ("fifo_priority", "simulator_priority"):
        if realtime.recorder_priority > getattr(realtime, name):
            raise rt.error("recorder_priority", realtime.recorder_priority,
                           f"at most loop.realtime.{name} ({getattr(realtime, name)}): the "
                           "recorder's writer must never preempt what the cycle waits for")
    rt.finish()
    return realtime


def _config_dir(source: str) -> Path:
    """The folder that relative paths in a config (``eds:``) start from: the file's own, or
    the current directory for a config that is not a file."""
    path = Path(source)
    return path.parent if path.is_file() else Path.cwd()


def parse_config(data: Any, source: str = "<config>") -> RobotConfig:
    """Validate a parsed YAML document and build a :class:`RobotConfig`."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: found {describe_value(data)} at the top level, expected a "
                          "mapping of sections (geometry, kinematics, timing, ...): is this a "
                          "robot.yaml?")
    root = Section(source, "", data)

    g = root.section("geometry")
    geometry = Geometry(*(g.number(k, positive=True) for k in
                          ("l0_mm", "l1_mm", "l2_mm", "l3_mm", "l4_mm", "L_mm")))
    g.finish()

    k = root.section("kinematics")
    wm = k.section("working_mode")
    kin = KinematicsConfig(wm.integer("s1", choices=(-1, 1)), wm.integer("s3", choices=(-1, 1)),
                           k.number("q3_row_length_mm", positive=True),
                           k.integer("fk_max_iterations", minimum=1),
                           k.number("fk_tolerance_mm", positive=True))
    wm.finish()
    k.finish()

    t = root.section("timing")
    timing = _timing_from(source, t.number("setpoint_period_s", positive=True),
                          t.number("input_period_s", positive=True),
                          t.number("accel_time_s", positive=True),
                          key="timing.setpoint_period_s")
    t.finish()

    command = _parse_command(root)
    tip = root.numbers("initial_tip_mm", 3)
    limits = _parse_limits(root)

    w = root.section("watchdog")
    watchdog = WatchdogConfig(w.number("det_warn", positive=True), w.number("det_stop", positive=True),
                              w.number("kinematic_margin_mm", non_negative=True),
                              w.number("input_timeout_s", positive=True),
                              w.integer("max_consecutive_overruns", minimum=1),
                              w.number("limit_clearance_mm", non_negative=True),
                              w.number("slowdown_time_s", positive=True),
                              w.number("tip_deviation_mm", positive=True,
                                       default=WatchdogConfig.tip_deviation_mm))
    if not watchdog.det_stop < watchdog.det_warn:
        raise w.error("det_stop", watchdog.det_stop, f"less than watchdog.det_warn ({watchdog.det_warn})")
    w.finish()

    lp = root.section("loop")
    realtime = _parse_realtime(lp.section("realtime"))
    policy = lp.raw("send_policy", SendPolicy.DEADLINE.value)
    if not isinstance(policy, str) or policy not in {p.value for p in SendPolicy}:
        raise lp.error("send_policy", policy, " or ".join(p.value for p in SendPolicy))
    loop = LoopConfig(lp.number("spin_margin_s", non_negative=True), realtime, SendPolicy(policy))
    if loop.spin_margin_s >= timing.setpoint_period_s:
        raise lp.error("spin_margin_s", loop.spin_margin_s,
                       f"less than the setpoint period t_s = {timing.setpoint_period_s} s")
    lp.finish()

    drives = parse_drives(root, _config_dir(source))
    bus = parse_bus(root)

    s = root.section("simulator")
    simulator = SimulatorConfig(s.numbers("max_velocity", 4, positive=True),
                                s.numbers("max_acceleration", 4, positive=True),
                                s.number("bandwidth_hz", positive=True),
                                s.numbers("home_switch", 4) if s.has("home_switch") else None)
    s.finish()
    root.finish()

    cfg = RobotConfig(source, geometry, kin, timing, command, tip, limits, watchdog, loop,
                      drives, bus, simulator)
    check_bus_load(cfg)
    check_lag_detection(cfg)
    check_setpoint_resolution(cfg)
    return dataclasses.replace(cfg, warnings=tuple(config_warnings(cfg)))


def check_bus_load(cfg: RobotConfig, key: str = "bus.bitrate") -> None:
    """Refuse a configuration whose worst-case cyclic CAN traffic exceeds 80 % of the bitrate."""
    from athena_hil.drivers.busload import REFUSE_FRACTION, config_bus_load

    load = config_bus_load(cfg)
    if load.fraction > REFUSE_FRACTION:
        raise ConfigError(
            f"{cfg.source}: key '{key}': the cyclic CAN traffic at t_s = "
            f"{cfg.timing.setpoint_period_s:g} s needs {load.describe()}, expected at most "
            f"{REFUSE_FRACTION:.0%}: lower the rate, raise drives.feedback_period_s "
            "(feedback every n-th SYNC) or the bitrate")


def check_lag_detection(cfg: RobotConfig) -> None:
    """Refuse a configuration in which a drive can lag further at the tip than the clearance
    before anything sees it.

    Two checks see a lagging drive: the drive's following-error window (0x6065, joint
    space) and the watchdog's measured tip (watchdog.tip_deviation_mm, tip space).  The
    window's worst effect at the tip is its Jacobian bound over the workspace
    (:func:`window_tip_effect_mm`); the first check to fire bounds the lag nobody sees, and
    that must not exceed watchdog.limit_clearance_mm (docs/safety.md)."""
    wd, window = cfg.watchdog, cfg.drives.following_error_window
    effect = window_tip_effect_mm(cfg)
    if min(effect, wd.tip_deviation_mm) <= wd.limit_clearance_mm:
        return
    raise ConfigError(
        f"{cfg.source}: key 'drives.following_error_window': found {list(window)}, whose lag moves "
        f"the tip up to {effect:.3g} mm (Jacobian bound over the workspace), with "
        f"watchdog.tip_deviation_mm = {wd.tip_deviation_mm:g}; expected the window or "
        f"tip_deviation_mm to keep a lagging drive's tip within watchdog.limit_clearance_mm = "
        f"{wd.limit_clearance_mm:g} mm: a smaller tip_deviation_mm or window, or a larger clearance")


def window_tip_effect_mm(cfg: RobotConfig) -> float:
    """The most that q1..q3, each lagging by its following-error window, move the tip: max over
    the workspace of sum_j |dX/dq_j| w_j (dX/dq = -A^-1), on a grid of 13 points per box edge
    (or over the cone and l_ins shell without a box).  Only points the watchdog lets the tip
    reach count: reachable, with every point watchdog.kinematic_margin_mm away (26
    directions) reachable too (A^-1 grows without bound at the reachability boundary); 0 if
    none is left."""
    ws = cfg.limits.workspace
    return _window_tip_effect_mm(cfg.geometry, cfg.kinematics, ws.l_ins_mm, ws.cone_axis,
                                 ws.cone_half_angle_rad, ws.box_mm,
                                 tuple(cfg.drives.following_error_window[:3]),
                                 cfg.watchdog.kinematic_margin_mm)


@functools.lru_cache(maxsize=16)
def _window_tip_effect_mm(geometry: Geometry, kinematics: KinematicsConfig, l_ins_mm, cone_axis,
                          half_angle_rad: float, box_mm, window, kinematic_margin_mm: float) -> float:
    # Imported here: the kinematics import this module.
    import numpy as np

    from athena_hil.core.kinematics import Kinematics

    tips = _workspace_grid(l_ins_mm, cone_axis, half_angle_rad, box_mm)
    kin = Kinematics(geometry, kinematics)
    if not len(tips):
        return 0.0
    ok = kin.reachable(tips)
    for d in itertools.product((-1.0, 0.0, 1.0), repeat=3):
        if any(d):
            ok &= kin.reachable(tips + kinematic_margin_mm * np.array(d) / np.linalg.norm(d))
    tips = tips[ok]
    if not len(tips):
        return 0.0
    d = np.linalg.inv(kin.jacobian(tips))
    return float((np.linalg.norm(d, axis=-2) * np.array(window)).sum(-1).max())


def setpoint_resolution_tip_mm(cfg: RobotConfig) -> float:
    """The most that rounding the q1..q3 setpoints to whole encoder counts (half a count each,
    drives.axes counts_per_unit) moves the tip: max of sum_j |dX/dq_j| / (2 counts_per_unit_j)
    over the grid of :func:`window_tip_effect_mm`, on the tips the watchdog lets the tip
    reach: reachable with watchdog.kinematic_margin_mm around, and |det A| normalised at
    least watchdog.det_stop (below it the robot stops; A^-1 grows without bound toward
    det A = 0).  q4 turns the instrument about its axis: no tip motion."""
    ws, wd = cfg.limits.workspace, cfg.watchdog
    half_counts = tuple(0.5 / axis.counts_per_unit for axis in cfg.drives.axes[:3])
    return _setpoint_resolution_tip_mm(cfg.geometry, cfg.kinematics, ws.l_ins_mm, ws.cone_axis,
                                       ws.cone_half_angle_rad, ws.box_mm, half_counts,
                                       wd.kinematic_margin_mm, wd.det_stop)


@functools.lru_cache(maxsize=16)
def _setpoint_resolution_tip_mm(geometry: Geometry, kinematics: KinematicsConfig, l_ins_mm, cone_axis,
                                half_angle_rad: float, box_mm, half_counts, kinematic_margin_mm: float,
                                det_stop: float) -> float:
    # Imported here: the kinematics import this module.
    import numpy as np

    from athena_hil.core.kinematics import Kinematics

    kin = Kinematics(geometry, kinematics)
    tips = _workspace_grid(l_ins_mm, cone_axis, half_angle_rad, box_mm)
    ok = kin.reachable(tips) if len(tips) else np.zeros(0, dtype=bool)
    for d in itertools.product((-1.0, 0.0, 1.0), repeat=3):
        if any(d) and len(tips):
            ok &= kin.reachable(tips + kinematic_margin_mm * np.array(d) / np.linalg.norm(d))
    tips = tips[ok]
    if len(tips):
        tips = tips[np.abs(kin.det_a(tips)) * kinematics.q3_row_length_mm >= det_stop]
    if not len(tips):
        return 0.0
    d = np.linalg.inv(kin.jacobian(tips))
    return float((np.linalg.norm(d, axis=-2) * np.array(half_counts)).sum(-1).max())


def _workspace_grid(l_ins_mm, cone_axis, half_angle_rad: float, box_mm):
    """The grid of tips :func:`window_tip_effect_mm` takes: 13 points per box edge, or over the
    cone and l_ins shell without a box; only those inside the l_ins range and the cone."""
    import numpy as np

    n = 13
    if box_mm is not None:
        axes = [np.linspace(lo, hi, n) for lo, hi in box_mm]
        tips = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    else:
        a = np.array(cone_axis)
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(a, u)
        l, th, ph = np.meshgrid(np.linspace(*l_ins_mm, n), np.linspace(0.0, half_angle_rad, n),
                                np.linspace(0.0, 2.0 * math.pi, 4 * n, endpoint=False), indexing="ij")
        radial = (np.cos(th)[..., None] * a + np.sin(th)[..., None]
                  * (np.cos(ph)[..., None] * u + np.sin(ph)[..., None] * w))
        tips = (l[..., None] * radial).reshape(-1, 3)
    length = np.linalg.norm(tips, axis=-1)
    inside = ((length >= l_ins_mm[0] - 1e-9) & (length <= l_ins_mm[1] + 1e-9)
              & (tips @ np.array(cone_axis) >= length * math.cos(half_angle_rad) - 1e-9))
    return tips[inside]


def check_setpoint_resolution(cfg: RobotConfig) -> None:
    """Refuse encoder resolutions whose rounding could put a setpoint on the bus outside a
    limit: the stop guarantee keeps the commanded tip watchdog.limit_clearance_mm inside,
    and the counts the drives get are within :func:`setpoint_resolution_tip_mm` of it, which
    must be less than that clearance (docs/safety.md)."""
    effect = setpoint_resolution_tip_mm(cfg)
    clearance = cfg.watchdog.limit_clearance_mm
    if effect < clearance:
        return
    counts = [axis.counts_per_unit for axis in cfg.drives.axes[:3]]
    raise ConfigError(
        f"{cfg.source}: key 'watchdog.limit_clearance_mm': found {clearance:g} mm, but rounding "
        f"the setpoints to whole counts (drives.axes counts_per_unit {counts} for q1..q3) moves "
        f"the tip up to {effect:.3g} mm (Jacobian bound over the workspace); expected a clearance "
        f"larger than that, or finer counts_per_unit, so that no setpoint sent lies outside a limit")


def config_warnings(cfg: RobotConfig) -> list[str]:
    """Legal but noteworthy settings: level changes that a_max cannot make within dt.

    Raises ConfigError for a level change that the smoother cannot plan at all (one that
    would last longer than smoothing.MAX_TRANSITION_TICKS)."""
    out = []
    dt = cfg.timing.accel_time_s
    # Both channels are planned (the watchdog sizes its stop reach from both); only an
    # enabled one is worth a warning.
    channels = [("command", "mm/s", "mm_s", cfg.command.staircase, True),
                ("command.twist", "rad/s", "rad_s", cfg.command.twist, cfg.command.twist_enabled)]
    # The smoother's own planner decides (one implementation of the transition rules);
    # imported here because smoothing imports this module.
    from athena_hil.core.smoothing import plan_transition

    for name, unit, key_unit, st, enabled in channels:
        for v_from, v_to, a_lim in level_transitions(st):
            try:
                plan = plan_transition(v_from, 0.0, v_to, a_lim, cfg.timing.ticks_per_accel,
                                       cfg.timing.setpoint_period_s)
            except ValueError as exc:
                raise ConfigError(
                    f"{cfg.source}: key '{name}.levels_{key_unit}': the change {v_from:g} -> {v_to:g} "
                    f"{unit} cannot be planned ({exc}): expected levels the smoother can reach "
                    f"with a_max_{key_unit}2") from None
            if enabled and plan.stretched:
                out.append(
                    f"{cfg.source}: {name}: the change {v_from:g} -> {v_to:g} {unit} cannot be made "
                    f"with a_max = {a_lim:g} and bounded jerk within dt = {dt:g} s "
                    f"(needs |dv| < {a_lim * dt:g} {unit}); "
                    f"the smoother stretches that transition to {plan.ticks} ticks ({plan.duration_s:g} s)")
    from athena_hil.drivers.busload import WARN_FRACTION, config_bus_load

    load = config_bus_load(cfg)
    if load.fraction > WARN_FRACTION:
        out.append(f"{cfg.source}: bus: the cyclic CAN traffic needs {load.describe()}, "
                   f"above {WARN_FRACTION:.0%}: little room for SDO, EMCY and retransmissions")
    out += bus_warnings(cfg.source, cfg.bus)
    if cfg.limits.placeholder:
        out.append(f"{cfg.source}: limits.placeholder is true: the joint and workspace limits are "
                   "placeholders, not the real robot's")
    return out


def level_transitions(st: Staircase) -> list[tuple[float, float, float]]:
    """Every (v_from, v_to, a_limit) pair of distinct signed levels, 0 included.

    The limit of a transition is the larger a_max of its two levels (level 0 has none).
    """
    signed = [(0.0, 0.0)] + [(s * v, a) for v, a in zip(st.levels, st.a_max, strict=True) for s in (1, -1)]
    return [(v0, v1, max(a0, a1)) for v0, a0 in signed for v1, a1 in signed if v0 != v1]


def load_config(path: str | Path | None = None) -> RobotConfig:
    """Load and validate ``path`` (default ``config/robot.yaml``)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    return parse_config(load_yaml_file(p), source=str(p))


def config_as_dict(cfg: RobotConfig) -> dict:
    """The validated configuration as plain data (for printing and summaries)."""
    out = dataclasses.asdict(cfg)
    out["drives"]["axes"] = [axis_as_dict(a) for a in cfg.drives.axes]
    return out
