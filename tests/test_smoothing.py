"""The online S-curve generator: the paper's Eq. 7/8, feasibility rules, continuity, limits, timing, drift."""

from __future__ import annotations

import itertools
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from athena_hil.config import load_config
from athena_hil.core.smoothing import (
    SETTLE_JERK_FACTOR,
    STRETCH_JERK_FACTOR,
    AxisSmoother,
    AxisState,
    PlanExcursion,
    PlanKind,
    PlanPiece,
    PlanState,
    Smoother,
    SmootherOutput,
    TransitionPlan,
    max_speed_to_stop_within,
    plan_transition,
    stopping_distance,
)

T_S = 0.01
N_DT = 25
DT = N_DT * T_S
EPS = 1e-9


# --------------------------------------------------------------------- the paper's formulas
def eq7(dv, a_max, dt):
    """The paper's Eq. 7 as printed."""
    t_act = (2 * dv - dt * a_max) / a_max
    return (dt - t_act) / 2, t_act, (dt - t_act) / 2


def eq8(dv, a0, a_max, dt):
    """The paper's Eq. 8 as printed: (t_ru, t_act, t_rd)."""
    den = a0 ** 2 - 2 * a0 * a_max + 2 * a_max ** 2
    t_ru = 2 * (a0 - a_max) * (dv - dt * a_max) / den
    t_act = (dt * (a0 ** 2 - 2 * a_max ** 2) - 2 * dv * (a0 - 2 * a_max)) / den
    t_star = 2 * a0 * (dt * a_max - dv) / den
    return t_ru, t_act, t_ru + t_star


@pytest.mark.parametrize("dv, a_max", [(5, 30), (10, 60), (7, 30), (4, 30), (-5, 30), (-12, 60)])
def test_eq7_time_parameters(dv, a_max):
    plan = plan_transition(1.0, 0.0, 1.0 + dv, a_max, N_DT, T_S)
    assert plan.kind == "eq7"
    assert plan.ticks == N_DT
    expected = eq7(abs(dv), a_max, DT)
    assert (plan.t_ramp_up_s, plan.t_const_s, plan.t_ramp_down_s) == pytest.approx(expected, abs=1e-12)
    assert plan.peak_a == math.copysign(a_max, dv)
    assert plan.jerk == pytest.approx(a_max / expected[0])


@pytest.mark.parametrize("v0, a0, v1, a_max", [
    (1.75, 30.0, 7.0, 30.0),        # accelerating toward a higher target, a0 at the old hold
    (1.0, 10.0, 12.0, 60.0),
    (-1.0, -20.0, -12.0, 60.0),     # mirrored: negative dv, negative a0
    (9.0, -10.0, -2.0, 60.0),       # braking, then a target beyond zero
])
def test_eq8_time_parameters(v0, a0, v1, a_max):
    plan = plan_transition(v0, a0, v1, a_max, N_DT, T_S)
    assert plan.kind == "eq8"
    s = math.copysign(1.0, plan.peak_a)
    # Eq. 8 is printed for a peak of +a_max: apply it in the mirrored frame.
    t_ru, t_act, t_rd = eq8(s * (v1 - v0), s * a0, a_max, DT)
    assert min(t_ru, t_act, t_rd) >= 0
    assert (plan.t_ramp_up_s, plan.t_const_s, plan.t_ramp_down_s) == pytest.approx((t_ru, t_act, t_rd), abs=1e-12)
    # Same jerk magnitude on both ramps (what Eq. 8 implies).
    assert abs(plan.peak_a - a0) == pytest.approx(plan.jerk * plan.t_ramp_up_s, abs=1e-9)
    assert a_max == pytest.approx(plan.jerk * plan.t_ramp_down_s)


@pytest.mark.parametrize("v0, a0, v1, a_max", [
    (2.0, -15.0, 10.0, 60.0),       # braking, then a target above: reverses the change
    (3.0, 25.0, -6.0, 60.0),        # accelerating, then a target below
    (8.99, 54.7, 9.992, 60.0),      # the watchdog's rescale just below the running target
])
def test_a_change_that_would_turn_v_around_settles_first(v0, a0, v1, a_max):
    """One trapezoid over dt from these states would carry v past the target and back (or the
    other way first): the plan ramps a0 to 0 at the settle's jerk, at least
    SETTLE_JERK_FACTOR * a_lim / dt, and then goes on from that steady velocity; where the
    ramp alone reaches the target, it is only the ramp.  v never leaves [v0's overshoot,
    v1]: it passes neither the target nor the settle's end."""
    plan = plan_transition(v0, a0, v1, a_max, N_DT, T_S)
    assert plan.kind is PlanKind.SETTLED
    first = plan.pieces[0]
    assert first.a == a0 and first.jerk * a0 < 0.0
    assert abs(first.jerk) >= SETTLE_JERK_FACTOR * a_max / DT * (1 - 1e-12) or \
        first.t_end_s == pytest.approx(2 * abs(v1 - v0) / abs(a0))     # the ramp alone
    assert plan.settle_s == pytest.approx(first.t_end_s)
    settled_v = first.state_after(first.t_end_s).v
    vs = [plan.state_at(k * T_S).v for k in range(plan.ticks + 1)]
    lo, hi = min(v0, v1, settled_v), max(v0, v1, settled_v)
    assert all(lo - 1e-12 <= v <= hi + 1e-12 for v in vs)
    assert plan.state_at(plan.duration_s) == PlanState(plan.dp_end, v1, 0.0)


