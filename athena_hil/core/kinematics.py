"""ATHENA inverse kinematics (the paper's Eq. 1-6) as read in ``docs/kinematics.md``.

Tip X = [x, y, z] mm, RCM at the origin.  The chain is
Eq. (2) P = k X with k = 1 - L/l_ins (= -sigma), Eq. (3) rho(P), and the closed
form of the reading of Eq. (4):

    c = rho2 - l4 (= l1'),  h = s1 sqrt(l1^2 - c^2),  q1 = rho1 + h,  q2 = rho1 - h,
    l3' = sqrt(l3^2 - h^2),  a = l3' + c sin rho3,  b = c cos rho3,  D = |(a, b)|,
    q3 = s3 asin(D / 2 l2) - atan2(b, a)  (+ pi when s3 = -1).

One implementation of every formula, shared by the scalar hot path and the
array API: the stage functions below take ``xp`` (the :mod:`math` module for
plain floats, :data:`_NP` for numpy arrays) and the time-derivative jet uses
only arithmetic, so it runs unchanged on floats and arrays.

Velocities and accelerations (Eq. 6, Qdot = -A Xdot, Qddot = -(Adot Xdot + A Xddot))
come from a second-order time jet pushed analytically through every stage
(the chain rule, no step sizes): for a tip velocity v and acceleration a it
gives J v and H[v, v] + J a with J = dQ/dX = -A.  A's columns are the jet with
v = e_j; Adot's columns -H[v, e_j] come from the same exact jets by
polarisation.  det(A) has a closed product form (docs/kinematics.md).

q4 = phi is decoupled and not handled here.
"""

from __future__ import annotations

import math
import types
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from athena_hil.config import Geometry, KinematicsConfig, RobotConfig

# --------------------------------------------------------------------------- conditions
#: Reachability conditions in evaluation order: margin name -> what fails when
#: the margin is <= 0.  A tip is reachable iff every margin is > 0 (strictly:
#: on a boundary A is infinite).
CONDITIONS: dict[str, str] = {
    "l_ins_min": "l_ins <= L_INS_MIN_MM (tip at the RCM)",
    "l_ins_max": "l_ins >= L",
    "E2": "E2: rho2 - l4 >= l1",
    "E2_low": "E2: rho2 - l4 <= 0",
    "h": "h: |h| >= l3",
    "E3": "E3: D >= 2 l2",
}
MARGIN_NAMES: tuple[str, ...] = tuple(CONDITIONS)

# Eq. (2) divides by l_ins: within a micrometre of the RCM the closed form and its
# derivatives lose all precision (A grows like L / l_ins^2), so the scalar and the
# array paths could disagree about a tip there.  Such a tip is unreachable by
# definition; the reachable workspace starts some 175 mm deeper.
L_INS_MIN_MM = 1e-3

# A margin that cannot be evaluated because an earlier condition fails (h when
# E2 fails, E3 when h fails, everything but l_ins_max when l_ins = 0) is -inf:
# outside by an unknown amount, so thresholds and min() treat it as the worst
# case.  It is not listed as failing: the earlier condition is the reason.
UNDEFINED_MARGIN = -math.inf

# FK accepts a tip only if its joint residual |IKM(tip) - q| (q3 scaled by
# kinematics.q3_row_length_mm) is this small.  A root of E3 on the other branch of
# the working mode s3 misses q3 by far more (2 asin(D / 2 l2) - pi), except within
# float precision of the E3 boundary, where both branches meet.
FK_MAX_RESIDUAL_MM = 1e-6
# Newton refines a solved tip only if its joint residual is above this: at rounding level a
# step moves the tip by A^-1 times rounding noise and cannot make it better (next to a
# det(A) = 0 surface it makes it worse).
FK_REFINE_ABOVE_MM = 1e-12

#: Why forward kinematics finds no tip: condition name -> text (FKError.failing).
FK_CONDITIONS: dict[str, str] = {
    "working_mode": "s1 (q1 - q2) <= 0: no solution in the working mode s1",
    "h": "h: |q1 - q2| / 2 >= l3",
    "E2": "E2: |q1 - q2| / 2 >= l1 (no rho2 - l4 > 0)",
    "E3": "E3: no rho3 for this q3",
    "s3": "E3's rho3 gives q3 on the other branch of the working mode s3",
    "rcm": "the tip would be at or behind the RCM (|P| >= L - L_INS_MIN_MM)",
    "boundary": "the tip is on a reachability boundary",
    "start_tip": "q has two tips and the start tip, whose sign of det(A) chooses, is unreachable",
}

# numpy behind the names of the math module, so stage functions are written once.
_NP = types.SimpleNamespace(sqrt=np.sqrt, sin=np.sin, cos=np.cos, atan2=np.arctan2, asin=np.arcsin)


# --------------------------------------------------------------------------- errors and results
class NonFiniteInputError(ValueError):
    """A tip, velocity, acceleration or joint value was NaN or infinite."""


class UnreachableError(ValueError):
    """The tip is outside the reachable workspace of the reading.

    ``condition`` is the text of the first failing condition (:data:`CONDITIONS`),
    ``failing`` the names of all failing ones, ``margins`` all margins in mm,
    ``tip_mm`` the tip, ``index`` its index in an array call (None for one tip).
    """

    def __init__(self, tip_mm, failing: tuple[str, ...], margins: dict[str, float],
                 index: tuple[int, ...] | None = None, detail: str | None = None):
        self.tip_mm = tuple(float(c) for c in tip_mm)
        self.failing = failing
        self.condition = CONDITIONS[failing[0]] if failing else (detail or "numerically singular")
        self.margins = margins
        self.index = index
        where = f" (array index {index})" if index is not None else ""
        shown = (" (" + ", ".join(f"{n} = {_fmt_margin(margins[n])} mm" for n in failing)
                 + "; a margin must be > 0)") if failing else ""
        super().__init__(f"tip {_fmt_tip(self.tip_mm)} mm{where} is unreachable: {self.condition}{shown}")


