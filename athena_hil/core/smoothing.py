"""Online segmented S-curve velocity smoothing (the paper's Section 3, Eq. 7 and 8).

Each axis follows a stepwise velocity command.  When the target changes (at
an input sample, or at any tick when the watchdog scales speed), the axis plans
a *transition* from its current (v, a) to the new target: a trapezoidal
acceleration profile (ramp a0 -> a_peak, hold a_peak, ramp a_peak -> 0) with
the same jerk magnitude on both ramps, lasting the constant acceleration time
dt (the paper's Note 1).  The rules, derived in ``docs/smoothing.md``:

* a0 = 0 and enough dv: the paper's Eq. 7; a0 != 0: its Eq. 8 (verified, correct
  as printed for a peak of +a_lim; the other sign is the mirror image).
* too little dv for a_lim within dt: no hold, a lower peak, still exactly dt.
* too much dv (|dv| >= a_lim * dt in the mirrored frame, e.g. -10 -> +10):
  the transition is stretched to the shortest whole number of ticks whose
  trapezoid at |a_peak| <= a_lim has a jerk <= STRETCH_JERK_FACTOR * a_lim / dt
  (the jerk of an Eq. 7 transition that holds a_lim for half of dt).
* the limit of a transition is a_lim = max(a_max of the previous target,
  a_max of the new target, |a0|): the last term keeps a continuous when a
  transition to a gentler level starts while a steeper one is still running.

Time is integer ticks.  A sample n ticks after the plan start is evaluated
exactly from the plan's polynomial pieces at t = n * t_s (never accumulated
float time).  At the end tick of a transition v is *assigned* the target and a
is set to 0; at rest with a zero target the position is never touched.

Records: a :class:`TransitionPlan` of :class:`PlanPiece` records, its
:class:`PlanKind`; :class:`PlanState` (dp, v, a) within a plan, :class:`AxisState`
(p, v, a) of an axis, :class:`PlanExcursion` of a running plan, and the
:class:`SmootherOutput` of all channels.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple, Sequence

# Relative margin for the infeasible boundary |dv| = a_lim * T (zero ramp time).
_FEASIBLE_MARGIN = 1e-12
# A target below this (axis units per second: 1 nm/s, 1 urad/s) is rest.
V_REST = 1e-6
# Jerk of stretched transitions, in units of a_lim / dt (see module docstring).
STRETCH_JERK_FACTOR = 4.0
# Longest transition planned (ticks; 11.6 days at 100 Hz): a velocity change that would take
# longer is refused, not planned (absurd inputs would otherwise loop for ever).
MAX_TRANSITION_TICKS = 10**8


class PlanKind(str, enum.Enum):
    """Which rule shaped a transition; a str ("eq7", ...) in check-config's table and JSON."""
    NONE = "none"               # nothing to move: already at the target with a = 0
    EQ7 = "eq7"                 # from a = 0, holds a_lim (the paper's Eq. 7)
    EQ8 = "eq8"                 # from a != 0, holds a_lim (the paper's Eq. 8)
    NO_HOLD = "no-hold"         # too little dv for a_lim within dt: a lower peak, still dt
    STRETCHED = "stretched"     # too much dv for dt: longer than dt at a bounded jerk

    def __str__(self) -> str:
        return self.value


class PlanState(NamedTuple):
    """The state within a plan: displacement from its start, velocity, acceleration (axis units)."""
    dp: float
    v: float
    a: float