def test_the_rescale_that_overshot_reaches_its_target_by_the_ramp():
    """At v = 8.99, a = 54.7 (a reversal toward 10) the watchdog asks for 9.992: one trapezoid
    over dt would go on up to 12.7 mm/s.  a is ramped out and v arrives at 9.992 exactly,
    never above."""
    plan = plan_transition(8.99, 54.7, 9.992, 60.0, N_DT, T_S)
    assert len([p for p in plan.pieces if p.jerk != 0.0]) == 1
    assert max(plan.state_at(k * T_S).v for k in range(plan.ticks + 1)) == pytest.approx(9.992)
    ramped_at_4 = 8.99 + 54.7 ** 2 / (2 * 960.0)     # ramped out at 4 a_lim / dt: past 10
    assert ramped_at_4 > 10.0


def test_eq8_reduces_to_eq7_at_zero_a0():
    assert eq8(5.0, 0.0, 30.0, DT) == pytest.approx(eq7(5.0, 30.0, DT))


def test_eq8_derivation_reaches_dv_in_dt():
    """Independent check of the printed Eq. 8: integrate its trapezoid and get dv back."""
    for dv, a0, am in [(8.0, 20.0, 60.0), (10.0, -30.0, 60.0), (6.0, 30.0, 30.0)]:
        t_ru, t_act, t_rd = eq8(dv, a0, am, DT)
        area = (a0 + am) / 2 * t_ru + am * t_act + am / 2 * t_rd
        assert area == pytest.approx(dv, abs=1e-12)
        assert t_ru + t_act + t_rd == pytest.approx(DT, abs=1e-12)


# --------------------------------------------------------------------- invariant harness
def run(axis_events, total_ticks, accel_ticks=N_DT, period=T_S, p0=0.0):
    """Drive one AxisSmoother; ``axis_events`` maps tick -> (v_target, a_max).

    Returns the samples (p, v, a) for ticks 0..total_ticks and the plans with their start tick.
    """
    ax = AxisSmoother(p0, accel_ticks, period)
    samples = [(ax.p, ax.v, ax.a)]
    plans = []
    for k in range(total_ticks):
        if k in axis_events:
            before = ax.target
            ax.set_target(*axis_events[k])
            if ax.target != before:
                plans.append((k, ax.plan))      # None: the target needed no transition
        samples.append(ax.step())
    return samples, plans


def check_invariants(samples, plans, period=T_S):
    """Every invariant of the smoother over one run: limits, continuity, exact arrival, rest."""
    active = [None] * len(samples)
    for idx, (k0, plan) in enumerate(plans):
        if plan is None:
            continue
        end = plans[idx + 1][0] if idx + 1 < len(plans) else None
        last = k0 + plan.ticks
        for k in range(k0 + 1, min(last, end) + 1 if end is not None else last + 1):
            if k < len(active):
                active[k] = (k0, plan)
        # Reached exactly at plan.ticks after the sample, unless replanned first.
        if (end is None or end >= last) and last < len(samples):
            assert samples[last][1] == plan.v_target
            assert samples[last][2] == 0.0
    for k in range(1, len(samples)):
        (p0, v0, a0), (p1, v1, a1) = samples[k - 1], samples[k]
        cur = active[k]
        if cur is None:
            assert a1 == 0.0 and a0 == 0.0 and v1 == v0
            if v1 == 0.0:
                assert p1 == p0                     # bit for bit at rest
            continue
        plan = cur[1]
        a_lim = plan.a_limit
        assert abs(a1) <= a_lim * (1 + EPS) + EPS
        assert abs(v1 - v0) <= a_lim * period * (1 + EPS) + EPS
        assert abs(a1 - a0) <= plan.jerk * period * (1 + 1e-7) + 1e-9
        # Position: increments agree with the trapezoid of v to the cubic's error bound.
        assert abs((p1 - p0) - 0.5 * (v0 + v1) * period) <= plan.jerk * period ** 3 / 12 + 1e-9


