"""The drive abstraction the control loop talks to.  No CAN here.

Lifecycle (like ros2_control's hardware interface)::

    configure()                  SDO configuration, NMT operational
    q0 = enable(k)               power state machine to OPERATION ENABLED; measured q1..q4
    every tick k:
        fb = feedback()          latest position/status per axis
        events = poll_events(k)  typed events since the last poll
        write(k, q, dq)          setpoints of q1..q4 for tick k (validated before anything is sent)
    quick_stop() / disable()
    close()

Time is the integer tick the loop passes (t = k * t_s): heartbeat and feedback
ages are measured in ticks, so the same code runs in real time and stepped.

Besides the interface this module holds what every implementation shares and
that needs no CAN: unit conversion (axis units <-> counts), the CiA 402 power
state words, the detection rules (:class:`DriveMonitor`) and the fault
injection spec (:class:`FaultSpec`, :func:`parse_fault`).
"""

from __future__ import annotations

import abc
import collections
import enum
import math
from dataclasses import dataclass
from typing import Iterable, Sequence

INT32_MIN = -(2 ** 31)
INT32_MAX = 2 ** 31 - 1


# --------------------------------------------------------------------------- events
class DriveEventKind(enum.Enum):
    FAULT = "fault"                      # statusword fault bit (3) rose
    EMCY = "emcy"                        # an EMCY frame with a non-zero error code
    HEARTBEAT_LOST = "heartbeat_lost"    # no heartbeat for > 1.5 x producer time
    FEEDBACK_STALE = "feedback_stale"    # no feedback TPDO for > 3 feedback periods
    FOLLOWING_ERROR = "following_error"  # statusword bit 13, EMCY 0x8611, or |target - actual| > window
    UNEXPECTED_FRAME = "unexpected_frame"  # a frame nobody here expects (first one per CAN id)
    SEND_ERROR = "send_error"            # the bus refused a frame; that cycle's SYNC is not sent
    BUS_OFF = "bus_off"                  # the CAN controller reports bus-off
    STATE_ERROR = "state_error"          # a drive left OPERATION ENABLED (or NMT OPERATIONAL) by itself
    LIMIT_REFUSED = "limit_refused"      # a setpoint was refused (non-finite, joint limit, int32)


@dataclass(frozen=True)
class DriveEvent:
    """Something the loop must know, with the node, the axis and the tick it was seen at."""
    kind: DriveEventKind
    node_id: int | None
    axis: str | None
    tick: int
    detail: str
    emcy_code: int | None = None


@dataclass(frozen=True)
class AxisFeedback:
    """The latest feedback of one axis."""
    axis: str
    node_id: int
    position: float             # axis units: mm (q1, q2) or rad (q3, q4)
    velocity: float | None      # axis units per second; None without velocity feedback
    statusword: int
    fault: bool
    operation_enabled: bool
    age_ticks: int              # ticks since this axis's last feedback frame


class DriveError(RuntimeError):
    """Start-up or enable failed.  The message names the node, the state seen and the state expected."""


class SetpointRefused(ValueError):
    """A setpoint was not sent: non-finite, outside the joint limits or outside int32 counts."""

    def __init__(self, axis: str, node_id: int, value: float, reason: str):
        super().__init__(f"axis {axis} (node {node_id}): setpoint {value!r} refused: {reason}; "
                         "nothing was sent this tick")
        self.axis = axis
        self.node_id = node_id
        self.value = value
        self.reason = reason