class PlanPiece(NamedTuple):
    """One polynomial piece of a plan, from ``t_start_s`` to ``t_end_s`` (plan time).

    ``dp``, ``v``, ``a``: the state at ``t_start_s``; within the piece the acceleration
    is a + jerk * tau, tau = t - t_start_s.
    """
    t_start_s: float
    t_end_s: float
    dp: float
    v: float
    a: float
    jerk: float

    def dp_after(self, tau_s: float) -> float:
        """The displacement ``tau_s`` seconds into the piece."""
        return self.dp + tau_s * (self.v + tau_s * (0.5 * self.a + tau_s * self.jerk / 6.0))

    def state_after(self, tau_s: float) -> PlanState:
        """The state ``tau_s`` seconds into the piece (exact: the piece is a polynomial)."""
        a, jerk = self.a, self.jerk
        return PlanState(self.dp_after(tau_s), self.v + tau_s * (a + 0.5 * jerk * tau_s), a + jerk * tau_s)

    def max_abs_dp(self) -> float:
        """Largest |dp| within the piece: at its start or where its velocity is zero."""
        best = abs(self.dp)
        for tau_s in _quadratic_roots(0.5 * self.jerk, self.a, self.v):
            if 0.0 < tau_s < self.t_end_s - self.t_start_s:
                best = max(best, abs(self.dp_after(tau_s)))
        return best


class TransitionPlan(NamedTuple):
    """A planned transition, relative to its start (t = 0, p = 0).

    Times in seconds, the shape in the axis's units (mm or rad).  ``pieces``: the
    non-empty pieces in time order.  A NamedTuple rather than a frozen dataclass: it builds
    in 0.4 us against 1.5 us for these 14 fields, once per replanning axis and watchdog
    stop check, and about a thousand times when a watchdog is built.
    """
    v_start: float
    a_start: float
    v_target: float
    a_limit: float
    ticks: int                  # duration in ticks; the target is reached at this tick
    duration_s: float
    kind: PlanKind
    peak_a: float               # signed
    jerk: float                 # magnitude, the same on both ramps
    t_ramp_up_s: float          # a0 -> peak   (the paper's t_ru)
    t_const_s: float            # hold at peak (the paper's t_act)
    t_ramp_down_s: float        # peak -> 0    (the paper's t_rd)
    pieces: tuple[PlanPiece, ...]
    dp_end: float               # displacement at the end

    @property
    def stretched(self) -> bool:
        return self.kind is PlanKind.STRETCHED

    def state_at(self, t: float) -> PlanState:
        """(dp, v, a) at time t in [0, duration_s] (exact, from the pieces)."""
        for piece in self.pieces:
            if t < piece.t_end_s:
                return piece.state_after(t - piece.t_start_s)
        return PlanState(self.dp_end, self.v_target, 0.0)

    def max_excursion(self) -> float:
        """Largest |dp| reached during the transition (piece ends and velocity zeros)."""
        best = abs(self.dp_end)
        for piece in self.pieces:
            best = max(best, piece.max_abs_dp())
        return best


def _quadratic_roots(c2: float, c1: float, c0: float) -> tuple[float, ...]:
    if c2 == 0.0:
        return (-c0 / c1,) if c1 != 0.0 else ()
    disc = c1 * c1 - 4.0 * c2 * c0
    if disc < 0.0:
        return ()
    s = math.sqrt(disc)
    return ((-c1 - s) / (2.0 * c2), (-c1 + s) / (2.0 * c2))


class _Trapezoid(NamedTuple):
    """An acceleration trapezoid in the mirrored frame (peak >= 0)."""
    peak_a: float
    t_ramp_up_s: float
    t_const_s: float
    t_ramp_down_s: float
    jerk: float
    saturated: bool             # the peak is a_lim (Eq. 7/8), not lower (no hold)


class _Profile(NamedTuple):
    """A stretched transition's trapezoid: its sign (+1: peak >= 0), length and shape."""
    sign: float
    ticks: int
    shape: _Trapezoid


_NOTHING_TO_DO = _Trapezoid(0.0, 0.0, 0.0, 0.0, 0.0, False)