@pytest.mark.parametrize("events", [
    {10: (5.0, 30.0), 70: (0.0, 30.0)},                     # Table 1 x
    {0: (5.0, 30.0), 10: (10.0, 60.0), 50: (0.0, 60.0)},     # Table 1 z (stage 7 mid-transition)
    {0: (10.0, 60.0), 40: (-10.0, 60.0), 90: (0.0, 60.0)},   # reversal: stretched
    {0: (-5.0, 30.0), 13: (5.0, 30.0), 27: (0.0, 30.0)},     # reversal mid-transition
    {0: (10.0, 60.0), 12: (5.0, 30.0), 17: (0.0, 30.0)},     # gentler level while steeper runs
])
def test_invariants_on_named_sequences(events):
    samples, plans = run(events, 200)
    check_invariants(samples, plans)
    assert samples[-1][1] == 0.0 and samples[-1][2] == 0.0


def test_target_reached_exactly_dt_after_input_sample():
    samples, plans = run({10: (5.0, 30.0)}, 60)
    assert [k for k, (p, v, a) in enumerate(samples) if v == 5.0][0] == 10 + N_DT
    assert all(v != 5.0 for p, v, a in samples[:10 + N_DT])
    assert samples[10 + N_DT][2] == 0.0


def test_too_little_dv_no_hold_lower_peak_still_dt():
    # Table 1 stage 7: 0 -> 5 started 0.1 s earlier (a = 30 in its hold), then 10.
    ax = AxisSmoother(0.0, N_DT, T_S)
    ax.set_target(5.0, 30.0)
    for _ in range(10):
        ax.step()
    assert ax.a == pytest.approx(30.0)
    ax.set_target(10.0, 60.0)
    plan = ax.plan
    assert plan.kind == "no-hold" and plan.t_const_s == 0.0
    assert plan.ticks == N_DT
    assert 30.0 < plan.peak_a < 60.0
    assert plan.a_limit == 60.0                     # the larger of the two levels' a_max
    for _ in range(N_DT):
        ax.step()
    assert (ax.v, ax.a) == (10.0, 0.0)


def test_triangle_peak_from_rest():
    plan = plan_transition(5.0, 0.0, 10.0, 60.0, N_DT, T_S)
    assert plan.kind == "no-hold"
    assert plan.peak_a == pytest.approx(2 * 5.0 / DT)       # area of a triangle over dt
    assert plan.t_ramp_up_s == pytest.approx(DT / 2)


def _eq7_jerk(dv, a_max, T):
    t_act = 2 * dv / a_max - T
    t_r = (T - t_act) / 2
    return math.inf if t_r <= 0 else a_max / t_r


@pytest.mark.parametrize("v0, v1, a_max", [(-10.0, 10.0, 60.0), (5.0, -5.0, 30.0), (10.0, -5.0, 60.0),
                                           (0.0, 20.0, 60.0)])
def test_too_much_dv_is_the_quickest_trapezoid_at_the_jerk_cap(v0, v1, a_max):
    """|dv| >= a_max * dt: ramps at the jerk cap STRETCH_JERK_FACTOR * a_max / dt to a_max,
    the hold that makes dv, ramps back: T = |dv| / a_max + a_max / cap, then held at the
    target to the next whole tick, where v is the target."""
    plan = plan_transition(v0, 0.0, v1, a_max, N_DT, T_S)
    assert plan.kind == "stretched"
    cap = STRETCH_JERK_FACTOR * a_max / DT
    dv = abs(v1 - v0)
    T = dv / a_max + a_max / cap
    assert plan.jerk == pytest.approx(cap) and abs(plan.peak_a) == a_max
    assert (plan.t_ramp_up_s, plan.t_ramp_down_s) == pytest.approx((a_max / cap, a_max / cap))
    assert plan.t_ramp_up_s + plan.t_const_s + plan.t_ramp_down_s == pytest.approx(T)
    assert plan.ticks == math.ceil(T / T_S - 1e-9) and plan.ticks * T_S >= T
    assert plan.state_at(T)[1:] == pytest.approx((v1, 0.0)) == plan.state_at(plan.duration_s)[1:]
    samples, plans = run({0: (v0, a_max), 40: (v1, a_max)}, 40 + plan.ticks + 5)
    check_invariants(samples, plans)
    assert samples[40 + plan.ticks][1] == v1
    assert samples[40 + plan.ticks - 1][1] != v1


