"""The drive interface the control loop talks to, and its events.  No CAN here.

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

This module owns the :class:`Drives` ABC, :class:`DriveEvent` with its
:class:`DriveEventKind`, :class:`AxisFeedback` and the two errors
(:class:`DriveError`, :class:`SetpointRefused`).  It imports nothing from this
package; the watchdog and the loop import these names from here.
"""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass
from typing import NamedTuple, Sequence


# --------------------------------------------------------------------------- events
class DriveEventKind(enum.Enum):
    FAULT = "fault"                      # statusword fault bit (3) rose
    EMCY = "emcy"                        # an EMCY frame with a non-zero error code
    HEARTBEAT_LOST = "heartbeat_lost"    # no heartbeat for > 1.5 x producer time
    FEEDBACK_STALE = "feedback_stale"    # no feedback TPDO for > drives.feedback_stale_periods
    FOLLOWING_ERROR = "following_error"  # statusword bit 13, EMCY 0x8611, or |target - actual| > window
    UNEXPECTED_FRAME = "unexpected_frame"  # a frame nobody here expects (first one per CAN id)
    SEND_ERROR = "send_error"            # the bus refused a frame; that cycle's SYNC is not sent
    BUS_OFF = "bus_off"                  # the CAN controller reports bus-off
    STATE_ERROR = "state_error"          # a drive left OPERATION ENABLED (or NMT OPERATIONAL) by itself
    LIMIT_REFUSED = "limit_refused"      # a setpoint was refused (non-finite, joint limit, int32)


@dataclass(frozen=True, slots=True)
class DriveEvent:
    """Something the loop must know, with the node, the axis and the tick it was seen at."""
    kind: DriveEventKind
    node_id: int | None
    axis: str | None
    tick: int
    detail: str
    emcy_code: int | None = None


class AxisFeedback(NamedTuple):
    """The latest feedback of one axis (built for every axis every cycle: a NamedTuple, which
    is built in about half the time of a frozen dataclass)."""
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
    def feedback(self, extra_age_ticks: int = 0) -> tuple[AxisFeedback, ...]:
        """The latest feedback per axis (received frames are processed first), each axis's
        ``age_ticks`` counted ``extra_age_ticks`` more (the cycles of setpoints by which the
        caller's SYNC lags its setpoint)."""

    @abc.abstractmethod
    def receive(self) -> None:
        """Take in the frames received so far (feedback, events), without building the
        feedback records."""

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
