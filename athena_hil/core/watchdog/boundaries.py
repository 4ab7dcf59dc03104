"""The watchdog's boundaries: margins, their gradients, inward normals and tip distances.

Every boundary is a margin m(X) > 0 inside, in its own unit: the workspace limits
(l_ins range, cone around the RCM, optional box; mm), the kinematic reachability
margins (mm of the reading's quantities), the joint position limits of q1..q3
(through the IKM) and |det A| against det_stop.  With its gradient g (forward
differences, refreshed as the tip moves) a margin becomes a tip distance
d = m / |g| - clearance and an inward normal n = g / |g|.
"""

from __future__ import annotations

import math
from typing import Sequence

from athena_hil.config import AXIS_NAMES, RobotConfig
from athena_hil.core.kinematics import JointState, Kinematics, UnreachableError

# Gradients are re-estimated when the tip has moved this far (max-norm, mm) from
# where they were estimated; in between the margins are evaluated exactly and
# only their directions are reused.
GRADIENT_REFRESH_MM = 0.5
_FD_STEP_MM = 1e-3
# The det(A) boundary sits this fraction of the warning band above det_stop,
# so the scaled approach ends at rest before the hard stop triggers.
DET_CLEARANCE_FRACTION = 0.1
# Slack of the crossing checks (mm, or the margin's unit for the exact rest point).
EPS_MM = 1e-9
NO_DIRECTION = (0.0, 0.0, 0.0)