def test_target_change_at_an_arbitrary_tick():
    samples, plans = run({3: (5.0, 30.0), 7: (2.5, 30.0), 8: (4.0, 30.0), 29: (0.0, 30.0)}, 120)
    check_invariants(samples, plans)
    assert [k for k, p in plans if p is not None] == [3, 7, 8, 29]


def test_same_target_does_not_replan():
    ax = AxisSmoother(0.0, N_DT, T_S)
    ax.set_target(5.0, 30.0)
    plan = ax.plan
    ax.step()
    ax.set_target(5.0, 30.0)
    assert ax.plan is plan


def test_bad_target_is_refused():
    ax = AxisSmoother(0.0, N_DT, T_S)
    for v, a in ((math.nan, 30.0), (5.0, math.inf), (5.0, -1.0)):
        with pytest.raises(ValueError, match="set_target"):
            ax.set_target(v, a)
    assert ax.at_rest and ax.target == 0.0


# --------------------------------------------------------------------- random sequences
LEVELS = [(0.0, 0.0), (5.0, 30.0), (-5.0, 30.0), (10.0, 60.0), (-10.0, 60.0)]
target = st.one_of(
    st.sampled_from(LEVELS),
    # Watchdog-style scaled targets at any tick.
    st.tuples(st.sampled_from(LEVELS[1:]), st.floats(0.0, 1.0)).map(lambda t: (t[0][0] * t[1], t[0][1])),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 40), target), min_size=1, max_size=12),
       st.sampled_from([(N_DT, T_S), (250, 0.001), (3, 0.05)]))
def test_random_command_sequences_keep_all_invariants(changes, timing):
    accel_ticks, period = timing
    scale = round(T_S / period) if period < T_S else 1
    events, k = {}, 0
    for gap, tgt in changes:
        k += gap * scale
        events[k] = tgt
    events[k + 1] = (0.0, 60.0)
    samples, plans = run(events, k + 3 * accel_ticks + 10, accel_ticks, period)
    check_invariants(samples, plans, period)
    assert all(abs(a) <= 60.0 * (1 + EPS) for _, _, a in samples)
    assert samples[-1][1:] == (0.0, 0.0)


# --------------------------------------------------------------------- drift and integration
def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def test_no_drift_over_ten_minutes_of_rest():
    cfg = load_config()
    sm = Smoother(cfg.timing, (200.0, 150.0, -100.0), q4_channel=True)
    start = [_bits(c) for c in sm.state()]
    for _ in range(60_000):          # 10 minutes at 100 Hz
        out = sm.step()
    assert [_bits(c) for c in out] == start
    assert sm.at_rest


def test_no_drift_at_rest_after_motion():
    ax = AxisSmoother(123.456, N_DT, T_S)
    ax.set_target(10.0, 60.0)
    for _ in range(37):
        ax.step()
    ax.set_target(-5.0, 30.0)
    for _ in range(13):
        ax.step()
    ax.set_target(0.0, 30.0)
    while not ax.at_rest:
        ax.step()
    p = _bits(ax.p)
    for _ in range(60_000):
        assert ax.step()[1] == 0.0
    assert _bits(ax.p) == p


def test_cumulative_trapezoid_agrees_with_exact_position():
    """The paper integrates v with cumtrapz at t_s; the exact pieces differ by at most
    sum(jerk * t_s^3 / 12) over the ramp ticks (the trapezoid rule's error on a cubic)."""
    events = {10: (5.0, 30.0), 70: (0.0, 30.0), 100: (-10.0, 60.0), 110: (10.0, 60.0), 190: (0.0, 60.0)}
    samples, plans = run(events, 300)
    trapz = 0.0
    bound = 0.0
    worst = 0.0
    jmax = max(p.jerk for _, p in plans if p is not None)
    for k in range(1, len(samples)):
        trapz += 0.5 * (samples[k - 1][1] + samples[k][1]) * T_S
        bound += jmax * T_S ** 3 / 12
        worst = max(worst, abs(trapz - samples[k][0]))
    assert worst <= bound
    assert worst < 1e-3                 # mm: the stated tolerance


# --------------------------------------------------------------------- stopping helpers
@pytest.mark.parametrize("v, a, a_lim", [(10.0, 0.0, 60.0), (5.0, 30.0, 30.0), (4.0, -20.0, 60.0),
                                         (-7.0, 10.0, 60.0), (1.0, -55.0, 60.0)])
