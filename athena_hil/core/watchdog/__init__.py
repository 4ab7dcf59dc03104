"""Supervision every cycle: limits with speed scaling, singularity, input, drives, overruns.

The watchdog is a decision core with explicit state: the loop calls
:meth:`Watchdog.scale_targets` at step 3 of every cycle (before smoothing) and
:meth:`Watchdog.check_joints` at step 6 (after the IKM); both are deterministic
functions of their arguments and the watchdog's state.  It never talks to CAN:
it answers with targets for the smoother, ``send`` for the setpoint and a
:class:`WatchdogState` (the loop calls ``drives.quick_stop()`` on QUICK_STOP and
``drives.disable()`` after STOPPED or the quick stop).

Boundaries (docs/watchdog.md): the workspace limits (l_ins range, cone around
the RCM, optional box), the joint position limits of q1..q3 (through the IKM),
the kinematic reachability margins and |det A| >= det_stop.  Each is a margin
m(X) > 0 inside; with its gradient g (finite differences, refreshed as the tip
moves) it becomes a tip distance d = m / |g| - clearance and an inward normal
n = g / |g|.  Near a boundary:

1. comfort: the commanded velocity's approach speed toward each boundary is
   limited to d / slowdown_time_s (and to what the smoother can stop within d),
   by scaling only the axes whose command moves toward it, so the tip slides
   along a boundary and motion away from it is never scaled;
2. guarantee: the candidate targets are accepted only if the smoother, taking
   them now and told to stop one tick later (the watchdog acts one tick after
   it sees), comes to rest inside: the smoother's own code is run on a scratch
   copy of each axis, the stop's extent is checked against every boundary
   (linearised) and the rest point exactly (IKM and margins).  Otherwise the
   approaching axes, then all axes, get target 0, which is always safe: it is
   the stop that the previous cycle verified.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from functools import partial
from typing import Sequence

from athena_hil.drivers.base import DriveEvent, DriveEventKind

from athena_hil.core.command import MappedCommand
from athena_hil.config import AXIS_NAMES, RobotConfig
from athena_hil.core.kinematics import JointState, Kinematics, UnreachableError
from athena_hil.core.smoothing import V_REST, AxisSmoother, Smoother, max_speed_to_stop_within, plan_transition

# Gradients are re-estimated when the tip has moved this far (max-norm, mm) from
# where they were estimated; in between the margins are evaluated exactly and
# only their directions are reused.
GRADIENT_REFRESH_MM = 0.5
_FD_STEP_MM = 1e-3
# An allowed approach speed below this fraction of the lowest level is zero:
# the tip comes to rest instead of creeping toward the boundary for ever.
CREEP_FRACTION = 0.05
# Joint speed scaling keeps |dq| at most this fraction of max_velocity.
JOINT_SPEED_FRACTION = 0.95
# The det(A) boundary sits this fraction of the warning band above det_stop,
# so the scaled approach ends at rest before the hard stop triggers.
DET_CLEARANCE_FRACTION = 0.1
# The far-field bound on a stop's reach is the grid maximum times this.
_REACH_SAFETY = 1.25
_EPS_MM = 1e-9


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


_LATCHED = (WatchdogState.STOPPING, WatchdogState.STOPPED, WatchdogState.QUICK_STOP)
_NO_EVENTS: tuple[WatchdogEvent, ...] = ()
_OUTPUT_FIELDS = ("x_mm", "y_mm", "z_mm", "vx_mm_s", "vy_mm_s", "vz_mm_s", "ax_mm_s2", "ay_mm_s2",
                  "az_mm_s2", "q4_rad", "dq4_rad_s", "ddq4_rad_s2")
_NO_MOTION = (0.0, 0.0, 0.0)
_JOINT_FIELDS = ("q1_mm", "q2_mm", "q3_rad", "dq1_mm_s", "dq2_mm_s", "dq3_rad_s", "ddq1_mm_s2",
                 "ddq2_mm_s2", "ddq3_rad_s2", "det_A", "det_A_normalised")


class Watchdog:
    """Supervision of one run.  ``events`` lists every event so far; ``stop_reason``
    is the first reason that latched a stop (None while running)."""

    def __init__(self, cfg: RobotConfig, kinematics: Kinematics):
        self.cfg = cfg
        self.kin = kinematics
        wd = cfg.watchdog
        t = cfg.timing
        self._t_s = t.setpoint_period_s
        self._accel_ticks = t.ticks_per_accel
        self._tau_s = wd.slowdown_time_s
        self._twist = cfg.command.twist_enabled
        st = cfg.command.staircase
        self._v_top = st.levels[-1]
        self._a_low = min(st.a_max)
        self._creep = CREEP_FRACTION * st.levels[0]
        tw = cfg.command.twist
        self._creep4 = CREEP_FRACTION * tw.levels[0]
        self._a_low4 = min(tw.a_max)

        self.state = WatchdogState.RUNNING
        self.stop_kind = StopKind.NONE
        self.stop_reason: str | None = None
        self.stop_event: WatchdogEvent | None = None   # the event that latched the stop in force
        self.events: list[WatchdogEvent] = []
        self._pending: list[WatchdogEvent] = []
        self._new: list[WatchdogEvent] = []
        self._det_sign = 0.0
        self._a_last = [0.0, 0.0, 0.0, 0.0]
        self._stop_deadline: int | None = None
        self._announced: set[str] = set()
        self._input_reported: set[str] = set()
        self._reported: set = set()
        self._js: JointState | None = None          # IKM of the smoother's current tip
        self._js_tip: tuple[float, float, float] | None = None
        self._command_memo: tuple = (None, (), ())   # (MappedCommand, v, a_max) of _command
        self._n_over = wd.max_consecutive_overruns

        # ---- boundaries: name, clearance (tip mm), kind
        lim = cfg.limits
        ws = lim.workspace
        names: list[str] = ["l_ins_min", "l_ins_max", "cone"]
        clear: list[float] = [wd.limit_clearance_mm] * 3
        self._box = ws.box_mm
        self._box_first = len(names)
        if self._box is not None:
            for axis in "xyz":
                names += [f"box.{axis}_min", f"box.{axis}_max"]
                clear += [wd.limit_clearance_mm] * 2
        self._box_end = len(names)
        self._kin_names = tuple(kinematics.margins(cfg.initial_tip_mm))
        names += [f"kinematic.{n}" for n in self._kin_names]
        clear += [wd.kinematic_margin_mm] * len(self._kin_names)
        self._j0 = len(names)
        for axis in AXIS_NAMES[:3]:
            names += [f"{axis}_min", f"{axis}_max"]
            clear += [wd.limit_clearance_mm] * 2
        self._det_index = len(names)
        names.append("det_A")
        clear.append(0.0)
        self.boundary_names: tuple[str, ...] = tuple(names)
        self._clear = clear
        n = len(names)
        self._m = [0.0] * n            # margins at the tip (native units)
        self._mx = [0.0] * n           # scratch margins (gradient steps, rest point)
        self._g = [[0.0, 0.0, 0.0] for _ in range(n)]   # gradients (native units per mm)
        self._gn = [0.0] * n
        self._n = [_NO_MOTION] * n     # inward unit normals g / |g|
        self._d = [0.0] * n            # tip distances to the boundaries minus clearance (mm)
        self._g_tip: tuple[float, float, float] | None = None
        self._far = [0.0] * n          # tip distance below which a boundary is considered
        self._l_ins = ws.l_ins_mm
        self._cone_axis = ws.cone_axis
        self._cone_sin = math.sin(ws.cone_half_angle_rad)
        self._cone_cos = math.cos(ws.cone_half_angle_rad)
        self._qlim = lim.joints.position
        self._vmax = lim.joints.max_velocity
        self._amax = lim.joints.max_acceleration
        self._det_stop = wd.det_stop
        self._det_warn = wd.det_warn
        self._det_clear = DET_CLEARANCE_FRACTION * (wd.det_warn - wd.det_stop)
        self._q4_clear_rad = wd.limit_clearance_mm / cfg.kinematics.q3_row_length_mm

        # ---- how far a stop can reach: the far field needs no prediction
        reach, ticks = self._reach(self._v_top, max(st.a_max))
        reach4, ticks4 = self._reach(tw.levels[-1], max(tw.a_max))
        self._far_mm = math.sqrt(3.0) * reach + self._v_top * self._tau_s
        self._reach_mm = math.sqrt(3.0) * reach
        self._far4_rad = reach4 + tw.levels[-1] * self._tau_s
        # A controlled stop that is not at rest by then escalates to a quick stop.
        self.stop_timeout_ticks = max(ticks, ticks4) + self._accel_ticks

        # ---- scratch axes for the predictions, and the stop-plan cache per axis
        self._scratch = [AxisSmoother(0.0, self._accel_ticks, self._t_s) for _ in range(4)]
        self._cache_key: list = [None] * 4
        self._cache_ext = [(0.0, 0.0, 0.0)] * 4
        self._ext_t = [(0.0, 0.0, 0.0)] * 4    # (lo, hi, end) relative displacement, candidate
        self._ext_0 = [None] * 4               # same for target 0, computed when needed
        self._cruise_memo: list = [None] * 4

    # ------------------------------------------------------------------ construction helpers
    def _reach(self, v_top: float, a_top: float) -> tuple[float, int]:
        """Bound of |displacement| of one tick at any target then a stop, over |v| <= v_top,
        |a| <= a_top (the smoother's planner on a grid, times a safety factor); and the
        longest stop in ticks."""
        t_s, n = self._t_s, self._accel_ticks
        worst, ticks = 0.0, 0
        grid = [i / 4.0 for i in range(-4, 5)]
        for fv in grid:
            for fa in grid:
                v0, a0 = fv * v_top, fa * a_top
                for target in (-v_top, 0.0, v_top):
                    plan = plan_transition(v0, a0, target, a_top, n, t_s)
                    dp1, v1, a1 = plan.state_at(t_s)
                    stop = plan_transition(v1, a1, 0.0, a_top, n, t_s)
                    worst = max(worst, abs(dp1) + stop.max_excursion())
                    ticks = max(ticks, stop.ticks + 1)
        return _REACH_SAFETY * worst, ticks

    # ------------------------------------------------------------------ events and latches
    def _event(self, tick: int, kind: str, detail: str, node_id: int | None = None) -> WatchdogEvent:
        ev = WatchdogEvent(tick, kind, detail, node_id)
        self.events.append(ev)
        self._pending.append(ev)
        self._new.append(ev)
        return ev

    def take_events(self) -> list[WatchdogEvent]:
        """The events since the last call (each event is returned once)."""
        out, self._pending = self._pending, []
        return out

    def _latch(self, tick: int, kind: StopKind, event_kind: str, detail: str,
               node_id: int | None = None) -> None:
        """Record the event and enter the stop it calls for (a quick stop overrides a controlled one).

        Once stopping, a condition that persists (a joint speed, an input fault) is
        recorded once; drive events are distinct per node and always recorded.
        """
        key = (event_kind, detail) if event_kind.startswith("drive_") else event_kind
        if self.state in _LATCHED and key in self._reported:
            return
        self._reported.add(key)
        ev = self._event(tick, event_kind, detail, node_id)
        if kind is StopKind.NONE:
            return
        if kind is StopKind.QUICK:
            if self.state is not WatchdogState.QUICK_STOP:
                self.stop_reason = self.stop_reason or f"{event_kind}: {detail}"
                self.stop_event = self.stop_event or ev
                self.state = WatchdogState.QUICK_STOP
                self.stop_kind = StopKind.QUICK
            return
        if self.state not in _LATCHED:
            self.state = WatchdogState.STOPPING
            self.stop_kind = StopKind.CONTROLLED
            self.stop_reason = f"{event_kind}: {detail}"
            self.stop_event = ev
            self._stop_deadline = tick + self.stop_timeout_ticks

    def input_hygiene(self, tick: int, mapped) -> None:
        """Report deflections that the command mapper zeroed (NaN/inf) or clamped (outside
        [-1, 1]): logged, no stop (the mapping already made them safe).  One event per
        episode, when a clean sample follows a bad one it is re-armed."""
        for what, flags in (("input_non_finite", mapped.non_finite), ("input_clamped", mapped.clamped)):
            if any(flags):
                if what not in self._input_reported:
                    self._input_reported.add(what)
                    axes = ", ".join(n for n, f in zip(("x", "y", "z", "twist"), flags) if f)
                    self._event(tick, what, f"deflection {axes}: "
                                + ("not a finite number, mapped to 0" if what == "input_non_finite"
                                   else "outside [-1, 1], clamped"))
            else:
                self._input_reported.discard(what)

    def request_stop(self, tick: int, reason: str) -> None:
        """A controlled stop asked for from outside (operator, signal, end of scenario)."""
        if self.state not in _LATCHED:
            self._latch(tick, StopKind.CONTROLLED, "stop_requested", reason)

    def refused(self, tick: int, detail: str) -> None:
        """The drives refused this tick's setpoint (nothing was sent): quick stop."""
        self._latch(tick, StopKind.QUICK, "setpoint_refused", detail)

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
        ax, ay, az = smoother.axes
        q4 = smoother.q4
        # One sum is NaN/inf if any value is (the values only built for the message).
        if not math.isfinite(ax.p + ay.p + az.p + ax.v + ay.v + az.v + ax.a + ay.a + az.a
                             + q4.p + q4.v + q4.a):
            state_values = (ax.p, ay.p, az.p, ax.v, ay.v, az.v, ax.a, ay.a, az.a, q4.p, q4.v, q4.a)
            bad = [f"{n} = {v!r}" for n, v in zip(_OUTPUT_FIELDS, state_values) if not math.isfinite(v)]
            self._latch(tick, StopKind.QUICK, "non_finite", "smoother state " + ", ".join(bad))

        for ev in drive_events:
            self._latch(tick, drive_reaction(ev.kind), f"drive_{ev.kind.value}", ev.detail, ev.node_id)
        if input_fault is not None:
            self._latch(tick, StopKind.CONTROLLED, "input_fault", input_fault)
        n_over = self._n_over
        if overruns_in_a_row >= n_over:
            self._latch(tick, StopKind.CONTROLLED, "overruns",
                        f"{overruns_in_a_row} loop overruns in a row (limit {n_over})")

        c, a_cmd = self._command(tick, commanded)

        if self.state is WatchdogState.STOPPING:
            if smoother.at_rest:
                self.state = WatchdogState.STOPPED
                self._event(tick, "stopped", f"at rest after the controlled stop ({self.stop_reason})")
            elif tick > self._stop_deadline:
                self._latch(tick, StopKind.QUICK, "stop_timeout",
                            f"not at rest {self.stop_timeout_ticks} ticks after the controlled stop began")
        if self.state in _LATCHED:
            return self._decision(self._zero_targets(), 0.0)

        if input_stale:
            if self.state is not WatchdogState.PAUSED:
                self._event(tick, "input_stale", "input stale: command set to zero through the smoother")
                self.state = WatchdogState.PAUSED
            return self._decision(self._zero_targets(), 0.0)
        if self.state is WatchdogState.PAUSED:
            if any(c):
                return self._decision(self._zero_targets(), 0.0)
            self._event(tick, "input_resumed", "fresh neutral input: following the command again")
            self.state = WatchdogState.RUNNING

        T = list(c)
        # Zero targets are always safe (the stop the previous cycle verified).
        limiting = self._shape_cartesian(tick, smoother, T, a_cmd) if (c[0] or c[1] or c[2]) else None
        if self._twist:
            limiting = self._shape_q4(smoother.q4, T, a_cmd) or limiting
        else:
            T[3] = 0.0
        scale = 1.0
        targets = []
        a_last = self._a_last
        for i in range(4):
            t_i, c_i = T[i], c[i]
            # A scaled target below the creep speed is rest, not a crawl.
            if t_i != c_i and abs(t_i) < (self._creep if i < 3 else self._creep4):
                t_i = 0.0
            if c_i != 0.0 and t_i / c_i < scale:
                scale = t_i / c_i
            if t_i != 0.0:
                a_last[i] = a_cmd[i]
            targets.append((t_i, a_last[i]))
        scale = max(0.0, scale)
        if limiting is not None:
            if self.state is WatchdogState.RUNNING:
                self.state = WatchdogState.SLOWING
                self._announced = set()
            name, detail = limiting
            if name not in self._announced:
                self._announced.add(name)
                # A comfort scaling's message is built only here, when it is announced.
                self._event(tick, "slowdown", detail if isinstance(detail, str) else detail())
        elif self.state is WatchdogState.SLOWING:
            self.state = WatchdogState.RUNNING
            self._event(tick, "slowdown_end", "no boundary limits the command")
        return self._decision(tuple(targets), scale)

    def _decision(self, targets, scale: float) -> TargetDecision:
        events = self._take_new()
        return TargetDecision(targets, scale, self.state, self.stop_kind, events)

    def _take_new(self) -> tuple[WatchdogEvent, ...]:
        """The events since the previous decision (of either step)."""
        if not self._new:
            return _NO_EVENTS
        out = tuple(self._new)
        self._new = []
        return out

    def _zero_targets(self) -> tuple[tuple[float, float], ...]:
        a = self._a_last
        return ((0.0, a[0]), (0.0, a[1]), (0.0, a[2]), (0.0, a[3]))

    def _command(self, tick: int, commanded) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(v, a_max) of x, y, z, twist; a non-finite entry latches a stop and counts as 0."""
        memo = self._command_memo
        if commanded is memo[0]:
            return memo[1], memo[2]
        axes = getattr(commanded, "axes", commanded)
        c = [0.0, 0.0, 0.0, 0.0]
        a = [0.0, 0.0, 0.0, 0.0]
        finite = True
        for i, cmd in enumerate(axes[:4]):
            v, a_max = cmd if isinstance(cmd, tuple) else (cmd.v, cmd.a_max)
            if not (math.isfinite(v) and math.isfinite(a_max)):
                self._latch(tick, StopKind.CONTROLLED, "non_finite",
                            f"command {('x', 'y', 'z', 'twist')[i]}: v = {v!r}, a_max = {a_max!r}")
                finite = False
                continue
            c[i], a[i] = v, a_max
        c, a = tuple(c), tuple(a)
        if finite and type(commanded) is MappedCommand:
            # The loop passes the same (frozen) mapped command until the next input sample.
            self._command_memo = (commanded, c, a)
        return c, a

    # ------------------------------------------------------------------ boundaries
    def _joint_state_at(self, x: float, y: float, z: float) -> JointState:
        if self._js is not None and self._js_tip == (x, y, z):
            return self._js
        js = self.kin.joint_state(x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._js, self._js_tip = js, (x, y, z)
        return js

    def _margins_into(self, m: list[float], x: float, y: float, z: float, js,
                      kin_margins: Sequence[float] | None = None) -> None:
        """Every boundary's margin at tip (x, y, z) with its IKM ``js`` (native units, > 0 inside);
        ``kin_margins``: the kinematics' margins of that tip if already known (a PointState's)."""
        self._workspace_into(m, x, y, z)
        i = self._box_end
        if kin_margins is None:
            kin_margins = self.kin.margin_values(x, y, z)
        for value in kin_margins:
            m[i] = value
            i += 1
        for q, (lo, hi) in zip((js.q1_mm, js.q2_mm, js.q3_rad), self._qlim):
            m[i] = q - lo
            m[i + 1] = hi - q
            i += 2
        sign = self._det_sign or math.copysign(1.0, js.det_A_normalised)
        m[i] = sign * js.det_A_normalised - self._det_stop - self._det_clear

    def _workspace_into(self, m: list[float], x: float, y: float, z: float) -> None:
        """The workspace limits' margins (mm): l_ins range, cone, box; no IKM needed."""
        l = math.sqrt(x * x + y * y + z * z)
        m[0] = l - self._l_ins[0]
        m[1] = self._l_ins[1] - l
        ax, ay, az = self._cone_axis
        along = x * ax + y * ay + z * az
        perp = math.sqrt(max(0.0, l * l - along * along))
        m[2] = self._cone_sin * along - self._cone_cos * perp     # distance to the cone surface
        i = 3
        if self._box is not None:
            for value, (lo, hi) in zip((x, y, z), self._box):
                m[i] = value - lo
                m[i + 1] = hi - value
                i += 2

    def _refresh_gradients(self, x: float, y: float, z: float) -> None:
        """Forward differences of every margin at the tip (3 IKM + margin evaluations)."""
        m, mx, h = self._m, self._mx, _FD_STEP_MM
        for k in range(3):
            step = [x, y, z]
            step[k] += h
            try:
                ps = self.kin.point_state(step[0], step[1], step[2])
                sgn = 1.0
            except UnreachableError:    # within a micrometre of a boundary: step the other way
                step[k] -= 2.0 * h
                ps = self.kin.point_state(step[0], step[1], step[2])
                sgn = -1.0
            self._margins_into(mx, step[0], step[1], step[2], ps, ps.margins)
            for j in range(len(m)):
                self._g[j][k] = sgn * (mx[j] - m[j]) / h
        for j, g in enumerate(self._g):
            gn = self._gn[j] = math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
            # The inward normal, used by every check until the next refresh; a boundary without
            # a gradient has no direction (only its exact margin checks it).
            self._n[j] = (g[0] / gn, g[1] / gn, g[2] / gn) if gn > 0.0 else _NO_MOTION
        self._g_tip = (x, y, z)
        # Where scaling starts: the comfort zone; for det(A) its warning band as a tip distance.
        far = self._far
        for j in range(len(far)):
            far[j] = self._far_mm
        gd = self._gn[self._det_index]
        band = self._det_warn - self._det_stop - self._det_clear
        far[self._det_index] = max(self._reach_mm, band / gd if gd > 0.0 else 0.0)

    def _shape_cartesian(self, tick: int, smoother: Smoother, T: list[float],
                         a_cmd: list[float]) -> tuple[str, str] | None:
        """Scale T[0:3] in place for every boundary; return (boundary, detail) if it limited them."""
        axes = smoother.axes
        x, y, z = axes[0].p, axes[1].p, axes[2].p
        try:
            js = self._joint_state_at(x, y, z)
        except (UnreachableError, ValueError) as exc:
            self._latch(tick, StopKind.QUICK, "unreachable", str(exc))
            T[0] = T[1] = T[2] = 0.0
            return None
        m = self._m
        self._margins_into(m, x, y, z, js)
        gt = self._g_tip
        if gt is None or max(abs(x - gt[0]), abs(y - gt[1]), abs(z - gt[2])) > GRADIENT_REFRESH_MM:
            self._refresh_gradients(x, y, z)
        d, gn, clear = self._d, self._gn, self._clear
        limiting = None
        best = 1.0

        # Joint speeds: dq = J T with J's rows the gradients of q1..q3; scale all of T.
        for k in range(3):
            g = self._g[self._j0 + 2 * k]
            dq = abs(g[0] * T[0] + g[1] * T[1] + g[2] * T[2])
            cap = JOINT_SPEED_FRACTION * self._vmax[k]
            if dq > cap:
                f = cap / dq
                T[0] *= f
                T[1] *= f
                T[2] *= f
                if f < best:
                    best = f
                    limiting = (f"{AXIS_NAMES[k]}_speed",
                                f"{AXIS_NAMES[k]} speed {dq:.4g} would exceed {cap:.4g} "
                                f"({JOINT_SPEED_FRACTION:g} x max_velocity): command scaled by {f:.3f}")

        active = []
        far = self._far
        for j in range(len(m)):
            gj = gn[j]
            dj = m[j] / gj - clear[j] if gj > 0.0 else (math.inf if m[j] > -math.inf else -math.inf)
            d[j] = dj
            if dj < far[j]:
                active.append(j)
        if not active:
            return limiting
        active.sort(key=d.__getitem__)

        # 1. comfort: the approach speed toward each boundary <= its allowed speed
        for j in active:
            s = self._comfort(j, T)
            if s < 1.0 and (s < best or limiting is None):
                best, limiting = s, (self.boundary_names[j], partial(self._comfort_detail, j, s))

        # 2. guarantee: the stop that follows one tick at T must end inside.  Only a
        # boundary within a stop's reach can be crossed by it.
        critical = [j for j in active if d[j] < self._reach_mm]
        if not critical:
            return limiting
        failing = self._verify(smoother, T, a_cmd, critical)
        if failing:
            for j in failing:
                g = self._g[j]
                for i in range(3):
                    if g[i] * T[i] < 0.0:
                        T[i] = 0.0
            name = self.boundary_names[failing[0]]
            limiting = (name, f"{name}: the stop after this tick would end {d[failing[0]]:.3f} mm "
                              "or less from the limit: approaching axes set to 0")
            if self._verify(smoother, T, a_cmd, critical):
                T[0] = T[1] = T[2] = 0.0
                limiting = (name, f"{name}: every axis set to 0 (stop verified last cycle)")
        return limiting

    def _comfort(self, j: int, T: list[float]) -> float:
        """Scale the axes of T that approach boundary j so its approach speed is allowed;
        return the scale (1.0: not scaled)."""
        n0, n1, n2 = self._n[j]
        toward = 0.0         # approach speed of the axes moving toward the boundary (> 0)
        away = 0.0           # and of the others (<= 0)
        for ni, ti in ((n0, T[0]), (n1, T[1]), (n2, T[2])):
            if ni * ti < 0.0:
                toward -= ni * ti
            else:
                away -= ni * ti
        if toward <= 0.0:
            return 1.0
        dist = self._d[j]
        if j == self._det_index:
            band = self._det_warn - self._det_stop - self._det_clear
            allowed = self._v_top * min(1.0, max(0.0, self._m[j] / band))
        else:
            allowed = (0.0 if dist <= 0.0 else
                       min(dist / self._tau_s,
                           max_speed_to_stop_within(dist, self._a_low, self._accel_ticks, self._t_s)))
        if allowed < self._creep:
            allowed = 0.0
        if toward + away <= allowed:
            return 1.0
        s = max(0.0, min(1.0, (allowed - away) / toward))
        for i, ni in enumerate((n0, n1, n2)):
            if ni * T[i] < 0.0:
                T[i] *= s
        return s

    def _comfort_detail(self, j: int, s: float) -> str:
        """The slowdown message of a comfort scaling by ``s`` at boundary j (this tick's margins)."""
        if j == self._det_index:
            what = (f"det_A: normalised |det A| {self._m[j] + self._det_stop + self._det_clear:.4f} "
                    f"below det_warn {self._det_warn:g}")
        else:
            what = (f"{self.boundary_names[j]}: {self._d[j] + self._clear[j]:.3f} mm from the limit "
                    f"(clearance {self._clear[j]:g} mm)")
        return f"{what}: approach scaled by {s:.3f}"

    def _verify(self, smoother: Smoother, T: list[float], a_cmd: list[float],
                active: list[int]) -> list[int]:
        """Boundaries that the stop after one tick at T would cross (empty: T is safe)."""
        axes = smoother.axes
        ext_t, ext_0 = self._ext_t, self._ext_0
        g_all = self._g
        for i in range(3):
            # An axis no nearby boundary depends on (box faces of other axes) needs no prediction.
            if any(g_all[j][i] != 0.0 for j in active):
                ext_t[i] = self._extent(i, axes[i], T[i], a_cmd[i] if T[i] != 0.0 else self._a_last[i])
            else:
                ext_t[i] = _NO_MOTION
            ext_0[i] = ext_t[i] if T[i] == 0.0 else None
        failing = []
        d = self._d
        normals = self._n
        for j in active:
            n_j = normals[j]
            worst = d[j]
            for i in range(3):
                ni = n_j[i]
                if ni == 0.0:
                    continue
                lo, hi, _ = ext_t[i]
                toward = ni * lo if ni > 0.0 else ni * hi        # <= 0
                if ni * T[i] >= 0.0 and T[i] != 0.0:
                    # An axis moving away from j (or along it) gets no closer than its stop
                    # now would take it: the smoother decelerates toward a target beyond 0.
                    if ext_0[i] is None:
                        ext_0[i] = self._extent(i, axes[i], 0.0, self._a_last[i])
                    lo0, hi0, _ = ext_0[i]
                    toward = max(toward, ni * lo0 if ni > 0.0 else ni * hi0)
                worst += toward
            if worst < min(0.0, d[j]) - _EPS_MM:
                failing.append(j)
        if failing or all(self._box_first <= j < self._box_end for j in active):
            return failing       # box faces are planes: the linear check is exact
        # The rest point, exactly: the workspace margins, and the IKM ones if any is near.
        ex = axes[0].p + ext_t[0][2]
        ey = axes[1].p + ext_t[1][2]
        ez = axes[2].p + ext_t[2][2]
        mx, m = self._mx, self._m
        if max(active) < self._box_end:
            self._workspace_into(mx, ex, ey, ez)
        else:
            try:
                ps = self.kin.point_state(ex, ey, ez)
            except (UnreachableError, ValueError):
                return active      # the rest point is out of reach: every nearby boundary counts
            self._margins_into(mx, ex, ey, ez, ps, ps.margins)
        for j in active:
            need = self._clear[j] * self._gn[j]
            if mx[j] < min(need, m[j]) - _EPS_MM:
                failing.append(j)
        return failing

    def _extent(self, i: int, axis: AxisSmoother, target: float, a_max: float):
        """(lo, hi, end) displacement from ``axis.p`` if the axis takes ``target`` now and the
        target becomes 0 one tick later: the smoother's own code on a scratch copy."""
        if abs(target) < V_REST:
            target = 0.0
            if axis.at_rest:
                return _NO_MOTION
        cruise = axis.a == 0.0 and target == axis.v and not axis.in_transition
        if cruise:
            # Cruising at the target: the prediction is the same every tick, relative to p.
            key = (target, axis.target_a_max, a_max)
            memo = self._cruise_memo[i]
            if memo is not None and memo[0] == key:
                return memo[1]
        s = self._scratch[i]
        s.copy_from(axis)
        p0 = axis.p
        fresh_at = None
        if target != s.target:
            s.set_target(target, a_max)
            if target == 0.0:
                fresh_at = p0
        p1, _, _ = s.step()
        if s.target != 0.0:
            s.set_target(0.0, a_max)
            fresh_at = p1
        plan_key = s.plan_key
        if plan_key is None:
            lo, hi, end = p1, p1, p1
        elif fresh_at is not None:
            lo, hi, end = _plan_extent(*s.plan_excursion(), fresh_at)
            self._cache_key[i], self._cache_ext[i] = plan_key, (lo, hi, end)
        elif self._cache_key[i] == plan_key:
            self._cache_key[i] = plan_key
            lo, hi, end = self._cache_ext[i]
        else:
            # A stop plan the watchdog did not see start: run it out on the scratch.
            lo = hi = p1
            while not s.at_rest:
                p, _, _ = s.step()
                lo, hi = min(lo, p), max(hi, p)
            end = s.p
            self._cache_key[i], self._cache_ext[i] = plan_key, (lo, hi, end)
        out = (min(lo, p0, p1) - p0, max(hi, p0, p1) - p0, end - p0)
        if cruise:
            self._cruise_memo[i] = (key, out)
        return out

    def _shape_q4(self, axis: AxisSmoother, T: list[float], a_cmd: list[float]) -> tuple[str, str] | None:
        """The twist channel against the q4 limits and speed (1-D: exact, no IKM)."""
        lo_lim, hi_lim = self._qlim[3]
        c4 = self._q4_clear_rad
        limiting = None
        cap = JOINT_SPEED_FRACTION * self._vmax[3]
        if abs(T[3]) > cap:
            limiting = ("q4_speed", f"q4 speed {abs(T[3]):.4g} rad/s capped at {cap:.4g}")
            T[3] = math.copysign(cap, T[3])
        if T[3] == 0.0:
            return limiting
        up = T[3] > 0.0
        dist = (hi_lim - axis.p if up else axis.p - lo_lim) - c4
        if dist >= self._far4_rad:
            return limiting
        allowed = 0.0 if dist <= 0.0 else min(
            dist / self._tau_s, max_speed_to_stop_within(dist, self._a_low4, self._accel_ticks, self._t_s))
        if allowed < self._creep4:
            allowed = 0.0
        name = "q4_max" if up else "q4_min"
        if abs(T[3]) > allowed:
            limiting = (name, f"{name}: {dist + c4:.4f} rad from the limit: approach scaled by "
                              f"{allowed / abs(T[3]):.3f}")
            T[3] = math.copysign(allowed, T[3])
        if T[3] != 0.0:
            lo, hi, _ = self._extent(3, axis, T[3], a_cmd[3])
            if (hi if up else -lo) > max(0.0, dist):
                T[3] = 0.0
                limiting = (name, f"{name}: the stop after this tick would pass the clearance: target 0")
        return limiting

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
        if self.state is WatchdogState.QUICK_STOP:
            return self._joint_decision(False)
        if error is not None or joint_state is None:
            self._latch(tick, StopKind.QUICK, "unreachable",
                        str(error) if error is not None else "no joint state for this setpoint")
            return self._joint_decision(False)
        js = joint_state
        # One sum is NaN/inf if any value is (the values only built for the message).
        if not math.isfinite(out[0] + out[1] + out[2] + out[3] + out[4] + out[5] + out[6] + out[7]
                             + out[8] + out[9] + out[10] + out[11] + js.q1_mm + js.q2_mm + js.q3_rad
                             + js.dq1_mm_s + js.dq2_mm_s + js.dq3_rad_s + js.ddq1_mm_s2
                             + js.ddq2_mm_s2 + js.ddq3_rad_s2 + js.det_A + js.det_A_normalised):
            values = tuple(out[:12]) + tuple(getattr(js, f) for f in _JOINT_FIELDS)
            bad = [f"{n} = {v!r}" for n, v in zip(_OUTPUT_FIELDS + _JOINT_FIELDS, values)
                   if not math.isfinite(v)]
            self._latch(tick, StopKind.QUICK, "non_finite", "setpoint " + ", ".join(bad))
            return self._joint_decision(False)
        q = (js.q1_mm, js.q2_mm, js.q3_rad, out[9])
        for k in range(4):
            lo, hi = self._qlim[k]
            if not lo <= q[k] <= hi:
                self._latch(tick, StopKind.QUICK, "joint_limit",
                            f"{AXIS_NAMES[k]} = {q[k]:.6g} outside [{lo:g}, {hi:g}]: setpoint not sent")
                return self._joint_decision(False)
        det_n = js.det_A_normalised
        sign = math.copysign(1.0, det_n) if det_n != 0.0 else 0.0
        if self._det_sign == 0.0:
            self._det_sign = sign
        if sign != self._det_sign:
            self._latch(tick, StopKind.CONTROLLED, "det_sign_change",
                        f"normalised det(A) = {det_n:.6g}: sign changed from {self._det_sign:+g} "
                        "(the seed requires a constant sign)")
        elif abs(det_n) < self._det_stop:
            self._latch(tick, StopKind.CONTROLLED, "singularity",
                        f"normalised |det A| = {abs(det_n):.6g} < det_stop {self._det_stop:g}")
        dq = (js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s, out[10])
        ddq = (js.ddq1_mm_s2, js.ddq2_mm_s2, js.ddq3_rad_s2, out[11])
        for k in range(4):
            if abs(dq[k]) > self._vmax[k]:
                self._latch(tick, StopKind.CONTROLLED, "joint_velocity_limit",
                            f"|d{AXIS_NAMES[k]}| = {abs(dq[k]):.6g} > max_velocity {self._vmax[k]:g}")
            if abs(ddq[k]) > self._amax[k]:
                self._latch(tick, StopKind.CONTROLLED, "joint_acceleration_limit",
                            f"|dd{AXIS_NAMES[k]}| = {abs(ddq[k]):.6g} > max_acceleration "
                            f"{self._amax[k]:g}")
        self._js, self._js_tip = js, (out[0], out[1], out[2])
        return self._joint_decision(True)

    def _joint_decision(self, send: bool) -> JointDecision:
        return JointDecision(send, self.state, self.stop_kind, self._take_new())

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
        m = [0.0] * len(self.boundary_names)
        self._margins_into(m, x, y, z, js)
        det_index = self._det_index
        out = []
        for j, name in enumerate(self.boundary_names):
            value = m[j] + (self._det_clear if j == det_index else 0.0)
            if not value > 0.0:
                out.append(f"tip [{x:.6g}, {y:.6g}, {z:.6g}] mm: {name} margin {value:.6g} "
                           "(must be > 0)")
        lo, hi = self._qlim[3]
        if not lo <= q4_rad <= hi:
            out.append(f"q4 = {q4_rad:.6g} rad outside [{lo:g}, {hi:g}]")
        return tuple(out)


def _plan_extent(dp_end: float, excursion: float, start: float) -> tuple[float, float, float]:
    """Absolute (lo, hi, end) of a stop plan starting at ``start``, from its end
    displacement and largest excursion (AxisSmoother.plan_excursion).

    A stop whose largest excursion is its end displacement is monotone (the
    velocity keeps its sign), so it lies between start and end; otherwise only
    the excursion's size is known and both sides are assumed.
    """
    end = start + dp_end
    if excursion <= abs(dp_end) * (1.0 + 1e-9) + 1e-12:
        return min(start, end), max(start, end), end
    return start - excursion, start + excursion, end