class Boundaries:
    """Every boundary of one run and its state at the smoother's tip.

    Layout (indices into every per-boundary list): the workspace limits first (the
    box faces at ``box_first:box_end``), then the kinematic margins, the joint limits
    (``j0 + 2k``: q_{k+1} min, ``j0 + 2k + 1``: max) and ``det_index`` last.

    State that crosses ticks, all refreshed by :meth:`update` at the tip:

    - ``m``: the margins at the tip (native units), exact every update;
    - ``g``, ``gn``, ``n``: the gradients (native units per mm), their norms and the
      inward unit normals, estimated at ``gradient_tip`` and reused until the tip has
      moved GRADIENT_REFRESH_MM from there;
    - ``far``: per boundary the tip distance below which it is considered (with the
      gradients: the det(A) warning band as a tip distance);
    - ``d``: the tip distances to the boundaries minus their clearances (mm);
    - ``det_sign``: the sign of det A at the first checked setpoint (0.0 before it),
      the side of the det_A boundary the run keeps to.

    ``mx`` is scratch space for margins elsewhere (gradient steps, a stop's rest point).
    """

    def __init__(self, cfg: RobotConfig, kinematics: Kinematics, *, far_mm: float, reach_mm: float):
        """``far_mm``: the distance beyond which a boundary cannot limit anything (a stop's
        reach plus the slowdown zone); ``reach_mm``: how far any stop can reach."""
        self.kin = kinematics
        wd = cfg.watchdog
        lim = cfg.limits
        ws = lim.workspace
        names: list[str] = ["l_ins_min", "l_ins_max", "cone"]
        clear: list[float] = [wd.limit_clearance_mm] * 3
        self._box = ws.box_mm
        self.box_first = len(names)
        if self._box is not None:
            for axis in "xyz":
                names += [f"box.{axis}_min", f"box.{axis}_max"]
                clear += [wd.limit_clearance_mm] * 2
        self.box_end = len(names)
        kin_names = tuple(kinematics.margins(cfg.initial_tip_mm))
        names += [f"kinematic.{n}" for n in kin_names]
        clear += [wd.kinematic_margin_mm] * len(kin_names)
        self.j0 = len(names)
        for axis in AXIS_NAMES[:3]:
            names += [f"{axis}_min", f"{axis}_max"]
            clear += [wd.limit_clearance_mm] * 2
        self.det_index = len(names)
        names.append("det_A")
        clear.append(0.0)
        self.names: tuple[str, ...] = tuple(names)
        self.clear = clear
        n = len(names)
        self.m = [0.0] * n
        self.mx = [0.0] * n
        self._stepped = ([0.0] * n, [0.0] * n, [0.0] * n)   # the margins one FD step along x, y, z
        self.g = [[0.0, 0.0, 0.0] for _ in range(n)]
        self.gn = [0.0] * n
        self.n = [NO_DIRECTION] * n
        self.d = [0.0] * n
        self.far = [0.0] * n
        self.gradient_tip: tuple[float, float, float] | None = None
        self.det_sign = 0.0

        self._l_ins = ws.l_ins_mm
        self._cone_axis = ws.cone_axis
        self._cone_sin = math.sin(ws.cone_half_angle_rad)
        self._cone_cos = math.cos(ws.cone_half_angle_rad)
        self._q123_limits = tuple(lim.joints.position[:3])
        self.det_stop = wd.det_stop
        self.det_warn = wd.det_warn
        self.det_clear = DET_CLEARANCE_FRACTION * (wd.det_warn - wd.det_stop)
        self._far_mm = far_mm
        self._reach_mm = reach_mm

    # ------------------------------------------------------------------ the tip
    def update(self, x: float, y: float, z: float, js: JointState) -> list[int]:
        """The margins, distances (and when the tip has moved far enough, the gradients) at
        tip (x, y, z) with its IKM ``js``; return the nearby boundaries, nearest first
        (empty: the far field, nothing can limit the command)."""
        m = self.m
        self.margins_into(m, x, y, z, js)
        gt = self.gradient_tip
        if gt is None or max(abs(x - gt[0]), abs(y - gt[1]), abs(z - gt[2])) > GRADIENT_REFRESH_MM:
            self._refresh_gradients(x, y, z)
        d, gn, clear, far = self.d, self.gn, self.clear, self.far
        nearby = []
        for j in range(len(m)):
            gj = gn[j]
            dj = m[j] / gj - clear[j] if gj > 0.0 else (math.inf if m[j] > -math.inf else -math.inf)
            d[j] = dj
            if dj < far[j]:
                nearby.append(j)
        if nearby:
            nearby.sort(key=d.__getitem__)
        return nearby

    def margins_into(self, m: list[float], x: float, y: float, z: float, js,
                     kin_margins: Sequence[float] | None = None) -> None:
        """Every boundary's margin at tip (x, y, z) with its IKM ``js`` (a JointState or a
        PointState: q1..q3 and det_A_normalised) into ``m``; ``kin_margins``: the
        kinematics' margins of that tip if already known (a PointState's)."""
        self.workspace_into(m, x, y, z)
        i = self.box_end
        if kin_margins is None:
            kin_margins = self.kin.margin_values(x, y, z)
        for value in kin_margins:
            m[i] = value
            i += 1
        (q1_lo, q1_hi), (q2_lo, q2_hi), (q3_lo, q3_hi) = self._q123_limits
        m[i], m[i + 1] = js.q1_mm - q1_lo, q1_hi - js.q1_mm
        m[i + 2], m[i + 3] = js.q2_mm - q2_lo, q2_hi - js.q2_mm
        m[i + 4], m[i + 5] = js.q3_rad - q3_lo, q3_hi - js.q3_rad
        sign = self.det_sign or math.copysign(1.0, js.det_A_normalised)
        m[i + 6] = sign * js.det_A_normalised - self.det_stop - self.det_clear

    def workspace_into(self, m: list[float], x: float, y: float, z: float) -> None:
        """The workspace limits' margins (mm) into ``m``: l_ins range, cone, box; no IKM needed."""
        l = math.sqrt(x * x + y * y + z * z)
        m[0] = l - self._l_ins[0]
        m[1] = self._l_ins[1] - l
        ax, ay, az = self._cone_axis
        along = x * ax + y * ay + z * az
        perp = math.sqrt(max(0.0, l * l - along * along))
        m[2] = self._cone_sin * along - self._cone_cos * perp     # distance to the cone surface
        if self._box is not None:
            (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi) = self._box
            m[3], m[4] = x - x_lo, x_hi - x
            m[5], m[6] = y - y_lo, y_hi - y
            m[7], m[8] = z - z_lo, z_hi - z

    def _refresh_gradients(self, x: float, y: float, z: float) -> None:
        """Forward differences of every margin at the tip (3 IKM + margin evaluations), the
        inward normals and the distances at which each boundary starts to count."""
        m, h = self.m, _FD_STEP_MM
        sign = [1.0, 1.0, 1.0]         # the direction of each axis's step
        for k in range(3):
            step = [x, y, z]
            step[k] += h
            try:
                ps = self.kin.point_state(step[0], step[1], step[2])
            except UnreachableError:    # within a micrometre of a boundary: step the other way
                step[k] -= 2.0 * h
                ps = self.kin.point_state(step[0], step[1], step[2])
                sign[k] = -1.0
            self.margins_into(self._stepped[k], step[0], step[1], step[2], ps, ps.margins)
        (mx, my, mz), (sx, sy, sz) = self._stepped, sign
        # One pass over the boundaries: the gradient, its length and the inward normal, used
        # by every check until the next refresh; a boundary without a gradient has no
        # direction (only its exact margin checks it).
        for j, g in enumerate(self.g):
            mj = m[j]
            gx = g[0] = sx * (mx[j] - mj) / h
            gy = g[1] = sy * (my[j] - mj) / h
            gz = g[2] = sz * (mz[j] - mj) / h
            gn = self.gn[j] = math.sqrt(gx * gx + gy * gy + gz * gz)
            self.n[j] = (gx / gn, gy / gn, gz / gn) if gn > 0.0 else NO_DIRECTION
        self.gradient_tip = (x, y, z)
        # Where scaling starts: the comfort zone; for det(A) its warning band as a tip distance.
        far = self.far
        for j in range(len(far)):
            far[j] = self._far_mm
        gd = self.gn[self.det_index]
        band = self.det_warn - self.det_stop - self.det_clear
        far[self.det_index] = max(self._reach_mm, band / gd if gd > 0.0 else 0.0)

    # ------------------------------------------------------------------ other points
    def failing_at_rest(self, x: float, y: float, z: float, nearby: Sequence[int]) -> list[int]:
        """The boundaries of ``nearby`` that a stop resting at (x, y, z) would leave less than
        their clearance (or less than the tip has now), evaluated exactly: the workspace
        margins analytically, the IKM ones only if such a boundary is among ``nearby``.
        A rest point out of reach fails every nearby boundary."""
        mx, m = self.mx, self.m
        if max(nearby) < self.box_end:
            self.workspace_into(mx, x, y, z)
        else:
            try:
                ps = self.kin.point_state(x, y, z)
            except (UnreachableError, ValueError):
                return list(nearby)
            self.margins_into(mx, x, y, z, ps, ps.margins)
        failing = []
        for j in nearby:
            need = self.clear[j] * self.gn[j]
            if mx[j] < min(need, m[j]) - EPS_MM:
                failing.append(j)
        return failing

    def pose_violations(self, x: float, y: float, z: float, js: JointState) -> list[str]:
        """The boundaries a pose is not strictly inside of, each with its margin."""
        m = [0.0] * len(self.names)
        self.margins_into(m, x, y, z, js)
        out = []
        for j, name in enumerate(self.names):
            value = m[j] + (self.det_clear if j == self.det_index else 0.0)
            if not value > 0.0:
                out.append(f"tip [{x:.6g}, {y:.6g}, {z:.6g}] mm: {name} margin {value:.6g} "
                           "(must be > 0)")
        return out