def test_stopping_distance_matches_the_executed_stop(v, a, a_lim):
    # Build the state (v, a) by running a smoother, then stop it and measure.
    ax = AxisSmoother(0.0, N_DT, T_S)
    ax.v, ax.a, ax.target, ax.target_a_max = v, a, v, a_lim     # a state mid-transition
    predicted = ax.stopping_distance()
    # The axis's stop keeps its lag (here 0: quicker than the plain stop where it may be).
    assert predicted == plan_transition(v, a, 0.0, a_lim, N_DT, T_S, lag=0.0).max_excursion()
    assert predicted <= stopping_distance(v, a, a_lim, N_DT, T_S) + 1e-12
    p0 = ax.p
    ax.set_target(0.0, 0.0)
    reach = 0.0
    while not ax.at_rest:
        reach = max(reach, abs(ax.step()[0] - p0))
    assert reach <= predicted + 1e-12
    assert reach == pytest.approx(predicted, abs=a_lim * T_S ** 2)   # sampled vs continuous maximum


def test_max_speed_to_stop_within_is_the_inverse():
    for d in (0.1, 0.5, 1.0):
        v = max_speed_to_stop_within(d, 60.0, N_DT, T_S)
        assert stopping_distance(v, 0.0, 60.0, N_DT, T_S) == pytest.approx(d)
    v = max_speed_to_stop_within(100.0, 60.0, N_DT, T_S)      # capped below the stretch boundary
    assert v < 60.0 * DT
    assert plan_transition(v, 0.0, 0.0, 60.0, N_DT, T_S).ticks == N_DT
    assert max_speed_to_stop_within(0.0, 60.0, N_DT, T_S) == 0.0


# --------------------------------------------------------------------- the 3+1 axis smoother
def test_smoother_axes_and_q4_channel():
    cfg = load_config()
    sm = Smoother(cfg.timing, (1.0, 2.0, 3.0, 0.5), q4_channel=True)
    sm.set_targets([(5.0, 30.0), (0.0, 0.0), (-10.0, 60.0), (0.2, 1.2)])
    for _ in range(cfg.timing.ticks_per_accel):
        out = sm.step()
    assert (out.vx_mm_s, out.vy_mm_s, out.vz_mm_s, out.dq4_rad_s) == (5.0, 0.0, -10.0, 0.2)
    assert out.y_mm == 2.0
    assert out.x_mm == pytest.approx(1.0 + 5.0 * cfg.timing.accel_time_s / 2)
    no_q4 = Smoother(cfg.timing, (1.0, 2.0, 3.0), q4_channel=False)
    no_q4.set_targets([(5.0, 30.0), (0.0, 0.0), (0.0, 0.0), (0.2, 1.2)])
    out = no_q4.step()
    assert (out.q4_rad, out.dq4_rad_s, out.ddq4_rad_s2) == (0.0, 0.0, 0.0)
    assert out.ax_mm_s2 > 0.0


def test_smoother_wakes_up_for_a_target_set_on_an_axis_directly():
    cfg = load_config()
    sm = Smoother(cfg.timing, (0.0, 0.0, 0.0), q4_channel=False)
    rest = sm.step()
    assert sm.step() is rest                      # idle: the same output, nothing recomputed
    sm.axes[1].set_target(5.0, 30.0)
    assert sm.step().vy_mm_s > 0.0


# --------------------------------------------------------------------- copies and plan identity
@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 40), st.floats(-12.0, 12.0)), min_size=1, max_size=6),
       st.integers(0, 30))
def test_copy_from_continues_exactly_like_the_original(changes, extra_ticks):
    """A scratch copy taken at any tick (mid-plan, cruising or at rest) steps bit for bit like
    the original, and its plan key and excursion are the original's."""
    ax = AxisSmoother(3.0, N_DT, T_S)
    for ticks, v in changes:
        ax.set_target(v, 30.0)
        for _ in range(ticks):
            ax.step()
    for _ in range(extra_ticks):
        ax.step()
    copy = AxisSmoother(-50.0, N_DT, T_S)
    copy.copy_from(ax)
    if ax.in_transition:      # every slot, so a slot added later cannot be left out silently
        for name in AxisSmoother.__slots__:
            assert getattr(copy, name) == getattr(ax, name), name
    assert copy.plan_key == ax.plan_key
    assert copy.plan_excursion() == ax.plan_excursion()
    for _ in range(N_DT * 3):
        assert copy.step() == ax.step()
    copy.set_target(-4.0, 60.0)
    ax.set_target(-4.0, 60.0)
    assert [copy.step() for _ in range(40)] == [ax.step() for _ in range(40)]


