"""Online segmented S-curve velocity smoothing (seed Section 3, Eq. 7 and 8).

Each axis follows a stepwise velocity command.  When the target changes (at
an input sample, or at any tick when the watchdog scales speed), the axis plans
a *transition* from its current (v, a) to the new target: a trapezoidal
acceleration profile (ramp a0 -> a_peak, hold a_peak, ramp a_peak -> 0) with
the same jerk magnitude on both ramps, lasting the constant acceleration time
dt (seed Note 1).  The rules, derived in ``docs/smoothing.md``:

* a0 = 0 and enough dv: seed Eq. 7; a0 != 0: seed Eq. 8 (verified, correct as
  printed for a peak of +a_lim; the other sign is the mirror image).
* too little dv for a_lim within dt: no hold, a lower peak, still exactly dt.
* too much dv (|dv| >= a_lim * dt in the mirrored frame, e.g. -10 -> +10):
  the transition is stretched to the shortest whole number of ticks whose
  trapezoid at |a_peak| <= a_lim has a jerk <= STRETCH_JERK_FACTOR * a_lim / dt
  (the jerk of a seed Eq. 7 transition that holds a_lim for half of dt).
* the limit of a transition is a_lim = max(a_max of the previous target,
  a_max of the new target, |a0|): the last term keeps a continuous when a
  transition to a gentler level starts while a steeper one is still running.

Time is integer ticks.  A sample n ticks after the plan start is evaluated
exactly from the plan's polynomial pieces at t = n * t_s (never accumulated
float time).  At the end tick of a transition v is *assigned* the target and a
is set to 0; at rest with a zero target the position is never touched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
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


@dataclass(frozen=True)
class TransitionPlan:
    """A planned transition, relative to its start (t = 0, p = 0).

    Times in seconds, the shape in the axis's units (mm or rad).
    ``pieces``: (t_start, t_end, dp, v, a, jerk) per non-empty piece, with the
    state (dp, v, a) at t_start; within a piece a(t) = a + jerk * tau.
    """
    v_start: float
    a_start: float
    v_target: float
    a_limit: float
    ticks: int               # duration in ticks; the target is reached at this tick
    duration_s: float
    kind: str                # "eq7", "eq8", "no-hold", "stretched", "none"
    peak_a: float            # signed
    jerk: float              # magnitude, the same on both ramps
    t_ramp_up_s: float       # a0 -> peak   (seed t_ru)
    t_const_s: float         # hold at peak (seed t_act)
    t_ramp_down_s: float     # peak -> 0    (seed t_rd)
    pieces: tuple[tuple[float, float, float, float, float, float], ...]
    dp_end: float            # displacement at the end

    @property
    def stretched(self) -> bool:
        return self.kind == "stretched"

    def state_at(self, t: float) -> tuple[float, float, float]:
        """(dp, v, a) at time t in [0, duration_s] (exact, from the pieces)."""
        for t0, t1, dp, v, a, j in self.pieces:
            if t < t1:
                break
        else:
            return self.dp_end, self.v_target, 0.0
        tau = t - t0
        return (dp + tau * (v + tau * (0.5 * a + tau * j / 6.0)),
                v + tau * (a + 0.5 * j * tau), a + j * tau)

    def max_excursion(self) -> float:
        """Largest |dp| reached during the transition (piece ends and velocity zeros)."""
        return _max_excursion(self.pieces, self.dp_end)


def _max_excursion(pieces, dp_end: float) -> float:
    """Largest |dp| over ``pieces`` (a plan's) ending at ``dp_end``: piece ends and velocity zeros."""
    best = abs(dp_end)
    for t0, t1, dp, v, a, j in pieces:
        best = max(best, abs(dp))
        for tau in _quadratic_roots(0.5 * j, a, v):
            if 0.0 < tau < t1 - t0:
                best = max(best, abs(dp + tau * (v + tau * (0.5 * a + tau * j / 6.0))))
    return best


def _quadratic_roots(c2: float, c1: float, c0: float) -> tuple[float, ...]:
    if c2 == 0.0:
        return (-c0 / c1,) if c1 != 0.0 else ()
    disc = c1 * c1 - 4.0 * c2 * c0
    if disc < 0.0:
        return ()
    s = math.sqrt(disc)
    return ((-c1 - s) / (2.0 * c2), (-c1 + s) / (2.0 * c2))


def _shape(a0: float, dv: float, a_lim: float, T: float):
    """Trapezoid in the mirrored frame (dv >= a0 * T / 2, |a0| <= a_lim), duration T.

    Returns (peak, t_up, t_const, t_down, jerk, saturated).  The peak is
    >= max(a0, 0).  Unsaturated (no hold): t_up + t_down = T with
    dv = T (p^2 - a0^2/2) / (2p - a0), solved for p.  Saturated (peak a_lim):
    seed Eq. 8 (Eq. 7 when a0 = 0).
    """
    m = dv / T
    peak = m + math.hypot(m - 0.5 * a0, 0.5 * a0)      # hypot: no underflow of the squares
    if peak < a_lim:
        span = 2.0 * peak - a0          # = jerk * T
        if span <= 0.0:                 # dv = a0 = 0: nothing to do
            return 0.0, 0.0, 0.0, 0.0, 0.0, False
        t_up = (peak - a0) * T / span
        return peak, t_up, 0.0, T - t_up, span / T, False
    denom = a0 * a0 - 2.0 * a0 * a_lim + 2.0 * a_lim * a_lim      # > 0
    t_up = 2.0 * (a0 - a_lim) * (dv - T * a_lim) / denom           # Eq. 8 t_ru
    t_star = 2.0 * a0 * (T * a_lim - dv) / denom                   # Eq. 8 t*
    t_down = t_up + t_star                                         # Eq. 8 t_rd
    t_const = max(0.0, T - t_up - t_down)                          # Eq. 8 t_act (same value)
    jerk = a_lim / t_down
    return a_lim, t_up, t_const, t_down, jerk, True


def plan_transition(v0: float, a0: float, v_target: float, a_lim: float,
                    accel_ticks: int, period_s: float) -> TransitionPlan:
    """Plan the transition from (v0, a0) to v_target with the rules of this module.

    ``accel_ticks`` = dt / t_s.  ``a_lim`` is raised to |a0| if smaller (a
    stays continuous).  Pure: used by the smoother, the stopping helpers and
    the config checks.
    """
    return TransitionPlan(v0, a0, v_target, *_solve(v0, a0, v_target, a_lim, accel_ticks, period_s))


def _solve(v0: float, a0: float, v_target: float, a_lim: float, accel_ticks: int, period_s: float):
    """The plan as a plain tuple (the smoother's hot path skips the dataclass)."""
    abs_a0 = abs(a0)
    if abs_a0 > a_lim:          # max(a_lim, |a0|) without the call
        a_lim = abs_a0
    if not a_lim > 0.0:
        raise ValueError(f"transition {v0} -> {v_target}: acceleration limit {a_lim}, expected > 0")
    dv = v_target - v0
    if dv == 0.0 and a0 == 0.0:
        return a_lim, 0, 0.0, "none", 0.0, 0.0, 0.0, 0.0, 0.0, (), 0.0
    T = dt = accel_ticks * period_s
    ticks = accel_ticks
    s = 1.0 if dv >= 0.5 * a0 * T else -1.0
    if s * dv >= a_lim * T * (1.0 - _FEASIBLE_MARGIN):
        kind = "stretched"
        j_cap = STRETCH_JERK_FACTOR * a_lim / dt
        an, dvn = s * a0, s * dv
        # Eq. 8 solved for T at jerk = j_cap; then verified (and extended) below.
        t_min = dvn / a_lim + (an * an - 2 * an * a_lim + 2 * a_lim * a_lim) / (2 * a_lim * j_cap)
        if not t_min / period_s < MAX_TRANSITION_TICKS:
            # Also the bound of the loop below: each pass adds a tick, and T keeps changing.
            raise ValueError(f"transition {v0} -> {v_target} at a_lim {a_lim}: it would last "
                             f"{t_min:.6g} s, more than {MAX_TRANSITION_TICKS} ticks of {period_s} s")
        ticks = max(accel_ticks + 1, math.ceil(t_min / period_s - 1e-9))
        while True:
            T = ticks * period_s
            s = 1.0 if dv >= 0.5 * a0 * T else -1.0
            if s * dv < a_lim * T * (1.0 - _FEASIBLE_MARGIN):
                shape = _shape(s * a0, s * dv, a_lim, T)
                if shape[4] <= j_cap * (1.0 + 1e-9):
                    break
            ticks += 1
        peak_n, t_up, t_const, t_down, jerk, _ = shape
    else:
        peak_n, t_up, t_const, t_down, jerk, saturated = _shape(s * a0, s * dv, a_lim, T)
        kind = ("eq8" if a0 != 0.0 else "eq7") if saturated else "no-hold"
    peak = s * peak_n

    pieces = []
    t, dp, v, a = 0.0, 0.0, v0, a0
    for dur, a_end in ((t_up, peak), (t_const, peak), (t_down, 0.0)):
        if dur <= 0.0:
            continue
        j = (a_end - a) / dur
        pieces.append((t, t + dur, dp, v, a, j))
        dp += dur * (v + dur * (0.5 * a + dur * j / 6.0))
        v += dur * (a + 0.5 * j * dur)
        a = a_end
        t += dur
    if not pieces:      # only for differences at the edge of float range: nothing to move
        return a_lim, 0, 0.0, "none", 0.0, 0.0, 0.0, 0.0, 0.0, (), 0.0
    return a_lim, ticks, T, kind, peak, jerk, t_up, t_const, t_down, tuple(pieces), dp


class AxisSmoother:
    """One axis: position p, velocity v, acceleration a at the current tick, and its plan.

    :meth:`set_target` may be called at any tick; :meth:`step` then advances
    exactly one tick t_s and returns the new (p, v, a).  A target reached at
    tick k is held (constant v, exact p = p_k + v * n * t_s) until the next change.
    """

    __slots__ = ("p", "v", "a", "target", "target_a_max", "_accel_ticks", "_period_s",
                 "_n", "_p0", "_ticks", "_pieces", "_piece", "_t_switch", "_cur", "_dp_end",
                 "_raw", "_plan_start", "_plan_obj")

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
        self._n = 0            # ticks since the start of the current plan or cruise
        self._p0 = self.p      # position at that start
        self._ticks = 0        # length of the running plan in ticks; 0 = no plan
        self._raw = None
        self._plan_obj = None

    @property
    def plan(self) -> TransitionPlan | None:
        """The running transition (None when cruising or at rest)."""
        if not self._ticks:
            return None
        if self._plan_obj is None:
            self._plan_obj = TransitionPlan(*self._plan_start, *self._raw)
        return self._plan_obj

    @property
    def in_transition(self) -> bool:
        """True while a plan runs (False when cruising or at rest): :attr:`plan` without building it."""
        return self._ticks != 0

    @property
    def plan_key(self) -> tuple | None:
        """Equal for two axes running the same plan (the same start state, target and limit),
        None when no plan runs: :attr:`plan`'s equality without building the plan."""
        return (self._plan_start, self._raw) if self._ticks else None

    def plan_excursion(self) -> tuple[float, float]:
        """(dp_end, largest |dp|) of the running plan relative to its start, as
        ``plan.dp_end`` and ``plan.max_excursion()`` (no plan: (0.0, 0.0))."""
        if not self._ticks:
            return 0.0, 0.0
        return self._dp_end, _max_excursion(self._pieces, self._dp_end)

    def copy_from(self, other: "AxisSmoother") -> None:
        """Take over ``other``'s whole state and running plan (the watchdog's scratch copies).

        The plan's own slots are copied only while ``other`` runs one: without a plan they
        are never read, and set_target sets them all when it starts one.
        """
        self.p, self.v, self.a = other.p, other.v, other.a
        self.target, self.target_a_max = other.target, other.target_a_max
        self._accel_ticks, self._period_s = other._accel_ticks, other._period_s
        self._n, self._p0, self._ticks = other._n, other._p0, other._ticks
        self._raw, self._plan_obj = other._raw, other._plan_obj
        if other._ticks:
            self._plan_start, self._pieces, self._piece = other._plan_start, other._pieces, other._piece
            self._cur, self._t_switch, self._dp_end = other._cur, other._t_switch, other._dp_end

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
        v, a = self.v, self.a
        raw = _solve(v, a, v_target, max(self.target_a_max, a_max), self._accel_ticks, self._period_s)
        self.target = v_target
        self.target_a_max = a_max if v_target != 0.0 else 0.0
        self._p0 = self.p
        self._n = 0
        self._plan_obj = None
        ticks = raw[1]
        self._ticks = ticks
        if not ticks:             # already there with a = 0
            self.v = v_target
            self.a = 0.0
            return
        self._raw = raw
        self._plan_start = (v, a, v_target)
        pieces = raw[9]
        self._pieces = pieces
        self._piece = 0
        self._cur = pieces[0][:1] + pieces[0][2:]      # (t_start, dp, v, a, jerk)
        self._t_switch = pieces[0][1] if len(pieces) > 1 else math.inf
        self._dp_end = raw[10]

    def step(self) -> tuple[float, float, float]:
        """Advance one tick; return (p, v, a) at the new tick."""
        if self._ticks:
            n = self._n + 1
            if n < self._ticks:
                self._n = n
                t = n * self._period_s
                if t >= self._t_switch:
                    self._next_piece(t)
                t0, dp, v, a, j = self._cur
                tau = t - t0
                self.a = a_new = a + j * tau
                self.v = v_new = v + tau * (a + 0.5 * j * tau)
                self.p = p = self._p0 + dp + tau * (v + tau * (0.5 * a + tau * j * (1.0 / 6.0)))
                return p, v_new, a_new
            # End of the transition: the target exactly, a = 0, exact end position.
            self.p = p = self._p0 + self._dp_end
            self.v = v = self.target
            self.a = 0.0
            self._ticks = 0
            self._plan_obj = None
            self._p0 = p
            self._n = 0
            return p, v, 0.0
        v = self.v
        if v == 0.0:
            return self.p, 0.0, 0.0              # rest: position untouched, bit for bit
        n = self._n + 1
        self._n = n
        self.p = p = self._p0 + v * (n * self._period_s)
        return p, v, 0.0

    def _next_piece(self, t: float) -> None:
        pieces = self._pieces
        i = self._piece
        last = len(pieces) - 1
        while i < last and t >= pieces[i][1]:
            i += 1
        self._piece = i
        self._cur = pieces[i][:1] + pieces[i][2:]
        self._t_switch = pieces[i][1] if i < last else math.inf

    @property
    def at_rest(self) -> bool:
        return self.v == 0.0 and self.a == 0.0 and not self._ticks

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
    without touching any state; a target set on any channel (through
    :meth:`set_targets`, :meth:`set_axis_target` or an axis directly) moves it again.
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
        self._all = self.axes + ((self.q4,) if q4_channel else ())
        self._out = self.state()
        self._idle = True

    def set_targets(self, commands) -> None:
        """Set the targets from a MappedCommand, or a sequence of objects with ``v``
        and ``a_max`` (x, y, z[, twist]), or of (v, a_max) pairs.  The twist entry
        is used only with the q4 channel."""
        axes = getattr(commands, "axes", commands)
        for smoother, cmd in zip(self._all, axes):
            v = cmd[0] if isinstance(cmd, tuple) else cmd.v
            # The target an axis already has needs no call: set_target would return at once
            # (a stored target is 0.0 or at least V_REST, so a rest command matches only 0.0).
            # NaN compares unequal to everything, so it always reaches set_target's check.
            t = smoother.target
            if v != t and not (abs(v) < V_REST and t == 0.0):
                smoother.set_target(v, cmd[1] if isinstance(cmd, tuple) else cmd.a_max)
                # Only a new target ends idling: at rest with the same targets, step keeps
                # returning the output it has (the loop sets targets every tick).
                self._idle = False

    def set_axis_target(self, index: int, v_target: float, a_max: float) -> None:
        """Set one channel's target: 0, 1, 2 = x, y, z; 3 = q4 (with the q4 channel only)."""
        self._all[index].set_target(v_target, a_max)
        self._idle = False

    def step(self) -> SmootherOutput:
        """Advance all channels one tick; return the state at the new tick."""
        x, y, z = self.axes
        if self._idle and not (x._ticks or y._ticks or z._ticks or self.q4._ticks):
            return self._out
        # An axis at rest (no plan, v = 0) steps to itself: its step is not called.
        px, vx, ax = x.step() if x._ticks or x.v != 0.0 else (x.p, 0.0, 0.0)
        py, vy, ay = y.step() if y._ticks or y.v != 0.0 else (y.p, 0.0, 0.0)
        pz, vz, az = z.step() if z._ticks or z.v != 0.0 else (z.p, 0.0, 0.0)
        if self.q4_channel:
            q4 = self.q4
            p4, v4, a4 = q4.step()
            moving = q4._ticks or v4 != 0.0
        else:
            p4, v4, a4 = self.q4.p, 0.0, 0.0
            moving = False
        # tuple.__new__ skips the NamedTuple's keyword handling: half the cost per tick.
        self._out = out = _new_tuple(SmootherOutput, (px, py, pz, vx, vy, vz, ax, ay, az, p4, v4, a4))
        self._idle = not (moving or x._ticks or y._ticks or z._ticks
                          or vx != 0.0 or vy != 0.0 or vz != 0.0)
        return out

    def state(self) -> SmootherOutput:
        """The state at the current tick (without stepping)."""
        x, y, z = self.axes
        q = self.q4
        return SmootherOutput(x.p, y.p, z.p, x.v, y.v, z.v, x.a, y.a, z.a, q.p, q.v, q.a)

    @property
    def at_rest(self) -> bool:
        return all(s.at_rest for s in self._all)


_new_tuple = tuple.__new__