def _trapezoid(a0: float, dv: float, a_lim: float, T: float) -> _Trapezoid:
    """Trapezoid in the mirrored frame (dv >= a0 * T / 2, |a0| <= a_lim), duration T.

    The peak is >= max(a0, 0).  Unsaturated (no hold): t_up + t_down = T with
    dv = T (p^2 - a0^2/2) / (2p - a0), solved for p.  Saturated (peak a_lim):
    the paper's Eq. 8 (Eq. 7 when a0 = 0).
    """
    m = dv / T
    peak = m + math.hypot(m - 0.5 * a0, 0.5 * a0)      # hypot: no underflow of the squares
    if peak < a_lim:
        span = 2.0 * peak - a0          # = jerk * T
        if span <= 0.0:                 # dv = a0 = 0: nothing to do
            return _NOTHING_TO_DO
        t_up = (peak - a0) * T / span
        return _Trapezoid(peak, t_up, 0.0, T - t_up, span / T, False)
    denom = a0 * a0 - 2.0 * a0 * a_lim + 2.0 * a_lim * a_lim      # > 0
    t_up = 2.0 * (a0 - a_lim) * (dv - T * a_lim) / denom           # Eq. 8 t_ru
    t_star = 2.0 * a0 * (T * a_lim - dv) / denom                   # Eq. 8 t*
    t_down = t_up + t_star                                         # Eq. 8 t_rd
    t_const = max(0.0, T - t_up - t_down)                          # Eq. 8 t_act (same value)
    return _Trapezoid(a_lim, t_up, t_const, t_down, a_lim / t_down, True)


def _stretched_profile(v0: float, a0: float, v_target: float, a_lim: float,
                       accel_ticks: int, period_s: float, sign: float) -> _Profile:
    """The shortest whole number of ticks whose trapezoid keeps the jerk within the cap."""
    dv = v_target - v0
    dt = accel_ticks * period_s
    j_cap = STRETCH_JERK_FACTOR * a_lim / dt
    an, dvn = sign * a0, sign * dv
    # Eq. 8 solved for T at jerk = j_cap; then verified (and extended) below.
    t_min = dvn / a_lim + (an * an - 2 * an * a_lim + 2 * a_lim * a_lim) / (2 * a_lim * j_cap)
    if not t_min / period_s < MAX_TRANSITION_TICKS:
        # Also the bound of the loop below: each pass adds a tick, and T keeps changing.
        raise ValueError(f"transition {v0} -> {v_target} at a_lim {a_lim}: it would last "
                         f"{t_min:.6g} s, more than {MAX_TRANSITION_TICKS} ticks of {period_s} s")
    ticks = max(accel_ticks + 1, math.ceil(t_min / period_s - 1e-9))
    while True:
        T = ticks * period_s
        sign = 1.0 if dv >= 0.5 * a0 * T else -1.0
        if sign * dv < a_lim * T * (1.0 - _FEASIBLE_MARGIN):
            shape = _trapezoid(sign * a0, sign * dv, a_lim, T)
            if shape.jerk <= j_cap * (1.0 + 1e-9):
                return _Profile(sign, ticks, shape)
        ticks += 1


def plan_transition(v0: float, a0: float, v_target: float, a_lim: float,
                    accel_ticks: int, period_s: float) -> TransitionPlan:
    """Plan the transition from (v0, a0) to v_target with the rules of this module.

    ``accel_ticks`` = dt / t_s.  ``a_lim`` is raised to |a0| if smaller (a
    stays continuous).  Pure: used by the smoother, the stopping helpers and
    the config checks.
    """
    a_lim = max(a_lim, abs(a0))
    if not a_lim > 0.0:
        raise ValueError(f"transition {v0} -> {v_target}: acceleration limit {a_lim}, expected > 0")
    dv = v_target - v0
    if dv == 0.0 and a0 == 0.0:
        return _no_transition(v0, a0, v_target, a_lim)
    dt = accel_ticks * period_s
    sign = 1.0 if dv >= 0.5 * a0 * dt else -1.0
    if sign * dv >= a_lim * dt * (1.0 - _FEASIBLE_MARGIN):
        kind = PlanKind.STRETCHED
        profile = _stretched_profile(v0, a0, v_target, a_lim, accel_ticks, period_s, sign)
        sign, ticks, shape = profile.sign, profile.ticks, profile.shape
    else:
        ticks = accel_ticks
        shape = _trapezoid(sign * a0, sign * dv, a_lim, dt)
        if not shape.saturated:
            kind = PlanKind.NO_HOLD
        else:
            kind = PlanKind.EQ8 if a0 != 0.0 else PlanKind.EQ7
    peak = sign * shape.peak_a

    pieces = []
    t, dp, v, a = 0.0, 0.0, v0, a0
    for dur, a_end in ((shape.t_ramp_up_s, peak), (shape.t_const_s, peak), (shape.t_ramp_down_s, 0.0)):
        if dur <= 0.0:
            continue
        jerk = (a_end - a) / dur
        pieces.append(PlanPiece(t, t + dur, dp, v, a, jerk))
        # The piece's state_after(dur), written out: 0.9 us less per plan (2.9 against 3.8 us),
        # 2.7 us on a tick where all three axes replan.
        dp += dur * (v + dur * (0.5 * a + dur * jerk / 6.0))
        v += dur * (a + 0.5 * jerk * dur)
        a = a_end
        t += dur
    if not pieces:      # only for differences at the edge of float range: nothing to move
        return _no_transition(v0, a0, v_target, a_lim)
    return TransitionPlan(v0, a0, v_target, a_lim, ticks, ticks * period_s, kind, peak,
                          shape.jerk, shape.t_ramp_up_s, shape.t_const_s, shape.t_ramp_down_s,
                          tuple(pieces), dp)