def test_plan_key_and_excursion_agree_with_the_plan():
    ax = AxisSmoother(0.0, N_DT, T_S)
    assert (ax.plan_key, ax.in_transition, ax.plan_excursion()) == (None, False, (0.0, 0.0, 0.0))
    ax.set_target(5.0, 30.0)
    ax.step()
    plan = ax.plan
    assert ax.in_transition
    assert ax.plan_excursion() == (plan.dp_end, *plan.dp_range())
    assert ax.plan_excursion().max_abs_dp == plan.max_excursion()
    twin = AxisSmoother(0.0, N_DT, T_S)
    twin.set_target(5.0, 30.0)
    assert twin.plan_key == ax.plan_key and twin.plan == plan       # same plan, planned apart
    twin_other = AxisSmoother(0.0, N_DT, T_S)
    twin_other.set_target(5.0, 60.0)
    assert twin_other.plan_key != ax.plan_key and twin_other.plan != plan
    for _ in range(N_DT):
        ax.step()
    assert (ax.plan_key, ax.in_transition) == (None, False)       # cruising at the target


@pytest.mark.parametrize("v_target", [1e300, -1e300, 1e12])
def test_a_transition_too_long_to_plan_is_refused(v_target):
    """A finite but absurd velocity change is refused, not planned for ever; the limit is
    MAX_TRANSITION_TICKS, far beyond any stretched level change of a real config."""
    from athena_hil.core.smoothing import MAX_TRANSITION_TICKS
    with pytest.raises(ValueError, match="would last .* more than"):
        plan_transition(0.0, 0.0, v_target, 30.0, N_DT, T_S)
    ax = AxisSmoother(0.0, N_DT, T_S)
    with pytest.raises(ValueError, match="would last"):
        ax.set_target(v_target, 30.0)
    assert (ax.target, ax.v, ax.at_rest) == (0.0, 0.0, True)      # nothing changed
    # a large change well inside the limit (500 s) is still planned, stretched
    plan = plan_transition(0.0, 0.0, 15000.0, 30.0, N_DT, T_S)
    assert plan.stretched and 15000.0 / 30.0 / T_S <= plan.ticks < MAX_TRANSITION_TICKS


# --------------------------------------------------------------------- the records
@pytest.mark.parametrize("v0, a0, v1, a_max, kind", [
    (1.0, 0.0, 6.0, 30.0, PlanKind.EQ7), (1.75, 30.0, 7.0, 30.0, PlanKind.EQ8),
    (5.0, 0.0, 10.0, 60.0, PlanKind.NO_HOLD), (-10.0, 0.0, 10.0, 60.0, PlanKind.STRETCHED),
    (5.0, 0.0, 5.0, 30.0, PlanKind.NONE),
])
def test_a_plan_is_a_record_of_named_pieces(v0, a0, v1, a_max, kind):
    """The plan, its kind, its pieces and its states are named records; the pieces chain
    (each starts where the one before ends) and end at the plan's end."""
    plan = plan_transition(v0, a0, v1, a_max, N_DT, T_S)
    assert isinstance(plan, TransitionPlan) and plan.kind is kind and plan.kind == kind.value
    assert plan.stretched == (kind is PlanKind.STRETCHED)
    assert all(type(piece) is PlanPiece for piece in plan.pieces)
    if kind is PlanKind.NONE:
        assert (plan.ticks, plan.pieces, plan.dp_end) == (0, (), 0.0)
        return
    assert plan.pieces[0].t_start_s == 0.0 and (plan.pieces[0].v, plan.pieces[0].a) == (v0, a0)
    for before, after in itertools.pairwise(plan.pieces):
        end = before.state_after(before.t_end_s - before.t_start_s)
        assert after.t_start_s == before.t_end_s
        assert (after.dp, after.v, after.a) == pytest.approx(tuple(end), abs=1e-12)
    state = plan.state_at(plan.duration_s / 2)
    assert type(state) is PlanState
    dp, v, a = state
    assert (dp, v, a) == (state.dp, state.v, state.a)
    assert plan.state_at(plan.duration_s) == PlanState(plan.dp_end, v1, 0.0)
    assert plan.duration_s == plan.ticks * T_S


def test_an_axis_steps_to_named_states_and_keys_its_plan_by_the_plan():
    ax = AxisSmoother(1.0, N_DT, T_S)
    assert ax.step() == AxisState(1.0, 0.0, 0.0)
    ax.set_target(5.0, 30.0)
    state = ax.step()
    assert type(state) is AxisState and state == (ax.p, ax.v, ax.a)
    assert ax.plan_key == ax.plan == plan_transition(0.0, 0.0, 5.0, 30.0, N_DT, T_S)
    assert type(ax.plan_excursion()) is PlanExcursion
    assert ax.plan_excursion().dp_end == ax.plan.dp_end


