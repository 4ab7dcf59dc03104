"""ATHENA inverse kinematics (seed Eq. 1-6) as read in ``docs/kinematics.md``.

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

# FK accepts a Newton solution only if the joint residual (q3 scaled by
# kinematics.q3_row_length_mm) is this small: a guard against a stall at a
# singular A, where the steps are tiny but the residual is not.
FK_MAX_RESIDUAL_MM = 1e-6
# Damped Newton: halve a step that leaves the workspace or raises the residual, at most this often.
_FK_MAX_HALVINGS = 40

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
    """Forward kinematics found no tip for the joint values (no solution or no convergence)."""

    def __init__(self, q, reason: str, iterations: int = 0, residual_mm: float | None = None):
        self.q = tuple(float(c) for c in q)
        self.reason = reason
        self.iterations = iterations
        self.residual_mm = residual_mm
        super().__init__(f"forward kinematics of q = ({self.q[0]:.6g} mm, {self.q[1]:.6g} mm, "
                         f"{self.q[2]:.6g} rad): {reason}")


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
        self._last_pose: _Pose | None = None     # joint_state's last closed form (margin_values)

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
            cols.append(np.stack([(hm - hp) / (4.0 * scale) for hp, hm in zip(h_plus, h_minus)], axis=-1))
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
        self._last_pose = s
        dq1, dq2, dq3, ddq1, ddq2, ddq3 = _jet(p, s, vx, vy, vz, ax, ay, az)
        det = _det_a(p, s)
        # One check covers NaN/inf input and overflow within float precision of a boundary.
        if not math.isfinite(dq1 + dq2 + dq3 + ddq1 + ddq2 + ddq3 + det):
            raise self._non_finite((x_mm, y_mm, z_mm), (vx, vy, vz), (ax, ay, az))
        return JointState(s.q1, s.q2, s.q3, dq1, dq2, dq3, ddq1, ddq2, ddq3, det, det * p.row3_mm)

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
        return dict(zip(MARGIN_NAMES, self._margins(x, y, z)))

    def margin_values(self, x_mm: float, y_mm: float, z_mm: float) -> tuple[float, ...]:
        """The values of :meth:`margins` in MARGIN_NAMES order for a finite float tip (the
        watchdog's per-cycle path: no dict).  The tip of the last :meth:`joint_state` call
        reuses that call's closed form (the same stage values, so the same margins)."""
        s = self._last_pose
        if s is not None and s.x == x_mm and s.y == y_mm and s.z == z_mm:
            return _margin_values(self._p, s.l, s.c, abs(s.h), s.D)
        return self._margins(x_mm, y_mm, z_mm)

    def diagnose(self, tip_mm) -> Reachability:
        """Reachability of one finite tip: failing conditions, margins, det(A), conditioning.

        Never raises for a finite tip (NonFiniteInputError otherwise).
        """
        x, y, z = _one_tip(tip_mm)
        m = dict(zip(MARGIN_NAMES, self._margins(x, y, z)))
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
    def fk(self, q, tip_guess_mm=None) -> np.ndarray:
        """Tip (mm) whose IKM is q = [q1_mm, q2_mm, q3_rad] (shape (3,) or (..., 3)).

        Damped Newton with A from ``tip_guess_mm`` (default: the configured
        initial tip), at most ``kinematics.fk_max_iterations`` iterations; done
        when a step is <= ``kinematics.fk_tolerance_mm`` and the joint residual
        (q3 scaled by q3_row_length_mm) <= FK_MAX_RESIDUAL_MM.  Raises FKError.
        """
        qa = np.asarray(q, dtype=float)
        if qa.shape[-1:] != (3,):
            raise ValueError(f"q: expected shape (..., 3) [q1_mm, q2_mm, q3_rad], got {qa.shape}")
        _require_finite(qa, "q")
        guess = self.initial_tip_mm if tip_guess_mm is None else tip_guess_mm
        if guess is None:
            raise ValueError("fk: no tip_guess_mm and no configured initial tip to start from")
        guess = np.broadcast_to(np.asarray(guess, dtype=float), qa.shape)
        _require_finite(guess, "tip_guess_mm")
        out = np.empty_like(qa)
        for idx in np.ndindex(qa.shape[:-1]):
            out[idx] = self._fk_one(qa[idx], guess[idx])
        return out

    def _fk_one(self, q: np.ndarray, guess: np.ndarray) -> np.ndarray:
        p = self._p
        h = 0.5 * (q[0] - q[1])
        if not p.s1 * h > 0:
            raise FKError(q, f"q1 - q2 = {q[0] - q[1]:.6g} mm has no solution in working mode "
                             f"s1 = {int(p.s1)} (needs s1 (q1 - q2) > 0)")
        if not abs(h) < p.l3:
            raise FKError(q, f"|q1 - q2| / 2 = {abs(h):.6g} mm is not < l3 = {p.l3:g} mm")
        weight = np.array([1.0, 1.0, p.row3_mm])

        def residual(tip):   # weighted q(tip) - q, or None outside the workspace
            s = self._pose(*tip)
            return None if s is None else (np.array([s.q1, s.q2, s.q3]) - q) * weight

        x = np.array(guess, dtype=float)
        r = residual(x)
        if r is None:
            raise FKError(q, f"the start tip {_fmt_tip(x)} mm is unreachable: "
                             f"{self._unreachable(tuple(x)).condition}")
        tol = self.config.fk_tolerance_mm
        for it in range(1, self.config.fk_max_iterations + 1):
            # q(x - dx) = q(x) - J dx = q  =>  J dx = r, J = -A
            try:
                dx = np.linalg.solve(-self.jacobian(x), r / weight)
            except (np.linalg.LinAlgError, UnreachableError) as exc:
                raise FKError(q, f"A is singular at {_fmt_tip(x)} mm ({exc})", it,
                              float(np.linalg.norm(r))) from None
            step = 1.0
            for _ in range(_FK_MAX_HALVINGS):
                x_new = x - step * dx
                r_new = residual(x_new)
                if r_new is not None and (step * np.linalg.norm(dx) <= tol
                                          or np.linalg.norm(r_new) < np.linalg.norm(r)):
                    break
                step *= 0.5
            else:
                raise FKError(q, f"no Newton step from {_fmt_tip(x)} mm stays in the workspace and "
                                 "lowers the residual (no tip for these joint values near the start)",
                              it, float(np.linalg.norm(r)))
            x, r = x_new, r_new
            if step * np.linalg.norm(dx) <= tol and np.linalg.norm(r) <= FK_MAX_RESIDUAL_MM:
                return x
        raise FKError(q, f"no convergence in {self.config.fk_max_iterations} iterations "
                         f"(last tip {_fmt_tip(x)} mm)", self.config.fk_max_iterations,
                      float(np.linalg.norm(r)))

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
        p = self._p
        x, y, z = _components(tip_mm, "tip_mm")
        with np.errstate(all="ignore"):   # NaN where a stage is undefined; masked out below
            l = _l_ins(_NP, x, y, z)
            k, u, w, rho1, rho2, rho3, c, hh = _stage_rho(_NP, p, x, y, z, l)
            abs_h, l3p, sr, cr, a, b, D = _stage_abd(_NP, p, c, hh, rho3)
            h, E, q1, q2, q3 = _stage_q(_NP, p, rho1, abs_h, a, b, D)
            ok = np.logical_and.reduce([m > 0 for m in _margin_values(p, l, c, abs_h, D)])
        # D = 0 (a, b both zero: possible only if l1 = l3) leaves q3 undefined.
        ok &= (D > 0) & np.isfinite(q1) & np.isfinite(q2) & np.isfinite(q3)
        if not np.all(ok):
            self._raise_first(np.stack([x, y, z], axis=-1), ok)
        return _Pose(x, y, z, l, k, u, w, rho1, rho2, rho3, c, h, l3p, sr, cr, a, b, D, E, q1, q2, q3)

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
