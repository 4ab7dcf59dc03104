"""Online segmented S-curve velocity smoothing (the paper's Section 3, Eq. 7 and 8).

Each axis follows a stepwise velocity command.  When the target changes (at
an input sample, or at any tick when the watchdog scales speed), the axis plans
a *transition* from its current (v, a) to the new target: a trapezoidal
acceleration profile (ramp a0 -> a_peak, hold a_peak, ramp a_peak -> 0) with
the same jerk magnitude on both ramps, lasting the constant acceleration time
dt (the paper's Note 1).  The rules, derived in ``docs/smoothing.md``:

* from steady state (a0 = 0) with enough dv: the paper's Eq. 7; a change that continues
  the running transition (a0 != 0, the peak on the side of a0): its Eq. 8 (verified,
  correct as printed for a peak of +a_lim; the other sign is the mirror image).
* too little dv for a_lim within dt: no hold, a lower peak, still exactly dt.
* too much dv (|dv| >= a_lim * dt in the mirrored frame, e.g. -10 -> +10): the quickest
  trapezoid at |a_peak| <= a_lim whose jerk is STRETCH_JERK_FACTOR * a_lim / dt (stretched).
* a change that reverses or interrupts a transition (one trapezoid would turn v around):
  the acceleration in force is ramped to 0 first (the settle, at least as steep as the
  plan it replaces and SETTLE_JERK_FACTOR * a_lim / dt), then the transition from that
  steady velocity; where the ramp alone reaches the target, only the ramp.  v never passes
  the target of the plan it interrupts.
* the lag, the integral of the targets minus the displacement, is kept at the paper's own
  v_target * dt / 2 (the tip dt / 2 behind): a transition from steady state travels
  (v_m + v1) * T / 2 in its duration T, and T is chosen for it (T = dt: Eq. 7 exactly when
  the lag is already that); the limits: the quickest S-curve, never longer than dt for a
  slow-down or a stop, a reversal via rest where the tip is ahead.
* the limit of a transition is a_lim = max(a_max of the previous target, a_max of the new
  target, |a0|, the limit of the transition it interrupts): the last terms keep a
  continuous and an interrupted transition as steep as it was.

Time is integer ticks.  A sample n ticks after the plan start is evaluated
exactly from the plan's polynomial pieces at t = n * t_s (never accumulated
float time).  A transition ends at a whole tick (held at the target after its
last piece): v is *assigned* the target there and a is set to 0; at rest with a
zero target the position is never touched.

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
# Jerk of stretched transitions and the quickest S-curves, in units of a_lim / dt (a full
# reversal at the top level must be quick enough to keep the lag within v_top * dt:
# docs/smoothing.md).
STRETCH_JERK_FACTOR = 12.0
# Least jerk of a settle, the ramp of the acceleration in force to 0 that starts a change
# which reverses or interrupts a transition, in units of a_lim / dt.
SETTLE_JERK_FACTOR = 24.0
# A speed-up that gives back lag lasts at most this much longer than dt, in units of dt.
MAX_RETIME_FACTOR = 3.0
# Bisection steps of a retimed continuation (its duration to 2^-12 of the range searched).
_RETIME_BISECTIONS = 12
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
    SETTLED = "settled"         # a reversed or interrupted transition: a ramped to 0 first
    RETIMED = "retimed"         # its duration chosen to give back lag (from steady, or Eq. 8)
    VIA_REST = "via-rest"       # a reversal with the tip ahead: quickest stop, timed start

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
        lo, hi = self.dp_range()
        return max(-lo, hi)

    def dp_range(self) -> tuple[float, float]:
        """The least and the largest dp within the piece: at its start or where its velocity
        is zero (its end is the next piece's start, or the plan's end)."""
        lo = hi = self.dp
        for tau_s in _quadratic_roots(0.5 * self.jerk, self.a, self.v):
            if 0.0 < tau_s < self.t_end_s - self.t_start_s:
                dp = self.dp_after(tau_s)
                lo, hi = min(lo, dp), max(hi, dp)
        return lo, hi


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
    settle_s: float = 0.0       # the settle: a0 ramped to 0 before the transition (SETTLED)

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

    def dp_range(self) -> tuple[float, float]:
        """The least and the largest dp reached during the transition (piece ends and velocity
        zeros): a plan that reverses on its way has both signs."""
        lo = hi = self.dp_end
        for piece in self.pieces:
            p_lo, p_hi = piece.dp_range()
            lo, hi = min(lo, p_lo), max(hi, p_hi)
        return lo, hi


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


class _Leg(NamedTuple):
    """One leg of a plan: the acceleration goes linearly to ``a_end`` in ``duration_s``."""
    duration_s: float
    a_end: float


class _Chain(NamedTuple):
    """Legs chained into pieces from a start state, and the state at their end."""
    pieces: tuple[PlanPiece, ...]
    t: float
    dp: float
    v: float


def _trapezoid_legs(peak: float, shape: _Trapezoid) -> tuple[_Leg, ...]:
    """Ramp to ``peak`` (signed), hold it, ramp to 0: the legs of ``shape``."""
    return (_Leg(shape.t_ramp_up_s, peak), _Leg(shape.t_const_s, peak), _Leg(shape.t_ramp_down_s, 0.0))


def _chain(v0: float, a0: float, legs: Sequence[_Leg]) -> _Chain:
    """The pieces of ``legs`` from (v0, a0); legs of no duration are left out."""
    pieces = []
    t, dp, v, a = 0.0, 0.0, v0, a0
    for dur, a_end in legs:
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
    return _Chain(tuple(pieces), t, dp, v)


def _fastest_s(dv: float, a_lim: float, j_cap: float) -> float:
    """Duration of the quickest symmetric S-curve that changes v by |dv| from steady state
    (|a| <= a_lim, jerk <= j_cap): a trapezoid holding a_lim, or a triangle."""
    dv = abs(dv)
    if dv * j_cap >= a_lim * a_lim:
        return dv / a_lim + a_lim / j_cap
    return 2.0 * math.sqrt(dv / j_cap)


def plan_transition(v0: float, a0: float, v_target: float, a_lim: float,
                    accel_ticks: int, period_s: float, *, jerk: float = 0.0,
                    lag: float | None = None) -> TransitionPlan:
    """Plan the transition from (v0, a0) to v_target with the rules of this module.

    ``accel_ticks`` = dt / t_s.  ``a_lim`` is raised to |a0| if smaller (a stays
    continuous).  ``jerk``: the largest jerk of the plan this one replaces (a settle is at
    least that steep, so it never carries v past that plan's target).  ``lag``: the axis's
    lag (the integral of its targets minus its displacement) when this plan starts, which
    the plan keeps at v_target * dt / 2 where it can; None: the plan as if it were.  Pure:
    used by the smoother, the stopping helpers and the config checks.
    """
    a_lim = max(a_lim, abs(a0))
    if not a_lim > 0.0:
        raise ValueError(f"transition {v0} -> {v_target}: acceleration limit {a_lim}, expected > 0")
    dv = v_target - v0
    if dv == 0.0 and a0 == 0.0:
        return _no_transition(v0, a0, v_target, a_lim)
    if a0 == 0.0:
        return _steady_plan(v0, v_target, a_lim, accel_ticks, period_s, lag)
    dt = accel_ticks * period_s
    sign = 1.0 if dv >= 0.5 * a0 * dt else -1.0
    if sign * a0 < 0.0:
        # One trapezoid would turn v around: the change reverses or interrupts the transition.
        return _settled_plan(v0, a0, v_target, a_lim, accel_ticks, period_s, jerk, lag)
    # The change continues the running transition: the paper's Eq. 8 (or its no-hold form,
    # or stretched).
    if sign * dv >= a_lim * dt * (1.0 - _FEASIBLE_MARGIN):
        j_cap = STRETCH_JERK_FACTOR * a_lim / dt
        an = sign * a0
        T = sign * dv / a_lim + (an * an - 2.0 * an * a_lim + 2.0 * a_lim * a_lim) / (2.0 * a_lim * j_cap)
        _check_length(v0, v_target, a_lim, T, period_s)
        if (1.0 if dv >= 0.5 * a0 * T else -1.0) != sign:
            return _settled_plan(v0, a0, v_target, a_lim, accel_ticks, period_s, jerk, lag)
        t_up, t_down = (a_lim - an) / j_cap, a_lim / j_cap
        shape = _Trapezoid(a_lim, t_up, T - t_up - t_down, t_down, j_cap, True)
        plan = _composite(v0, a0, v_target, a_lim, _trapezoid_legs(sign * a_lim, shape),
                          PlanKind.STRETCHED, period_s, shape=shape, peak=sign * a_lim)
    else:
        shape = _trapezoid(sign * a0, sign * dv, a_lim, dt)
        kind = PlanKind.EQ8 if shape.saturated else PlanKind.NO_HOLD
        peak = sign * shape.peak_a
        chain = _chain(v0, a0, _trapezoid_legs(peak, shape))
        if not chain.pieces:      # only for differences at the edge of float range: nothing to move
            return _no_transition(v0, a0, v_target, a_lim)
        plan = TransitionPlan(v0, a0, v_target, a_lim, accel_ticks, dt, kind, peak, shape.jerk,
                              shape.t_ramp_up_s, shape.t_const_s, shape.t_ramp_down_s,
                              chain.pieces, chain.dp)
    if lag is None:
        return plan
    return _retimed_continuation(plan, sign, lag, accel_ticks, period_s)


def _retimed_continuation(plan: TransitionPlan, sign: float, lag: float, accel_ticks: int,
                          period_s: float) -> TransitionPlan:
    """An Eq. 8 plan that continues the running transition, kept as printed unless it leaves a
    lag error of _lag_resolution or more: then the same trapezoid (equal jerk on both
    ramps, peak on the side of a0) over the duration T that leaves v1 * dt / 2, found by
    bisection within: the jerk cap; dt for a slow-down (longer would hold a speed above the
    one allowed); MAX_RETIME_FACTOR * dt more for a speed-up, and no longer than keeps v
    monotone (T <= 2 dv / a0)."""
    v0, a0, v1, a_lim = plan.v_start, plan.a_start, plan.v_target, plan.a_limit
    dt = accel_ticks * period_s
    dvn, an = sign * (v1 - v0), sign * a0
    want = 0.5 * v1 * dt
    if abs(want - (lag + v1 * plan.duration_s - plan.dp_end)) < _lag_resolution(v1 - v0, period_s):
        return plan
    j_cap = STRETCH_JERK_FACTOR * a_lim / dt
    t_lo = max(dvn / a_lim + (an * an - 2.0 * an * a_lim + 2.0 * a_lim * a_lim) / (2.0 * a_lim * j_cap),
               math.sqrt(2.0 * dvn / j_cap))
    slow_down = v0 * v1 >= 0.0 and abs(v1) <= abs(v0)
    t_hi = dt if slow_down else min(dt + MAX_RETIME_FACTOR * dt, 2.0 * dvn / an * (1.0 - 1e-9))
    if not t_lo < t_hi:
        return plan

    def lag_after(T: float) -> float:
        shape = _trapezoid(an, dvn, a_lim, T)
        return lag + v1 * T - _legs_dp(v0, a0, _trapezoid_legs(sign * shape.peak_a, shape))

    lo, hi = t_lo, t_hi
    rising = lag_after(hi) > lag_after(lo)
    for _ in range(_RETIME_BISECTIONS):
        mid = 0.5 * (lo + hi)
        if (lag_after(mid) < want) == rising:
            lo = mid
        else:
            hi = mid
    T = 0.5 * (lo + hi)
    shape = _trapezoid(an, dvn, a_lim, T)
    peak = sign * shape.peak_a
    retimed = _composite(v0, a0, v1, a_lim, _trapezoid_legs(peak, shape), PlanKind.RETIMED,
                         period_s, shape=shape, peak=peak)
    left = want - lag_after(T)
    if v0 * v1 > 0.0 or left * v1 < _lag_resolution(v1 - v0, period_s):
        return retimed
    # Through zero with the tip still ahead: brake to rest as quickly as the limits allow,
    # wait there, start (VIA_REST), if that leaves less of the lag to give back.
    pre = _to_rest(v0, a0, a_lim, dt, plan.jerk)
    before = _chain(v0, a0, pre)
    via = _via_rest(before.v, v1, a_lim, accel_ticks, period_s, lag + v1 * before.t - before.dp,
                    pre, v0, a0)
    return via if _better(_lag_left(via, lag, (), v0, a0, dt), left) else retimed


def _to_rest(v0: float, a0: float, a_lim: float, dt: float, jerk_in: float) -> tuple[_Leg, ...]:
    """From (v0, a0) with a0 braking toward rest: the ramp of a0 to 0 that reaches rest, where
    the settle's jerk allows it; otherwise the settle (then a steady velocity remains)."""
    j_settle = max(jerk_in, SETTLE_JERK_FACTOR * a_lim / dt)
    if a0 * v0 < 0.0 and a0 * a0 <= 2.0 * abs(v0) * j_settle:
        return (_Leg(2.0 * abs(v0) / abs(a0), 0.0),)
    return (_Leg(abs(a0) / j_settle, 0.0),)


def _legs_dp(v0: float, a0: float, legs: Sequence[_Leg]) -> float:
    """The displacement over ``legs`` from (v0, a0) (what _chain computes, without pieces)."""
    dp, v, a = 0.0, v0, a0
    for dur, a_end in legs:
        if dur <= 0.0:
            continue
        jerk = (a_end - a) / dur
        dp += dur * (v + dur * (0.5 * a + dur * jerk / 6.0))
        v += dur * (a + 0.5 * jerk * dur)
        a = a_end
    return dp


def _lag_resolution(dv: float, period_s: float) -> float:
    """The smallest lag error a plan gives back: half a tick of its velocity change.  Less
    is left, so the paper's plans stay as printed (Table 1 stage 7's Eq. 8 leaves 2.6 um)."""
    return 0.5 * abs(dv) * period_s


def _check_length(v0: float, v_target: float, a_lim: float, T: float, period_s: float) -> None:
    if not T / period_s < MAX_TRANSITION_TICKS:
        raise ValueError(f"transition {v0} -> {v_target} at a_lim {a_lim}: it would last "
                         f"{T:.6g} s, more than {MAX_TRANSITION_TICKS} ticks of {period_s} s")


def _steady_plan(v_m: float, v1: float, a_lim: float, accel_ticks: int, period_s: float,
                 lag: float | None, pre: tuple[_Leg, ...] = (), v0: float | None = None,
                 a0: float = 0.0) -> TransitionPlan:
    """The transition from steady v_m to v1, a symmetric S-curve of duration T, after the legs
    ``pre`` that lead from (v0, a0) to v_m (a settle; none: v0 = v_m).

    It travels (v_m + v1) * T / 2, so it leaves the lag ``lag`` + (v1 - v_m) * T / 2 (``lag``:
    the lag at v_m).  T = dt is the paper's Eq. 7 (or its no-hold form; after a settle, the
    rest of dt); more dv than a_lim * dt takes the quickest S-curve at the jerk cap
    (stretched).  With ``lag`` given, T
    is the one that leaves v1 * dt / 2 (docs/smoothing.md), within: the quickest S-curve, and
    the nominal T for a slow-down or a stop (longer would hold a speed above the one
    allowed), MAX_RETIME_FACTOR * dt more for a speed-up.  A reversal that would need longer
    (its braking must stay as quick as a stop's) and a speed-up that would need much longer
    go via rest (:func:`_via_rest`).
    """
    if v0 is None:
        v0 = v_m
    dv = v1 - v_m
    dt = accel_ticks * period_s
    T_fast = _fastest_s(dv, a_lim, STRETCH_JERK_FACTOR * a_lim / dt)
    # After a settle the S-curve takes the rest of dt: the change is complete dt after it.
    rest_of_dt = dt - sum(leg.duration_s for leg in pre)
    stretched = abs(dv) >= a_lim * rest_of_dt * (1.0 - _FEASIBLE_MARGIN)
    T_nominal = T_fast if stretched else rest_of_dt
    _check_length(v_m, v1, a_lim, T_nominal, period_s)
    T = T_nominal
    if lag is not None and dv != 0.0:
        give_back = 0.5 * v1 * dt - (lag + 0.5 * dv * T_nominal)      # lag still to give back
        if abs(give_back) >= _lag_resolution(dv, period_s):
            T = max(T_nominal + 2.0 * give_back / dv, min(T_fast, T_nominal))
            if T > T_nominal:               # the tip is ahead
                if v_m * v1 < 0.0:
                    return _via_rest(v_m, v1, a_lim, accel_ticks, period_s, lag, pre, v0, a0)
                if abs(v1) <= abs(v_m):
                    T = T_nominal           # a slow-down or a stop: never longer
                elif T > T_nominal + MAX_RETIME_FACTOR * dt:
                    T = T_nominal + MAX_RETIME_FACTOR * dt
                    short = give_back - 0.5 * dv * (T - T_nominal)
                    if v_m != 0.0:          # via rest, if that leaves less of it
                        via = _via_rest(v_m, v1, a_lim, accel_ticks, period_s, lag, pre, v0, a0)
                        if _better(_lag_left(via, lag, pre, v0, a0, dt), short):
                            return via
    shape = _trapezoid(0.0, abs(dv), a_lim, T)
    peak = math.copysign(shape.peak_a, dv)
    if T == dt and not pre:         # the paper's plan, exactly
        chain = _chain(v_m, 0.0, _trapezoid_legs(peak, shape))
        if not chain.pieces:        # only for differences at the edge of float range
            return _no_transition(v_m, 0.0, v1, a_lim)
        kind = PlanKind.EQ7 if shape.saturated else PlanKind.NO_HOLD
        return TransitionPlan(v_m, 0.0, v1, a_lim, accel_ticks, dt, kind, peak, shape.jerk,
                              shape.t_ramp_up_s, shape.t_const_s, shape.t_ramp_down_s,
                              chain.pieces, chain.dp)
    if pre:
        kind = PlanKind.SETTLED
    elif T == T_nominal:
        kind = PlanKind.STRETCHED
    else:
        kind = PlanKind.RETIMED
    return _composite(v0, a0, v1, a_lim, pre + _trapezoid_legs(peak, shape), kind, period_s,
                      shape=shape, settle_s=pre[0].duration_s if pre else 0.0)


def _better(left: float, other: float) -> bool:
    """Whether a plan that leaves ``left`` of the lag to give back is closer to v1 * dt / 2
    than one that leaves ``other``."""
    return abs(left) < abs(other)


def _lag_left(plan: TransitionPlan, lag_m: float, pre: tuple[_Leg, ...], v0: float, a0: float,
              dt: float) -> float:
    """The lag ``plan`` leaves short of v1 * dt / 2, given the lag ``lag_m`` after ``pre``."""
    before = _chain(v0, a0, pre)
    lag0 = lag_m - (plan.v_target * before.t - before.dp)
    return 0.5 * plan.v_target * dt - (lag0 + plan.v_target * plan.duration_s - plan.dp_end)


def _via_rest(v_m: float, v1: float, a_lim: float, accel_ticks: int, period_s: float,
              lag: float, pre: tuple[_Leg, ...], v0: float, a0: float) -> TransitionPlan:
    """A reversal whose tip is ahead: the quickest stop from v_m, then the start from rest
    timed to leave v1 * dt / 2 (its quickest start gives back a little more, never less)."""
    dt = accel_ticks * period_s
    T_stop, stop_legs = 0.0, ()
    if abs(v_m) >= V_REST:          # else at rest already (the legs before brake to rest)
        T_stop = _fastest_s(v_m, a_lim, STRETCH_JERK_FACTOR * a_lim / dt)
        stop = _trapezoid(0.0, abs(v_m), a_lim, T_stop)
        stop_legs = _trapezoid_legs(-math.copysign(stop.peak_a, v_m), stop)
    lag_at_rest = lag + v1 * T_stop - 0.5 * v_m * T_stop
    start = _steady_plan(0.0, v1, a_lim, accel_ticks, period_s, lag_at_rest)
    legs = pre + stop_legs + _trapezoid_legs(start.peak_a, start)
    return _composite(v0, a0, v1, a_lim, legs, PlanKind.VIA_REST, period_s, shape=start,
                      settle_s=pre[0].duration_s if pre else 0.0)


def _settled_plan(v0: float, a0: float, v1: float, a_lim: float, accel_ticks: int,
                  period_s: float, jerk_in: float, lag: float | None) -> TransitionPlan:
    """A change that reverses or interrupts a transition: a0 ramped to 0 (the settle), then
    the transition from that steady velocity; where the ramp alone reaches the target at
    the settle's jerk, just the ramp (no overshoot past it), unless it would leave the tip
    ahead by _lag_resolution or more and the settle and a timed transition leave less."""
    dt = accel_ticks * period_s
    j_settle = max(jerk_in, SETTLE_JERK_FACTOR * a_lim / dt)
    settle = (_Leg(abs(a0) / j_settle, 0.0),)
    chain = _chain(v0, a0, settle)
    lag_m = None if lag is None else lag + v1 * chain.t - chain.dp
    ahead = v1 - v0 if a0 > 0.0 else v0 - v1       # > 0: the target lies where a0 drives v
    if ahead > 0.0 and a0 * a0 <= 2.0 * ahead * j_settle:
        t_ramp = 2.0 * ahead / abs(a0)
        ramp = _composite(v0, a0, v1, a_lim, (_Leg(t_ramp, 0.0),), PlanKind.SETTLED, period_s,
                          settle_s=t_ramp)
        if lag is None:
            return ramp
        left = _lag_left(ramp, lag, (), v0, a0, dt)
        if left * v1 < _lag_resolution(v1 - v0, period_s):
            return ramp
        timed = _steady_plan(chain.v, v1, a_lim, accel_ticks, period_s, lag_m, settle, v0, a0)
        return timed if _better(_lag_left(timed, lag, (), v0, a0, dt), left) else ramp
    return _steady_plan(chain.v, v1, a_lim, accel_ticks, period_s, lag_m, settle, v0, a0)


def _composite(v0: float, a0: float, v1: float, a_lim: float, legs: Sequence[_Leg], kind: PlanKind,
               period_s: float, *, shape: _Trapezoid | TransitionPlan = _NOTHING_TO_DO,
               peak: float | None = None, settle_s: float = 0.0) -> TransitionPlan:
    """A plan of ``legs``, held at v1 up to the next whole tick (v is the target there, so
    the hold keeps the lag); ``shape``: the S-curve the legs end with (its ramp and hold
    times are the plan's)."""
    chain = _chain(v0, a0, legs)
    ticks = max(1, math.ceil(chain.t / period_s - 1e-9))
    pieces, dp = chain.pieces, chain.dp
    tail = ticks * period_s - chain.t
    if tail > 0.0:
        pieces += (PlanPiece(chain.t, ticks * period_s, dp, v1, 0.0, 0.0),)
        dp += v1 * tail
    top_jerk = 0.0
    if peak is None:
        peak = a0
        for piece in pieces:
            a_end = piece.a + piece.jerk * (piece.t_end_s - piece.t_start_s)
            if abs(a_end) > abs(peak):
                peak = a_end
    for piece in pieces:
        top_jerk = max(top_jerk, abs(piece.jerk))
    return TransitionPlan(v0, a0, v1, a_lim, ticks, ticks * period_s, kind, peak, top_jerk,
                          shape.t_ramp_up_s, shape.t_const_s, shape.t_ramp_down_s,
                          pieces, dp, settle_s)


def _no_transition(v0: float, a0: float, v_target: float, a_lim: float) -> TransitionPlan:
    return TransitionPlan(v0, a0, v_target, a_lim, 0, 0.0, PlanKind.NONE,
                          0.0, 0.0, 0.0, 0.0, 0.0, (), 0.0)


class AxisState(NamedTuple):
    """One axis at one tick: position, velocity, acceleration (mm or rad, per s, per s^2)."""
    p: float
    v: float
    a: float


class PlanExcursion(NamedTuple):
    """Where a running plan ends and the least and largest displacement it reaches on the
    way, relative to its start (axis units): a plan that reverses has both signs."""
    dp_end: float
    dp_min: float
    dp_max: float

    @property
    def max_abs_dp(self) -> float:
        return max(-self.dp_min, self.dp_max)


_NO_EXCURSION = PlanExcursion(0.0, 0.0, 0.0)


class AxisSmoother:
    """One axis: position p, velocity v, acceleration a at the current tick, and its plan.

    :meth:`set_target` may be called at any tick; :meth:`step` then advances
    exactly one tick t_s and returns the new :class:`AxisState`.  A target reached at
    tick k is held (constant v, exact p = p_k + v * n * t_s) until the next change.
    """

    __slots__ = ("p", "v", "a", "target", "target_a_max", "_accel_ticks", "_period_s",
                 "_n", "_p0", "_lag0", "_plan", "_piece_index", "_piece", "_t_next_piece_s")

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
        self._lag0 = 0.0            # lag at that start (see the lag property)
        self._plan: TransitionPlan | None = None     # the running plan
        self._piece_index = 0       # the plan's piece evaluated now ...
        self._piece: PlanPiece | None = None
        self._t_next_piece_s = math.inf     # ... until this plan time (inf: the last piece)

    @property
    def lag(self) -> float:
        """The integral of the targets since the start minus the displacement since the start
        (axis units): how far the axis is behind the velocity it was commanded."""
        return self._lag0 + self.target * (self._n * self._period_s) - (self.p - self._p0)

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
        """The running plan's ``dp_end`` and ``dp_range()`` (no plan: all 0.0)."""
        plan = self._plan
        if plan is None:
            return _NO_EXCURSION
        return PlanExcursion(plan.dp_end, *plan.dp_range())

    def copy_from(self, other: AxisSmoother) -> None:
        """Take over ``other``'s whole state and running plan (the watchdog's scratch copies)."""
        self.p, self.v, self.a = other.p, other.v, other.a
        self.target, self.target_a_max = other.target, other.target_a_max
        self._accel_ticks, self._period_s = other._accel_ticks, other._period_s
        self._n, self._p0, self._lag0, self._plan = other._n, other._p0, other._lag0, other._plan
        self._piece_index, self._piece = other._piece_index, other._piece
        self._t_next_piece_s = other._t_next_piece_s

    def set_target(self, v_target: float, a_max: float) -> None:
        """Command a new velocity; plans only if it differs from the current target.

        The transition's limit is the largest of the previous target's a_max, ``a_max``,
        |a| now and the limit of a transition still running; the plan is given the
        axis's lag (:attr:`lag`) to keep.  |v_target| < V_REST counts as 0.  A zero target
        has no a_max of its own: pass the a_max of the level being left or 0.0; rest is
        stored with 0.0, so a later start from rest is limited by the new level's a_max only.
        """
        if abs(v_target) < V_REST:
            v_target = 0.0
        if v_target == self.target:
            return
        if not (math.isfinite(v_target) and math.isfinite(a_max) and a_max >= 0.0):
            raise ValueError(f"set_target: found v_target={v_target!r}, a_max={a_max!r}, "
                             "expected finite numbers with a_max >= 0")
        running = self._plan
        lag = self.lag
        a_lim = max(self.target_a_max, a_max)
        jerk = 0.0
        if running is not None:     # an interrupted transition keeps its limit and jerk
            a_lim = max(a_lim, running.a_limit)
            jerk = running.jerk
        plan = plan_transition(self.v, self.a, v_target, a_lim, self._accel_ticks, self._period_s,
                               jerk=jerk, lag=lag)
        self.target = v_target
        self.target_a_max = a_max if v_target != 0.0 else 0.0
        self._p0 = self.p
        self._lag0 = lag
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
            self._lag0 += self.target * (plan.ticks * self._period_s) - plan.dp_end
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
        running = self._plan
        jerk = 0.0
        if running is not None:
            a_lim, jerk = max(a_lim, running.a_limit), running.jerk
        return plan_transition(self.v, self.a, 0.0, a_lim, self._accel_ticks, self._period_s,
                               jerk=jerk, lag=self.lag).max_excursion()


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