# --------------------------------------------------------------------------- units
@dataclass(frozen=True)
class AxisScale:
    """Axis units <-> drive counts for one axis: counts = round(sign * q * counts_per_unit) + offset.

    ``limits`` are the joint limits in axis units; a setpoint outside them, or whose
    counts fall outside int32, is refused (never clamped, never wrapped).
    """
    axis: str
    node_id: int
    counts_per_unit: float
    sign: int
    offset_counts: int
    limits: tuple[float, float]

    def to_counts(self, q: float) -> int:
        """Target counts of position ``q`` (axis units); raises :class:`SetpointRefused`."""
        # ``type(q) is float`` first: the loop's setpoints are plain floats, and the two
        # isinstance checks cost more than the rest of the conversion.
        if ((type(q) is not float and (not isinstance(q, (int, float)) or isinstance(q, bool)))
                or not math.isfinite(q)):
            raise SetpointRefused(self.axis, self.node_id, q, "not a finite number")
        lo, hi = self.limits
        if not lo <= q <= hi:
            raise SetpointRefused(self.axis, self.node_id, q,
                                  f"outside the joint limits [{lo:g}, {hi:g}]")
        return self._checked(round(self.sign * q * self.counts_per_unit) + self.offset_counts, q)

    def velocity_to_counts(self, dq: float) -> int:
        """Velocity ``dq`` (axis units/s) as counts/s (0x60B1); raises :class:`SetpointRefused`."""
        if ((type(dq) is not float and (not isinstance(dq, (int, float)) or isinstance(dq, bool)))
                or not math.isfinite(dq)):
            raise SetpointRefused(self.axis, self.node_id, dq, "velocity not a finite number")
        return self._checked(round(self.sign * dq * self.counts_per_unit), dq)

    def from_counts(self, counts: int) -> float:
        """Position in axis units of a drive position in counts."""
        return (counts - self.offset_counts) / (self.sign * self.counts_per_unit)

    def velocity_from_counts(self, counts_per_s: int) -> float:
        return counts_per_s / (self.sign * self.counts_per_unit)

    def length_to_counts(self, length: float) -> int:
        """An unsigned distance (e.g. the following-error window) in counts."""
        return round(abs(length) * self.counts_per_unit)

    def _checked(self, counts: int, value: float) -> int:
        if not INT32_MIN <= counts <= INT32_MAX:
            raise SetpointRefused(self.axis, self.node_id, value,
                                  f"{counts} counts is outside int32 [{INT32_MIN}, {INT32_MAX}]")
        return counts


def axis_scales(cfg) -> tuple[AxisScale, ...]:
    """The four :class:`AxisScale` of a :class:`athena_hil.config.RobotConfig`."""
    return tuple(AxisScale(a.name, a.node_id, a.counts_per_unit, a.sign, a.offset_counts, lim)
                 for a, lim in zip(cfg.drives.axes, cfg.limits.joints.position))


def feedback_divisor(cfg) -> int:
    """Feedback TPDOs every n-th SYNC (see :func:`drivers.busload.feedback_divisor`)."""
    from .busload import feedback_divisor as divisor
    return divisor(cfg.drives.feedback_period_s, cfg.timing.setpoint_period_s)


# --------------------------------------------------------------------------- CiA 402 words
class PowerState(enum.Enum):
    """CiA 402 power drive system states, as decoded from the statusword."""
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80            # acts on the rising edge of bit 7

SW_FAULT = 1 << 3
SW_QUICK_STOP = 1 << 5           # 1 = quick stop NOT active
SW_FOLLOWING_ERROR = 1 << 13     # CSP: following error

# (mask, value) per state, CiA 402 statusword table.
_STATE_PATTERNS = (
    (0x4F, 0x00, PowerState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, PowerState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, PowerState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, PowerState.SWITCHED_ON),
    (0x6F, 0x27, PowerState.OPERATION_ENABLED),
    (0x6F, 0x07, PowerState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, PowerState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, PowerState.FAULT),
)


def power_state(statusword: int) -> PowerState | None:
    """The CiA 402 state a statusword reports, or None for a pattern the standard does not define."""
    for mask, value, state in _STATE_PATTERNS:
        if statusword & mask == value:
            return state
    return None


def describe_statusword(statusword: int) -> str:
    state = power_state(statusword)
    return f"{state.value if state else 'UNDEFINED STATE'} (statusword 0x{statusword:04X})"


