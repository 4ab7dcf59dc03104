"""ATHENA kinematics against the reading in docs/kinematics.md.

The references here are written from the equations, not from the module:
raw E1..E3 residuals, an independent Newton solver on them, tips built from
chosen rho values, and central differences for A and Adot.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from athena_hil.config import Geometry, load_config
from athena_hil.core.kinematics import (
    CONDITIONS,
    FK_CONDITIONS,
    L_INS_MIN_MM,
    MARGIN_NAMES,
    UNDEFINED_MARGIN,
    FKError,
    JointState,
    Kinematics,
    NonFiniteInputError,
    UnreachableError,
)

CFG = load_config()
G = CFG.geometry
KIN = Kinematics.from_config(CFG)
X0 = np.array([200.0, 150.0, -100.0])
PSI0 = math.atan2(150.0, 200.0)
THETA0 = math.asin(100.0 / math.sqrt(200.0 ** 2 + 150.0 ** 2 + 100.0 ** 2))
L_INS0 = math.sqrt(200.0 ** 2 + 150.0 ** 2 + 100.0 ** 2)
Q0_DOC = (48.988, -194.657, 1.02783)   # kinematics.md, "Numbers at X0"

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])


# --------------------------------------------------------------------------- independent references
def rho_ref(tip, g: Geometry = G):
    """Eq. (2)-(3) exactly as printed: sigma = (L - l)/l, P = -sigma X."""
    x, y, z = (float(c) for c in tip)
    l_ins = math.sqrt(x * x + y * y + z * z)
    sigma = (g.L_mm - l_ins) / l_ins
    xp, yp, zp = -sigma * x, -sigma * y, -sigma * z
    return yp, math.sqrt(zp ** 2 + (xp + g.l0_mm) ** 2), math.atan2(xp + g.l0_mm, zp)


def residuals_ref(tip, q, g: Geometry = G):
    """E1..E3 of kinematics.md with l1' = sqrt(l1^2 - h^2), l3' = sqrt(l3^2 - h^2) literally."""
    rho1, rho2, rho3 = rho_ref(tip, g)
    q1, q2, q3 = q
    h = (q1 - q2) / 2
    l1p = math.sqrt(g.l1_mm ** 2 - h * h)
    l3p = math.sqrt(g.l3_mm ** 2 - h * h)
    e1 = rho1 - (q1 + q2) / 2
    e2 = h * h + (rho2 - g.l4_mm) ** 2 - g.l1_mm ** 2
    e3 = ((l3p - g.l2_mm * math.sin(q3) + l1p * math.sin(rho3)) ** 2
          + (g.l2_mm * math.cos(q3) - l1p * math.cos(rho3)) ** 2 - g.l2_mm ** 2)
    return np.array([e1, e2, e3])


def newton_ref(tip, q_start):
    """Solve E1..E3 for q by damped Newton with a finite-difference Jacobian (no closed form).

    A step that leaves the domain of l1', l3' (|h| > l1 or l3) or raises the residual is halved.
    """
    q = np.array(q_start, dtype=float)
    r = residuals_ref(tip, q)
    for _ in range(60):
        jac = np.empty((3, 3))
        for j in range(3):
            dq = np.zeros(3)
            dq[j] = 1e-7
            jac[:, j] = (residuals_ref(tip, q + dq) - residuals_ref(tip, q - dq)) / 2e-7
        step = np.linalg.solve(jac, r)
        for _ in range(30):
            try:
                r_new = residuals_ref(tip, q - step)
            except ValueError:          # math domain error: outside the square roots' domain
                step = step / 2
                continue
            if np.max(np.abs(r_new)) <= np.max(np.abs(r)) or np.max(np.abs(step)) < 1e-13:
                break
            step = step / 2
        else:
            raise AssertionError(f"reference Newton found no descent step at {tip}")
        q, r = q - step, r_new
        if np.max(np.abs(step)) < 1e-13:
            return q
    raise AssertionError(f"reference Newton did not converge at {tip}")


def tip_ref(psi, theta, l_ins):
    """Eq. (1) written out."""
    return np.array([l_ins * math.cos(psi) * math.cos(theta), l_ins * math.sin(psi) * math.cos(theta),
                     -l_ins * math.sin(theta)])


def tip_from_rho(rho1, rho2, rho3, g: Geometry = G):
    """A tip with the given rho (inverse of Eq. 2-3 for l_ins < L: P = -(L - l) X / l)."""
    p = np.array([rho2 * math.sin(rho3) - g.l0_mm, rho1, rho2 * math.cos(rho3)])
    norm = np.linalg.norm(p)
    return -p * (g.L_mm - norm) / norm


def kin_for(**geometry_changes) -> Kinematics:
    return Kinematics(dataclasses.replace(G, **geometry_changes), CFG.kinematics, CFG.initial_tip_mm)


rcm_near_x0 = st.tuples(st.floats(PSI0 - 0.25, PSI0 + 0.25), st.floats(THETA0 - 0.25, THETA0 + 0.25),
                        st.floats(175.0, 285.0))


def reachable_tip(rcm, kin: Kinematics = KIN):
    tip = tip_ref(*rcm)
    assume(kin.diagnose(tip).reachable)
    return tip


# --------------------------------------------------------------------------- the numbers of kinematics.md
def test_x0_matches_the_design_note():
    rho = KIN.rho(X0)
    assert rho == pytest.approx((-72.834, 208.617, 1.33589), abs=1e-3)
    assert rho == pytest.approx(rho_ref(X0), abs=1e-12)
    assert KIN.ik(X0) == pytest.approx(Q0_DOC, abs=1e-3)
    assert KIN.ik(X0)[2] == pytest.approx(Q0_DOC[2], abs=1e-5)
    det = KIN.diagnose(X0).det_A
    assert det == pytest.approx(-2.08e-3, rel=5e-3)
    assert det == pytest.approx(np.linalg.det(KIN.jacobian(X0)), rel=1e-9)


def test_x0_insertion_range_along_its_direction_matches_the_design_note():
    # "Along the X0 direction the reachable insertion depth is roughly 175 ... 285 mm"
    depths = np.arange(150.0, 300.0, 0.5)
    ok = [KIN.diagnose(tip_ref(PSI0, THETA0, d)).reachable for d in depths]
    reach = depths[np.array(ok)]
    assert reach.min() == pytest.approx(175, abs=5) and reach.max() == pytest.approx(285, abs=5)
    assert np.all(np.diff(reach) == pytest.approx(0.5))   # one interval, no holes
    assert KIN.margins(X0)["E3"] > 0 and KIN.diagnose(tip_ref(PSI0, THETA0, 290.0)).failing == ("E3",)


def test_independent_newton_solver_agrees_with_the_closed_form_at_x0():
    q = newton_ref(X0, Q0_DOC)
    assert np.max(np.abs(q - KIN.ik(X0))) < 1e-6


@FAST
@given(rcm_near_x0)
def test_independent_newton_solver_agrees_across_the_workspace(rcm):
    """Continuation from X0's documented q in RCM parameters picks the working mode's branch."""
    tip = reachable_tip(rcm)
    q = np.array(Q0_DOC)
    start = np.array([PSI0, THETA0, L_INS0])
    for t in np.linspace(0.0, 1.0, 13)[1:]:
        step_tip = tip_ref(*(start + t * (np.array(rcm) - start)))
        assume(KIN.diagnose(step_tip).reachable)
        q = newton_ref(step_tip, q)
    assert np.max(np.abs(q - KIN.ik(tip))) < 1e-6


# --------------------------------------------------------------------------- IKM
@FAST
@given(rcm_near_x0)
def test_constraint_residuals_vanish_over_the_reachable_workspace(rcm):
    tip = reachable_tip(rcm)
    q = KIN.ik(tip)
    assert np.max(np.abs(residuals_ref(tip, q))) <= 1e-9
    assert q[0] >= q[1]                                  # working mode s1 = +1


@pytest.mark.parametrize("s1,s3", [(1, -1), (-1, 1), (-1, -1)])
def test_other_working_modes_solve_the_same_equations(s1, s3):
    kin = Kinematics(G, dataclasses.replace(CFG.kinematics, s1=s1, s3=s3), tuple(X0))
    base = KIN.ik(X0)
    q = kin.ik(X0)
    assert np.max(np.abs(residuals_ref(X0, q))) <= 1e-9
    assert np.sign(q[0] - q[1]) == s1
    assert (q[2] != pytest.approx(base[2])) == (s3 == -1)
    assert np.allclose(kin.fk(q, X0 + [1.0, -1.0, 1.0]), X0, atol=1e-9)
    assert np.allclose(-kin.jacobian(X0), central_jacobian(kin, X0), rtol=1e-6, atol=1e-9)


def test_rcm_parameters_round_trip_through_eq1():
    psi, theta, l_ins = KIN.rcm_from_tip(X0)
    assert (psi, theta, l_ins) == pytest.approx((PSI0, THETA0, L_INS0), abs=1e-12)
    rng = np.random.default_rng(5)
    tips = rng.uniform(-300, 300, (50, 3))
    assert np.allclose(KIN.tip_from_rcm(*KIN.rcm_from_tip(tips)), tips, atol=1e-9)
    assert np.allclose(KIN.tip_from_rcm(0.3, -0.2, 250.0), tip_ref(0.3, -0.2, 250.0), atol=1e-12)


def test_array_shapes_follow_the_tip_array():
    rng = np.random.default_rng(2)
    tips = X0 + rng.uniform(-5, 5, (2, 4, 3))
    v = np.array([3.0, -2.0, 1.0])
    q, a, adot = KIN.ik(tips), KIN.jacobian(tips), KIN.jacobian_dot(tips, v)
    assert q.shape == (2, 4, 3) and a.shape == (2, 4, 3, 3) and adot.shape == (2, 4, 3, 3)
    assert KIN.ik(X0).shape == (3,) and KIN.jacobian(X0).shape == (3, 3)
    for idx in np.ndindex(2, 4):
        assert np.array_equal(q[idx], KIN.ik(tips[idx]))
        assert np.allclose(a[idx], KIN.jacobian(tips[idx]), rtol=1e-14, atol=0)
        assert np.allclose(adot[idx], KIN.jacobian_dot(tips[idx], v), rtol=1e-12, atol=1e-18)
    rho1, rho2, rho3 = KIN.rho(tips)
    assert rho1.shape == (2, 4) and np.allclose(rho2[1, 2], rho_ref(tips[1, 2])[1], atol=1e-12)
    for bad in ([1.0, 2.0], np.zeros((4, 2)), 5.0):
        with pytest.raises(ValueError, match="shape"):
            KIN.ik(bad)


def test_an_unreachable_tip_in_an_array_names_its_index():
    tips = np.stack([X0, X0, tip_ref(PSI0, THETA0, 295.0)])
    with pytest.raises(UnreachableError) as err:
        KIN.ik(tips)
    assert err.value.index == (2,) and err.value.failing == ("E3",)
    assert "index (2,)" in str(err.value)


# --------------------------------------------------------------------------- A, Adot, Eq. (6)
def central_jacobian(kin, tip, step_mm=1e-4):
    return np.stack([(kin.ik(tip + step_mm * e) - kin.ik(tip - step_mm * e)) / (2 * step_mm)
                     for e in np.eye(3)], axis=-1)


@FAST
@given(rcm_near_x0)
def test_a_matches_central_differences(rcm):
    tip = reachable_tip(rcm)
    assume(min(KIN.margins(tip).values()) > 2.0)   # finite differences need room
    a = KIN.jacobian(tip)
    assert np.allclose(-a, central_jacobian(KIN, tip), rtol=1e-6, atol=1e-8 * np.abs(a).max())
    assert KIN.diagnose(tip).det_A == pytest.approx(np.linalg.det(a), rel=1e-9, abs=1e-15)


@FAST
@given(rcm_near_x0, st.tuples(*[st.floats(-20, 20)] * 3))
def test_adot_matches_central_differences_of_a(rcm, v):
    tip = reachable_tip(rcm)
    assume(min(KIN.margins(tip).values()) > 2.0)
    v = np.array(v)
    assume(np.linalg.norm(v) > 1e-3)
    eps = 1e-4 / np.linalg.norm(v)                # a 1e-4 mm step along v
    numeric = (KIN.jacobian(tip + eps * v) - KIN.jacobian(tip - eps * v)) / (2 * eps)
    adot = KIN.jacobian_dot(tip, v)
    assert np.allclose(adot, numeric, rtol=1e-5, atol=1e-7 * np.abs(KIN.jacobian(tip)).max() * np.linalg.norm(v)
                       + 1e-14)


def test_adot_is_linear_in_v_and_zero_at_rest():
    v = np.array([4.0, -1.0, 2.5])
    assert np.allclose(KIN.jacobian_dot(X0, 3 * v), 3 * KIN.jacobian_dot(X0, v), rtol=1e-12)
    assert np.array_equal(KIN.jacobian_dot(X0, np.zeros(3)), np.zeros((3, 3)))


@FAST
@given(rcm_near_x0, st.tuples(*[st.floats(-20, 20)] * 3), st.tuples(*[st.floats(-100, 100)] * 3))
def test_joint_state_is_eq6_with_a_and_adot(rcm, v, acc):
    tip = reachable_tip(rcm)
    v, acc = np.array(v), np.array(acc)
    js = KIN.joint_state(*map(float, tip), *map(float, v), *map(float, acc))
    a = KIN.jacobian(tip)
    q = [js.q1_mm, js.q2_mm, js.q3_rad]
    dq = [js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s]
    ddq = [js.ddq1_mm_s2, js.ddq2_mm_s2, js.ddq3_rad_s2]
    scale = np.abs(a).max() * (1 + np.linalg.norm(v) ** 2 + np.linalg.norm(acc))
    assert np.allclose(q, KIN.ik(tip), rtol=0, atol=1e-12)
    assert np.allclose(dq, -a @ v, rtol=1e-12, atol=1e-13 * scale)
    assert np.allclose(ddq, -(KIN.jacobian_dot(tip, v) @ v + a @ acc), rtol=1e-9, atol=1e-12 * scale)
    assert js.det_A == KIN.diagnose(tip).det_A
    assert js.det_A_normalised == pytest.approx(CFG.kinematics.q3_row_length_mm * js.det_A, rel=1e-15)
    assert all(type(getattr(js, f.name)) is float for f in dataclasses.fields(JointState))


def test_joint_velocity_and_acceleration_are_the_derivatives_along_a_smooth_path():
    def path(t):   # mm, a few mm around X0 like Table 1, with all three axes curved
        return X0 + np.stack([6 * np.sin(t), 4 * (1 - np.cos(2 * t)), -3 * t * t + 2 * t], axis=-1)

    def path_v(t):
        return np.stack([6 * np.cos(t), 8 * np.sin(2 * t), -6 * t + 2], axis=-1)

    def path_a(t):
        return np.stack([-6 * np.sin(t), 16 * np.cos(2 * t), -6 + 0 * t], axis=-1)

    dt = 1e-4
    for t in np.linspace(0.0, 1.2, 9):
        q_m, q_0, q_p = KIN.ik(path(np.array([t - dt, t, t + dt])))
        js = KIN.joint_state(*path(t), *path_v(t), *path_a(t))
        assert np.allclose([js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s], (q_p - q_m) / (2 * dt),
                           rtol=1e-6, atol=1e-7)
        assert np.allclose([js.ddq1_mm_s2, js.ddq2_mm_s2, js.ddq3_rad_s2], (q_p - 2 * q_0 + q_m) / dt ** 2,
                           rtol=1e-4, atol=1e-3)


# --------------------------------------------------------------------------- det(A) and its normalisation
def test_det_a_stays_negative_and_well_above_the_watchdog_thresholds_near_x0():
    rng = np.random.default_rng(3)
    tips = X0 + rng.uniform(-8, 8, (400, 3))
    tips = tips[[KIN.diagnose(t).reachable for t in tips]]
    assert len(tips) > 300
    det_n = np.array([KIN.diagnose(t).det_A_normalised for t in tips])
    assert np.all(det_n < 0)
    assert np.all(np.abs(det_n) > 4 * CFG.watchdog.det_warn)
    assert np.allclose(det_n, CFG.kinematics.q3_row_length_mm * np.linalg.det(KIN.jacobian(tips)), rtol=1e-9)


def test_condition_number_is_that_of_the_normalised_a():
    a = KIN.jacobian(X0)
    a[2] *= CFG.kinematics.q3_row_length_mm
    assert KIN.diagnose(X0).condition_number == pytest.approx(np.linalg.cond(a), rel=1e-12)
    # Near the E3 boundary A blows up (a type-1 singularity): the condition number shows it.
    near = tip_ref(PSI0, THETA0, 285.5)
    assert 0 < KIN.margins(near)["E3"] < 0.2
    assert KIN.diagnose(near).condition_number > 10 * KIN.diagnose(X0).condition_number


# --------------------------------------------------------------------------- reachability, one condition at a time
# Tips built from chosen rho values (or a special geometry) so that exactly one condition fails.
def _only(kin, tip, name):
    d = kin.diagnose(tip)
    assert d.failing == (name,) and not d.reachable
    assert d.det_A is None and d.condition_number is None
    m = kin.margins(tip)
    assert m[name] <= 0 and all(v > 0 or v == UNDEFINED_MARGIN for n, v in m.items() if n != name)
    assert not any(math.isnan(v) for v in m.values())
    with pytest.raises(UnreachableError) as err:
        kin.ik(tip)
    assert err.value.condition == CONDITIONS[name] and err.value.failing == (name,)
    assert err.value.margins == m and err.value.tip_mm == pytest.approx(tuple(tip))
    with pytest.raises(UnreachableError):
        kin.joint_state(*tip, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for api in (kin.jacobian, lambda t: kin.jacobian_dot(t, [1.0, 0.0, 0.0])):
        with pytest.raises(UnreachableError):
            api(tip)
    return m


def test_unreachable_e2_only():
    tip = tip_from_rho(-70.0, 260.0, 1.3)                 # rho2 - l4 = 210 > l1 = 200
    assert KIN.rho(tip) == pytest.approx((-70.0, 260.0, 1.3), abs=1e-9)
    m = _only(KIN, tip, "E2")
    assert m["E2"] == pytest.approx(G.l1_mm - (260.0 - G.l4_mm), abs=1e-9)
    assert m["h"] == UNDEFINED_MARGIN and m["E3"] == UNDEFINED_MARGIN


def test_unreachable_h_only():
    tip = tip_from_rho(-70.0, 150.0, 1.3)                 # |h| = sqrt(200^2 - 100^2) = 173.2 > l3
    m = _only(KIN, tip, "h")
    assert m["h"] == pytest.approx(G.l3_mm - math.sqrt(G.l1_mm ** 2 - 100.0 ** 2), abs=1e-9)
    assert m["E3"] == UNDEFINED_MARGIN


def test_unreachable_e3_only():
    tip = tip_from_rho(-50.0, 240.0, 1.2)                 # c = 190: D = 342 > 2 l2 = 300
    m = _only(KIN, tip, "E3")
    c = 240.0 - G.l4_mm
    hh = G.l1_mm ** 2 - c * c
    d = math.hypot(math.sqrt(G.l3_mm ** 2 - hh) + c * math.sin(1.2), c * math.cos(1.2))
    assert m["E3"] == pytest.approx(2 * G.l2_mm - d, abs=1e-9)


def test_unreachable_e2_low_only():
    # rho2 < l4 needs l3 > l1 to pass the h condition (with the paper's geometry h fails first).
    kin = kin_for(l3_mm=250.0)
    tip = np.array([67.5, math.sqrt(80.0 ** 2 - 67.5 ** 2), 0.0])   # l_ins = 80: rho2 = 30 < l4
    m = _only(kin, tip, "E2_low")
    assert m["E2_low"] == pytest.approx(30.0 - G.l4_mm, abs=1e-9)


def test_unreachable_l_ins_min_only():
    m = _only(KIN, np.zeros(3), "l_ins_min")
    assert m["l_ins_min"] == -L_INS_MIN_MM and m["l_ins_max"] == G.L_mm
    assert all(m[n] == UNDEFINED_MARGIN for n in ("E2", "E2_low", "h", "E3"))
    # Within L_INS_MIN_MM of the RCM every path agrees: unreachable (no precision left there).
    tip = np.array([1e-160, 1e-160, 1e-160])
    assert _only(KIN, tip, "l_ins_min")["l_ins_min"] < 0
    with pytest.raises(UnreachableError):
        KIN.joint_state(*tip.tolist(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_unreachable_l_ins_max_only():
    # With l0 = 200 the platform stays reachable as P passes the RCM (the paper's geometry: E2 fails too).
    kin = kin_for(l0_mm=200.0)
    for tip in ([G.L_mm, 0.0, 0.0], [G.L_mm + 1.0, 0.0, 0.0]):
        m = _only(kin, np.array(tip), "l_ins_max")
        assert m["l_ins_max"] == pytest.approx(G.L_mm - tip[0], abs=1e-12)
    with pytest.raises(UnreachableError):
        kin.rho([0.0, 0.0, 0.0])
    assert kin.rho([G.L_mm + 1.0, 0.0, 0.0])[1] == pytest.approx(201.0, abs=1e-9)


def test_margin_names_are_the_documented_ones():
    assert MARGIN_NAMES == ("l_ins_min", "l_ins_max", "E2", "E2_low", "h", "E3")
    assert list(KIN.margins(X0)) == list(MARGIN_NAMES)
    m = KIN.margins(X0)
    rho1, rho2, rho3 = rho_ref(X0)
    h = (Q0_DOC[0] - Q0_DOC[1]) / 2
    assert m["E2"] == pytest.approx(G.l1_mm - (rho2 - G.l4_mm), abs=1e-9)
    assert m["h"] == pytest.approx(G.l3_mm - h, abs=2e-3)
    assert m["l_ins_max"] == pytest.approx(G.L_mm - L_INS0, abs=1e-12)


# --------------------------------------------------------------------------- never NaN
@settings(max_examples=300, deadline=None)
@given(st.tuples(*[st.floats(-600, 600)] * 3), st.tuples(*[st.floats(-1e3, 1e3)] * 6))
def test_no_nan_anywhere_for_any_finite_tip(tip, va):
    d = KIN.diagnose(tip)
    assert not any(math.isnan(v) for v in d.margins_mm.values())
    if d.reachable:
        assert all(v > 0 for v in d.margins_mm.values()) and not d.failing
    elif not d.failing:
        # Unreachable with every margin > 0 happens only within float precision of a
        # boundary (e.g. a tip 1e-146 mm from the RCM, where A is not finite).
        assert min(d.margins_mm.values()) < 1e-6, d
    else:
        assert not all(v > 0 for v in d.margins_mm.values())
    try:
        js = KIN.joint_state(*tip, *va)
    except UnreachableError as err:
        assert not d.reachable and err.condition
        with pytest.raises(UnreachableError):
            KIN.ik(tip)
        return
    assert d.reachable
    assert all(math.isfinite(getattr(js, f.name)) for f in dataclasses.fields(JointState))
    assert np.all(np.isfinite(KIN.ik(tip))) and np.all(np.isfinite(KIN.jacobian(tip)))
    assert all(math.isfinite(v) for v in (d.det_A, d.det_A_normalised, d.condition_number))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_refused(bad):
    tip = [200.0, bad, -100.0]
    for call in (lambda: KIN.ik(tip), lambda: KIN.jacobian(tip), lambda: KIN.margins(tip),
                 lambda: KIN.diagnose(tip), lambda: KIN.rho(tip), lambda: KIN.joint_state(*tip, 0, 0, 0, 0, 0, 0),
                 lambda: KIN.jacobian_dot(X0, [0.0, bad, 0.0]), lambda: KIN.fk([50.0, bad, 1.0])):
        with pytest.raises(NonFiniteInputError):
            call()
    x0 = [float(c) for c in X0]   # plain floats, as the loop passes them
    with pytest.raises(NonFiniteInputError, match="v_mm_s"):
        KIN.joint_state(*x0, 1.0, bad, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(NonFiniteInputError, match="a_mm_s2"):
        KIN.joint_state(*x0, 0.0, 0.0, 0.0, 0.0, 0.0, bad)


# --------------------------------------------------------------------------- FK
@settings(max_examples=40, deadline=None)
@given(st.tuples(st.floats(PSI0 - 0.12, PSI0 + 0.12), st.floats(THETA0 - 0.12, THETA0 + 0.12),
                 st.floats(200.0, 280.0)))
def test_fk_inverts_ik(rcm):
    tip = reachable_tip(rcm)
    assert np.max(np.abs(KIN.fk(KIN.ik(tip)) - tip)) <= 1e-9


def random_reachable_tips(kin: Kinematics, n: int, seed: int) -> np.ndarray:
    """n tips drawn uniformly from the ball |X| < L around the RCM, kept where reachable:
    the whole reachable set, far beyond the configured workspace limits."""
    rng = np.random.default_rng(seed)
    found, count = [], 0
    while count < n:
        d = rng.normal(size=(200_000, 3))
        d /= np.linalg.norm(d, axis=1)[:, None]
        tips = d * (kin.geometry.L_mm * rng.uniform(size=(200_000, 1)) ** (1.0 / 3.0))
        tips = tips[kin.reachable(tips)]
        found.append(tips)
        count += len(tips)
    return np.concatenate(found)[:n]


def test_fk_inverts_ik_over_the_whole_reachable_set():
    """FK(IK(x)) = x for 100 000 random reachable tips, the mode of each given by det(A)'s sign.

    A tip is recovered to 1e-9 mm, except where the joint values cannot say where the tip is
    to 1e-9 mm: q carries its own rounding (ulp(q)), and |A^-1| ulp(q) is the tip travel it
    hides. That happens only next to a det(A) = 0 surface (|A^-1| grows without bound), for a
    handful of the tips; there FK must still be as good as q allows (within 32 |A^-1| ulp(q)).
    """
    tips = random_reachable_tips(KIN, 100_000, seed=7)
    assert np.ptp(tips, axis=0).min() > 300           # spread far beyond the configured box
    q = KIN.ik(tips)
    det = KIN.det_a(tips)
    back = KIN.fk(q, det_sign=np.sign(det))
    err_mm = np.max(np.abs(back - tips), axis=1)
    hidden_mm = np.max((np.abs(np.linalg.inv(KIN.jacobian(tips)))
                        @ (np.abs(q) * np.finfo(float).eps)[..., None])[..., 0], axis=1)
    missed = err_mm > 1e-9
    assert np.count_nonzero(missed) <= 10                          # <= 0.01 % of the tips
    assert np.all(err_mm[missed] <= 32.0 * hidden_mm[missed])      # ... as close as q allows
    assert np.all(np.abs(det[missed]) * KIN.config.q3_row_length_mm < 0.01)   # next to det = 0
    # and every tip found is a tip of its q, to float precision
    residual = np.abs(KIN.ik(back) - q) * [1.0, 1.0, KIN.config.q3_row_length_mm]
    assert np.max(residual) <= 1e-9


def test_fk_of_a_pose_far_from_the_start_tip():
    """Found by solving, not by a search from the configured start tip."""
    q = (-1.15655, -206.318, 1.29883)
    tip = KIN.fk(q)
    assert tip == pytest.approx([131.753, 137.296, -125.318], abs=1e-3)
    assert np.max(np.abs(KIN.ik(tip) - q)) <= 1e-12


def test_fk_from_a_guess_and_on_arrays():
    rng = np.random.default_rng(4)
    tips = X0 + rng.uniform(-5, 5, (3, 3))
    assert np.max(np.abs(KIN.fk(KIN.ik(tips)) - tips)) <= 1e-9
    assert np.max(np.abs(KIN.fk(KIN.ik(tips[0]), tip_guess_mm=tips[0] + 0.5) - tips[0])) <= 1e-9
    assert KIN.fk(KIN.ik(tips.reshape(3, 1, 3))).shape == (3, 1, 3)


def test_two_tips_of_one_q_lie_on_both_sides_of_det_zero():
    tip = np.array([126.0, 56.0, 136.0])          # above the RCM, near a det(A) = 0 surface
    q = KIN.ik(tip)
    both = KIN.fk_tips(q)
    assert len(both) == 2
    for other in both:
        assert np.max(np.abs(KIN.ik(other) - q)) <= 1e-12
    signs = sorted(np.sign(KIN.det_a(t)) for t in both)
    assert signs == [-1.0, 1.0]
    assert np.sign(KIN.det_a(tip)) == -1.0
    assert np.max(np.abs(KIN.fk(q, det_sign=-1) - tip)) <= 1e-9
    other = KIN.fk(q, det_sign=+1)
    assert np.linalg.norm(other - tip) > 10 and KIN.det_a(other) > 0
    assert np.max(np.abs(KIN.fk(q) - tip)) <= 1e-9          # det(A) < 0 at X0, the default start
    assert np.max(np.abs(KIN.fk(q, tip_guess_mm=other) - other)) <= 1e-9
    assert len(KIN.fk_tips(KIN.ik(X0))) == 1


@pytest.mark.parametrize("q,failing,reason", [
    ((-150.0, 50.0, 1.0), ("working_mode",), "working mode"),     # q1 < q2 with s1 = +1
    ((150.0, -250.0, 1.0), ("h",), "l3"),                         # |q1 - q2| / 2 = 200 > l3
    ((10.0, -10.0, 1.33), ("E3",), "E3 has no rho3"),             # |kappa / R| > 1
    ((48.988, -194.657, 2.9), ("rcm", "s3"), "other branch"),     # one root behind the RCM
])
def test_fk_without_a_solution_names_the_condition(q, failing, reason):
    with pytest.raises(FKError, match=reason) as err:
        KIN.fk(q)
    assert err.value.q == q and err.value.failing == failing and err.value.index is None
    assert set(failing) <= set(FK_CONDITIONS)
    assert KIN.fk_tips(q) == ()


def test_fk_with_l3_above_l1_names_e2():
    kin = kin_for(l3_mm=250.0)
    with pytest.raises(FKError, match="not < l1") as err:
        kin.fk((205.0, -205.0, 1.0))           # h = 205 mm: < l3 = 250, > l1 = 200
    assert err.value.failing == ("E2",)


def test_fk_on_an_array_names_the_index_of_the_first_q_without_a_tip():
    q = np.array([KIN.ik(X0), [10.0, -10.0, 1.33], [-150.0, 50.0, 1.0]])
    with pytest.raises(FKError, match=r"array index \(1,\)") as err:
        KIN.fk(q)
    assert err.value.index == (1,) and err.value.failing == ("E3",)


def test_newton_is_only_a_refinement():
    """One iteration gives the tip as well as fifty: the solve does not iterate."""
    kin = Kinematics(G, dataclasses.replace(CFG.kinematics, fk_max_iterations=1), tuple(X0))
    for tip in (X0 + [8.0, -6.0, 5.0], np.array([131.753, 137.296, -125.318])):
        assert np.max(np.abs(kin.fk(KIN.ik(tip)) - tip)) <= 1e-9


def test_newton_refines_a_tip_that_is_off_and_keeps_to_its_iteration_bound():
    """The refinement on its own: tips 1e-4 mm off (residual far above rounding) come back."""
    from athena_hil.core.kinematics import _fk_refine

    tips = np.array([X0, [131.753, 137.296, -125.318]])
    q = KIN.ik(tips)
    off = tips + 1e-4
    residual = np.max(np.abs(KIN.ik(off) - q) * [1.0, 1.0, KIN.config.q3_row_length_mm], axis=1)
    back, res, iterations = _fk_refine(KIN._p, q, off, residual, 50, 1e-10)
    assert np.max(np.abs(back - tips)) <= 1e-9 and np.all(res < 1e-9) and 2 <= iterations <= 6
    _, res_one, one = _fk_refine(KIN._p, q, off, residual, 1, 1e-10)
    assert one == 1 and np.all(res_one < residual)


def test_the_start_tip_only_chooses_between_two_tips():
    two = KIN.ik([126.0, 56.0, 136.0])
    with pytest.raises(FKError, match="start tip") as err:
        KIN.fk(two, tip_guess_mm=[0.0, 0.0, 0.0])
    assert err.value.failing == ("start_tip",)
    assert np.max(np.abs(KIN.fk(KIN.ik(X0), tip_guess_mm=[0.0, 0.0, 0.0]) - X0)) <= 1e-9
    no_start = Kinematics(G, CFG.kinematics)
    assert np.max(np.abs(no_start.fk(KIN.ik(X0)) - X0)) <= 1e-9       # one tip: nothing to choose
    with pytest.raises(ValueError, match="two tips"):
        no_start.fk(two)
    assert np.max(np.abs(no_start.fk(two, det_sign=-1) - [126.0, 56.0, 136.0])) <= 1e-9
    with pytest.raises(ValueError, match="det_sign"):
        KIN.fk(KIN.ik(X0), det_sign=0)
    with pytest.raises(ValueError, match="shape"):
        KIN.fk([1.0, 2.0])


def test_reachable_is_the_rule_of_ik():
    tips = np.array([X0, [215.0, 161.0, -108.0], [0.0, 0.0, 0.0], [126.0, 56.0, 136.0]])
    assert KIN.reachable(tips).tolist() == [True, False, False, True]
    assert KIN.reachable(X0).shape == ()
    for tip, ok in zip(tips, KIN.reachable(tips), strict=True):
        assert KIN.diagnose(tip).reachable == ok


def _last_reachable(kin, tip_of, inside, outside):
    """Bisect a 1-parameter family of tips to the last float inside the workspace."""
    for _ in range(200):
        mid = 0.5 * (inside + outside)
        if mid in (inside, outside):
            break
        if kin.diagnose(tip_of(mid)).reachable:
            inside = mid
        else:
            outside = mid
    return tip_of(inside), tip_of(outside)


@pytest.mark.parametrize("name,tip_of,inside,outside", [
    ("E3", lambda d: tip_ref(PSI0, THETA0, d), L_INS0, 300.0),
    ("h", lambda d: tip_ref(PSI0, THETA0, d), L_INS0, 150.0),
    ("E2", lambda r2: tip_from_rho(-70.0, r2, 0.2), 208.0, 260.0),   # small rho3: E3 holds at h = 0
])
def test_no_nan_at_the_last_float_before_a_boundary(name, tip_of, inside, outside):
    tip_in, tip_out = _last_reachable(KIN, tip_of, inside, outside)
    assert KIN.diagnose(tip_out).failing == (name,)
    assert 0 < KIN.margins(tip_in)[name] < 1e-9
    try:
        js = KIN.joint_state(*map(float, tip_in), 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    except UnreachableError as err:          # derivatives overflowing is refused, not returned
        assert "float precision" in str(err)
    else:
        assert all(math.isfinite(getattr(js, f.name)) for f in dataclasses.fields(JointState))
        assert KIN.diagnose(tip_in).condition_number > 1e6   # the boundary is a singularity of A
    with pytest.raises(UnreachableError, match=CONDITIONS[name].split(":")[0]):
        KIN.joint_state(*map(float, tip_out), 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)


@FAST
@given(rcm_near_x0, st.tuples(*[st.floats(-20.0, 20.0)] * 3))
def test_margin_values_are_the_margins_whatever_joint_state_computed_last(rcm, other):
    """The watchdog's tuple path equals margins() bit for bit, and is a function of the tip
    alone: the same values after a joint_state call at that tip, at another tip, or none."""
    tip = [float(c) for c in tip_ref(*rcm)]
    elsewhere = [c + d for c, d in zip(tip, other, strict=True)]
    fresh = Kinematics.from_config(CFG)
    expected = tuple(KIN.margins(tip).values())
    assert fresh.margin_values(*tip) == expected
    for last in (tip, elsewhere):
        try:
            fresh.joint_state(*last, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        except UnreachableError:
            pass
        assert fresh.margin_values(*tip) == expected
        assert fresh.margin_values(*elsewhere) == tuple(KIN.margins(elsewhere).values())