def _no_transition(v0: float, a0: float, v_target: float, a_lim: float) -> TransitionPlan:
    return TransitionPlan(v0, a0, v_target, a_lim, 0, 0.0, PlanKind.NONE,
                          0.0, 0.0, 0.0, 0.0, 0.0, (), 0.0)


class AxisState(NamedTuple):
    """One axis at one tick: position, velocity, acceleration (mm or rad, per s, per s^2)."""
    p: float
    v: float
    a: float


class PlanExcursion(NamedTuple):
    """Where a running plan ends and how far it reaches, relative to its start (axis units)."""
    dp_end: float
    max_abs_dp: float


_NO_EXCURSION = PlanExcursion(0.0, 0.0)


class AxisSmoother:
    """One axis: position p, velocity v, acceleration a at the current tick, and its plan.

    :meth:`set_target` may be called at any tick; :meth:`step` then advances
    exactly one tick t_s and returns the new :class:`AxisState`.  A target reached at
    tick k is held (constant v, exact p = p_k + v * n * t_s) until the next change.
    """

    __slots__ = ("p", "v", "a", "target", "target_a_max", "_accel_ticks", "_period_s",
                 "_n", "_p0", "_plan", "_piece_index", "_piece", "_t_next_piece_s")

    def __init__(self, position: float, accel_ticks: int, period_s: float):
        if not math.isfinite(position):
            raise ValueError(f"initial position: found {position!r}, expected a finite number")
        if accel_ticks < 1 or not period_s > 0:
            raise ValueError(f"accel_ticks {accel_ticks} / period_s {period_s}: expected >= 1 / > 0")
        self.p = float(position)
        self.v = 0.0
        self.a = 0.0
        self.target = 0.0
        self.target_a_max = 0.0
        self._accel_ticks = accel_ticks
        self._period_s = period_s
        self._n = 0                 # ticks since the start of the current plan or cruise
        self._p0 = self.p           # position at that start
        self._plan: TransitionPlan | None = None     # the running plan
        self._piece_index = 0       # the plan's piece evaluated now ...
        self._piece: PlanPiece | None = None
        self._t_next_piece_s = math.inf     # ... until this plan time (inf: the last piece)

    @property
    def plan(self) -> TransitionPlan | None:
        """The running transition (None when cruising or at rest)."""
        return self._plan

    @property
    def in_transition(self) -> bool:
        """True while a plan runs (False when cruising or at rest)."""
        return self._plan is not None

    @property
    def plan_key(self) -> TransitionPlan | None:
        """Equal (==) for two axes running the same plan (the same start state, target, limit
        and timing), None when no plan runs.  The key is the running plan itself."""
        return self._plan

    def plan_excursion(self) -> PlanExcursion:
        """The running plan's ``dp_end`` and ``max_excursion()`` (no plan: both 0.0)."""
        plan = self._plan
        if plan is None:
            return _NO_EXCURSION
        return PlanExcursion(plan.dp_end, plan.max_excursion())

    def copy_from(self, other: AxisSmoother) -> None:
        """Take over ``other``'s whole state and running plan (the watchdog's scratch copies)."""
        self.p, self.v, self.a = other.p, other.v, other.a
        self.target, self.target_a_max = other.target, other.target_a_max
        self._accel_ticks, self._period_s = other._accel_ticks, other._period_s
        self._n, self._p0, self._plan = other._n, other._p0, other._plan
        self._piece_index, self._piece = other._piece_index, other._piece
        self._t_next_piece_s = other._t_next_piece_s

    def set_target(self, v_target: float, a_max: float) -> None:
        """Command a new velocity; plans only if it differs from the current target.

        The transition's limit is the larger of the previous target's a_max and
        ``a_max`` (and |a| now).  |v_target| < V_REST counts as 0.  A zero target has no a_max of its own: pass
        the a_max of the level being left or 0.0; rest is stored with 0.0, so
        a later start from rest is limited by the new level's a_max only.
        """
        if abs(v_target) < V_REST:
            v_target = 0.0
        if v_target == self.target:
            return
        if not (math.isfinite(v_target) and math.isfinite(a_max) and a_max >= 0.0):
            raise ValueError(f"set_target: found v_target={v_target!r}, a_max={a_max!r}, "
                             "expected finite numbers with a_max >= 0")
        plan = plan_transition(self.v, self.a, v_target, max(self.target_a_max, a_max),
                               self._accel_ticks, self._period_s)
        self.target = v_target
        self.target_a_max = a_max if v_target != 0.0 else 0.0
        self._p0 = self.p
        self._n = 0
        if not plan.ticks:          # already there with a = 0
            self._plan = None
            self.v = v_target
            self.a = 0.0
            return
        self._plan = plan
        self._select_piece(0)

    def _select_piece(self, index: int) -> None:
        pieces = self._plan.pieces
        self._piece_index = index
        self._piece = pieces[index]
        # Past the last piece's end (rounding of the piece times against n * t_s) the last
        # piece goes on until the end tick.
        self._t_next_piece_s = self._piece.t_end_s if index < len(pieces) - 1 else math.inf

    def step(self) -> AxisState:
        """Advance one tick; return the state at the new tick."""
        plan = self._plan
        if plan is not None:
            n = self._n + 1
            if n < plan.ticks:
                self._n = n
                t = n * self._period_s
                while t >= self._t_next_piece_s:
                    self._select_piece(self._piece_index + 1)
                piece = self._piece
                tau = t - piece.t_start_s
                v, a, jerk = piece.v, piece.a, piece.jerk
                self.a = a + jerk * tau
                self.v = v + tau * (a + 0.5 * jerk * tau)
                # tau * jerk * (1.0 / 6.0) rounds differently from PlanPiece.dp_after's
                # tau * jerk / 6.0; the ticks' positions are this expression, bit for bit.
                self.p = self._p0 + piece.dp + tau * (v + tau * (0.5 * a + tau * jerk * (1.0 / 6.0)))
                return AxisState(self.p, self.v, self.a)
            # End of the transition: the target exactly, a = 0, exact end position.
            self.p = self._p0 + plan.dp_end
            self.v = self.target
            self.a = 0.0
            self._plan = None
            self._p0 = self.p
            self._n = 0
            return AxisState(self.p, self.v, 0.0)
        if self.v == 0.0:
            return AxisState(self.p, 0.0, 0.0)      # rest: position untouched, bit for bit
        self._n += 1
        self.p = self._p0 + self.v * (self._n * self._period_s)
        return AxisState(self.p, self.v, 0.0)

    @property
    def at_rest(self) -> bool:
        return self.v == 0.0 and self.a == 0.0 and self._plan is None

    def stopping_distance(self, a_max: float = 0.0) -> float:
        """Largest |displacement| if the target became 0 now (same rules as set_target)."""
        if self.at_rest:
            return 0.0
        a_lim = max(self.target_a_max, a_max, abs(self.a))
        return plan_transition(self.v, self.a, 0.0, a_lim, self._accel_ticks,
                               self._period_s).max_excursion()


