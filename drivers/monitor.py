"""The supervision rules: what the master concludes from what the drives report.

This module owns :class:`DriveMonitor`, pure and tick-based, which every
:class:`~.base.Drives` implementation shares: it keeps the latest feedback per
axis and turns observations and ages into :class:`~.base.DriveEvent`.  It
imports :mod:`.base`, :mod:`.constants`, :mod:`.states` and :mod:`.units`; no CAN.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Sequence

from .base import AxisFeedback, DriveEvent, DriveEventKind
from .constants import EMCY_FOLLOWING_ERROR, EMCY_NO_ERROR_MASK, NMT_OPERATIONAL, NMT_STATE_NAMES
from .states import (
    SW_FAULT,
    SW_FOLLOWING_ERROR,
    SW_FOLLOWS_COMMAND,
    SW_REMOTE,
    PowerState,
    describe_statusword,
    power_state,
)
from .units import AxisScale

#: Targets kept for the following check (beyond the demand latency): the feedback answering
#: an older SYNC is not checked.
TARGET_HISTORY_TICKS = 64


@dataclass(slots=True)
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
    not_following_command: bool = False   # enabled, but statusword bit 9 or bit 12 is 0


class DriveMonitor:
    """The detection rules, shared by all implementations; pure and tick-based.

    Implementations feed it observations stamped with ticks; it keeps the latest
    feedback per axis and turns observations and ages into :class:`DriveEvent`:

    - FAULT on the rising edge of statusword bit 3; STATE_ERROR when a drive that
      should be enabled leaves OPERATION ENABLED without a fault;
    - STATE_ERROR also when an enabled drive reports statusword bit 9 (remote) or bit 12
      (CSP: the drive follows the command value) as 0: it no longer takes the targets;
    - FOLLOWING_ERROR on statusword bit 13, EMCY 0x8611, or when the feedback position
      of SYNC k differs by more than the window from the target of SYNC k - L, L the
      drive's demand latency in SYNCs (``demand_latency_syncs``): a drive reports at SYNC k
      where it got to with the target it was sent L SYNCs before;
    - HEARTBEAT_LOST when the last heartbeat is older than 1.5 x producer time;
    - FEEDBACK_STALE when the last feedback is older than ``stale_periods`` feedback periods
      (``drives.feedback_stale_periods``, default 3).

    Each condition gives one event per episode (re-armed once it clears).
    """

    def __init__(self, scales: Sequence[AxisScale], windows: Sequence[float], t_s: float,
                 feedback_divisor: int, heartbeat_producer_s: float | None,
                 demand_latency_syncs: int = 0, stale_periods: int = 3):
        self.axes = [_AxisWatch(s, w) for s, w in zip(scales, windows, strict=True)]
        self.demand_latency_syncs = demand_latency_syncs
        self._history_ticks = TARGET_HISTORY_TICKS + demand_latency_syncs
        self._by_node = {s.node_id: i for i, s in enumerate(scales)}
        self.stale_periods = stale_periods
        self.stale_after_ticks = stale_periods * feedback_divisor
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
            if len(self._target_ticks) > self._history_ticks:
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
        if self.expect_enabled and state is PowerState.OPERATION_ENABLED:
            self._check_command_bits(i, tick, statusword)
        if statusword & SW_FOLLOWING_ERROR:
            self._following(i, tick, f"statusword bit 13 (0x{statusword:04X})")
        else:
            sent = tick - self.demand_latency_syncs
            target = self._targets.get(sent, (None,) * len(self.axes))[i]
            if target is not None and state is PowerState.OPERATION_ENABLED:
                error = position - target
                if abs(error) > a.window:
                    self._following(i, tick, f"|target {target:.6g} (tick {sent}) - actual "
                                             f"{position:.6g} (tick {tick})| = {abs(error):.6g} "
                                             f"> window {a.window:g} (master check)")
                    return
            a.following = False

    def _check_command_bits(self, i: int, tick: int, statusword: int) -> None:
        """Bit 9 (remote: the drive takes the controlword) and bit 12 (CSP: it follows the
        target) of an enabled drive; one STATE_ERROR per episode."""
        a = self.axes[i]
        missing = [name for bit, name in ((SW_REMOTE, "bit 9 (remote)"),
                                          (SW_FOLLOWS_COMMAND, "bit 12 (drive follows the command value)"))
                   if not statusword & bit]
        if not missing:
            a.not_following_command = False
        elif not a.not_following_command:
            a.not_following_command = True
            self.event(DriveEventKind.STATE_ERROR, i, tick,
                       f"statusword 0x{statusword:04X} in OPERATION ENABLED has {' and '.join(missing)} "
                       "= 0: the drive does not take the master's targets")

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
        if code & EMCY_NO_ERROR_MASK == 0:
            return    # error reset / no error
        self.event(DriveEventKind.EMCY, i, tick,
                   f"EMCY 0x{code:04X} ({description}), error register 0x{register:02X}", code)
        if code == EMCY_FOLLOWING_ERROR:
            self._following(i, tick, "EMCY 0x8611")

    def on_heartbeat(self, i: int, tick: int, nmt_state: int) -> None:
        a = self.axes[i]
        a.heartbeat_tick = tick
        a.heartbeat_lost = False
        if self.expect_enabled and nmt_state != NMT_OPERATIONAL:
            name = NMT_STATE_NAMES.get(nmt_state, nmt_state)
            self.event(DriveEventKind.STATE_ERROR, i, tick,
                       f"heartbeat reports NMT {name}, expected OPERATIONAL")

    def check(self, tick: int) -> None:
        """Age checks at ``tick``: heartbeat lost and stale feedback."""
        for i, a in enumerate(self.axes):
            if a.feedback_tick is not None and not a.stale and tick - a.feedback_tick > self.stale_after_ticks:
                a.stale = True
                self.event(DriveEventKind.FEEDBACK_STALE, i, tick,
                           f"no feedback for {tick - a.feedback_tick} ticks "
                           f"(limit {self.stale_after_ticks} = {self.stale_periods} feedback periods)")
            if (self.heartbeat_limit_ticks is not None and a.heartbeat_tick is not None
                    and not a.heartbeat_lost and tick - a.heartbeat_tick > self.heartbeat_limit_ticks):
                a.heartbeat_lost = True
                self.event(DriveEventKind.HEARTBEAT_LOST, i, tick,
                           f"no heartbeat for {tick - a.heartbeat_tick} ticks "
                           f"(limit {self.heartbeat_limit_ticks:g} = 1.5 x producer time)")

    def feedback(self, now_tick: int, extra_age_ticks: int = 0) -> tuple[AxisFeedback, ...]:
        """Every axis's latest feedback at ``now_tick``, its age counted ``extra_age_ticks`` more."""
        out = []
        for a in self.axes:
            sw = a.statusword
            age = now_tick - a.feedback_tick if a.feedback_tick is not None else now_tick
            out.append(AxisFeedback(a.scale.axis, a.scale.node_id, a.position, a.velocity, sw,
                                    bool(sw & SW_FAULT), power_state(sw) is PowerState.OPERATION_ENABLED,
                                    max(0, age) + extra_age_ticks))
        return tuple(out)