class FKError(ValueError):
    """Forward kinematics found no tip for the joint values.

    ``failing`` names the conditions (:data:`FK_CONDITIONS`), ``reason`` says it
    with the numbers, ``index`` is the index of ``q`` in an array call (None for one).
    """

    def __init__(self, q, reason: str, iterations: int = 0, residual_mm: float | None = None,
                 failing: tuple[str, ...] = (), index: tuple[int, ...] | None = None):
        self.q = tuple(float(c) for c in q)
        self.reason = reason
        self.iterations = iterations
        self.residual_mm = residual_mm
        self.failing = failing
        self.index = index
        where = f" (array index {index})" if index is not None else ""
        super().__init__(f"forward kinematics of q = ({self.q[0]:.6g} mm, {self.q[1]:.6g} mm, "
                         f"{self.q[2]:.6g} rad){where}: {reason}")


def _fmt_tip(tip) -> str:
    return "[" + ", ".join(f"{c:.6g}" for c in tip) + "]"


def _fmt_margin(m: float) -> str:
    return "undefined" if m == UNDEFINED_MARGIN else f"{m:.6g}"


@dataclass(frozen=True, slots=True)
class JointState:
    """Joint position, velocity and acceleration for one tip state (plain floats)."""
    q1_mm: float
    q2_mm: float
    q3_rad: float
    dq1_mm_s: float
    dq2_mm_s: float
    dq3_rad_s: float
    ddq1_mm_s2: float
    ddq2_mm_s2: float
    ddq3_rad_s2: float
    det_A: float              # det(A), rows mm/mm, mm/mm, rad/mm
    det_A_normalised: float   # det(A) * q3_row_length_mm, dimensionless


class PointState(NamedTuple):
    """Joint position, det(A) and reachability margins of one tip at rest (no derivatives)."""
    q1_mm: float
    q2_mm: float
    q3_rad: float
    det_A_normalised: float
    margins: tuple[float, ...]   # MARGIN_NAMES order, mm, > 0 inside


@dataclass(frozen=True)
class Reachability:
    """Diagnosis of one tip: which conditions fail, the margins, the conditioning."""
    reachable: bool
    failing: tuple[str, ...]          # names from CONDITIONS, evaluation order
    margins_mm: dict[str, float] = field(default_factory=dict)
    det_A: float | None = None
    det_A_normalised: float | None = None
    condition_number: float | None = None   # 2-norm condition of diag(1, 1, q3_row_length) A

    @property
    def conditions(self) -> tuple[str, ...]:
        """The failing conditions as text."""
        return tuple(CONDITIONS[n] for n in self.failing)


# --------------------------------------------------------------------------- the formulas
@dataclass(frozen=True, slots=True)
class _Params:
    l0: float
    l1: float
    l2: float
    l3: float
    l4: float
    L: float
    s1: float
    s3: float
    q3_offset: float     # 0 for s3 = +1, pi for s3 = -1
    l1_sq: float
    l3_sq: float
    two_l2: float
    four_l2_sq: float
    row3_mm: float       # q3 row scale of the normalised A


class _Pose(NamedTuple):
    """Intermediate values of the closed form at one tip (floats or arrays)."""
    x: float
    y: float
    z: float
    l: float        # l_ins
    k: float        # P = k X
    u: float        # X_P + l0
    w: float        # Z_P
    rho1: float
    rho2: float
    rho3: float
    c: float        # rho2 - l4 = l1'
    h: float        # (q1 - q2) / 2
    l3p: float      # l3'
    sr: float       # sin rho3
    cr: float       # cos rho3
    a: float
    b: float
    D: float
    E: float        # sqrt(4 l2^2 - D^2) = 2 l2 cos(asin(D / 2 l2))
    q1: float
    q2: float
    q3: float


def _l_ins(xp, x, y, z):
    return xp.sqrt(x * x + y * y + z * z)


def _stage_rho(xp, p: _Params, x, y, z, l):
    """Eq. (2)-(3): P = k X and rho; needs l_ins > 0.  Returns (k, u, w, rho1, rho2, rho3, c, h^2)."""
    k = 1.0 - p.L / l
    u = k * x + p.l0
    w = k * z
    rho2 = xp.sqrt(u * u + w * w)
    c = rho2 - p.l4
    return k, u, w, k * y, rho2, xp.atan2(u, w), c, p.l1_sq - c * c   # E2 gives h^2 = l1^2 - c^2


def _stage_abd(xp, p: _Params, c, hh, rho3):
    """E3's coefficients; needs 0 <= h^2 <= l3^2.  Returns (|h|, l3', sin rho3, cos rho3, a, b, D)."""
    l3p = xp.sqrt(p.l3_sq - hh)
    sr, cr = xp.sin(rho3), xp.cos(rho3)
    a = l3p + c * sr
    b = c * cr
    return xp.sqrt(hh), l3p, sr, cr, a, b, xp.sqrt(a * a + b * b)


def _stage_q(xp, p: _Params, rho1, abs_h, a, b, D):
    """Closed form of E1-E3 in the working mode; needs D <= 2 l2.  Returns (h, E, q1, q2, q3)."""
    h = p.s1 * abs_h
    E = xp.sqrt(p.four_l2_sq - D * D)
    q3 = p.s3 * xp.asin(D / p.two_l2) - xp.atan2(b, a) + p.q3_offset
    return h, E, rho1 + h, rho1 - h, q3


def _margin_values(p: _Params, l, c, abs_h, D):
    """The margins in MARGIN_NAMES order (mm, > 0 inside)."""
    return (l - L_INS_MIN_MM, p.L - l, p.l1 - c, c, p.l3 - abs_h, p.two_l2 - D)


