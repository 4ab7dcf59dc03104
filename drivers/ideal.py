"""Ideal in-process drives: no CAN, perfect tracking, for fast unit tests of the loop.

Every accepted setpoint is the position at once (the feedback of tick k is the
target of tick k).  The setpoint validation, the power states reported in the
statusword and the detection rules are the real ones, so the loop's reactions
can be tested without a bus.  Faults: ``emcy``, ``heartbeat_stop``,
``tpdo_stop``, ``bus_silence``, ``following_error`` (the axis stalls),
``position_limit``; the CAN-level ones (``tpdo_delay``, ``rpdo_drop``,
``sdo_refuse``) and the bus ones need the simulator.

This module owns :class:`IdealDrives`.  It imports :mod:`.base`,
:mod:`.busload`, :mod:`.constants`, :mod:`.faults`, :mod:`.monitor`,
:mod:`.states` and :mod:`.units`; no CAN.
"""

from __future__ import annotations

from typing import Iterable, Sequence

from .base import AxisFeedback, DriveError, DriveEvent, DriveEventKind, Drives, SetpointRefused
from .busload import config_feedback_divisor, master_heartbeat_every
from .constants import EMCY_POSITION_LIMIT, ERROR_REGISTER_GENERIC, NMT_OPERATIONAL
from .faults import FaultSpec, FaultSpecError, format_fault
from .monitor import DriveMonitor
from .states import REPORTED_STATUSWORD, PowerState
from .units import axis_scales

_SW_SWITCH_ON_DISABLED = REPORTED_STATUSWORD[PowerState.SWITCH_ON_DISABLED]
_SW_READY = REPORTED_STATUSWORD[PowerState.READY_TO_SWITCH_ON]
_SW_ENABLED = REPORTED_STATUSWORD[PowerState.OPERATION_ENABLED]
_SW_QUICK_STOP = REPORTED_STATUSWORD[PowerState.QUICK_STOP_ACTIVE]
_SW_FAULT = REPORTED_STATUSWORD[PowerState.FAULT]
_SUPPORTED = ("emcy", "heartbeat_stop", "tpdo_stop", "bus_silence", "following_error",
              "position_limit")


