"""The fixed-rate control loop: the shell around the core's cycle.

Every t_s the loop:

1. waits for its deadline (:class:`~athena_hil.shell.timebase.FixedRateScheduler`);
2. samples the input every u = T_S / t_s ticks and collects the drives' events;
3. steps the core's :class:`~athena_hil.core.cycle.Cycle` (command, watchdog,
   smoothing, kinematics, joint checks), given the sample and the events;
4. sends the setpoint and the SYNC, or the quick stop, through the drives;
5. records the cycle (:mod:`athena_hil.shell.records`) and applies the end-of-run rules.

``loop.send_policy`` says when step 4 happens.  ``after_compute``: as soon as the
cycle's compute is done, so the SYNC leaves after the compute and its jitter is the
compute's spread.  ``deadline``: at the next wake-up, before anything else, so the
SYNC leaves at the wake-up and its jitter is the wake-up's; the SYNC of wake-up k
carries the setpoint of cycle k - 1, one period later.  At wake-up 0 nothing has
been computed: its frames carry the start setpoint the drives already hold (the
bumpless start).  Steps 4 and 5 of a cycle and its end-of-run rules always go
together: the last cycle's setpoint, or its quick stop, goes out at its deadline
before the drives are disabled, and a quick stop held for
:func:`quick_stop_hold_ticks` counts from the SYNC that carried it.

The loop composes; it implements no stage.  Time inside is the integer tick; the
clock (real or stepped) only decides when a cycle starts.  The drives count SYNCs
by wake-up; the cycle counts setpoints by cycle.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Sequence

from athena_hil.config import RobotConfig, SendPolicy
from athena_hil.core.cycle import Cycle, CycleInput, CycleResult, StageProbe
from athena_hil.core.kinematics import Kinematics
from athena_hil.core.watchdog import StopKind, WatchdogEvent, WatchdogState
from athena_hil.drivers.base import SetpointRefused
from athena_hil.inputs.sources import InputSample, InputSource
from athena_hil.shell.recorder import Recorder
from athena_hil.shell.records import EVENTS_STREAM, TIMING_STREAM, TRAJECTORY_STREAM, EventRow, TimingRow, TrajectoryRow
from athena_hil.shell.timebase import FixedRateScheduler, Wake

# After a CiA 402 quick stop the drives decelerate on their own; the loop keeps
# SYNC going at least this long before it disables them (quick_stop_hold_ticks).
QUICK_STOP_HOLD_S = 0.2


def quick_stop_hold_ticks(cfg: RobotConfig) -> int:
    """Ticks of SYNC after a quick stop before the drives are disabled: QUICK_STOP_HOLD_S, or,
    if longer, the slowest joint's braking time from its max_velocity on 0x6085 (its
    max_acceleration) plus 2 ticks.  Disabling a drive that still moves lets it coast."""
    t_s = cfg.timing.setpoint_period_s
    j = cfg.limits.joints
    brake_s = max(v / a for v, a in zip(j.max_velocity, j.max_acceleration, strict=True))
    return max(1, round(QUICK_STOP_HOLD_S / t_s), math.ceil(brake_s / t_s - 1e-9) + 2)


@dataclass
class LoopFault:
    """A fault of the control PC itself, injected at a tick: ``overrun`` stalls
    the loop for ``count`` cycles of ``periods`` periods each."""
    kind: str
    at_tick: int
    periods: float = 3.0
    count: int = 1


class Computed(NamedTuple):
    """A cycle computed, its frames not sent yet: its result, its wake-up, when its compute ended."""
    result: CycleResult
    wake: Wake
    compute_done_ns: int


@dataclass
class RunResult:
    """What the loop did, for summary.json."""
    cycles: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    stop_reason: str = ""
    stop_event: WatchdogEvent | None = None    # the watchdog event that latched the stop
    final_tip_mm: tuple[float, float, float] = (math.nan,) * 3    # the smoother's last tip
    final_q: tuple[float, ...] = ()                                # the setpoint the drives hold
    final_commanded_tip_mm: tuple[float, float, float] = (math.nan,) * 3   # that setpoint's tip
    final_measured_q: tuple[float, ...] = ()                       # the drives' last feedback
    final_measured_tip_mm: tuple[float, float, float] | None = None   # its tip (None: no feedback)
    drive_setpoints_sent: int = 0      # the drives' own count of cycles whose frames all went out
    max_abs_accel_mm_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    setpoints_sent: int = 0
    setpoints_held: int = 0
    standstill_tick: int | None = None
    stop_tick: int | None = None
    events: list = field(default_factory=list)


class ControlLoop:
    """Runs the cycle at the scheduler's rate until the watchdog has stopped the robot."""

    def __init__(self, cfg: RobotConfig, kinematics: Kinematics, inputs: InputSource, drives,
                 recorder: Recorder, scheduler: FixedRateScheduler, *,
                 start_tip_mm: Sequence[float], start_q: Sequence[float],
                 duration_ticks: int | None,
                 stop_request: Callable[[], str | None] = lambda: None,
                 status: Callable[[int, "ControlLoop"], None] | None = None,
                 loop_faults: Sequence[LoopFault] = (),
                 probe: StageProbe | None = None):
        self.cfg = cfg
        self.kin = kinematics
        self.inputs = inputs
        self.drives = drives
        self.recorder = recorder
        self.scheduler = scheduler
        self.clock = scheduler.clock
        self.duration_ticks = duration_ticks
        self.stop_request = stop_request
        self.status = status
        self.loop_faults = sorted(loop_faults, key=lambda f: f.at_tick)
        self.probe = probe
        self.cycle = Cycle(cfg, kinematics, start_tip_mm, start_q[3])
        self.mapper = self.cycle.mapper
        self.smoother = self.cycle.smoother
        self.watchdog = self.cycle.watchdog
        self.quick_stop_hold_ticks = quick_stop_hold_ticks(cfg)
        self.send_policy = cfg.loop.send_policy
        self.last_q = tuple(start_q)       # the setpoint the drives hold
        self.result = RunResult()
        self.last_result: CycleResult | None = None    # the cycle's result of the last tick
        self.tick = 0
        self.scale = 1.0
        self.state_name = WatchdogState.RUNNING.name
        # Between input samples the last sample stays in force (its deflection, fault, staleness).
        self._sample = InputSample(0, (0.0, 0.0, 0.0, 0.0), None, None, 0, None)
        self._quick_stop_until: int | None = None
        self._stalls = list(self.loop_faults)
        self._stall_left = 0
        self._stall_ns = 0
        self._cycles_recorded = 0

    # ------------------------------------------------------------------ the loop
    def run(self) -> RunResult:
        """Run cycles until stopped; always leaves the drives disabled and the files flushed."""
        # A thread waiting for the GIL is handed it after the switch interval at the latest
        # (CPython's default 5 ms, longer than a 1 kHz period): half a period bounds how long
        # the loop waits for it after waking, and the in-process simulator while the loop overruns.
        switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval_s, 0.5 * self.cfg.timing.setpoint_period_s))
        at_deadline = self.send_policy is SendPolicy.DEADLINE
        waiting: Computed | None = None      # the cycle whose frames go out at the next wake-up
        k = 0
        try:
            while True:
                wake = self.scheduler.wait()
                if at_deadline:
                    if waiting is None:
                        self._send_start(k)
                    elif self._deliver(waiting, k, wake):
                        break
                self.tick = k
                result = self.cycle.step(self._cycle_input(k, wake), self.probe)
                self.last_result = result
                computed = Computed(result, wake, self.clock.now_ns())
                if at_deadline:
                    waiting = computed
                elif self._deliver(computed, k, wake):
                    break
                self._inject_stall(k)
                self.scheduler.end_cycle()
                k += 1
        finally:
            sys.setswitchinterval(switch_interval_s)
            self._finish()
        return self.result

    def _deliver(self, computed: Computed, sync_tick: int, send_wake: Wake) -> bool:
        """Steps 4 and 5 of a computed cycle, at wake-up ``sync_tick``: its frames, its rows,
        the end-of-run rules.  True when the run ends."""
        if self.send_policy is SendPolicy.DEADLINE:
            self._take_in_answers()
        frames_before = self.drives.counters["frames_sent"]
        sent = self._send(computed.result, sync_tick)
        self._record(computed, send_wake, sent, frames_before)
        return self._run_ends(computed.result.tick, computed.result)

    def _take_in_answers(self) -> None:
        """Before the wake-up's SYNC (deadline policy): the drives' answers to the last SYNC
        that arrived after the cycle's poll are read now, so each is taken as the answer to the
        SYNC it answered, not to the one about to go out (the drives stamp a TPDO with the
        last SYNC sent)."""
        self.drives.receive()

    def _send_start(self, sync_tick: int) -> None:
        """Wake-up 0 under the deadline policy: the start setpoint the drives already hold,
        with its SYNC, on the deadline (no cycle has computed one yet)."""
        self._take_in_answers()
        try:
            self.drives.write(sync_tick, self.last_q, None)
        except SetpointRefused as exc:     # nothing was sent: the cycle quick-stops
            self.cycle.refused(sync_tick, str(exc))
        self.result.drive_setpoints_sent = self.drives.counters["setpoints_sent"]

    def _cycle_input(self, k: int, wake: Wake) -> CycleInput:
        """Stage 1 and the shell's inputs to the cycle: the sample (every u ticks), the stop
        requests (operator, end of the scenario, recorder health) and the drives' events."""
        sampled = k % self.cfg.timing.ticks_per_input == 0
        if sampled:
            self._sample = self.inputs.sample(k, wake.wake_ns * 1e-9)
        if self.probe is not None:
            self.probe("input")
        reason = self.stop_request()
        if reason is None and self.duration_ticks is not None and k >= self.duration_ticks:
            reason = "scenario complete"
        if self.recorder.error is not None:
            reason = f"recorder failed: {self.recorder.error}"
        drive_events = self.drives.poll_events(k)
        # Under the deadline policy the SYNC of wake-up k carries the setpoint of cycle k - 1,
        # so feedback that answered it is one cycle of setpoints older than its SYNC; the
        # cycle compares it with that setpoint (drives.demand_latency_syncs before it).
        feedback = self.drives.feedback(1 if self.send_policy is SendPolicy.DEADLINE else 0)
        if self.probe is not None:
            self.probe("poll")
        s = self._sample
        return CycleInput(k, s.deflection if sampled else None, s.fault, s.stale, drive_events,
                          self.scheduler.overruns_in_a_row, reason, feedback)

    def _send(self, result: CycleResult, sync_tick: int) -> bool:
        """Stage 7: the cycle's setpoint then SYNC, or the quick stop, as the SYNC of wake-up
        ``sync_tick``.  True when a new setpoint went out; a held or refused setpoint leaves
        the drives on the last one sent."""
        k = result.tick
        sent = False
        if result.state is WatchdogState.QUICK_STOP and self._quick_stop_until is None:
            # The quick stop itself carries this cycle's RPDOs and SYNC; the hold counts from it.
            self.drives.quick_stop()
            self._quick_stop_until = k + self.quick_stop_hold_ticks
            self.result.stop_tick = k
        else:
            sp = result.setpoint
            q, dq = (sp.q, sp.dq) if sp is not None else (self.last_q, None)
            try:
                self.drives.write(sync_tick, q, dq)
                self.last_q = q
                sent = sp is not None
            except SetpointRefused as exc:     # nothing was sent this tick
                self.cycle.refused(k, str(exc))
        if sent:
            self.result.setpoints_sent += 1
        else:
            self.result.setpoints_held += 1
        if self.probe is not None:
            self.probe("encode")
        return sent

    def _record(self, computed: Computed, send_wake: Wake, sent: bool, frames_before: int) -> None:
        """Stage 8: the cycle's rows, queued and flushed in one non-blocking write, once its
        frames went out (at ``send_wake``)."""
        sent_ns = self.clock.now_ns()
        t_s = self.cfg.timing.setpoint_period_s
        result, wake = computed.result, computed.wake
        k = result.tick
        self._cycles_recorded += 1
        # The watchdog's state after the send: a refused setpoint quick-stops in this cycle.
        state = self.watchdog.state
        self.state_name = state.name
        self.scale = result.targets.scale
        self._track(result.output)
        self._track_measured(result)
        # A setpoint went out only if the drives' writer says its frames did (a refused frame
        # costs the cycle its SYNC, and nothing is raised).
        went = self.drives.counters["setpoints_sent"]
        if sent and went == self.result.drive_setpoints_sent:
            sent = False
            self.watchdog.setpoint_not_sent(k)     # the drives hold the one before
        self.result.drive_setpoints_sent = went
        s = self._sample
        rec = self.recorder.queue
        rec(TRAJECTORY_STREAM, tuple(TrajectoryRow.of(result, time_s=k * t_s, state=state, q_held=self.last_q,
                                                      sent=sent, deflection=s.deflection)))
        sampled = result.sampled
        change, age = s.change_time_s, s.age_s
        rec(TIMING_STREAM, tuple(TimingRow(
            k, wake.deadline_ns, wake.wake_ns, computed.compute_done_ns, sent_ns,
            self.drives.counters["frames_sent"] - frames_before, int(sampled),
            round(change * 1e9) if sampled and change is not None else -1,
            round(age * 1e9) if sampled and age is not None else -1,
            s.reports_drained if sampled else 0, send_wake.deadline_ns)))
        for ev in self.watchdog.take_events():
            rec(EVENTS_STREAM, tuple(EventRow.of(ev, t_s)))
            self.result.events.append(ev)
        self.recorder.flush()
        if self.probe is not None:
            self.probe("record")
        if self.result.stop_tick is None and self.watchdog.stop_kind is not StopKind.NONE:
            self.result.stop_tick = k
        if self.status is not None:
            self.status(k, self)

    def _track_measured(self, result: CycleResult) -> None:
        """The end of the run as the drives see it: the setpoint they hold and their feedback."""
        r = self.result
        held = self.watchdog.measured.history.last
        if held is not None:
            r.final_commanded_tip_mm = held.tip_mm
        m = result.measured
        if m is not None:
            r.final_measured_q = m.q
            r.final_measured_tip_mm = m.tip_mm

    def _run_ends(self, k: int, result: CycleResult) -> bool:
        """The end-of-run rules: the quick stop held long enough, or at rest after a controlled stop."""
        if self._quick_stop_until is not None:
            return k >= self._quick_stop_until
        if self.watchdog.state is WatchdogState.STOPPED:
            self.result.standstill_tick = k
            return True
        return False

    def _inject_stall(self, k: int) -> None:
        """Injected stalls of the control PC (``overrun`` loop faults of the fault matrix)."""
        while self._stalls and self._stalls[0].at_tick <= k:
            f = self._stalls.pop(0)
            self._stall_left, self._stall_ns = f.count, int(f.periods * self.scheduler.period_ns)
        if self._stall_left:
            self._stall_left -= 1
            self.clock.stall(self._stall_ns)


    def _track(self, out) -> None:
        r = self.result
        ax, ay, az = r.max_abs_accel_mm_s2
        r.max_abs_accel_mm_s2 = (max(ax, abs(out.ax_mm_s2)), max(ay, abs(out.ay_mm_s2)),
                                 max(az, abs(out.az_mm_s2)))
        r.final_tip_mm = (out.x_mm, out.y_mm, out.z_mm)

    def _finish(self) -> None:
        r = self.result
        r.cycles = self._cycles_recorded
        r.overruns = self.scheduler.overruns
        r.skipped_deadlines = self.scheduler.skipped_deadlines
        r.stop_reason = self.watchdog.stop_reason or "loop ended"
        r.stop_event = self.watchdog.stop_event
        r.final_q = tuple(self.last_q)
        try:
            self.drives.disable()
        except Exception as exc:  # the run must still end and flush its files
            print(f"athena-hil: disabling the drives failed: {exc}", file=sys.stderr)