# --------------------------------------------------------------------------- detection rules
@dataclass
class _AxisWatch:
    scale: AxisScale
    window: float                     # following-error window, axis units
    statusword: int = 0
    position: float = math.nan
    velocity: float | None = None
    feedback_tick: int | None = None  # tick of the SYNC the last feedback answered
    heartbeat_tick: int | None = None
    stale: bool = False
    heartbeat_lost: bool = False
    following: bool = False


class DriveMonitor:
    """The detection rules, shared by all implementations; pure and tick-based.

    Implementations feed it observations stamped with ticks; it keeps the latest
    feedback per axis and turns observations and ages into :class:`DriveEvent`:

    - FAULT on the rising edge of statusword bit 3; STATE_ERROR when a drive that
      should be enabled leaves OPERATION ENABLED without a fault;
    - FOLLOWING_ERROR on statusword bit 13, EMCY 0x8611, or when the feedback
      position differs from the target of the SYNC it answers by more than the window;
    - HEARTBEAT_LOST when the last heartbeat is older than 1.5 x producer time;
    - FEEDBACK_STALE when the last feedback is older than 3 feedback periods.

    Each condition gives one event per episode (re-armed once it clears).
    """

    EMCY_FOLLOWING_ERROR = 0x8611
    EMCY_POSITION_LIMIT = 0x8612      # CiA 402: reference limit

    def __init__(self, scales: Sequence[AxisScale], windows: Sequence[float], t_s: float,
                 feedback_divisor: int, heartbeat_producer_s: float | None):
        self.axes = [_AxisWatch(s, w) for s, w in zip(scales, windows)]
        self._by_node = {s.node_id: i for i, s in enumerate(scales)}
        self.stale_after_ticks = 3 * feedback_divisor
        # Heartbeat lost when age * t_s > 1.5 * producer; compared in ticks.
        self.heartbeat_limit_ticks = (None if heartbeat_producer_s is None
                                      else 1.5 * heartbeat_producer_s / t_s)
        self.expect_enabled = False
        self._enabled_lost_reported: set[int] = set()
        self._targets: dict[int, tuple[float, ...]] = {}
        self._target_ticks: collections.deque[int] = collections.deque()
        self._events: list[DriveEvent] = []

    def index_of(self, node_id: int) -> int | None:
        return self._by_node.get(node_id)

    def event(self, kind: DriveEventKind, i: int | None, tick: int, detail: str,
              emcy_code: int | None = None) -> None:
        node = axis = None
        if i is not None:
            node, axis = self.axes[i].scale.node_id, self.axes[i].scale.axis
            detail = f"node {node} ({axis}): {detail}"
        self._events.append(DriveEvent(kind, node, axis, tick, detail, emcy_code))

    def take_events(self) -> list[DriveEvent]:
        out, self._events = self._events, []
        return out

    def start_watch(self, tick: int) -> None:
        """Start the age clocks at ``tick`` (after enable): nothing is stale before it."""
        for a in self.axes:
            a.feedback_tick = tick if a.feedback_tick is None else max(a.feedback_tick, tick)
            a.heartbeat_tick = tick if a.heartbeat_tick is None else max(a.heartbeat_tick, tick)
            a.stale = a.heartbeat_lost = False

    def on_target(self, tick: int, targets: Sequence[float]) -> None:
        """Remember the targets sent with the SYNC of ``tick`` (for the following check)."""
        if tick not in self._targets:
            self._target_ticks.append(tick)
            if len(self._target_ticks) > 64:
                self._targets.pop(self._target_ticks.popleft(), None)
        self._targets[tick] = tuple(targets)

    def on_feedback(self, i: int, tick: int, statusword: int, position: float) -> None:
        a = self.axes[i]
        rose = statusword & ~a.statusword
        a.statusword, a.position, a.feedback_tick = statusword, position, tick
        a.stale = False
        if rose & SW_FAULT:
            self.event(DriveEventKind.FAULT, i, tick, f"drive fault: {describe_statusword(statusword)}")
        state = power_state(statusword)
        if (self.expect_enabled and not statusword & SW_FAULT
                and state is not PowerState.OPERATION_ENABLED and not a.following):
            self._enabled_lost(i, tick, statusword)
        if statusword & SW_FOLLOWING_ERROR:
            self._following(i, tick, f"statusword bit 13 (0x{statusword:04X})")
        else:
            target = self._targets.get(tick, (None,) * len(self.axes))[i]
            if target is not None and state is PowerState.OPERATION_ENABLED:
                error = position - target
                if abs(error) > a.window:
                    self._following(i, tick, f"|target {target:.6g} - actual {position:.6g}| = "
                                             f"{abs(error):.6g} > window {a.window:g} (master check)")
                    return
            a.following = False

    def _enabled_lost(self, i: int, tick: int, statusword: int) -> None:
        if i not in self._enabled_lost_reported:
            self._enabled_lost_reported.add(i)
            self.event(DriveEventKind.STATE_ERROR, i, tick,
                       f"left OPERATION ENABLED by itself: now {describe_statusword(statusword)}")

    def set_expect_enabled(self, expected: bool) -> None:
        """Whether the drives should be in OPERATION ENABLED (True between enable and quick stop/disable)."""
        self.expect_enabled = expected
        self._enabled_lost_reported.clear()

    def _following(self, i: int, tick: int, why: str) -> None:
        a = self.axes[i]
        if not a.following:
            a.following = True
            self.event(DriveEventKind.FOLLOWING_ERROR, i, tick, f"following error: {why}")

    def on_velocity(self, i: int, velocity: float) -> None:
        self.axes[i].velocity = velocity

    def on_emcy(self, i: int, tick: int, code: int, register: int, description: str) -> None:
        if code & 0xFF00 == 0:
            return    # error reset / no error
        self.event(DriveEventKind.EMCY, i, tick,
                   f"EMCY 0x{code:04X} ({description}), error register 0x{register:02X}", code)
        if code == self.EMCY_FOLLOWING_ERROR:
            self._following(i, tick, "EMCY 0x8611")

    def on_heartbeat(self, i: int, tick: int, nmt_state: int) -> None:
        a = self.axes[i]
        a.heartbeat_tick = tick
        a.heartbeat_lost = False
        if self.expect_enabled and nmt_state != 5:
            names = {0: "BOOT-UP", 4: "STOPPED", 127: "PRE-OPERATIONAL"}
            self.event(DriveEventKind.STATE_ERROR, i, tick,
                       f"heartbeat reports NMT {names.get(nmt_state, nmt_state)}, expected OPERATIONAL")

    def check(self, tick: int) -> None:
        """Age checks at ``tick``: heartbeat lost and stale feedback."""
        for i, a in enumerate(self.axes):
            if a.feedback_tick is not None and not a.stale and tick - a.feedback_tick > self.stale_after_ticks:
                a.stale = True
                self.event(DriveEventKind.FEEDBACK_STALE, i, tick,
                           f"no feedback for {tick - a.feedback_tick} ticks "
                           f"(limit {self.stale_after_ticks} = 3 feedback periods)")
            if (self.heartbeat_limit_ticks is not None and a.heartbeat_tick is not None
                    and not a.heartbeat_lost and tick - a.heartbeat_tick > self.heartbeat_limit_ticks):
                a.heartbeat_lost = True
                self.event(DriveEventKind.HEARTBEAT_LOST, i, tick,
                           f"no heartbeat for {tick - a.heartbeat_tick} ticks "
                           f"(limit {self.heartbeat_limit_ticks:g} = 1.5 x producer time)")

    def feedback(self, now_tick: int) -> tuple[AxisFeedback, ...]:
        out = []
        for a in self.axes:
            sw = a.statusword
            age = now_tick - a.feedback_tick if a.feedback_tick is not None else now_tick
            out.append(AxisFeedback(a.scale.axis, a.scale.node_id, a.position, a.velocity, sw,
                                    bool(sw & SW_FAULT),
                                    power_state(sw) is PowerState.OPERATION_ENABLED, max(0, age)))
        return tuple(out)


