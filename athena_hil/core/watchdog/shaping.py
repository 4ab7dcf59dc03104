"""Shaping of the smoother's targets near the limits: joint speeds, comfort scaling, the guarantee.

Per cycle with a non-zero command (docs/watchdog.md):

1. joint speeds: dq = J T (J's rows the gradients of q1..q3) at most
   JOINT_SPEED_FRACTION x max_velocity, by scaling all of T (the direction is kept);
2. comfort: the approach speed toward each nearby boundary at most d / slowdown_time_s
   (and what the smoother can stop within d), by scaling only the axes whose target
   moves toward it, so the tip slides along a boundary and motion away from one is
   never scaled; a scaled target below the creep speed is then 0;
3. guarantee: the targets are accepted only if the stop after one tick at them ends
   inside (:class:`StopPredictor`); otherwise the approaching axes, then all axes,
   get target 0, which is always safe: it is the stop the previous cycle verified.
   The targets verified are the ones handed out: nothing changes them after this step.

The twist channel (q4) gets the same rules, 1-D and exact, against the q4 limits.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

from athena_hil.config import AXIS_NAMES, RobotConfig
from athena_hil.core.kinematics import JointState
from athena_hil.core.smoothing import AxisSmoother, Smoother, max_speed_to_stop_within
from athena_hil.core.watchdog.boundaries import Boundaries
from athena_hil.core.watchdog.stop_predictor import StopPredictor

# An allowed approach speed below this fraction of the lowest level is zero:
# the tip comes to rest instead of creeping toward the boundary for ever.
CREEP_FRACTION = 0.05
# Joint speed scaling keeps |dq| at most this fraction of max_velocity.
JOINT_SPEED_FRACTION = 0.95


class Limit(NamedTuple):
    """What limited the command this tick: ``name`` (a boundary, ``q<k>_speed``, ``q4_min``,
    ``q4_max``) and its message; a comfort scaling's message is built from this tick's
    margins by :meth:`Shaper.describe`, only when it is announced."""
    name: str
    detail: str | None = None    # None: a comfort scaling of ``boundary`` by ``scale``
    boundary: int = -1
    scale: float = 1.0


class Shaper:
    """The targets of one tick from the command: shaped toward the limits, creep cut to rest.

    State that crosses ticks: ``a_last``, per channel (x, y, z, twist) the a_max of
    its last non-zero target: the a_max a zero target carries (the level being left).
    """

    def __init__(self, cfg: RobotConfig, boundaries: Boundaries, predictor: StopPredictor, *,
                 reach_mm: float, far4_rad: float):
        """``reach_mm``: how far any Cartesian stop can reach (boundaries farther away cannot
        be crossed); ``far4_rad``: the q4 distance beyond which the twist is never limited."""
        self._b = boundaries
        self._predictor = predictor
        t = cfg.timing
        self._t_s = t.setpoint_period_s
        self._accel_ticks = t.ticks_per_accel
        self._tau_s = cfg.watchdog.slowdown_time_s
        st = cfg.command.staircase
        self._v_top = st.levels[-1]
        self._a_low = min(st.a_max)
        self._creep = CREEP_FRACTION * st.levels[0]
        tw = cfg.command.twist
        self._creep4 = CREEP_FRACTION * tw.levels[0]
        self._a_low4 = min(tw.a_max)
        joints = cfg.limits.joints
        self._vmax = joints.max_velocity
        self._q4_limits = joints.position[3]
        self._q4_clear_rad = cfg.watchdog.limit_clearance_mm / cfg.kinematics.q3_row_length_mm
        self._reach_mm = reach_mm
        self._far4_rad = far4_rad
        self.a_last = [0.0, 0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ the targets
    def targets(self, c: Sequence[float], T: Sequence[float],
                a_cmd: Sequence[float]) -> tuple[tuple[tuple[float, float], ...], float]:
        """((v_target, a_max) per channel, the scale of the targets over the command c)
        from the shaped targets T; a scaled target below the creep speed is rest."""
        scale = 1.0
        targets = []
        a_last = self.a_last
        for i in range(4):
            t_i, c_i = T[i], c[i]
            if t_i != c_i and abs(t_i) < (self._creep if i < 3 else self._creep4):
                t_i = 0.0
            if c_i != 0.0 and t_i / c_i < scale:
                scale = t_i / c_i
            if t_i != 0.0:
                a_last[i] = a_cmd[i]
            targets.append((t_i, a_last[i]))
        return tuple(targets), max(0.0, scale)

    def zero_targets(self) -> tuple[tuple[float, float], ...]:
        """Target 0 on every channel, each with the a_max of the level being left."""
        a = self.a_last
        return ((0.0, a[0]), (0.0, a[1]), (0.0, a[2]), (0.0, a[3]))

    def describe(self, limit: Limit) -> str:
        """The slowdown message of ``limit`` (a comfort scaling's from this tick's margins)."""
        if limit.detail is not None:
            return limit.detail
        b, j = self._b, limit.boundary
        if j == b.det_index:
            what = (f"det_A: normalised |det A| {b.m[j] + b.det_stop + b.det_clear:.4f} "
                    f"below det_warn {b.det_warn:g}")
        else:
            what = (f"{b.names[j]}: {b.d[j] + b.clear[j]:.3f} mm from the limit "
                    f"(clearance {b.clear[j]:g} mm)")
        return f"{what}: approach scaled by {limit.scale:.3f}"

    # ------------------------------------------------------------------ x, y, z
    def cartesian(self, smoother: Smoother, T: list[float], a_cmd: Sequence[float],
                  js: JointState) -> Limit | None:
        """Shape T[0:3] in place for every boundary at the smoother's tip (IKM ``js``);
        return the limit that scaled them most, if any."""
        b = self._b
        axes = smoother.axes
        nearby = b.update(axes[0].p, axes[1].p, axes[2].p, js)
        limit, best = None, 1.0
        # Joint speeds: dq = J T with J's rows the gradients of q1..q3; scale all of T.
        g_all, j0 = b.g, b.j0
        for k in range(3):
            g = g_all[j0 + 2 * k]           # the gradient of q_k - lo: grad q_k
            dq = abs(g[0] * T[0] + g[1] * T[1] + g[2] * T[2])
            cap = JOINT_SPEED_FRACTION * self._vmax[k]
            if dq > cap:
                f = cap / dq
                T[0] *= f
                T[1] *= f
                T[2] *= f
                if f < best:
                    best = f
                    limit = Limit(f"{AXIS_NAMES[k]}_speed",
                                  f"{AXIS_NAMES[k]} speed {dq:.4g} would exceed {cap:.4g} "
                                  f"({JOINT_SPEED_FRACTION:g} x max_velocity): command scaled by {f:.3f}")
        if not nearby:
            return limit
        # Comfort: the approach speed toward each boundary at most its allowed speed.
        for j in nearby:
            s = self._comfort(j, T)
            if s < 1.0 and (s < best or limit is None):
                best, limit = s, Limit(b.names[j], None, j, s)
        # The creep rule before the guarantee, so that the targets verified are the ones
        # handed out (targets() finds nothing more to cut).  A target below the creep speed
        # has been scaled: every level is at least 20 times the creep speed.
        creep = self._creep
        for i in range(3):
            if abs(T[i]) < creep:
                T[i] = 0.0
        # Guarantee: only a boundary within a stop's reach can be crossed by it.
        d, reach_mm = b.d, self._reach_mm
        critical = [j for j in nearby if d[j] < reach_mm]
        if not critical:
            return limit
        return self._guarantee(smoother, T, a_cmd, critical) or limit

    def _comfort(self, j: int, T: list[float]) -> float:
        """Scale the axes of T that approach boundary j so its approach speed is allowed;
        return the scale (1.0: not scaled)."""
        b = self._b
        n0, n1, n2 = b.n[j]
        toward = 0.0         # approach speed of the axes moving toward the boundary (> 0)
        away = 0.0           # and of the others (<= 0)
        for ni, ti in ((n0, T[0]), (n1, T[1]), (n2, T[2])):
            if ni * ti < 0.0:
                toward -= ni * ti
            else:
                away -= ni * ti
        if toward <= 0.0:
            return 1.0
        dist = b.d[j]
        if j == b.det_index:
            band = b.det_warn - b.det_stop - b.det_clear
            allowed = self._v_top * min(1.0, max(0.0, b.m[j] / band))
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

    def _guarantee(self, smoother: Smoother, T: list[float], a_cmd: Sequence[float],
                   critical: list[int]) -> Limit | None:
        """Keep T only if the stop after one tick at it ends inside every critical boundary;
        else the approaching axes, then all axes, get target 0."""
        failing = self._predictor.failing(smoother, T, a_cmd, self.a_last, critical)
        if not failing:
            return None
        b = self._b
        for j in failing:
            g = b.g[j]
            for i in range(3):
                if g[i] * T[i] < 0.0:
                    T[i] = 0.0
        first = failing[0]
        name = b.names[first]
        limit = Limit(name, f"{name}: the stop after this tick would end {b.d[first]:.3f} mm "
                            "or less from the limit: approaching axes set to 0")
        if self._predictor.failing(smoother, T, a_cmd, self.a_last, critical):
            T[0] = T[1] = T[2] = 0.0
            limit = Limit(name, f"{name}: every axis set to 0 (stop verified last cycle)")
        return limit

    # ------------------------------------------------------------------ twist
    def q4(self, axis: AxisSmoother, T: list[float], a_cmd: Sequence[float]) -> Limit | None:
        """Shape the twist target T[3] against the q4 limits and speed (1-D: exact, no IKM)."""
        lo_lim, hi_lim = self._q4_limits
        c4 = self._q4_clear_rad
        limit = None
        cap = JOINT_SPEED_FRACTION * self._vmax[3]
        if abs(T[3]) > cap:
            limit = Limit("q4_speed", f"q4 speed {abs(T[3]):.4g} rad/s capped at {cap:.4g}")
            T[3] = math.copysign(cap, T[3])
        if T[3] == 0.0:
            return limit
        up = T[3] > 0.0
        dist = (hi_lim - axis.p if up else axis.p - lo_lim) - c4
        if dist >= self._far4_rad:
            return limit
        allowed = 0.0 if dist <= 0.0 else min(
            dist / self._tau_s, max_speed_to_stop_within(dist, self._a_low4, self._accel_ticks, self._t_s))
        if allowed < self._creep4:
            allowed = 0.0
        name = "q4_max" if up else "q4_min"
        if abs(T[3]) > allowed:
            limit = Limit(name, f"{name}: {dist + c4:.4f} rad from the limit: approach scaled by "
                                f"{allowed / abs(T[3]):.3f}")
            T[3] = math.copysign(allowed, T[3])
        if T[3] != 0.0:
            lo, hi, _ = self._predictor.extent(3, axis, T[3], a_cmd[3])
            if (hi if up else -lo) > max(0.0, dist):
                T[3] = 0.0
                limit = Limit(name, f"{name}: the stop after this tick would pass the clearance: target 0")
        return limit