def _jet(p: _Params, s: _Pose, vx, vy, vz, ax, ay, az):
    """Time derivatives of q along X(t) with Xdot = v, Xddot = a, by the chain rule.

    Each intermediate y gets (ydot, yddot); square roots use y^2 = f:
    y ydot = fdot/2, y yddot + ydot^2 = fddot/2.  Returns
    (J v, H[v, v] + J a) as six components: Qdot and Qddot.
    """
    x, y, z, l, k, u, w, rho1, rho2, rho3, c, h, l3p, sr, cr, a, b, D, E, _, _, _ = s
    # l_ins and k = 1 - L / l
    ld = (x * vx + y * vy + z * vz) / l
    ldd = (vx * vx + vy * vy + vz * vz + x * ax + y * ay + z * az - ld * ld) / l
    kd = p.L * ld / (l * l)
    kdd = p.L * (ldd - 2.0 * ld * ld / l) / (l * l)
    # P = k X (rho1 = Y_P, u = X_P + l0, w = Z_P)
    ud = kd * x + k * vx
    udd = kdd * x + 2.0 * kd * vx + k * ax
    r1d = kd * y + k * vy
    r1dd = kdd * y + 2.0 * kd * vy + k * ay
    wd = kd * z + k * vz
    wdd = kdd * z + 2.0 * kd * vz + k * az
    # rho2 = |(u, w)|, rho3 = atan2(u, w); c = rho2 - l4
    cd = (u * ud + w * wd) / rho2
    cdd = (ud * ud + u * udd + wd * wd + w * wdd - cd * cd) / rho2
    r3d = (w * ud - u * wd) / (rho2 * rho2)
    r3dd = (w * udd - u * wdd) / (rho2 * rho2) - 2.0 * cd * r3d / rho2
    # h^2 = l1^2 - c^2, l3'^2 = l3^2 - h^2 = l3^2 - l1^2 + c^2
    hd = -c * cd / h
    hdd = -(cd * cd + c * cdd + hd * hd) / h
    l3d = c * cd / l3p
    l3dd = (cd * cd + c * cdd - l3d * l3d) / l3p
    # a = l3' + c sin rho3, b = c cos rho3
    srd, srdd = cr * r3d, cr * r3dd - sr * r3d * r3d
    crd, crdd = -sr * r3d, -sr * r3dd - cr * r3d * r3d
    ad = l3d + cd * sr + c * srd
    add = l3dd + cdd * sr + 2.0 * cd * srd + c * srdd
    bd = cd * cr + c * crd
    bdd = cdd * cr + 2.0 * cd * crd + c * crdd
    # D = |(a, b)|; alpha = asin(D / 2 l2) with E alphad = Dd; phi = atan2(b, a)
    Dd = (a * ad + b * bd) / D
    Ddd = (ad * ad + a * add + bd * bd + b * bdd - Dd * Dd) / D
    ald = Dd / E
    aldd = (Ddd + D * ald * ald) / E
    phd = (a * bd - b * ad) / (D * D)
    phdd = (a * bdd - b * add) / (D * D) - 2.0 * Dd * phd / D
    return (r1d + hd, r1d - hd, p.s3 * ald - phd,
            r1dd + hdd, r1dd - hdd, p.s3 * aldd - phdd)


def _det_a(p: _Params, s: _Pose):
    """det(A) = -det(dQ/dX) = 2 (dh/dc) (dq3/drho3) k^2 / rho2.

    dQ/dX factors as (dQ/drho)(drho/dP)(dP/dX) with determinants
    -2 (dh/dc)(dq3/drho3), 1/rho2 and k^2 (docs/kinematics.md).
    """
    dh_dc = -s.c / s.h
    dq3_drho3 = p.s3 * s.b * s.l3p / (s.D * s.E) + 1.0 - s.a * s.l3p / (s.D * s.D)
    return 2.0 * dh_dc * dq3_drho3 * s.k * s.k / s.rho2


# --------------------------------------------------------------------------- forward kinematics
# FK is the closed form run backwards, one equation at a time (docs/kinematics.md):
# E1 and h = (q1 - q2) / 2 give rho1 = (q1 + q2) / 2; E2 gives rho2 = l4 + sqrt(l1^2 - h^2);
# E3 with q3 known is one equation in rho3,
#     alpha sin rho3 - beta cos rho3 = kappa,   alpha = l3' - l2 sin q3,  beta = l2 cos q3,
#     kappa = (l2^2 - alpha^2 - beta^2 - c^2) / (2 c),   c = rho2 - l4,
# i.e. R sin(rho3 - phase) = kappa with R = |(alpha, beta)|: two roots per turn; and rho
# gives P and the tip (|P| = L - l_ins).  A root is a tip if the IKM of that tip is q (the
# working mode's s3 branch); of two such tips, one lies on each side of a det(A) = 0 surface.


class _FKRoots(NamedTuple):
    """Per q (arrays): E1-E3 solved for rho; ``rho3`` holds the two roots of E3 (or NaN)."""
    h: np.ndarray
    rho1: np.ndarray
    rho2: np.ndarray
    kappa_over_r: np.ndarray   # |.| > 1: E3 has no root
    rho3: tuple[np.ndarray, np.ndarray]


class _FKCandidate(NamedTuple):
    """One root of E3 as a tip (arrays over q): the tip, whether it is a tip of q, and why not."""
    rho3: np.ndarray
    tip: np.ndarray            # (n, 3)
    p_norm: np.ndarray         # |P| = L - l_ins
    reachable: np.ndarray      # the tip's closed form exists
    residual_mm: np.ndarray    # max |IKM(tip) - q|, q3 scaled; inf where not reachable
    det_a: np.ndarray          # det(A) at the tip (NaN where not reachable)
    q_of_tip: np.ndarray       # IKM(tip) (n, 3)

    @property
    def valid(self) -> np.ndarray:
        return self.reachable & (self.residual_mm <= FK_MAX_RESIDUAL_MM)