# --------------------------------------------------------------------------- fault injection
FAULT_KINDS = {
    "emcy": "the drive faults with an EMCY code (param, default 0x2310 continuous over-current)",
    "heartbeat_stop": "the drive stops producing heartbeats",
    "tpdo_stop": "the drive stops sending feedback TPDOs",
    "tpdo_delay": "the drive sends its TPDOs param SYNCs late (default 5)",
    "rpdo_drop": "the drive ignores RPDOs (keeps its last controlword and target)",
    "bus_silence": "every simulated node falls silent (no frame sent, none processed)",
    "following_error": "the motor stalls; the following error grows past 0x6065 (EMCY 0x8611)",
    "sdo_refuse": "the drive aborts SDO writes during configure (param = object index, default all)",
    "position_limit": "the drive reports its position limit reached (EMCY 0x8612) and faults",
    # Faults of the bus and its other participants (no node: the whole bus).
    "send_error": "the master's CAN adapter refuses its next param frames (default 1) "
                  "with CanOperationError (transmit queue full)",
    "bus_off": "the master's CAN controller goes bus-off: one error frame (CAN_ERR_BUSOFF), "
               "then every send fails and nothing is received",
    "foreign_frames": "a node that is not ours (param = its node id, default 0x7F) sends a "
                      "TPDO1, an EMCY and an SDO request every 50 SYNCs",
}
_DEFAULT_PARAMS = {"emcy": 0x2310, "tpdo_delay": 5, "send_error": 1, "foreign_frames": 0x7F}
#: Kinds that act on the whole bus and take no node.
BUS_FAULT_KINDS = ("bus_silence", "send_error", "bus_off", "foreign_frames")


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault: ``kind`` (see FAULT_KINDS) from tick ``at_tick`` on, at ``node_id``
    (None = every node), with an optional parameter."""
    kind: str
    at_tick: int
    node_id: int | None = None
    param: float | int | None = None

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; known kinds: {', '.join(FAULT_KINDS)}")
        if isinstance(self.at_tick, bool) or not isinstance(self.at_tick, int) or self.at_tick < 0:
            raise ValueError(f"fault {self.kind}: at_tick {self.at_tick!r}, expected an integer >= 0")
        if self.node_id is not None and not (isinstance(self.node_id, int) and 1 <= self.node_id <= 127):
            raise ValueError(f"fault {self.kind}: node {self.node_id!r}, expected a node id in 1..127")
        if self.kind in BUS_FAULT_KINDS and self.node_id is not None:
            raise ValueError(f"fault {self.kind} acts on the whole bus; it takes no node")

    @property
    def value(self) -> float | int | None:
        """The parameter, or its default for the kind."""
        return self.param if self.param is not None else _DEFAULT_PARAMS.get(self.kind)

    def applies_to(self, node_id: int) -> bool:
        return self.node_id is None or self.node_id == node_id


def parse_fault(text: str, t_s: float, node_ids: Iterable[int] | None = None) -> FaultSpec:
    """Parse ``KIND@TIME[:NODE][=PARAM]``: TIME in seconds (a multiple of t_s), NODE a node id,
    PARAM a number (``0x`` hex allowed).  E.g. ``emcy@1.5:3``, ``emcy@1.5:3=0x5441``,
    ``tpdo_delay@2:1=8``, ``bus_silence@1``."""
    where = f"fault {text!r}"
    head, _, param_text = text.partition("=")
    kind, at, rest = head.partition("@")
    kind = kind.strip()
    if not at:
        raise ValueError(f"{where}: expected KIND@TIME[:NODE][=PARAM], e.g. emcy@1.5:3")
    if kind not in FAULT_KINDS:
        raise ValueError(f"{where}: unknown kind {kind!r}; known kinds: {', '.join(FAULT_KINDS)}")
    time_text, _, node_text = rest.partition(":")
    try:
        time_s = float(time_text)
    except ValueError:
        raise ValueError(f"{where}: time {time_text!r} is not a number of seconds") from None
    if not math.isfinite(time_s) or time_s < 0:
        raise ValueError(f"{where}: time {time_text!r}, expected a finite time >= 0 s")
    ratio = time_s / t_s
    tick = round(ratio)
    if abs(ratio - tick) > 1e-6 * max(1.0, ratio):
        raise ValueError(f"{where}: time {time_s:g} s is not a multiple of t_s = {t_s:g} s")
    node = None
    if node_text:
        try:
            node = int(node_text, 0)
        except ValueError:
            raise ValueError(f"{where}: node {node_text!r} is not an integer") from None
        known = sorted(node_ids) if node_ids is not None else None
        if known is not None and node not in known:
            raise ValueError(f"{where}: node {node} is not a configured drive (nodes: {known})")
    param = None
    if param_text:
        try:
            param = int(param_text, 0)
        except ValueError:
            try:
                param = float(param_text)
            except ValueError:
                raise ValueError(f"{where}: parameter {param_text!r} is not a number") from None
    try:
        return FaultSpec(kind, tick, node, param)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def format_fault(spec: FaultSpec, t_s: float) -> str:
    """The ``KIND@TIME[:NODE][=PARAM]`` text of a spec (inverse of :func:`parse_fault`)."""
    text = f"{spec.kind}@{spec.at_tick * t_s:g}"
    if spec.node_id is not None:
        text += f":{spec.node_id}"
    if spec.param is not None:
        text += f"={spec.param:#x}" if spec.kind == "emcy" and isinstance(spec.param, int) else f"={spec.param:g}"
    return text


# --------------------------------------------------------------------------- interface
class Drives(abc.ABC):
    """The four axis drives q1..q4 as the control loop sees them.

    ``counters`` counts frames or operations (implementation-defined keys; at least
    ``setpoints_sent``, ``setpoints_refused`` and ``unexpected_frames``).
    """

    counters: dict[str, int]

    @abc.abstractmethod
    def configure(self) -> None:
        """Configure every drive (SDO) and bring it to NMT OPERATIONAL.  Raises DriveError."""

    @abc.abstractmethod
    def enable(self, tick: int, *, fault_reset: bool = False) -> tuple[float, float, float, float]:
        """Run each drive to OPERATION ENABLED (0x06, 0x07, 0x0F) holding its measured position;
        return the measured q1..q4 (axis units) for a bumpless start.  A drive in FAULT is
        reset (rising edge of bit 7) only with ``fault_reset=True``; otherwise DriveError."""

    @abc.abstractmethod
    def write(self, tick: int, q: Sequence[float], dq: Sequence[float] | None = None) -> None:
        """Send the setpoints q1..q4 (axis units) of tick ``tick`` and one SYNC.  Everything is
        validated first: on a bad value nothing is sent, a LIMIT_REFUSED event is recorded and
        :class:`SetpointRefused` is raised."""

    @abc.abstractmethod
    def feedback(self) -> tuple[AxisFeedback, ...]:
        """The latest feedback per axis (received frames are processed first)."""

    @abc.abstractmethod
    def poll_events(self, tick: int) -> list[DriveEvent]:
        """Events since the last poll, with the age checks done at ``tick``."""

    @abc.abstractmethod
    def quick_stop(self) -> None:
        """Controlword QUICK STOP (0x02) to every drive, now; later writes keep it."""

    @abc.abstractmethod
    def disable(self) -> None:
        """Power stage off on every drive, now: SHUTDOWN (0x06), or DISABLE VOLTAGE (0x00)
        after a quick stop."""

    @abc.abstractmethod
    def close(self) -> None:
        """Disable if still enabled and release the bus.  Safe to call twice."""

    def __enter__(self) -> "Drives":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
