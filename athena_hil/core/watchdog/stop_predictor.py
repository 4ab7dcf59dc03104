"""The stop guarantee: would the stop that follows one tick at the candidate targets end inside?

The watchdog acts one tick after it sees, so the prediction is: take the targets
now, step one tick, then target 0 with the a_max of the level being left.  It is
computed by the smoother's own code (:class:`AxisSmoother` ``copy_from``,
``set_target``, ``step``) on a scratch copy of each axis, so the rules are the
smoother's, in one place.  A stop's extent is checked against every nearby
boundary linearised, and its rest point exactly.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

from athena_hil.core.smoothing import V_REST, AxisSmoother, Smoother, plan_transition
from athena_hil.core.watchdog.boundaries import EPS_MM, Boundaries

# The far-field bound on a stop's reach is the grid maximum times this.
_REACH_SAFETY = 1.25


class StopReach(NamedTuple):
    """How far one tick at any target and the stop after it can take an axis."""
    reach: float        # bound of |displacement| (the axis's unit)
    ticks: int          # the longest such stop, in ticks


def stop_reach(v_top: float, a_top: float, accel_ticks: int, period_s: float) -> StopReach:
    """Bound of |displacement| of one tick at any target then a stop, over |v| <= v_top,
    |a| <= a_top and the lag at either end of the range a plan gives back (the smoother's
    planner on a grid, times a safety factor); and the longest stop in ticks."""
    worst, ticks = 0.0, 0
    grid = [i / 4.0 for i in range(-4, 5)]
    lag_span = 2.0 * v_top * accel_ticks * period_s
    for fv in grid:
        for fa in grid:
            v0, a0 = fv * v_top, fa * a_top
            for target in (-v_top, 0.0, v_top):
                for lag in (None, -lag_span, lag_span):
                    plan = plan_transition(v0, a0, target, a_top, accel_ticks, period_s, lag=lag)
                    dp1, v1, a1 = plan.state_at(period_s)
                    stop = plan_transition(v1, a1, 0.0, a_top, accel_ticks, period_s, jerk=plan.jerk)
                    worst = max(worst, abs(dp1) + stop.max_excursion())
                    ticks = max(ticks, stop.ticks + 1)
    return StopReach(_REACH_SAFETY * worst, ticks)


class StopExtent(NamedTuple):
    """Where a predicted stop takes an axis, relative to its position now."""
    lo: float           # least displacement on the way
    hi: float           # largest displacement on the way
    end: float          # displacement at rest


NO_MOTION = StopExtent(0.0, 0.0, 0.0)


class _PlanSpan(NamedTuple):
    """The absolute positions a stop plan spans."""
    lo: float
    hi: float
    end: float


class _AxisPredictions:
    """One channel's prediction state: the scratch copy the predictions run on, and the
    stops already predicted.

    - ``stop_key`` / ``stop_span``: the last stop plan started on the scratch
      (``AxisSmoother.plan_key``) and the positions it spans: once the real axis runs
      that very plan, its extent is known without running it out;
    - ``cruise_key`` / ``cruise_extent``: (target, the axis's target a_max, the stop's
      a_max, the axis's lag) of the last prediction made while cruising at the target, and
      its extent relative to the axis position, which stays the same tick after tick of
      the cruise (one plan of the smoother saved per cruising axis and tick).
    """

    __slots__ = ("scratch", "stop_key", "stop_span", "cruise_key", "cruise_extent")

    def __init__(self, accel_ticks: int, period_s: float):
        self.scratch = AxisSmoother(0.0, accel_ticks, period_s)
        self.stop_key: tuple | None = None
        self.stop_span = _PlanSpan(0.0, 0.0, 0.0)
        self.cruise_key: tuple[float, float, float, float] | None = None
        self.cruise_extent: StopExtent = NO_MOTION


class StopPredictor:
    """The stop guarantee over the Cartesian channels and q4 (channels 0..3).

    Its only state across ticks is one :class:`_AxisPredictions` per channel (the
    scratch axis and the stops already predicted); ``boundaries`` is read, never changed.
    """

    def __init__(self, boundaries: Boundaries, accel_ticks: int, period_s: float):
        self._b = boundaries
        self._axes = [_AxisPredictions(accel_ticks, period_s) for _ in range(4)]

    def failing(self, smoother: Smoother, T: Sequence[float], a_cmd: Sequence[float],
                a_last: Sequence[float], nearby: Sequence[int]) -> list[int]:
        """Boundaries of ``nearby`` that the stop after one tick at targets T would cross
        (empty: T is safe).  ``a_cmd``: the command's a_max per channel; ``a_last``: the
        a_max a zero target carries (the level being left)."""
        axes = smoother.axes
        b = self._b
        g_all = b.g
        ext_t: list[StopExtent] = [NO_MOTION] * 3         # the stop after one tick at T
        for i in range(3):
            # An axis no nearby boundary depends on (box faces of other axes) needs no prediction.
            if any(g_all[j][i] != 0.0 for j in nearby):
                ext_t[i] = self.extent(i, axes[i], T[i], a_cmd[i] if T[i] != 0.0 else a_last[i])
        failing = []
        d = b.d
        normals = b.n
        for j in nearby:
            n_j = normals[j]
            worst = d[j]
            for i in range(3):
                ni = n_j[i]
                if ni == 0.0:
                    continue
                # Each axis counted as far toward j as its own predicted stop goes, whatever its
                # target: an axis turning away brakes as its plan does, which may be later than
                # its stop now would (a fresh dt toward a target just beyond zero).
                lo, hi, _ = ext_t[i]
                worst += ni * lo if ni > 0.0 else ni * hi        # <= 0
            if worst < min(0.0, d[j]) - EPS_MM:
                failing.append(j)
        box_first, box_end = b.box_first, b.box_end
        if failing or all(box_first <= j < box_end for j in nearby):
            return failing       # box faces are planes: the linear check is exact
        # The rest point, exactly.
        return b.failing_at_rest(axes[0].p + ext_t[0].end, axes[1].p + ext_t[1].end,
                                 axes[2].p + ext_t[2].end, nearby)

    def extent(self, i: int, axis: AxisSmoother, target: float, a_max: float) -> StopExtent:
        """The extent of channel i's stop if ``axis`` takes ``target`` now and the target
        becomes 0 one tick later (with ``a_max``): the smoother's own code on the scratch."""
        if abs(target) < V_REST:
            target = 0.0
            if axis.at_rest:
                return NO_MOTION
        cache = self._axes[i]
        cruise = axis.a == 0.0 and target == axis.v and not axis.in_transition
        if cruise:
            # A cruise keeps its lag, and a stop's length depends on it.
            key = (target, axis.target_a_max, a_max, axis.lag)
            if cache.cruise_key == key:
                return cache.cruise_extent
        s = cache.scratch
        s.copy_from(axis)
        p0 = axis.p
        fresh_at = None            # where a stop plan started on the scratch begins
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
            # The plan's least and largest displacement: a stop that starts while the axis
            # still brakes hard reverses, and both of its legs count.
            dp_end, dp_min, dp_max = s.plan_excursion()
            lo, hi, end = cache.stop_span = _PlanSpan(fresh_at + dp_min, fresh_at + dp_max,
                                                      fresh_at + dp_end)
            cache.stop_key = plan_key
        elif cache.stop_key == plan_key:
            lo, hi, end = cache.stop_span
        else:
            # A stop plan the watchdog did not see start: run it out on the scratch.
            lo = hi = p1
            while not s.at_rest:
                p, _, _ = s.step()
                lo, hi = min(lo, p), max(hi, p)
            end = s.p
            cache.stop_key, cache.stop_span = plan_key, _PlanSpan(lo, hi, end)
        out = StopExtent(min(lo, p0, p1) - p0, max(hi, p0, p1) - p0, end - p0)
        if cruise:
            cache.cruise_key, cache.cruise_extent = key, out
        return out