def stopping_distance(v: float, a: float, a_lim: float, accel_ticks: int, period_s: float) -> float:
    """Largest |displacement| from state (v, a) until rest, if the target becomes 0 now."""
    if v == 0.0 and a == 0.0:
        return 0.0
    return plan_transition(v, a, 0.0, a_lim, accel_ticks, period_s).max_excursion()


def max_speed_to_stop_within(distance: float, a_lim: float, accel_ticks: int,
                             period_s: float) -> float:
    """Largest steady |v| (a = 0) whose stop travels at most ``distance``.

    From a steady speed the stop is a symmetric trapezoid lasting dt, so it
    travels v * dt / 2.  Speeds whose stop would have to be stretched beyond dt
    (|v| >= a_lim * dt) are not offered: the result stays just below that.
    """
    if distance <= 0.0:
        return 0.0
    dt = accel_ticks * period_s
    return min(2.0 * distance / dt, a_lim * dt * (1.0 - 1e-9))


class SmootherOutput(NamedTuple):
    """The smoothed tip (mm) and q4 channel (rad) at one tick."""
    x_mm: float
    y_mm: float
    z_mm: float
    vx_mm_s: float
    vy_mm_s: float
    vz_mm_s: float
    ax_mm_s2: float
    ay_mm_s2: float
    az_mm_s2: float
    q4_rad: float
    dq4_rad_s: float
    ddq4_rad_s2: float


