"""Supervision every cycle: limits with speed scaling, singularity, input, drives, overruns.

The watchdog is a decision core with explicit state: the loop calls
:meth:`Watchdog.scale_targets` at step 3 of every cycle (before smoothing) and
:meth:`Watchdog.check_joints` at step 6 (after the IKM); both are deterministic
functions of their arguments and the watchdog's state.  It never talks to CAN:
it answers with targets for the smoother, ``send`` for the setpoint and a
:class:`WatchdogState` (the loop calls ``drives.quick_stop()`` on QUICK_STOP and
``drives.disable()`` after STOPPED or the quick stop).

The parts, each owning its state (docs/watchdog.md):

- :mod:`.supervision`: states, stops, the drive reaction table, latches, the event log;
- :mod:`.boundaries`: margins, gradients, inward normals and tip distances of every limit;
- :mod:`.shaping`: joint-speed and comfort scaling of the targets, x, y, z and q4;
- :mod:`.stop_predictor`: the guarantee that the stop after one tick at the targets
  ends inside, by the smoother's own code on scratch copies of its axes;
- :mod:`.measured`: the tip of the drives' measured joints against the commanded tip,
  and the stop of the other drives on the commanded path when one does not follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import attrgetter
from typing import NamedTuple, Sequence

from athena_hil.config import AXIS_NAMES, RobotConfig
from athena_hil.core.command import MappedCommand
from athena_hil.core.kinematics import JointState, Kinematics, UnreachableError
from athena_hil.core.smoothing import Smoother
from athena_hil.core.watchdog.boundaries import DET_CLEARANCE_FRACTION, GRADIENT_REFRESH_MM, Boundaries
from athena_hil.core.watchdog.measured import (
    COMPENSATION_LOST,
    HeldSetpoint,
    MeasuredPose,
    MeasuredTip,
    MeasuredVerdict,
    SingleDriveGuard,
)
from athena_hil.core.watchdog.shaping import CREEP_FRACTION, JOINT_SPEED_FRACTION, Limit, Shaper
from athena_hil.core.watchdog.stop_predictor import StopPredictor, stop_reach
from athena_hil.core.watchdog.supervision import (
    DRIVE_REACTIONS,
    LATCHED,
    StopKind,
    Supervision,
    WatchdogEvent,
    WatchdogState,
    drive_reaction,
    non_finite_fields,
)
from athena_hil.drivers.base import AxisFeedback, DriveEvent

__all__ = ["Watchdog", "WatchdogState", "StopKind", "WatchdogEvent", "TargetDecision", "JointDecision",
           "DRIVE_REACTIONS", "drive_reaction", "GRADIENT_REFRESH_MM", "CREEP_FRACTION",
           "JOINT_SPEED_FRACTION", "DET_CLEARANCE_FRACTION", "HeldSetpoint", "MeasuredPose"]


@dataclass(frozen=True, slots=True)
class TargetDecision:
    """Step 3's answer: ``targets`` (v_target, a_max) for x, y, z, twist, to feed the smoother."""
    targets: tuple[tuple[float, float], ...]
    scale: float                 # speed of the targets over the command, in [0, 1]
    state: WatchdogState
    stop: StopKind               # the stop in force (NONE while running)
    events: tuple[WatchdogEvent, ...]


@dataclass(frozen=True, slots=True)
class JointDecision:
    """Step 6's answer: ``send`` False holds the last setpoint (this one is never sent)."""
    send: bool
    state: WatchdogState
    stop: StopKind
    events: tuple[WatchdogEvent, ...]


@dataclass(slots=True)
class TipJointState:
    """A tip (mm) and its IKM (updated in place: one per watchdog)."""
    tip_mm: tuple[float, float, float] | None = None
    joint_state: JointState | None = None


class CommandTargets(NamedTuple):
    """A mapped command and its checked (v, a_max) per channel x, y, z, twist."""
    command: MappedCommand
    v: tuple[float, ...]
    a_max: tuple[float, ...]


_CHANNELS = ("x", "y", "z", "twist")
_OUTPUT_FIELDS = ("x_mm", "y_mm", "z_mm", "vx_mm_s", "vy_mm_s", "vz_mm_s", "ax_mm_s2", "ay_mm_s2",
                  "az_mm_s2", "q4_rad", "dq4_rad_s", "ddq4_rad_s2")
_JOINT_FIELDS = ("q1_mm", "q2_mm", "q3_rad", "dq1_mm_s", "dq2_mm_s", "dq3_rad_s", "ddq1_mm_s2",
                 "ddq2_mm_s2", "ddq3_rad_s2", "det_A", "det_A_normalised")