def test_the_smoother_output_is_the_channels_state():
    cfg = load_config()
    sm = Smoother(cfg.timing, (1.0, 2.0, 3.0, 0.5), q4_channel=True)
    sm.set_axis_target(2, -5.0, 30.0)
    sm.set_axis_target(3, 0.2, 1.2)
    for _ in range(7):
        out = sm.step()
    assert type(out) is SmootherOutput and out == sm.state()
    z, q4 = sm.axes[2], sm.q4
    assert (out.z_mm, out.vz_mm_s, out.az_mm_s2) == (z.p, z.v, z.a)
    assert (out.q4_rad, out.dq4_rad_s, out.ddq4_rad_s2) == (q4.p, q4.v, q4.a)
    assert (out.x_mm, out.vx_mm_s, out.ax_mm_s2) == (1.0, 0.0, 0.0)


# --------------------------------------------------------------------- the lag
def _lag_left(plan, lag):
    """v1 * dt / 2 minus the lag ``plan`` leaves (> 0 in the direction of v1: the tip ahead)."""
    return 0.5 * plan.v_target * DT - (lag + plan.v_target * plan.duration_s - plan.dp_end)


@pytest.mark.parametrize("v0, v1, a_max", [(0.0, 5.0, 30.0), (0.0, -10.0, 60.0), (5.0, 10.0, 60.0),
                                           (10.0, 0.0, 60.0), (-5.0, 0.0, 30.0), (3.0, -3.0, 60.0)])
def test_a_transition_from_steady_state_with_the_nominal_lag_is_the_papers_own(v0, v1, a_max):
    """The lag v0 * dt / 2 is what the paper's transitions leave; from it, the plan given the
    lag is the very plan without one (Eq. 7 or its no-hold form, dt long), and it leaves
    v1 * dt / 2."""
    plain = plan_transition(v0, 0.0, v1, a_max, N_DT, T_S)
    kept = plan_transition(v0, 0.0, v1, a_max, N_DT, T_S, lag=0.5 * v0 * DT)
    assert kept == plain and plain.kind in (PlanKind.EQ7, PlanKind.NO_HOLD) and plain.ticks == N_DT
    assert _lag_left(plain, 0.5 * v0 * DT) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("v0, v1, a_max, lag, kind, left_mm", [
    (0.0, 10.0, 60.0, -0.5, PlanKind.RETIMED, 0.0),     # a start, the tip 0.5 mm ahead: slower
    (0.0, 10.0, 60.0, 0.2, PlanKind.RETIMED, 0.0),      # a start, the tip behind: quicker
    (0.0, 10.0, 60.0, 1.0, PlanKind.RETIMED, None),     # further behind than the quickest start gives
    (10.0, 0.0, 60.0, 0.95, PlanKind.RETIMED, 0.0),     # a stop, the tip 0.3 mm ahead: quicker
    (10.0, 0.0, 60.0, 1.55, PlanKind.EQ7, None),        # a stop, the tip behind: never longer than dt
    (10.0, -10.0, 60.0, 1.25, PlanKind.STRETCHED, None),   # a reversal: the quickest one
    (10.0, -10.0, 60.0, 2.75, PlanKind.VIA_REST, 0.0),  # a reversal, the tip ahead: via rest
])
def test_a_transition_from_steady_state_is_timed_to_keep_the_lag(v0, v1, a_max, lag, kind, left_mm):
    """From steady v0 with the lag ``lag`` (v0 * dt / 2 is nominal) the plan travels
    (v0 + v1) T / 2, so its duration T decides the lag it leaves: T is chosen to leave
    v1 * dt / 2, within its limits; where a limit binds, the tip stays behind, never ahead."""
    direction = math.copysign(1.0, v1 if v1 != 0.0 else v0)
    plan = plan_transition(v0, 0.0, v1, a_max, N_DT, T_S, lag=lag)
    assert plan.kind is kind
    left = _lag_left(plan, lag)
    if left_mm is not None:
        assert left == pytest.approx(left_mm, abs=1e-9)
    else:
        assert direction * left < 0.0           # a limit binds: the tip stays behind
    if v1 == 0.0:
        assert plan.ticks <= N_DT                # a stop never takes longer than dt
    vs = [plan.state_at(k * T_S).v for k in range(plan.ticks + 1)]
    assert min(v0, v1) - 1e-12 <= min(vs) and max(vs) <= max(v0, v1) + 1e-12
    assert plan.jerk <= STRETCH_JERK_FACTOR * a_max / DT * (1 + 1e-9)