def _closed_form_masked(p: _Params, x, y, z) -> tuple[_Pose, np.ndarray]:
    """The closed form on arrays and where it holds (every margin > 0, q finite); no raise."""
    with np.errstate(all="ignore"):   # NaN where a stage is undefined; masked out
        l = _l_ins(_NP, x, y, z)
        k, u, w, rho1, rho2, rho3, c, hh = _stage_rho(_NP, p, x, y, z, l)
        abs_h, l3p, sr, cr, a, b, D = _stage_abd(_NP, p, c, hh, rho3)
        h, E, q1, q2, q3 = _stage_q(_NP, p, rho1, abs_h, a, b, D)
        ok = np.logical_and.reduce([m > 0 for m in _margin_values(p, l, c, abs_h, D)])
    # D = 0 (a, b both zero: possible only if l1 = l3) leaves q3 undefined.
    ok &= (D > 0) & np.isfinite(q1) & np.isfinite(q2) & np.isfinite(q3)
    return _Pose(x, y, z, l, k, u, w, rho1, rho2, rho3, c, h, l3p, sr, cr, a, b, D, E, q1, q2, q3), ok


def _fk_roots(p: _Params, q: np.ndarray) -> _FKRoots:
    """E1, E2 and the two roots of E3 for q (n, 3)."""
    q1, q2, q3 = q[:, 0], q[:, 1], q[:, 2]
    h = 0.5 * (q1 - q2)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.sqrt(p.l1_sq - h * h)              # E2: c = rho2 - l4 = l1'
        l3p = np.sqrt(p.l3_sq - h * h)
        alpha = l3p - p.l2 * np.sin(q3)
        beta = p.l2 * np.cos(q3)
        kappa = (p.l2 * p.l2 - alpha * alpha - beta * beta - c * c) / (2.0 * c)
        ratio = kappa / np.hypot(alpha, beta)
        phase = np.arctan2(beta, alpha)
        half = np.arcsin(ratio)                   # NaN where |ratio| > 1: no root
    return _FKRoots(h, 0.5 * (q1 + q2), p.l4 + c, ratio, (phase + half, phase + np.pi - half))


def _fk_candidate(p: _Params, q: np.ndarray, roots: _FKRoots, rho3: np.ndarray) -> _FKCandidate:
    """The tip of one root of E3 (Eq. 3 and 2 backwards) and its IKM check."""
    with np.errstate(invalid="ignore"):
        xp = roots.rho2 * np.sin(rho3) - p.l0
        zp = roots.rho2 * np.cos(rho3)
        n = np.sqrt(xp * xp + roots.rho1 * roots.rho1 + zp * zp)   # |P| = L - l_ins
        scale = (n - p.L) / n                                      # X = P / k, k = -|P| / l_ins
        tip = np.stack([xp * scale, roots.rho1 * scale, zp * scale], axis=-1)
        in_front = n < p.L - L_INS_MIN_MM                          # NaN compares False
        tip = np.where(in_front[:, None], tip, 0.0)
    s, ok = _closed_form_masked(p, tip[:, 0], tip[:, 1], tip[:, 2])
    ok &= in_front
    q_tip = np.stack([s.q1, s.q2, s.q3], axis=-1)
    with np.errstate(invalid="ignore"):
        residual = _fk_residual(p, q_tip, q)
        det = _det_a(p, s)
    ok &= np.isfinite(det)
    return _FKCandidate(rho3, tip, n, ok, np.where(ok, residual, np.inf), det, q_tip)


def _fk_residual(p: _Params, q_tip: np.ndarray, q: np.ndarray) -> np.ndarray:
    """max |IKM(tip) - q| with q3 scaled by the q3 row length (mm)."""
    d = np.abs(q_tip - q)
    return np.maximum(np.maximum(d[:, 0], d[:, 1]), p.row3_mm * d[:, 2])