_joint_values = attrgetter(*_JOINT_FIELDS)


class Watchdog:
    """Supervision of one run.  ``events`` lists every event so far; ``stop_reason``
    is the first reason that latched a stop (None while running).

    Besides its parts' state, the watchdog keeps two things across ticks:

    - ``_tip_ikm``: the IKM of the tip it last saw, the setpoint :meth:`check_joints`
      was given (step 6) or the smoother's tip where :meth:`scale_targets` computed it.
      The next step 3 finds the smoother at the previous setpoint, so it reuses it;
    - ``_command_targets``: the last MappedCommand and its checked (v, a_max).  The loop
      passes the same (frozen) mapped command until the next input sample, so a
      command with finite values is checked once.
    """

    def __init__(self, cfg: RobotConfig, kinematics: Kinematics):
        self.cfg = cfg
        self.kin = kinematics
        t = cfg.timing
        st, tw = cfg.command.staircase, cfg.command.twist
        tau_s = cfg.watchdog.slowdown_time_s
        # How far a stop can reach: the far field needs no prediction.
        reach = stop_reach(st.levels[-1], max(st.a_max), t.ticks_per_accel, t.setpoint_period_s)
        reach4 = stop_reach(tw.levels[-1], max(tw.a_max), t.ticks_per_accel, t.setpoint_period_s)
        reach_mm = math.sqrt(3.0) * reach.reach
        # A controlled stop that is not at rest by then escalates to a quick stop.
        self.stop_timeout_ticks = max(reach.ticks, reach4.ticks) + t.ticks_per_accel

        self._sup = Supervision(self.stop_timeout_ticks)
        self._bounds = Boundaries(cfg, kinematics, far_mm=reach_mm + st.levels[-1] * tau_s,
                                  reach_mm=reach_mm)
        self.boundary_names: tuple[str, ...] = self._bounds.names
        self._predictor = StopPredictor(self._bounds, t.ticks_per_accel, t.setpoint_period_s)
        self._shaper = Shaper(cfg, self._bounds, self._predictor, reach_mm=reach_mm,
                              far4_rad=reach4.reach + tw.levels[-1] * tau_s)
        self._twist = cfg.command.twist_enabled
        self._max_overruns = cfg.watchdog.max_consecutive_overruns
        joints = cfg.limits.joints
        self._qlim = joints.position
        self._vmax = joints.max_velocity
        self._amax = joints.max_acceleration
        self._tip_ikm = TipJointState()
        self._command_targets: CommandTargets | None = None
        self._workspace_m = [0.0] * len(self._bounds.names)
        self.measured = MeasuredTip(cfg, kinematics, self._workspace_margin)
        self._guard = SingleDriveGuard(cfg, self.measured.solver, self._bounds.workspace_into,
                                       self._bounds.names[:self._bounds.box_end])

    # ------------------------------------------------------------------ the supervision's state
    @property
    def state(self) -> WatchdogState:
        return self._sup.state

    @property
    def stop_kind(self) -> StopKind:
        return self._sup.stop_kind

    @property
    def stop_reason(self) -> str | None:
        return self._sup.stop_reason

    @property
    def stop_event(self) -> WatchdogEvent | None:
        """The event that latched the stop in force (None while running)."""
        return self._sup.stop_event

    @property
    def events(self) -> list[WatchdogEvent]:
        return self._sup.events

    def take_events(self) -> list[WatchdogEvent]:
        """The events since the last call (each event is returned once)."""
        return self._sup.take_events()

    def input_hygiene(self, tick: int, mapped) -> None:
        """Report deflections that the command mapper zeroed (NaN/inf) or clamped (outside
        [-1, 1]): logged, no stop (the mapping already made them safe).  One event per
        episode, when a clean sample follows a bad one it is re-armed."""
        self._sup.input_hygiene(tick, mapped.non_finite, mapped.clamped)

    def request_stop(self, tick: int, reason: str) -> None:
        """A controlled stop asked for from outside (operator, signal, end of scenario)."""
        self._sup.request_stop(tick, reason)

    def refused(self, tick: int, detail: str) -> None:
        """The drives refused this tick's setpoint (nothing was sent): quick stop."""
        self._sup.latch(tick, StopKind.QUICK, "setpoint_refused", detail)

    # ------------------------------------------------------------------ step 3
    def scale_targets(self, tick: int, smoother: Smoother, commanded, *,
                      input_fault: str | None = None, input_stale: bool = False,
                      drive_events: Sequence[DriveEvent] = (),
                      overruns_in_a_row: int = 0) -> TargetDecision:
        """The targets for this tick's smoothing step, from the command and the situation.

        ``smoother`` is read, never changed: its axes' state and plans are what the
        predictions copy.  ``commanded``: a MappedCommand, or a sequence (x, y, z[, twist])
        of objects with ``v`` and ``a_max``, or of (v, a_max) pairs.  ``input_fault``
        (a sample's fault) latches a controlled stop; ``input_stale`` pauses (targets 0)
        until a fresh sample is neutral.  Drive events stop as :data:`DRIVE_REACTIONS`
        says; ``overruns_in_a_row`` >= watchdog.max_consecutive_overruns stops.
        """
        sup = self._sup
        self._latch_stop_reasons(tick, smoother, input_fault, drive_events, overruns_in_a_row)
        c, a_cmd = self._command(tick, commanded)
        if sup.state is WatchdogState.STOPPING:
            # While the other drives are stopped on the commanded path, the stop goes on.
            sup.follow_stop(tick, smoother.at_rest and self.measured.compensation is None)
        shaper = self._shaper
        if sup.state in LATCHED:
            return self._decision(shaper.zero_targets(), 0.0)
        if input_stale:
            sup.pause_for_stale_input(tick)
            return self._decision(shaper.zero_targets(), 0.0)
        if sup.state is WatchdogState.PAUSED and sup.still_paused(tick, command_is_neutral=not any(c)):
            return self._decision(shaper.zero_targets(), 0.0)

        T = list(c)
        limit = None
        # Zero targets are always safe (the stop the previous cycle verified).
        if T[0] or T[1] or T[2]:
            limit = self._shape_cartesian(tick, smoother, T, a_cmd)
        if self._twist:
            limit = shaper.q4(smoother.q4, T, a_cmd) or limit
        else:
            T[3] = 0.0
        targets, scale = shaper.targets(c, T, a_cmd)
        if limit is not None:
            if sup.announce(limit.name):
                sup.event(tick, "slowdown", shaper.describe(limit))
        elif sup.state is WatchdogState.SLOWING:
            sup.unlimited(tick)
        return self._decision(targets, scale)

    def _decision(self, targets, scale: float) -> TargetDecision:
        sup = self._sup
        return TargetDecision(targets, scale, sup.state, sup.stop_kind, sup.take_new())

    def _latch_stop_reasons(self, tick: int, smoother: Smoother, input_fault: str | None,
                            drive_events: Sequence[DriveEvent], overruns_in_a_row: int) -> None:
        """Step 3's reasons to stop: NaN/inf in the smoother's state (its output would be
        sent: quick stop), the drive events, an input fault and too many overruns."""
        sup = self._sup
        ax, ay, az = smoother.axes
        q4 = smoother.q4
        values = (ax.p, ay.p, az.p, ax.v, ay.v, az.v, ax.a, ay.a, az.a, q4.p, q4.v, q4.a)
        # The sum is finite when every value is; the fields are named only when it is not.
        if not math.isfinite(sum(values)):
            bad = non_finite_fields(_OUTPUT_FIELDS, values)
            if bad:
                sup.latch(tick, StopKind.QUICK, "non_finite", "smoother state " + ", ".join(bad))
        if drive_events:
            sup.drive_events(tick, drive_events)
        if input_fault is not None:
            sup.latch(tick, StopKind.CONTROLLED, "input_fault", input_fault)
        if overruns_in_a_row >= self._max_overruns:
            sup.latch(tick, StopKind.CONTROLLED, "overruns",
                      f"{overruns_in_a_row} loop overruns in a row (limit {self._max_overruns})")

    def _command(self, tick: int, commanded) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(v, a_max) of x, y, z, twist; a non-finite entry latches a stop and counts as 0."""
        known = self._command_targets
        if known is not None and commanded is known.command:
            return known.v, known.a_max
        axes = getattr(commanded, "axes", commanded)
        c = [0.0, 0.0, 0.0, 0.0]
        a = [0.0, 0.0, 0.0, 0.0]
        finite = True
        for i, cmd in enumerate(axes[:4]):
            v, a_max = cmd if isinstance(cmd, tuple) else (cmd.v, cmd.a_max)
            if not (math.isfinite(v) and math.isfinite(a_max)):
                self._sup.latch(tick, StopKind.CONTROLLED, "non_finite",
                                f"command {_CHANNELS[i]}: v = {v!r}, a_max = {a_max!r}")
                finite = False
                continue
            c[i], a[i] = v, a_max
        c, a = tuple(c), tuple(a)
        if finite and type(commanded) is MappedCommand:
            self._command_targets = CommandTargets(commanded, c, a)
        return c, a

    def _shape_cartesian(self, tick: int, smoother: Smoother, T: list[float], a_cmd) -> Limit | None:
        """Shape T[0:3] in place at the smoother's tip; an unreachable tip quick-stops."""
        axes = smoother.axes
        try:
            js = self._joint_state_at(axes[0].p, axes[1].p, axes[2].p)
        except (UnreachableError, ValueError) as exc:
            self._sup.latch(tick, StopKind.QUICK, "unreachable", str(exc))
            T[0] = T[1] = T[2] = 0.0
            return None
        limit = self._shaper.cartesian(smoother, T, a_cmd, js)
        # The speed at which a drive that stops following is caught in time, on the shaped
        # targets (the motion they make); scaled ones are shaped and verified once more.
        guarded = self._guard.limit((axes[0].p, axes[1].p, axes[2].p), T)
        if guarded is None:
            return limit
        limit = self._shaper.cartesian(smoother, T, a_cmd, js) or limit
        if limit is None:
            scale, what = guarded
            limit = Limit("single_drive", f"{what}: command scaled by {scale:.3f}")
        return limit

    def _joint_state_at(self, x: float, y: float, z: float) -> JointState:
        """The IKM of tip (x, y, z) (positions and det(A); the rates are not used)."""
        known = self._tip_ikm
        if known.tip_mm == (x, y, z):
            return known.joint_state
        js = self.kin.joint_state(x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        known.tip_mm, known.joint_state = (x, y, z), js
        return js

    # ------------------------------------------------------------------ step 6
    def check_joints(self, tick: int, out, joint_state: JointState | None,
                     error: Exception | None = None) -> JointDecision:
        """Check this tick's setpoint: ``out`` the smoother output (tip, q4 channel),
        ``joint_state`` its IKM (None with ``error`` when the IKM failed).

        NaN/inf anywhere, an IKM error, or a joint outside its position limits: the
        setpoint is not sent (``send`` False) and the drives quick-stop.  |det A| below
        det_stop, a det(A) sign change, or a joint speed/acceleration above its limit:
        controlled stop (the setpoint is finite and inside the limits, so it is sent).
        """
        sup = self._sup
        if sup.state is WatchdogState.QUICK_STOP:
            return self._joint_decision(False)
        if error is not None or joint_state is None:
            sup.latch(tick, StopKind.QUICK, "unreachable",
                      str(error) if error is not None else "no joint state for this setpoint")
            return self._joint_decision(False)
        js = joint_state
        # A sum is finite when every value is; the fields are named only when it is not.
        if (not (math.isfinite(sum(out[:12])) and math.isfinite(sum(_joint_values(js))))
                and self._non_finite_setpoint(tick, out, js)):
            return self._joint_decision(False)
        q = (js.q1_mm, js.q2_mm, js.q3_rad, out[9])
        for k in range(4):
            lo, hi = self._qlim[k]
            if not lo <= q[k] <= hi:
                sup.latch(tick, StopKind.QUICK, "joint_limit",
                          f"{AXIS_NAMES[k]} = {q[k]:.6g} outside [{lo:g}, {hi:g}]: setpoint not sent")
                return self._joint_decision(False)
        self._check_det(tick, js.det_A_normalised)
        dq = (js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s, out[10])
        ddq = (js.ddq1_mm_s2, js.ddq2_mm_s2, js.ddq3_rad_s2, out[11])
        for k in range(4):
            if abs(dq[k]) > self._vmax[k]:
                sup.latch(tick, StopKind.CONTROLLED, "joint_velocity_limit",
                          f"|d{AXIS_NAMES[k]}| = {abs(dq[k]):.6g} > max_velocity {self._vmax[k]:g}")
            if abs(ddq[k]) > self._amax[k]:
                sup.latch(tick, StopKind.CONTROLLED, "joint_acceleration_limit",
                          f"|dd{AXIS_NAMES[k]}| = {abs(ddq[k]):.6g} > max_acceleration "
                          f"{self._amax[k]:g}")
        ikm = self._tip_ikm
        ikm.tip_mm, ikm.joint_state = (out[0], out[1], out[2]), js
        return self._joint_decision(True)

    def _joint_decision(self, send: bool) -> JointDecision:
        sup = self._sup
        return JointDecision(send, sup.state, sup.stop_kind, sup.take_new())

    def _non_finite_setpoint(self, tick: int, out, js: JointState) -> bool:
        """True (and a quick stop naming the fields) if a value of the setpoint is NaN/inf."""
        bad = non_finite_fields(_OUTPUT_FIELDS + _JOINT_FIELDS, tuple(out[:12]) + _joint_values(js))
        if bad:
            self._sup.latch(tick, StopKind.QUICK, "non_finite", "setpoint " + ", ".join(bad))
        return bool(bad)

    def _check_det(self, tick: int, det_n: float) -> None:
        """det(A) keeps the sign of the first setpoint, |det A| stays >= det_stop: else a
        controlled stop (the setpoint itself is sent)."""
        bounds = self._bounds
        sign = math.copysign(1.0, det_n) if det_n != 0.0 else 0.0
        if bounds.det_sign == 0.0:
            bounds.det_sign = sign
        if sign != bounds.det_sign:
            self._sup.latch(tick, StopKind.CONTROLLED, "det_sign_change",
                            f"normalised det(A) = {det_n:.6g}: sign changed from {bounds.det_sign:+g} "
                            "(the paper requires a constant sign)")
        elif abs(det_n) < bounds.det_stop:
            self._sup.latch(tick, StopKind.CONTROLLED, "singularity",
                            f"normalised |det A| = {abs(det_n):.6g} < det_stop {bounds.det_stop:g}")

    # ------------------------------------------------------------------ the measured tip
    def hold_setpoint(self, setpoint: HeldSetpoint) -> None:
        """The drives hold ``setpoint`` from its tick on (the reference of later feedback)."""
        self.measured.hold(setpoint)

    def setpoint_not_sent(self, tick: int) -> None:
        """The setpoint of ``tick`` did not reach the drives (its frames were refused)."""
        self.measured.history.not_sent(tick)

    def observe_feedback(self, tick: int, feedback: Sequence[AxisFeedback]) -> MeasuredPose | None:
        """The drives' feedback as the loop read it at ``tick``: its measured tip is checked
        against the commanded one (docs/watchdog.md); returns the latest measured pose."""
        verdict = self.measured.observe(tick, feedback)
        # Once quick-stopped the drives brake on their own: the pose is only recorded.
        if verdict is not None and self._sup.state is not WatchdogState.QUICK_STOP:
            self._measured_stop(tick, verdict)
        return self.measured.latest

    def _measured_stop(self, tick: int, verdict: MeasuredVerdict) -> None:
        """A drive that does not follow: the others stop on the commanded path (a controlled
        stop of the smoother meanwhile), or all quick-stop."""
        sup = self._sup
        if verdict.compensate and sup.state is not WatchdogState.QUICK_STOP:
            sup.latch(tick, StopKind.CONTROLLED, verdict.kind, verdict.detail, verdict.node_id)
            return
        self.measured.end_compensation()
        sup.latch(tick, StopKind.QUICK, verdict.kind, verdict.detail, verdict.node_id)

    def compensation_setpoint(self, tick: int) -> HeldSetpoint | None:
        """While one drive does not follow: this tick's setpoint on the commanded path for the
        drives (None otherwise).  A path without a point for that drive quick-stops."""
        measured = self.measured
        if measured.compensation is None:
            return None
        if self._sup.state is WatchdogState.QUICK_STOP:
            measured.end_compensation()
            return None
        setpoint = measured.compensation_setpoint(tick)
        if setpoint is None:
            self._measured_stop(tick, MeasuredVerdict(
                COMPENSATION_LOST, "the commanded path has no setpoint where the "
                "lagging drive now stands: quick stop", measured.compensation.node_id, False))
        return setpoint

    def _workspace_margin(self, x: float, y: float, z: float) -> float:
        """The smallest workspace margin (mm) of tip (x, y, z): l_ins range, cone, box."""
        m = self._workspace_m
        self._bounds.workspace_into(m, x, y, z)
        return min(m[:self._bounds.box_end])

    # ------------------------------------------------------------------ start pose
    def check_pose(self, tip_mm: Sequence[float], q4_rad: float = 0.0) -> tuple[str, ...]:
        """The limits a pose violates (empty: inside), for a bumpless start to refuse with.

        Each entry names the limit and the margin found; an unreachable tip gives the
        kinematics' message.
        """
        x, y, z = (float(c) for c in tip_mm)
        try:
            js = self.kin.joint_state(x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        except (UnreachableError, ValueError) as exc:
            return (str(exc),)
        out = self._bounds.pose_violations(x, y, z, js)
        lo, hi = self._qlim[3]
        if not lo <= q4_rad <= hi:
            out.append(f"q4 = {q4_rad:.6g} rad outside [{lo:g}, {hi:g}]")
        return tuple(out)