def _stepped_positions(ax, v_target, a_max, ticks):
    s = AxisSmoother(0.0, N_DT, T_S)
    s.copy_from(ax)
    s.set_target(v_target, a_max)
    return [s.step().p - ax.p for _ in range(ticks)]


def test_a_target_just_beyond_zero_may_brake_later_than_the_stop_and_is_predicted_so():
    """An axis stopping (here 7 ticks into the stop from -10 mm/s) and given a target just
    beyond zero plans Eq. 8 over a fresh dt: it brakes later than the stop it was making and
    goes 0.07 mm further.  The watchdog therefore counts every axis as far as its own
    predicted stop goes, not (as for an axis turning away it once did) as its stop now."""
    from athena_hil.core.kinematics import Kinematics
    from athena_hil.core.watchdog.boundaries import Boundaries
    from athena_hil.core.watchdog.stop_predictor import StopPredictor

    ax = AxisSmoother(0.0, N_DT, T_S)
    for ticks, (v, a_max) in ((10, (-5.0, 30.0)), (12, (-10.0, 60.0)), (7, (0.0, 60.0))):
        ax.set_target(v, a_max)
        for _ in range(ticks):
            ax.step()
    stop = _stepped_positions(ax, 0.0, 60.0, 4 * N_DT)
    turning = _stepped_positions(ax, 0.516, 60.0, 4 * N_DT)
    assert min(turning) < min(stop) - 0.05
    cfg = load_config()
    predictor = StopPredictor(Boundaries(cfg, Kinematics.from_config(cfg), far_mm=10.0, reach_mm=5.0),
                              N_DT, T_S)
    assert predictor.extent(0, ax, 0.516, 60.0).lo <= min(turning) + 1e-9


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([(0.0, 30.0), (5.0, 30.0), (-5.0, 30.0), (10.0, 60.0),
                                           (-10.0, 60.0), (0.3, 60.0), (-0.3, 60.0)]),
                          st.integers(1, 40)), min_size=1, max_size=8))
def test_the_stop_prediction_contains_every_stop_the_smoother_makes(schedule):
    """The watchdog's stop prediction (``StopPredictor.extent``: one tick at the target, then
    the stop), tick after tick of a random schedule, ends where stepping the smoother ends
    and contains every position of that stop, a stop that reverses (one that starts while
    the axis still brakes hard) included: the extent is the plan's least and largest
    displacement (``AxisSmoother.plan_excursion``)."""
    from athena_hil.core.kinematics import Kinematics
    from athena_hil.core.watchdog.boundaries import Boundaries
    from athena_hil.core.watchdog.stop_predictor import StopPredictor

    cfg = load_config()
    predictor = StopPredictor(Boundaries(cfg, Kinematics.from_config(cfg), far_mm=10.0, reach_mm=5.0),
                              N_DT, T_S)
    axis = AxisSmoother(200.0, N_DT, T_S)
    a_last = 0.0
    for (v, a_max), ticks in schedule:
        a = a_max if v != 0.0 else a_last
        a_last = a
        for _ in range(ticks):
            ext = predictor.extent(0, axis, v, a)
            s = AxisSmoother(0.0, N_DT, T_S)
            s.copy_from(axis)
            s.set_target(v, a)
            path = [s.step().p]
            s.set_target(0.0, a)
            while not s.at_rest:
                path.append(s.step().p)
            assert ext.end == pytest.approx(s.p - axis.p, abs=1e-9)
            assert ext.lo <= min(path) - axis.p + 1e-9 and ext.hi >= max(path) - axis.p - 1e-9
            axis.set_target(v, a)
            axis.step()


def test_a_reversing_stop_reports_both_of_its_legs():
    """A stop that starts while the axis still brakes hard (v 0.2, a -60: even the settle's
    jerk carries v through zero) moves forward first, then back: plan_excursion gives both
    the least and the largest displacement."""
    ax = AxisSmoother(0.0, N_DT, T_S)
    ax.v, ax.a, ax.target, ax.target_a_max = 0.2, -60.0, -10.0, 60.0
    ax.set_target(0.0, 60.0)
    ex = ax.plan_excursion()
    assert ex.dp_min < 0.0 < ex.dp_max and ex.max_abs_dp == max(-ex.dp_min, ex.dp_max)
    plan = ax.plan
    dense = [plan.state_at(i * plan.duration_s / 2000).dp for i in range(2001)]
    assert max(dense) == pytest.approx(ex.dp_max, rel=1e-3) and min(dense) == pytest.approx(ex.dp_min, rel=1e-6)
    path = []
    while not ax.at_rest:
        path.append(ax.step().p)
    assert ex.dp_min <= min(path) + 1e-12 and max(path) <= ex.dp_max + 1e-12