class Smoother:
    """Three Cartesian axes (mm) and an optional q4 channel (rad), stepped together.

    While every channel is at rest :meth:`step` returns the same output object
    without touching any state (the loop then skips the inverse kinematics of an
    unchanged tip); a target set on any channel (through :meth:`set_targets`,
    :meth:`set_axis_target` or an axis directly) moves it again.
    """

    def __init__(self, timing, initial_position: Sequence[float], q4_channel: bool):
        """``timing``: config.Timing.  ``initial_position``: x, y, z in mm [, q4 in rad (default 0)]."""
        if len(initial_position) not in (3, 4):
            raise ValueError(f"initial_position: found {len(initial_position)} values, "
                             "expected 3 (x, y, z mm) or 4 (+ q4 rad)")
        self.timing = timing
        self.q4_channel = q4_channel
        n, t_s = timing.ticks_per_accel, timing.setpoint_period_s
        pos = [float(c) for c in initial_position] + ([0.0] if len(initial_position) == 3 else [])
        self.axes = tuple(AxisSmoother(c, n, t_s) for c in pos[:3])
        self.q4 = AxisSmoother(pos[3], n, t_s)
        self._channels = self.axes + ((self.q4,) if q4_channel else ())
        self._out = self.state()

    def set_targets(self, commands) -> None:
        """Set the targets from a MappedCommand, or a sequence of objects with ``v``
        and ``a_max`` (x, y, z[, twist]), or of (v, a_max) pairs.  The twist entry
        is used only with the q4 channel."""
        axes = getattr(commands, "axes", commands)
        # Not strict: a command always has a twist entry, the smoother a q4 channel only if enabled.
        for channel, cmd in zip(self._channels, axes, strict=False):
            v, a_max = cmd if isinstance(cmd, tuple) else (cmd.v, cmd.a_max)
            channel.set_target(v, a_max)

    def set_axis_target(self, index: int, v_target: float, a_max: float) -> None:
        """Set one channel's target: 0, 1, 2 = x, y, z; 3 = q4 (with the q4 channel only)."""
        self._channels[index].set_target(v_target, a_max)

    def step(self) -> SmootherOutput:
        """Advance all channels one tick; return the state at the new tick."""
        if self.at_rest:
            # Stepping would give the same values: the output of the tick that came to rest.
            return self._out
        for channel in self._channels:
            channel.step()
        self._out = self.state()
        return self._out

    def state(self) -> SmootherOutput:
        """The state at the current tick (without stepping)."""
        x, y, z = self.axes
        q = self.q4
        return SmootherOutput(x.p, y.p, z.p, x.v, y.v, z.v, x.a, y.a, z.a, q.p, q.v, q.a)

    @property
    def at_rest(self) -> bool:
        return all(channel.at_rest for channel in self._channels)