class IdealDrives(Drives):
    """Four perfect drives behind the :class:`Drives` interface."""

    def __init__(self, cfg, initial_q: Sequence[float] | None = None,
                 faults: Iterable[FaultSpec] = ()):
        self.scales = axis_scales(cfg)
        self.t_s = cfg.timing.setpoint_period_s
        self.monitor = DriveMonitor(self.scales, cfg.drives.following_error_window, self.t_s,
                                    config_feedback_divisor(cfg), cfg.drives.heartbeat_producer_s,
                                    stale_periods=cfg.drives.feedback_stale_periods)
        self.positions = list(initial_q if initial_q is not None else
                              [(lo + hi) / 2 for lo, hi in cfg.limits.joints.position])
        self.statuswords = [_SW_SWITCH_ON_DISABLED] * len(self.scales)
        self.heartbeat_every = master_heartbeat_every(cfg.drives.heartbeat_producer_s, self.t_s)
        self.pending = list(faults)
        for f in self.pending:
            if f.kind not in _SUPPORTED:
                raise FaultSpecError(f"fault {format_fault(f, self.t_s)}",
                                     f"{f.kind} is not modelled by IdealDrives (supported: "
                                     f"{', '.join(_SUPPORTED)}); use the simulator (--sim)")
        self.silent_feedback = [False] * len(self.scales)
        self.silent_heartbeat = [False] * len(self.scales)
        self.stalled = [False] * len(self.scales)
        self.counters = {"setpoints_sent": 0, "setpoints_refused": 0, "unexpected_frames": 0}
        self._configured = False
        self._now = 0

    def configure(self) -> None:
        self._configured = True

    def enable(self, tick: int, *, fault_reset: bool = False) -> tuple[float, float, float, float]:
        if not self._configured:
            raise DriveError("enable() before configure(): the drives are not configured")
        for i, sw in enumerate(self.statuswords):
            if sw == _SW_FAULT and not fault_reset:
                raise DriveError(f"node {self.scales[i].node_id} ({self.scales[i].axis}): in FAULT, "
                                 "expected SWITCH ON DISABLED; enable(fault_reset=True) resets it")
        self.statuswords = [_SW_ENABLED] * len(self.scales)
        self._now = tick
        self._report(tick)
        self.monitor.set_expect_enabled(True)
        self.monitor.start_watch(tick)
        return tuple(self.positions)

    def write(self, tick: int, q: Sequence[float], dq: Sequence[float] | None = None) -> None:
        n = len(self.scales)
        if len(q) != n or (dq is not None and len(dq) != n):
            raise ValueError(f"write: expected {n} positions (and velocities), "
                             f"got {len(q)}{'' if dq is None else f' and {len(dq)}'}")
        try:
            for s, v in zip(self.scales, q, strict=True):
                s.to_counts(v)
            if dq is not None:
                for s, v in zip(self.scales, dq, strict=True):
                    s.velocity_to_counts(v)
        except SetpointRefused as exc:
            self.counters["setpoints_refused"] += 1
            self.monitor.event(DriveEventKind.LIMIT_REFUSED, self.monitor.index_of(exc.node_id),
                               tick, str(exc))
            raise
        self._now = tick
        self._apply_faults(tick)
        for i, v in enumerate(q):
            if self.statuswords[i] == _SW_ENABLED and not self.stalled[i]:
                self.positions[i] = float(v)
        self.monitor.on_target(tick, q)
        self.counters["setpoints_sent"] += 1
        self._report(tick)

    def _apply_faults(self, tick: int) -> None:
        for f in [f for f in self.pending if tick >= f.at_tick]:
            self.pending.remove(f)
            for i, s in enumerate(self.scales):
                if not f.applies_to(s.node_id):
                    continue
                if f.kind in ("emcy", "position_limit"):
                    code = f.value if f.kind == "emcy" else EMCY_POSITION_LIMIT
                    self.statuswords[i] = _SW_FAULT
                    self.monitor.on_emcy(i, tick, code, ERROR_REGISTER_GENERIC, "injected")
                elif f.kind == "following_error":
                    self.stalled[i] = True
                if f.kind in ("tpdo_stop", "bus_silence"):
                    self.silent_feedback[i] = True
                if f.kind in ("heartbeat_stop", "bus_silence"):
                    self.silent_heartbeat[i] = True

    def _report(self, tick: int) -> None:
        for i in range(len(self.scales)):
            if not self.silent_feedback[i]:
                self.monitor.on_feedback(i, tick, self.statuswords[i], self.positions[i])
            if not self.silent_heartbeat[i] and tick % self.heartbeat_every == 0:
                self.monitor.on_heartbeat(i, tick, NMT_OPERATIONAL)

    def feedback(self, extra_age_ticks: int = 0) -> tuple[AxisFeedback, ...]:
        return self.monitor.feedback(self._now, extra_age_ticks)

    def receive(self) -> None:
        """Nothing to take in: the ideal drives report as they are stepped."""

    def poll_events(self, tick: int) -> list[DriveEvent]:
        self._now = max(self._now, tick)
        self.monitor.check(tick)
        return self.monitor.take_events()

    def quick_stop(self) -> None:
        self.monitor.set_expect_enabled(False)
        self.statuswords = [_SW_QUICK_STOP if sw == _SW_ENABLED else sw for sw in self.statuswords]
        self._report(self._now)

    def disable(self) -> None:
        self.monitor.set_expect_enabled(False)
        self.statuswords = [sw if sw == _SW_FAULT else
                            _SW_SWITCH_ON_DISABLED if sw == _SW_QUICK_STOP else _SW_READY
                            for sw in self.statuswords]
        self._report(self._now)

    def close(self) -> None:
        if any(sw in (_SW_ENABLED, _SW_QUICK_STOP) for sw in self.statuswords):
            self.disable()
