"""The watchdog's state machine: states, stops, the reaction table, latches and the event log.

:class:`Supervision` owns everything that says *what* the watchdog decided so far:
the state, the stop in force and why, every event, and the sets that keep a
persisting condition from being recorded tick after tick.  The geometric parts
(boundaries, shaping, the stop prediction) only compute; this module records.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Sequence

from athena_hil.drivers.base import DriveEvent, DriveEventKind


class WatchdogState(enum.Enum):
    """The watchdog's state; ``.name`` is the trajectory's ``state`` column."""
    RUNNING = "running"          # the command is followed unscaled
    SLOWING = "slowing"          # a boundary, the singularity or a joint speed limit scales it
    PAUSED = "paused"            # stale input: targets 0; follows again after fresh neutral input
    STOPPING = "stopping"        # controlled stop (latched): targets 0 until at rest
    STOPPED = "stopped"          # at rest after a controlled stop (latched): disable, end the run
    QUICK_STOP = "quick_stop"    # CiA 402 quick stop (latched): setpoints held, never sent; disable


class StopKind(enum.Enum):
    """How a reason to stop is handled."""
    NONE = "none"                # logged only
    CONTROLLED = "controlled"    # the drives still follow: smoother to zero, then disable
    QUICK = "quick"              # they may not: CiA 402 quick stop, hold the setpoint, disable


#: The reaction to each drive event.  A drive that faulted, lost its heartbeat
#: or feedback, left OPERATION ENABLED or lags beyond its window may not follow
#: setpoints: moving the other joints on would move the tip along an unplanned
#: path, so every drive quick-stops on its own ramp.  An EMCY without a fault
#: (a fault raises FAULT too) and a refused frame leave the drives following.
DRIVE_REACTIONS: dict[DriveEventKind, StopKind] = {
    DriveEventKind.FAULT: StopKind.QUICK,
    DriveEventKind.EMCY: StopKind.CONTROLLED,
    DriveEventKind.HEARTBEAT_LOST: StopKind.QUICK,
    DriveEventKind.FEEDBACK_STALE: StopKind.QUICK,
    DriveEventKind.FOLLOWING_ERROR: StopKind.QUICK,
    DriveEventKind.UNEXPECTED_FRAME: StopKind.NONE,
    DriveEventKind.SEND_ERROR: StopKind.CONTROLLED,
    DriveEventKind.BUS_OFF: StopKind.QUICK,
    DriveEventKind.STATE_ERROR: StopKind.QUICK,
    DriveEventKind.LIMIT_REFUSED: StopKind.QUICK,
}


def drive_reaction(kind: DriveEventKind) -> StopKind:
    """The stop a drive event calls for; a kind not in the table quick-stops."""
    return DRIVE_REACTIONS.get(kind, StopKind.QUICK)


@dataclass(frozen=True, slots=True)
class WatchdogEvent:
    """Something the watchdog saw or did at ``tick`` (time_s = tick * t_s)."""
    tick: int
    kind: str
    detail: str
    node_id: int | None = None   # the drive's node, for the events of a drive


#: The states a stop has latched: only a quick stop may still follow a controlled one.
LATCHED = (WatchdogState.STOPPING, WatchdogState.STOPPED, WatchdogState.QUICK_STOP)
NO_EVENTS: tuple[WatchdogEvent, ...] = ()
_CHANNEL_NAMES = ("x", "y", "z", "twist")


class Supervision:
    """State, stops and events of one run.

    Fields (all cross ticks):

    - ``state``, ``stop_kind``: the :class:`WatchdogState` and the stop in force;
    - ``stop_reason``: ``"kind: detail"`` of the first reason that latched a stop
      (None while running); ``stop_event``: the event that latched the stop in force;
    - ``stop_deadline``: the last tick a controlled stop may take to reach rest before
      it escalates to a quick stop (None before a controlled stop);
    - ``events``: every event so far.

    Private bookkeeping: the events not yet taken by :meth:`take_events` and those
    not yet handed out with a decision (:meth:`take_new`); the latch keys recorded
    (a condition that persists while stopping is recorded once); the input-hygiene
    kinds of the running episode; the boundaries announced in this SLOWING episode.
    """

    def __init__(self, stop_timeout_ticks: int):
        self.stop_timeout_ticks = stop_timeout_ticks
        self.state = WatchdogState.RUNNING
        self.stop_kind = StopKind.NONE
        self.stop_reason: str | None = None
        self.stop_event: WatchdogEvent | None = None
        self.stop_deadline: int | None = None
        self.events: list[WatchdogEvent] = []
        self._pending: list[WatchdogEvent] = []      # not yet returned by take_events
        self._new: list[WatchdogEvent] = []          # not yet in a decision
        self._reported: set = set()                  # latch keys: event kind, or (kind, detail) of a drive
        self._input_reported: set[str] = set()       # input-hygiene kinds of the running episode
        self._announced: set[str] = set()            # limits announced in this SLOWING episode

    # ------------------------------------------------------------------ the event log
    def event(self, tick: int, kind: str, detail: str, node_id: int | None = None) -> WatchdogEvent:
        """Record an event (no state change)."""
        ev = WatchdogEvent(tick, kind, detail, node_id)
        self.events.append(ev)
        self._pending.append(ev)
        self._new.append(ev)
        return ev

    def take_events(self) -> list[WatchdogEvent]:
        """The events since the last call (each event is returned once)."""
        out, self._pending = self._pending, []
        return out

    def take_new(self) -> tuple[WatchdogEvent, ...]:
        """The events since the previous decision (of either step)."""
        if not self._new:
            return NO_EVENTS
        out = tuple(self._new)
        self._new = []
        return out

    # ------------------------------------------------------------------ latches
    def latch(self, tick: int, kind: StopKind, event_kind: str, detail: str,
              node_id: int | None = None) -> None:
        """Record the event and enter the stop it calls for (a quick stop overrides a controlled one).

        Once stopping, a condition that persists (a joint speed, an input fault) is
        recorded once; drive events are distinct per node and always recorded.
        """
        key = (event_kind, detail) if event_kind.startswith("drive_") else event_kind
        if self.state in LATCHED and key in self._reported:
            return
        self._reported.add(key)
        ev = self.event(tick, event_kind, detail, node_id)
        if kind is StopKind.NONE:
            return
        if kind is StopKind.QUICK:
            if self.state is not WatchdogState.QUICK_STOP:
                self.stop_reason = self.stop_reason or f"{event_kind}: {detail}"
                self.stop_event = self.stop_event or ev
                self.state = WatchdogState.QUICK_STOP
                self.stop_kind = StopKind.QUICK
            return
        if self.state not in LATCHED:
            self.state = WatchdogState.STOPPING
            self.stop_kind = StopKind.CONTROLLED
            self.stop_reason = f"{event_kind}: {detail}"
            self.stop_event = ev
            self.stop_deadline = tick + self.stop_timeout_ticks

    def request_stop(self, tick: int, reason: str) -> None:
        """A controlled stop asked for from outside (ignored once a stop has latched)."""
        if self.state not in LATCHED:
            self.latch(tick, StopKind.CONTROLLED, "stop_requested", reason)

    def drive_events(self, tick: int, events: Sequence[DriveEvent]) -> None:
        """Each drive event as ``drive_<kind>``, with the stop :data:`DRIVE_REACTIONS` gives it."""
        for ev in events:
            self.latch(tick, drive_reaction(ev.kind), f"drive_{ev.kind.value}", ev.detail, ev.node_id)

    def follow_stop(self, tick: int, at_rest: bool) -> None:
        """A controlled stop in progress: STOPPED at rest, a quick stop past its deadline."""
        if self.state is not WatchdogState.STOPPING:
            return
        if at_rest:
            self.state = WatchdogState.STOPPED
            self.event(tick, "stopped", f"at rest after the controlled stop ({self.stop_reason})")
        elif tick > self.stop_deadline:
            self.latch(tick, StopKind.QUICK, "stop_timeout",
                       f"not at rest {self.stop_timeout_ticks} ticks after the controlled stop began")

    # ------------------------------------------------------------------ input
    def input_hygiene(self, tick: int, non_finite: Sequence[bool], clamped: Sequence[bool]) -> None:
        """Report channels the command mapper zeroed (NaN/inf) or clamped (outside [-1, 1]):
        one event per episode; a clean sample after a bad one re-arms it."""
        for what, flags in (("input_non_finite", non_finite), ("input_clamped", clamped)):
            if not any(flags):
                self._input_reported.discard(what)
                continue
            if what in self._input_reported:
                continue
            self._input_reported.add(what)
            channels = ", ".join(n for n, f in zip(_CHANNEL_NAMES, flags, strict=True) if f)
            self.event(tick, what, f"deflection {channels}: "
                       + ("not a finite number, mapped to 0" if what == "input_non_finite"
                          else "outside [-1, 1], clamped"))

    def pause_for_stale_input(self, tick: int) -> None:
        """Stale input pauses (targets 0); the event marks where the pause begins."""
        if self.state is not WatchdogState.PAUSED:
            self.event(tick, "input_stale", "input stale: command set to zero through the smoother")
            self.state = WatchdogState.PAUSED

    def still_paused(self, tick: int, command_is_neutral: bool) -> bool:
        """Paused by stale input, with fresh input again: a neutral command resumes
        (RUNNING); a deflected one keeps the pause (True), so the robot never moves on
        an intention from before the input went stale."""
        if self.state is not WatchdogState.PAUSED:
            return False
        if not command_is_neutral:
            return True
        self.event(tick, "input_resumed", "fresh neutral input: following the command again")
        self.state = WatchdogState.RUNNING
        return False

    # ------------------------------------------------------------------ slowing
    def announce(self, name: str) -> bool:
        """A limit scales the command this tick: enter SLOWING (a new episode when coming
        from RUNNING); True if ``name`` is new in the episode, so its ``slowdown`` event
        is due (the caller builds the message only then)."""
        if self.state is WatchdogState.RUNNING:
            self.state = WatchdogState.SLOWING
            self._announced = set()
        if name in self._announced:
            return False
        self._announced.add(name)
        return True

    def unlimited(self, tick: int) -> None:
        """Nothing limits the command this tick: SLOWING ends."""
        if self.state is WatchdogState.SLOWING:
            self.state = WatchdogState.RUNNING
            self.event(tick, "slowdown_end", "no boundary limits the command")

def non_finite_fields(names: Sequence[str], values: Sequence[float]) -> list[str]:
    """``name = value`` of each value that is NaN or infinite."""
    return [f"{n} = {v!r}" for n, v in zip(names, values, strict=True) if not math.isfinite(v)]