def _fk_refine(p: _Params, q: np.ndarray, tip: np.ndarray, residual: np.ndarray,
               max_iterations: int, tolerance_mm: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Newton steps J dX = IKM(X) - q from the solved tips whose residual is above
    FK_REFINE_ABOVE_MM, each kept only if it lowers the residual and stays reachable; until
    the steps are <= tolerance_mm or nothing improves.  Returns the tips, their residuals
    and the iterations run."""
    active = np.isfinite(residual) & (residual > FK_REFINE_ABOVE_MM)
    it = 0
    while active.any() and it < max_iterations:
        it += 1
        s, _ = _closed_form_masked(p, tip[:, 0], tip[:, 1], tip[:, 2])
        with np.errstate(all="ignore"):
            cols = [_jet(p, s, *e, 0.0, 0.0, 0.0)[:3] for e in np.eye(3)]
        J = np.stack([np.stack(c, axis=-1) for c in cols], axis=-1)           # dq/dX = -A
        r = np.stack([s.q1, s.q2, s.q3], axis=-1) - q
        with np.errstate(all="ignore"):
            det = _det_a(p, s)
        usable = active & np.all(np.isfinite(J), axis=(1, 2)) & np.isfinite(det) & (det != 0.0)
        step = np.zeros_like(tip)
        if usable.any():
            step[usable] = np.linalg.solve(J[usable], r[usable][..., None])[..., 0]
        new = tip - step
        s_new, ok_new = _closed_form_masked(p, new[:, 0], new[:, 1], new[:, 2])
        res_new = np.where(ok_new, _fk_residual(p, np.stack([s_new.q1, s_new.q2, s_new.q3], -1), q),
                           np.inf)
        better = usable & (res_new < residual)
        tip = np.where(better[:, None], new, tip)
        residual = np.where(better, res_new, residual)
        active = better & (np.max(np.abs(step), axis=1) > tolerance_mm)
    return tip, residual, it


def _fk_choose(first: _FKCandidate, second: _FKCandidate,
               sign: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per q the tip of the root that is a tip of q; of two, the one with det(A)'s sign
    ``sign`` (the smaller residual if both or neither has it).  Residual inf: no tip."""
    a, b = first.valid, second.valid
    prefer_a = np.sign(first.det_a) == sign
    prefer_b = np.sign(second.det_a) == sign
    take_b = b & (~a | np.where(prefer_a == prefer_b, second.residual_mm < first.residual_mm, prefer_b))
    tip = np.where(take_b[:, None], second.tip, first.tip)
    residual = np.where(take_b, second.residual_mm, np.where(a, first.residual_mm, np.inf))
    return tip, residual


def _fk_det_sign(det_sign, shape: tuple) -> np.ndarray:
    sign = np.broadcast_to(np.asarray(det_sign, dtype=float), shape).reshape(-1)
    if not np.all((sign == 1.0) | (sign == -1.0)):
        raise ValueError(f"det_sign: expected +1 or -1 (the sign of det(A)), got {det_sign!r}")
    return sign


def _fk_joint_values(q) -> np.ndarray:
    qa = np.asarray(q, dtype=float)
    if qa.ndim == 0 or qa.shape[-1] != 3:
        raise ValueError(f"q: expected shape (..., 3) [q1_mm, q2_mm, q3_rad], got {qa.shape}")
    _require_finite(qa, "q")
    return qa


def _flat_index(i: int, shape: tuple) -> tuple[int, ...] | None:
    return None if shape == () else tuple(int(k) for k in np.unravel_index(i, shape))


# --------------------------------------------------------------------------- the model
class Kinematics:
    """Closed-form IKM, A, Adot, FK and reachability of the ATHENA parallel module."""

    def __init__(self, geometry: Geometry, kin: KinematicsConfig,
                 initial_tip_mm: tuple[float, float, float] | None = None):
        g = geometry
        self.geometry = geometry
        self.config = kin
        self.initial_tip_mm = None if initial_tip_mm is None else tuple(float(c) for c in initial_tip_mm)
        self._p = _Params(g.l0_mm, g.l1_mm, g.l2_mm, g.l3_mm, g.l4_mm, g.L_mm,
                          float(kin.s1), float(kin.s3), 0.0 if kin.s3 == 1 else math.pi,
                          g.l1_mm ** 2, g.l3_mm ** 2, 2.0 * g.l2_mm, 4.0 * g.l2_mm ** 2,
                          kin.q3_row_length_mm)

    @classmethod
    def from_config(cls, cfg: RobotConfig) -> "Kinematics":
        """The model of a validated config; its initial tip is FK's default start."""
        return cls(cfg.geometry, cfg.kinematics, cfg.initial_tip_mm)

    # ------------------------------------------------------------------ Eq. (1)
    def rcm_from_tip(self, tip_mm):
        """Eq. (1) inverse: (psi_rad, theta_rad, l_ins_mm) of a tip (floats or arrays)."""
        x, y, z = _components(tip_mm, "tip_mm")
        return np.arctan2(y, x), np.arctan2(-z, np.hypot(x, y)), np.sqrt(x * x + y * y + z * z)

    def tip_from_rcm(self, psi_rad, theta_rad, l_ins_mm):
        """Eq. (1): tip (..., 3) in mm from the RCM parameters."""
        psi, theta, l_ins = np.broadcast_arrays(*(np.asarray(v, dtype=float)
                                                  for v in (psi_rad, theta_rad, l_ins_mm)))
        _require_finite(np.stack([psi, theta, l_ins], axis=-1), "RCM parameters")
        return np.stack([l_ins * np.cos(psi) * np.cos(theta), l_ins * np.sin(psi) * np.cos(theta),
                         -l_ins * np.sin(theta)], axis=-1)

    # ------------------------------------------------------------------ Eq. (2)-(5)
    def rho(self, tip_mm):
        """Eq. (2)-(3): (rho1_mm, rho2_mm, rho3_rad); needs l_ins > L_INS_MIN_MM."""
        x, y, z = _components(tip_mm, "tip_mm")
        l = _l_ins(_NP, x, y, z)
        ok = l > L_INS_MIN_MM
        if not np.all(ok):
            self._raise_first(np.stack([x, y, z], axis=-1), ok)
        _, _, _, rho1, rho2, rho3, _, _ = _stage_rho(_NP, self._p, x, y, z, l)
        return rho1, rho2, rho3

    def ik(self, tip_mm) -> np.ndarray:
        """Closed-form IKM: q = [q1_mm, q2_mm, q3_rad], shape (..., 3) like the tip.

        Raises UnreachableError (for the first unreachable tip of an array),
        never returns NaN.
        """
        s = self._poses(tip_mm)
        return np.stack([s.q1, s.q2, s.q3], axis=-1)

    def jacobian(self, tip_mm) -> np.ndarray:
        """A (..., 3, 3) with Qdot = -A Xdot (rows q1, q2, q3; columns x, y, z)."""
        s = self._poses(tip_mm)
        cols = [self._jet_q(s, *e, 0.0, 0.0, 0.0)[:3] for e in np.eye(3)]
        return -np.stack([np.stack(c, axis=-1) for c in cols], axis=-1)

    def jacobian_dot(self, tip_mm, v_mm_s) -> np.ndarray:
        """Adot (..., 3, 3) along tip velocity v, with Qddot = -(Adot Xdot + A Xddot).

        Column j is -H[v, e_j] (H the second derivative of q), from the exact
        second-order jets by polarisation: 4 s H[v, e] = H[v + s e] - H[v - s e].
        """
        s = self._poses(tip_mm)
        v = np.broadcast_to(np.asarray(v_mm_s, dtype=float), np.shape(s.x) + (3,))
        _require_finite(v, "v_mm_s")
        speed = np.linalg.norm(v, axis=-1)
        scale = np.where(speed > 0, speed, 1.0)   # |s e| = |v| keeps both jets the same size
        cols = []
        for e in np.eye(3):
            plus = v + scale[..., None] * e
            minus = v - scale[..., None] * e
            h_plus = self._jet_q(s, plus[..., 0], plus[..., 1], plus[..., 2], 0.0, 0.0, 0.0)[3:]
            h_minus = self._jet_q(s, minus[..., 0], minus[..., 1], minus[..., 2], 0.0, 0.0, 0.0)[3:]
            cols.append(np.stack([(hm - hp) / (4.0 * scale) for hp, hm in zip(h_plus, h_minus, strict=True)], axis=-1))
        return np.stack(cols, axis=-1)

    def det_a(self, tip_mm):
        """det(A) in mm/rad units (closed product form), float or array."""
        return _det_a(self._p, self._poses(tip_mm))

    # ------------------------------------------------------------------ the hot path
    def joint_state(self, x_mm: float, y_mm: float, z_mm: float,
                    vx: float, vy: float, vz: float,
                    ax: float, ay: float, az: float) -> JointState:
        """Q, Qdot, Qddot and det(A) for one tip state (mm, mm/s, mm/s^2), plain floats.

        The per-cycle path: math on floats, no numpy.  Raises UnreachableError
        for a tip outside the workspace and NonFiniteInputError for NaN/inf input.
        """
        p = self._p
        s = self._pose(x_mm, y_mm, z_mm)
        if s is None:
            raise self._unreachable((x_mm, y_mm, z_mm))
        dq1, dq2, dq3, ddq1, ddq2, ddq3 = _jet(p, s, vx, vy, vz, ax, ay, az)
        det = _det_a(p, s)
        # One check covers NaN/inf input and overflow within float precision of a boundary.
        if not math.isfinite(dq1 + dq2 + dq3 + ddq1 + ddq2 + ddq3 + det):
            raise self._non_finite((x_mm, y_mm, z_mm), (vx, vy, vz), (ax, ay, az))
        return JointState(s.q1, s.q2, s.q3, dq1, dq2, dq3, ddq1, ddq2, ddq3, det, det * p.row3_mm)

    def a_rows(self, x_mm: float, y_mm: float, z_mm: float) -> tuple[tuple[float, float, float], ...]:
        """The rows of A (Qdot = -A Xdot; rows q1, q2, q3, columns x, y, z) at one tip, plain
        floats: the same values as :meth:`jacobian`, from one pass of the closed form and the
        first-order jet along each axis.  Raises like :meth:`joint_state`."""
        p = self._p
        s = self._pose(x_mm, y_mm, z_mm)
        if s is None:
            raise self._unreachable((x_mm, y_mm, z_mm))
        cx = _jet(p, s, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        cy = _jet(p, s, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)
        cz = _jet(p, s, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
        rows = tuple((-cx[i], -cy[i], -cz[i]) for i in range(3))
        if not math.isfinite(sum(rows[0]) + sum(rows[1]) + sum(rows[2])):
            raise self._non_finite((x_mm, y_mm, z_mm), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        return rows

    def point_state(self, x_mm: float, y_mm: float, z_mm: float) -> PointState:
        """Q, det(A) normalised and the margins of one reachable tip, from one pass of the
        closed form (the watchdog's point checks: no jet, margins without a second pass).

        The same formulas and values as :meth:`joint_state` and :meth:`margins`; raises
        UnreachableError for a tip outside the workspace or det(A) not finite there.
        """
        p = self._p
        s = self._pose(x_mm, y_mm, z_mm)
        if s is None:
            raise self._unreachable((x_mm, y_mm, z_mm))
        det = _det_a(p, s)
        if not math.isfinite(det):
            raise self._non_finite((x_mm, y_mm, z_mm), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        return PointState(s.q1, s.q2, s.q3, det * p.row3_mm,
                          _margin_values(p, s.l, s.c, abs(s.h), s.D))

    def margins(self, tip_mm) -> dict[str, float]:
        """Reachability margins in mm (> 0 inside), keys MARGIN_NAMES, for one tip.

        A margin not evaluable because an earlier condition fails is -inf.
        """
        x, y, z = _one_tip(tip_mm)
        return dict(zip(MARGIN_NAMES, self._margins(x, y, z), strict=True))

    def margin_values(self, x_mm: float, y_mm: float, z_mm: float) -> tuple[float, ...]:
        """The values of :meth:`margins` in MARGIN_NAMES order for a finite float tip (the
        watchdog's per-cycle path: no dict), bit for bit; a function of the tip alone."""
        return self._margins(x_mm, y_mm, z_mm)

    def diagnose(self, tip_mm) -> Reachability:
        """Reachability of one finite tip: failing conditions, margins, det(A), conditioning.

        Never raises for a finite tip (NonFiniteInputError otherwise).
        """
        x, y, z = _one_tip(tip_mm)
        m = dict(zip(MARGIN_NAMES, self._margins(x, y, z), strict=True))
        failing = _failing(m)
        if failing:
            return Reachability(False, failing, m)
        # The closed form (or numpy's last bit in jacobian) may still refuse a tip whose
        # margins are > 0 by a few ulps, or its derivatives may overflow there.
        det = cond = math.nan
        s = self._pose(x, y, z)
        if s is not None:
            det = _det_a(self._p, s)
            try:
                cond = float(np.linalg.cond(np.diag([1.0, 1.0, self._p.row3_mm]) @ self.jacobian((x, y, z))))
            except UnreachableError:
                pass
        if not (math.isfinite(det) and math.isfinite(cond)):
            # Within float precision of a boundary: not reachable, no numbers to show.
            return Reachability(False, (), m)
        return Reachability(True, (), m, det, det * self._p.row3_mm, cond)

    # ------------------------------------------------------------------ FK
    def fk(self, q, tip_guess_mm=None, *, det_sign=None) -> np.ndarray:
        """Tip (mm) whose IKM is q = [q1_mm, q2_mm, q3_rad], shape (3,) or (..., 3) like q.

        Solved, not searched: E1 and E2 give rho1 and rho2, E3 gives rho3 (two roots
        per turn), rho gives the tip; Newton steps with A then refine it (at most
        ``kinematics.fk_max_iterations``, until a step is <= ``kinematics.fk_tolerance_mm``).
        Where q has two tips, one on each side of a det(A) = 0 surface, the one whose
        det(A) has the sign ``det_sign`` (+1 or -1) is returned; by default the sign at
        ``tip_guess_mm`` (default: the configured initial tip), which must then be reachable.
        Raises FKError for the first q without a tip, naming the conditions that fail.
        """
        qa = _fk_joint_values(q)
        shape = qa.shape[:-1]
        flat = qa.reshape(-1, 3)
        sign = None if det_sign is None else _fk_det_sign(det_sign, shape)
        p = self._p
        roots = _fk_roots(p, flat)
        first, second = (_fk_candidate(p, flat, roots, r) for r in roots.rho3)
        found = first.valid | second.valid
        if not found.all():
            raise self._fk_error(flat, roots, (first, second), int(np.argmin(found)), shape)
        two = first.valid & second.valid
        if sign is None:
            sign = self._fk_start_sign(flat, shape, tip_guess_mm, two)
        tip, residual = _fk_choose(first, second, sign)
        tip, _, _ = _fk_refine(p, flat, tip, residual, self.config.fk_max_iterations,
                               self.config.fk_tolerance_mm)
        return tip.reshape(qa.shape)

    def fk_tips(self, q) -> tuple[np.ndarray, ...]:
        """Every tip whose IKM is the one q = [q1_mm, q2_mm, q3_rad]: none, one, or two (one
        on each side of a det(A) = 0 surface), in the order of E3's roots, refined like fk's."""
        qa = _fk_joint_values(q)
        if qa.shape != (3,):
            raise ValueError(f"q: expected one [q1_mm, q2_mm, q3_rad], got shape {qa.shape}")
        flat = qa.reshape(1, 3)
        roots = _fk_roots(self._p, flat)
        tips = []
        for rho3 in roots.rho3:
            cand = _fk_candidate(self._p, flat, roots, rho3)
            if cand.valid[0]:
                tip, _, _ = _fk_refine(self._p, flat, cand.tip, cand.residual_mm,
                                       self.config.fk_max_iterations, self.config.fk_tolerance_mm)
                tips.append(tip[0])
        return tuple(tips)

    def reachable(self, tip_mm) -> np.ndarray:
        """Whether each tip of shape (3,) or (..., 3) is reachable (bool array of shape (...)):
        the rule of :meth:`ik`, which raises where this is False."""
        x, y, z = _components(tip_mm, "tip_mm")
        return _closed_form_masked(self._p, x, y, z)[1]

    def _fk_start_sign(self, q: np.ndarray, shape: tuple, tip_guess_mm,
                       needed: np.ndarray) -> np.ndarray:
        """det(A)'s sign at the start tip, per q (flat); it must be known where ``needed``
        (where q has two tips), and is 0 elsewhere."""
        sign = np.zeros(len(q))
        if not needed.any():
            return sign
        guess = self.initial_tip_mm if tip_guess_mm is None else tip_guess_mm
        i = int(np.argmax(needed))
        if guess is None:
            raise ValueError(f"fk: q = {q[i].tolist()} has two tips (one each side of det(A) = 0); "
                             "give tip_guess_mm or det_sign to choose (no configured initial tip)")
        g = np.asarray(guess, dtype=float)
        if g.ndim == 0 or g.shape[-1] != 3:
            raise ValueError(f"tip_guess_mm: expected shape (..., 3) [x, y, z], got {g.shape}")
        _require_finite(g, "tip_guess_mm")
        flat = np.broadcast_to(g, shape + (3,)).reshape(-1, 3)
        s, ok = _closed_form_masked(self._p, flat[:, 0], flat[:, 1], flat[:, 2])
        with np.errstate(all="ignore"):
            det = _det_a(self._p, s)
        ok &= np.isfinite(det) & (det != 0.0)
        if not ok[needed].all():
            i = int(np.argmax(needed & ~ok))
            raise FKError(q[i], f"q has two tips (one each side of det(A) = 0) and the start tip "
                                f"{_fmt_tip(flat[i])} mm (tip_guess_mm), whose sign of det(A) "
                                f"chooses between them, is unreachable: "
                                f"{self._unreachable(tuple(flat[i])).condition}",
                          failing=("start_tip",), index=_flat_index(i, shape))
        return np.where(needed, np.sign(np.where(ok, det, 0.0)), 0.0)

    def _fk_error(self, q: np.ndarray, roots: _FKRoots, cands, i: int, shape: tuple) -> FKError:
        """Why q[i] has no tip, with the numbers."""
        p = self._p
        qi, h = q[i], float(roots.h[i])
        index = _flat_index(i, shape)
        if not p.s1 * h > 0:
            return FKError(qi, f"q1 - q2 = {qi[0] - qi[1]:.6g} mm has no solution in working mode "
                               f"s1 = {int(p.s1)} (needs s1 (q1 - q2) > 0)", failing=("working_mode",),
                           index=index)
        if not abs(h) < p.l3:
            return FKError(qi, f"|q1 - q2| / 2 = {abs(h):.6g} mm is not < l3 = {p.l3:g} mm",
                           failing=("h",), index=index)
        if not abs(h) < p.l1:
            return FKError(qi, f"|q1 - q2| / 2 = {abs(h):.6g} mm is not < l1 = {p.l1:g} mm: E2 has "
                               "no rho2", failing=("E2",), index=index)
        ratio = float(roots.kappa_over_r[i])
        if not abs(ratio) <= 1.0:
            return FKError(qi, f"E3 has no rho3 for q3 = {qi[2]:.6g} rad at h = {h:.6g} mm "
                               f"(kappa / R = {ratio:.6g}, needs |kappa / R| <= 1)",
                           failing=("E3",), index=index)
        failing, parts = [], []
        for cand in cands:
            name, why = self._fk_why_not(cand, i, qi)
            failing.append(name)
            parts.append(f"root rho3 = {float(cand.rho3[i]):.6g} rad: {why}")
        return FKError(qi, "no tip: " + "; ".join(parts), failing=tuple(dict.fromkeys(failing)),
                       index=index)

    def _fk_why_not(self, cand: _FKCandidate, i: int, qi: np.ndarray) -> tuple[str, str]:
        p = self._p
        n = float(cand.p_norm[i])
        if not n < p.L - L_INS_MIN_MM:
            return "rcm", (f"|P| = {n:.6g} mm puts the tip at or behind the RCM (needs |P| < "
                           f"L = {p.L:g} mm)")
        tip = tuple(float(c) for c in cand.tip[i])
        if not cand.reachable[i]:
            return "boundary", (f"the tip {_fmt_tip(tip)} mm is unreachable: "
                                f"{self._unreachable(tip).condition}")
        return "s3", (f"the tip {_fmt_tip(tip)} mm has q3 = {float(cand.q_of_tip[i, 2]):.6g} rad in the "
                      f"working mode s3 = {int(p.s3)}, not {float(qi[2]):.6g} rad (a root on the other branch)")

    # ------------------------------------------------------------------ internals
    def _pose(self, x: float, y: float, z: float) -> _Pose | None:
        """The closed form for one tip with math floats; None if a margin is <= 0."""
        p = self._p
        l = _l_ins(math, x, y, z)
        if not (L_INS_MIN_MM < l < p.L):
            return None
        k, u, w, rho1, rho2, rho3, c, hh = _stage_rho(math, p, x, y, z, l)
        if not (0.0 < c < p.l1 and hh < p.l3_sq):
            return None
        abs_h, l3p, sr, cr, a, b, D = _stage_abd(math, p, c, hh, rho3)
        if not (abs_h < p.l3 and 0.0 < D < p.two_l2):   # D = 0 is possible only if l1 = l3
            return None
        h, E, q1, q2, q3 = _stage_q(math, p, rho1, abs_h, a, b, D)
        return _Pose(x, y, z, l, k, u, w, rho1, rho2, rho3, c, h, l3p, sr, cr, a, b, D, E, q1, q2, q3)

    def _margins(self, x: float, y: float, z: float) -> tuple[float, ...]:
        p = self._p
        l = _l_ins(math, x, y, z)
        if not l > L_INS_MIN_MM:
            return (l - L_INS_MIN_MM, p.L - l) + (UNDEFINED_MARGIN,) * 4
        _, _, _, _, _, rho3, c, hh = _stage_rho(math, p, x, y, z, l)
        if hh < 0:
            return (l - L_INS_MIN_MM, p.L - l, p.l1 - c, c) + (UNDEFINED_MARGIN,) * 2
        if hh > p.l3_sq:
            return (l - L_INS_MIN_MM, p.L - l, p.l1 - c, c, p.l3 - math.sqrt(hh), UNDEFINED_MARGIN)
        abs_h, _, _, _, _, _, D = _stage_abd(math, p, c, hh, rho3)
        return _margin_values(p, l, c, abs_h, D)

    def _poses(self, tip_mm) -> _Pose:
        """The closed form on arrays (shape (...,) per field); raises for the first unreachable tip."""
        x, y, z = _components(tip_mm, "tip_mm")
        pose, ok = _closed_form_masked(self._p, x, y, z)
        if not np.all(ok):
            self._raise_first(np.stack([x, y, z], axis=-1), ok)
        return pose

    def _jet_q(self, s: _Pose, vx, vy, vz, ax, ay, az):
        """The jet on arrays; overflow (a tip within float precision of a boundary) raises."""
        with np.errstate(all="ignore"):
            out = _jet(self._p, s, vx, vy, vz, ax, ay, az)
        finite = np.logical_and.reduce([np.isfinite(o) for o in out])
        if not np.all(finite):
            idx = tuple(int(i) for i in np.argwhere(~finite)[0]) if finite.ndim else None
            tips = np.stack([s.x, s.y, s.z], axis=-1)
            tip = tips[idx] if idx is not None else tips
            raise UnreachableError(tip, (), self.margins(tip), idx,
                                   detail="derivatives overflow: the tip is within float precision of a boundary")
        return out

    def _raise_first(self, tips: np.ndarray, ok: np.ndarray):
        idx = tuple(int(i) for i in np.argwhere(~np.asarray(ok))[0]) if np.ndim(ok) else None
        tip = tips[idx] if idx is not None else tips
        raise self._unreachable(tuple(tip), idx)

    def _unreachable(self, tip, index=None) -> UnreachableError:
        # Margins only (no A here: diagnose -> jacobian -> _unreachable must not recurse).
        m = self.margins(tip)
        failing = _failing(m)
        if failing:
            return UnreachableError(tip, failing, m, index)
        return UnreachableError(tip, (), m, index, detail="the tip is within float precision of a boundary")

    def _non_finite(self, tip, v, a) -> ValueError:
        for name, vec in (("tip_mm", tip), ("v_mm_s", v), ("a_mm_s2", a)):
            if not all(math.isfinite(c) for c in vec):
                return NonFiniteInputError(f"joint_state: {name} = {list(vec)} is not finite")
        return self._unreachable(tip)


def _failing(margins: dict[str, float]) -> tuple[str, ...]:
    """Names of the conditions that fail (margin <= 0); undefined margins follow from an earlier one."""
    return tuple(n for n in MARGIN_NAMES if not margins[n] > 0 and margins[n] != UNDEFINED_MARGIN)


# --------------------------------------------------------------------------- input checks
def _require_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(np.atleast_1d(arr)))[0]
        raise NonFiniteInputError(f"{name}: NaN or inf at index {tuple(int(i) for i in bad)}")


def _components(tip_mm, name: str):
    t = np.asarray(tip_mm, dtype=float)
    if t.ndim == 0 or t.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3) [x, y, z], got {t.shape}")
    _require_finite(t, name)
    return t[..., 0], t[..., 1], t[..., 2]


def _one_tip(tip_mm) -> tuple[float, float, float]:
    try:
        x, y, z = (float(c) for c in tip_mm)
    except (TypeError, ValueError):
        raise ValueError(f"tip_mm: expected three numbers [x, y, z], got {tip_mm!r}") from None
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise NonFiniteInputError(f"tip_mm = {[x, y, z]} is not finite")
    return x, y, z
