"""The fixed-rate control loop: one cycle every t_s composes the signal chain.

One cycle at tick k (the order of issue 5)::

    1 input sample (every u = T_S / t_s ticks)     inputs.sample
    2 command mapping                               command.CommandMapper
    3 watchdog scaling                              watchdog.Watchdog.scale_targets
    4 smoothing                                     smoothing.Smoother
    5 IKM: Q, Qdot = -A Xdot, Qddot                 kinematics.Kinematics.joint_state
    6 joint checks                                  watchdog.Watchdog.check_joints
    7 setpoints, then SYNC                          drivers Drives.write
    8 record                                        recorder.Recorder

The loop composes stages; it implements none of them.  Time inside is the
integer tick; the clock (real or stepped) only decides when a cycle starts.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Callable, Sequence

from athena_hil.drivers.base import SetpointRefused

from athena_hil.core.command import CommandMapper
from athena_hil.config import RobotConfig
from athena_hil.inputs.sources import InputSample, InputSource
from athena_hil.core.kinematics import Kinematics, NonFiniteInputError, UnreachableError
from athena_hil.shell.recorder import Recorder, StreamSpec
from athena_hil.core.smoothing import Smoother
from athena_hil.shell.timebase import FixedRateScheduler
from athena_hil.core.watchdog import StopKind, Watchdog, WatchdogEvent, WatchdogState

TRAJECTORY = StreamSpec("trajectory.csv", (
    # the contract of DESIGN.md, in its order
    "time_s", "x_mm", "y_mm", "z_mm", "vx_mm_s", "vy_mm_s", "vz_mm_s",
    "ax_mm_s2", "ay_mm_s2", "az_mm_s2", "q1_mm", "q2_mm", "q3_rad", "q4_rad",
    "dq1_mm_s", "dq2_mm_s", "dq3_rad_s", "ddq1_mm_s2", "ddq2_mm_s2", "ddq3_rad_s2",
    "det_A", "scale", "state",
    # more: what replay and the reliability tools need
    "tick", "dq4_rad_s", "ddq4_rad_s2", "det_A_normalised", "sent",
    "input_sampled", "in_x", "in_y", "in_z", "in_twist",
    "target_vx_mm_s", "target_vy_mm_s", "target_vz_mm_s"))
TIMING = StreamSpec("timing.csv", (
    "tick", "deadline_ns", "wake_ns", "compute_done_ns", "sent_ns", "frames_sent",
    "input_sampled", "input_change_ns", "input_age_ns", "reports_drained"))
EVENTS = StreamSpec("events.csv", ("tick", "time_s", "kind", "detail"))
STREAMS = (TRAJECTORY, TIMING, EVENTS)
_TRAJ, _TIMING, _EVENTS = range(3)

# After a CiA 402 quick stop the drives decelerate on their own; the loop keeps
# SYNC going at least this long before it disables them (quick_stop_hold_ticks).
QUICK_STOP_HOLD_S = 0.2


def quick_stop_hold_ticks(cfg: RobotConfig) -> int:
    """Ticks of SYNC after a quick stop before the drives are disabled: QUICK_STOP_HOLD_S, or,
    if longer, the slowest joint's braking time from its max_velocity on 0x6085 (its
    max_acceleration) plus 2 ticks.  Disabling a drive that still moves lets it coast."""
    t_s = cfg.timing.setpoint_period_s
    j = cfg.limits.joints
    brake_s = max(v / a for v, a in zip(j.max_velocity, j.max_acceleration))
    return max(1, round(QUICK_STOP_HOLD_S / t_s), math.ceil(brake_s / t_s - 1e-9) + 2)


@dataclass
class LoopFault:
    """A fault of the control PC itself, injected at a tick: ``overrun`` stalls
    the loop for ``count`` cycles of ``periods`` periods each."""
    kind: str
    at_tick: int
    periods: float = 3.0
    count: int = 1


@dataclass
class RunResult:
    """What the loop did, for summary.json."""
    cycles: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    stop_reason: str = ""
    stop_event: WatchdogEvent | None = None    # the watchdog event that latched the stop
    final_tip_mm: tuple[float, float, float] = (math.nan,) * 3
    final_q: tuple[float, ...] = ()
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
                 loop_faults: Sequence[LoopFault] = ()):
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
        self.mapper = CommandMapper(cfg.command)
        self.smoother = Smoother(cfg.timing, (*start_tip_mm, start_q[3]),
                                 q4_channel=cfg.command.twist_enabled)
        self.watchdog = Watchdog(cfg, kinematics)
        self.quick_stop_hold_ticks = quick_stop_hold_ticks(cfg)
        self.last_q = tuple(start_q)
        self.result = RunResult()
        self.tick = 0
        self.scale = 1.0
        self.state_name = WatchdogState.RUNNING.name

    # ------------------------------------------------------------------ the loop
    def run(self) -> RunResult:
        """Run cycles until stopped; always leaves the drives disabled and the files flushed."""
        t = self.cfg.timing
        u = t.ticks_per_input
        mapped = self.mapper.map((0.0, 0.0, 0.0, 0.0))
        sample = InputSample(0, (0.0, 0.0, 0.0, 0.0), None, None, 0, None)
        quick_stop_until: int | None = None
        stall_queue = list(self.loop_faults)
        stall_left = 0
        stall_ns = 0
        ikm_of = None                      # the smoother output that joint_state / error are of
        rec = self.recorder.queue          # a cycle's rows go to the pipe in one write (flush)
        period_ns = self.scheduler.period_ns
        k = 0
        # A thread waiting for the GIL is handed it after the switch interval at the latest
        # (CPython's default 5 ms, longer than a 1 kHz period): half a period bounds how long
        # the loop waits for it after waking, and the in-process simulator while the loop overruns.
        switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval_s, 0.5 * t.setpoint_period_s))
        try:
            while True:
                wake = self.scheduler.wait()
                self.tick = k
                now_s = wake.wake_ns * 1e-9

                # -- 1/2: input and command mapping, every u ticks
                sampled = k % u == 0
                if sampled:
                    sample = self.inputs.sample(k, now_s)
                    mapped = self.mapper.map(sample.deflection)
                    self.watchdog.input_hygiene(k, mapped)

                # -- operator, scenario end and recorder health become stop requests
                reason = self.stop_request()
                if reason is None and self.duration_ticks is not None and k >= self.duration_ticks:
                    reason = "scenario complete"
                recorder_error = self.recorder.error
                if recorder_error is not None:
                    reason = f"recorder failed: {recorder_error}"
                if reason is not None:
                    self.watchdog.request_stop(k, reason)

                drive_events = self.drives.poll_events(k)

                # -- 3/4: watchdog scaling feeds the smoother as targets
                stale = sample.stale
                decision = self.watchdog.scale_targets(
                    k, self.smoother, mapped, input_fault=None if stale else sample.fault,
                    input_stale=stale, drive_events=drive_events,
                    overruns_in_a_row=self.scheduler.overruns_in_a_row)
                self.smoother.set_targets(decision.targets)
                out = self.smoother.step()

                # -- 5/6: kinematics and the joint checks
                if out is not ikm_of:
                    # At rest the smoother returns the same output object: its IKM is the same.
                    joint_state, error = None, None
                    try:
                        joint_state = self.kin.joint_state(*out[:9])
                    except (UnreachableError, NonFiniteInputError) as exc:
                        error = exc
                    ikm_of = out
                check = self.watchdog.check_joints(k, out, joint_state, error)

                # -- 7: setpoints then SYNC; a held setpoint repeats the last one sent
                frames_before = self.drives.counters["frames_sent"]
                compute_done_ns = self.clock.now_ns()
                if check.send:
                    js = joint_state
                    q = (js.q1_mm, js.q2_mm, js.q3_rad, out.q4_rad)
                    dq = (js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s, out.dq4_rad_s)
                else:
                    q, dq = self.last_q, None
                sent = False        # a new setpoint went out this cycle
                if self.watchdog.state is WatchdogState.QUICK_STOP and quick_stop_until is None:
                    # The quick stop itself carries this cycle's RPDOs and SYNC.
                    self.drives.quick_stop()
                    quick_stop_until = k + self.quick_stop_hold_ticks
                    self.result.stop_tick = k
                    q = self.last_q
                else:
                    try:
                        self.drives.write(k, q, dq)
                        self.last_q = q
                        sent = check.send
                    except SetpointRefused as exc:     # nothing was sent this tick
                        self.watchdog.refused(k, str(exc))
                        q = self.last_q    # the record shows what the drives still hold
                if sent:
                    self.result.setpoints_sent += 1
                else:
                    self.result.setpoints_held += 1
                sent_ns = self.clock.now_ns()

                # -- 8: record
                state = self.watchdog.state
                self.state_name = state.name
                self.scale = decision.scale
                self._track(out)
                js = joint_state
                d = sample.deflection
                tg = decision.targets
                rec(_TRAJ, (
                    k * t.setpoint_period_s, out.x_mm, out.y_mm, out.z_mm,
                    out.vx_mm_s, out.vy_mm_s, out.vz_mm_s, out.ax_mm_s2, out.ay_mm_s2, out.az_mm_s2,
                    q[0], q[1], q[2], q[3],
                    *((js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s, js.ddq1_mm_s2, js.ddq2_mm_s2,
                       js.ddq3_rad_s2, js.det_A) if js is not None else (math.nan,) * 7),
                    decision.scale, state.name,
                    k, out.dq4_rad_s, out.ddq4_rad_s2,
                    js.det_A_normalised if js is not None else math.nan, int(sent),
                    int(sampled), d[0], d[1], d[2], d[3],
                    tg[0][0], tg[1][0], tg[2][0]))
                change = sample.change_time_s
                rec(_TIMING, (
                    k, wake.deadline_ns, wake.wake_ns, compute_done_ns, sent_ns,
                    self.drives.counters["frames_sent"] - frames_before, int(sampled),
                    round(change * 1e9) if sampled and change is not None else -1,
                    round(sample.age_s * 1e9) if sampled and sample.age_s is not None else -1,
                    sample.reports_drained if sampled else 0))
                for ev in self.watchdog.take_events():
                    rec(_EVENTS, (ev.tick, ev.tick * t.setpoint_period_s, ev.kind, ev.detail))
                    self.result.events.append(ev)
                self.recorder.flush()
                if self.result.stop_tick is None and self.watchdog.stop_kind is not StopKind.NONE:
                    self.result.stop_tick = k
                if self.status is not None:
                    self.status(k, self)

                # -- end of the run: controlled stop done, or quick stop held long enough
                if quick_stop_until is not None and k >= quick_stop_until:
                    break
                elif state is WatchdogState.STOPPED:
                    self.result.standstill_tick = k
                    break

                # -- injected stalls of the control PC (fault matrix: overrun bursts)
                while stall_queue and stall_queue[0].at_tick <= k:
                    f = stall_queue.pop(0)
                    stall_left, stall_ns = f.count, int(f.periods * period_ns)
                if stall_left:
                    stall_left -= 1
                    self.clock.stall(stall_ns)
                self.scheduler.end_cycle()
                k += 1
        finally:
            sys.setswitchinterval(switch_interval_s)
            self._finish(k)
        return self.result

    def _track(self, out) -> None:
        r = self.result
        ax, ay, az = r.max_abs_accel_mm_s2
        r.max_abs_accel_mm_s2 = (max(ax, abs(out.ax_mm_s2)), max(ay, abs(out.ay_mm_s2)),
                                 max(az, abs(out.az_mm_s2)))
        r.final_tip_mm = (out.x_mm, out.y_mm, out.z_mm)

    def _finish(self, k: int) -> None:
        r = self.result
        r.cycles = k + 1
        r.overruns = self.scheduler.overruns
        r.skipped_deadlines = self.scheduler.skipped_deadlines
        r.stop_reason = self.watchdog.stop_reason or "loop ended"
        r.stop_event = self.watchdog.stop_event
        r.final_q = tuple(self.last_q)
        try:
            self.drives.disable()
        except Exception as exc:  # the run must still end and flush its files
            print(f"athena-hil: disabling the drives failed: {exc}", file=sys.stderr)
