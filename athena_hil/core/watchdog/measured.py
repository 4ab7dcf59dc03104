"""The measured tip: the drives' feedback through the kinematics, supervised every feedback cycle.

The watchdog's other parts check what the bridge commands.  This part checks what
the drives did: every cycle with new feedback it solves the tip of the measured
q1..q3 (:class:`TipSolver`) and compares it with the commanded tip of the SYNC
the drives were following, ``drives.demand_latency_syncs`` SYNCs before the one
the feedback answered (:class:`SetpointHistory`).  Its verdicts:

- a measured position that is infinite, or measured joints without a tip: quick stop
  (NaN: an axis that has not reported since the enable, nothing to judge);
- the measured tip more than ``watchdog.tip_deviation_mm`` from that commanded tip,
  or nearer a workspace limit than ``limit_clearance_mm - tip_deviation_mm``: a drive
  does not follow.  When one drive accounts for the deviation, the others are
  stopped on the commanded path (:class:`Compensation`): they are sent back to the
  setpoint the path had where the lagging joint stands, so the tip returns to a
  tip the watchdog verified; at rest the drives quick-stop.  Otherwise they
  quick-stop at once.  docs/safety.md gives the reasons and the numbers.

Near a workspace limit :class:`SingleDriveGuard` slows the command so that a drive
that stops following is caught before the tip leaves the workspace.

This module computes and keeps the measured state; the facade (the package's
``__init__``) records the verdicts in the supervision.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable, NamedTuple, Sequence

from athena_hil.config import AXIS_NAMES, RobotConfig, SendPolicy
from athena_hil.core.kinematics import FKError, Kinematics, UnreachableError
from athena_hil.drivers.base import AxisFeedback
from athena_hil.drivers.busload import config_feedback_divisor

#: The Newton steps from the commanded tip end with a step of at most this (mm): a tenth
#: of a micrometre, below the drives' count resolution (1 um on q1, q2).
TIP_TOLERANCE_MM = 1e-4
#: Steps before the solver gives up and asks the closed-form FK (Kinematics.fk).
MAX_NEWTON_STEPS = 8
#: A at the commanded tip is computed again when that tip has moved this far (max-norm, mm).
JACOBIAN_REFRESH_MM = 0.5
#: Setpoints kept beyond the demand latency: the path a compensation may go back along.
HISTORY_TICKS = 64
#: The compensation ends at rest: the measured tip moved at most this far (mm) between
#: two feedbacks, twice in a row.
STANDSTILL_MM = 0.01
STANDSTILL_FEEDBACKS = 2
#: A compensation not at rest after this long ends in a quick stop all the same.
COMPENSATION_TIMEOUT_S = 0.25
#: Where more than one joint explains the measured tip, the one that stopped tracking its
#: setpoints over this long (s) is the one that does not follow.
TRACKING_WINDOW_S = 0.02

#: The event kinds of this part.  A measured tip off the commanded one means a drive does
#: not follow: its events are drive events (the run's outcome counts them as such).
NOT_FOLLOWING = "drive_not_following"
FEEDBACK_INVALID = "drive_feedback_invalid"     # a position not finite, or joints without a tip
COMPENSATED = "measured_compensated"            # the other drives at rest on the path: quick stop
COMPENSATION_LOST = "measured_compensation_lost"

Tip = tuple[float, float, float]
Joints = tuple[float, float, float, float]


class HeldSetpoint(NamedTuple):
    """The joint setpoint the drives hold after a tick, and its tip."""
    tick: int
    q: Joints                 # q1_mm, q2_mm, q3_rad, q4_rad
    tip_mm: Tip


class MeasuredPose(NamedTuple):
    """What the drives reported, through the kinematics: one per feedback SYNC."""
    feedback_tick: int        # the SYNC the feedback of q1..q3 answered
    q: Joints                 # measured q1_mm, q2_mm, q3_rad, q4_rad
    tip_mm: Tip | None        # the tip of the measured q1..q3 (None: they have none)
    reference: HeldSetpoint | None   # the setpoint the drives were following (SYNC - latency)
    deviation_mm: float       # |tip_mm - reference.tip_mm| (NaN without either)
    margin_mm: float          # the tip's smallest workspace margin (NaN without a tip)


class MeasuredVerdict(NamedTuple):
    """A reason to stop found in the feedback."""
    kind: str                 # the watchdog event kind
    detail: str
    node_id: int | None       # the drive that does not follow, where one is known
    compensate: bool          # stop the other drives on the commanded path first


class TipSolver:
    """The tip of measured joints q1..q3, solved from a commanded tip nearby.

    Newton steps X <- X - A^-1 (q_meas - IKM(X)) from the commanded tip (its IKM is the
    commanded setpoint, known), with A (Qdot = -A Xdot) of the commanded tip, kept for
    JACOBIAN_REFRESH_MM of its motion (the chord method; see :meth:`solve` for when A
    is taken at the iterate).  A step costs one scalar IKM; the drives follow closely,
    so one or two steps reach TIP_TOLERANCE_MM (10-30 us; one Kinematics.fk call costs
    0.4-1 ms).  Where the steps do not converge within MAX_NEWTON_STEPS, or leave the
    reachable set, the closed-form FK decides (Kinematics.fk, with the commanded tip
    choosing the det(A) side: the tip the steps would reach).  ``fallbacks`` counts those.
    """

    def __init__(self, kinematics: Kinematics):
        self.kin = kinematics
        self.fallbacks = 0
        self._a_tip: Tip | None = None
        self._a: tuple[Tip, Tip, Tip] | None = None        # rows of A at _a_tip
        self._a_inv: tuple[Tip, Tip, Tip] | None = None    # rows of A^-1 at _a_tip

    def a_inverse(self, tip: Tip) -> tuple[Tip, Tip, Tip] | None:
        """Rows of A^-1 near ``tip`` (None where A is singular there)."""
        self._refresh(tip)
        return self._a_inv

    def a_matrix(self, tip: Tip) -> tuple[Tip, Tip, Tip] | None:
        """Rows of A near ``tip`` (Qdot = -A Xdot; None where the tip is out of reach)."""
        self._refresh(tip)
        return self._a

    def _refresh(self, tip: Tip) -> None:
        at = self._a_tip
        if at is None or max(abs(tip[0] - at[0]), abs(tip[1] - at[1]),
                             abs(tip[2] - at[2])) > JACOBIAN_REFRESH_MM:
            self._a_tip = tip
            self._a, self._a_inv = self._matrices(tip)

    def _matrices(self, tip: Tip):
        """(rows of A, rows of A^-1) at ``tip``: (None, None) out of reach, A^-1 None if singular."""
        try:
            a = self.kin.a_rows(tip[0], tip[1], tip[2])
        except (UnreachableError, ValueError):
            return None, None
        return a, _inverse3(a)

    def solve(self, q: Sequence[float], start_tip: Tip, start_q: Sequence[float] | None = None) -> Tip:
        """The tip whose IKM is ``q`` (q1_mm, q2_mm, q3_rad), from ``start_tip`` nearby whose
        IKM is ``start_q`` (computed when not given); raises FKError if there is none.

        A step is accepted as the last when it is at most TIP_TOLERANCE_MM and at most half
        the step before (the steps shrink at least geometrically by 1/2 then, so the error
        left is below the step).  Steps that shrink more slowly (far from the start tip)
        take A at the present iterate: Newton's own steps from there."""
        inv = self.a_inverse(start_tip)
        if inv is not None:
            x, y, z = start_tip
            try:
                if start_q is None:
                    ps = self.kin.point_state(x, y, z)
                    start_q = (ps.q1_mm, ps.q2_mm, ps.q3_rad)
                r0, r1, r2 = q[0] - start_q[0], q[1] - start_q[1], q[2] - start_q[2]
                last = math.inf
                for _ in range(MAX_NEWTON_STEPS):
                    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = inv
                    dx = -(a0 * r0 + a1 * r1 + a2 * r2)
                    dy = -(b0 * r0 + b1 * r1 + b2 * r2)
                    dz = -(c0 * r0 + c1 * r1 + c2 * r2)
                    x, y, z = x + dx, y + dy, z + dz
                    size = max(abs(dx), abs(dy), abs(dz))
                    if size <= TIP_TOLERANCE_MM and size <= 0.5 * last:
                        return (x, y, z)
                    if size > 0.5 * last:
                        inv = self._matrices((x, y, z))[1]
                        if inv is None:
                            break
                    last = size
                    ps = self.kin.point_state(x, y, z)
                    r0, r1, r2 = q[0] - ps.q1_mm, q[1] - ps.q2_mm, q[2] - ps.q3_rad
            except (UnreachableError, ValueError):
                pass    # a step left the reachable set: the closed form decides
        self.fallbacks += 1
        tip = self.kin.fk([q[0], q[1], q[2]], tip_guess_mm=start_tip)
        return (float(tip[0]), float(tip[1]), float(tip[2]))


def _inverse3(m: Sequence[Sequence[float]]) -> tuple[Tip, Tip, Tip] | None:
    """The inverse of a 3x3 matrix by cofactors (None if singular or not finite)."""
    (a, b, c), (d, e, f), (g, h, i) = m
    co = (e * i - f * h, f * g - d * i, d * h - e * g)
    det = a * co[0] + b * co[1] + c * co[2]
    if det == 0.0 or not math.isfinite(det):
        return None
    r = 1.0 / det
    return ((co[0] * r, (c * h - b * i) * r, (b * f - c * e) * r),
            (co[1] * r, (a * i - c * g) * r, (c * d - a * f) * r),
            (co[2] * r, (b * g - a * h) * r, (a * e - b * d) * r))


class SetpointHistory:
    """The setpoints the drives held, one per tick, the last HISTORY_TICKS + latency."""

    def __init__(self, latency_syncs: int):
        self.latency_syncs = latency_syncs
        self._held: deque[HeldSetpoint] = deque(maxlen=HISTORY_TICKS + latency_syncs + 1)

    def hold(self, setpoint: HeldSetpoint) -> None:
        """``setpoint`` is held from its tick on (a tick given again replaces its entry)."""
        held = self._held
        if held and held[-1].tick >= setpoint.tick:
            held.pop()
        held.append(setpoint)

    def not_sent(self, tick: int) -> None:
        """The setpoint of ``tick`` never reached the drives (its frames were refused): they
        still hold the one before."""
        held = self._held
        if len(held) >= 2 and held[-1].tick == tick:
            before = held[-2]
            held[-1] = HeldSetpoint(tick, before.q, before.tip_mm)

    @property
    def last(self) -> HeldSetpoint | None:
        return self._held[-1] if self._held else None

    def followed_at(self, feedback_tick: int) -> HeldSetpoint | None:
        """The setpoint the drives were following when they answered SYNC ``feedback_tick``:
        the one held at ``feedback_tick - latency`` (the oldest kept if that is older)."""
        held = self._held
        if not held:
            return None
        want = feedback_tick - self.latency_syncs
        i = len(held) - 1 - (held[-1].tick - want)
        if i >= len(held):
            return held[-1]
        if i < 0:
            return held[0]
        if held[i].tick == want:
            return held[i]
        return next((s for s in reversed(held) if s.tick <= want), held[0])

    def path(self) -> tuple[HeldSetpoint, ...]:
        return tuple(self._held)


class Compensation:
    """The other drives stopped on the commanded path, where the lagging joint stands.

    ``path`` is the setpoint history when the lag was found; ``joint`` the lagging
    joint (0..2).  Each cycle the target is the path's setpoint interpolated at the
    lagging joint's measured value (the most recent pair of setpoints around it), so
    the tip is where the watchdog verified it would be when that joint was there.  The
    other joints go there within their limits, a step per tick of at most max_velocity
    x t_s (``max_step``) that changes by at most max_acceleration x t_s^2 per tick
    (``max_step_change``), in two phases, each with the joints in step with each other:
      1. brake: from the steps they made last on the path, all come to rest in the same
         number of ticks (the slowest joint's), so the tip goes on along the direction it
         had, slowing down (what :class:`SingleDriveGuard` counts);
      2. return: on the straight line in joint space to the goal, every joint the same
         fraction of its way each tick, with one braked progress (:func:`_braked_step`),
         so the tip stays near the chord between two tips inside the workspace.
    """

    def __init__(self, path: Sequence[HeldSetpoint], joint: int, node_id: int | None,
                 started_tick: int, max_step: Sequence[float], max_step_change: Sequence[float],
                 timeout_ticks: int):
        self.path = tuple(path)
        self.joint = joint
        self.node_id = node_id
        self.started_tick = started_tick
        self.max_step = tuple(max_step)
        self.max_step_change = tuple(max_step_change)
        self.timeout_ticks = timeout_ticks
        self.target: HeldSetpoint | None = None
        self._still = 0
        self._last_tip: Tip | None = None
        # Each joint's step per tick as the path left it (0 where the path has no two
        # consecutive setpoints at its end), and the ticks they take to brake together.
        last, before = (self.path[-1], self.path[-2]) if len(self.path) >= 2 else (None, None)
        steps = [0.0] * 4
        if last is not None and last.tick - before.tick == 1:
            steps = [b - a for a, b in zip(before.q, last.q, strict=True)]
        steps[joint] = 0.0
        brake_ticks = max(math.ceil(abs(d) / a) for d, a in zip(steps, self.max_step_change, strict=True))
        self._brake = [d / brake_ticks for d in steps] if brake_ticks else [0.0] * 4
        self._steps = steps
        self._brake_ticks = brake_ticks
        self._progress_step = 0.0      # phase 2: the normalised distance moved per tick

    def on_path(self, q_lagging: float) -> HeldSetpoint | None:
        """The path's setpoint (and tip) where the lagging joint equals ``q_lagging``; None
        if the path never had it there."""
        j, path = self.joint, self.path
        for i in range(len(path) - 1, 0, -1):
            a, b = path[i - 1], path[i]
            lo, hi = (a.q[j], b.q[j]) if a.q[j] <= b.q[j] else (b.q[j], a.q[j])
            if lo <= q_lagging <= hi:
                f = 0.0 if hi == lo else (q_lagging - a.q[j]) / (b.q[j] - a.q[j])
                q = tuple(a.q[k] + f * (b.q[k] - a.q[k]) for k in range(4))
                tip = tuple(a.tip_mm[k] + f * (b.tip_mm[k] - a.tip_mm[k]) for k in range(3))
                return HeldSetpoint(b.tick, q, tip)
        return None

    def step(self, held: HeldSetpoint, q_lagging: float) -> Joints | None:
        """This tick's joint setpoint: from ``held`` toward the path at ``q_lagging``, the
        lagging joint's own target set to where it stands.  None when the path has no such
        point."""
        goal = self.on_path(q_lagging)
        if goal is None:
            return None
        self.target = goal
        q = list(held.q)
        others = [k for k in range(4) if k != self.joint]
        if self._brake_ticks > 0:
            self._brake_ticks -= 1
            for k in others:
                self._steps[k] -= self._brake[k]
                q[k] += 0.0 if self._brake_ticks == 0 else self._steps[k]
        else:
            # The way left, in units of each joint's step change: the joint furthest from
            # its goal in those units sets the pace, the others take the same fraction.
            change = self.max_step_change
            left = [goal.q[k] - q[k] for k in range(4)]
            way = max(abs(left[k]) / change[k] for k in others)
            if way > 0.0:
                pace = min(self.max_step[k] / change[k] for k in others)
                self._progress_step = _braked_step(way, self._progress_step, pace, 1.0)
                for k in others:
                    q[k] += left[k] * (self._progress_step / way)
        q[self.joint] = q_lagging
        return (q[0], q[1], q[2], q[3])

    def at_rest(self, tip: Tip | None) -> bool:
        """Count the feedbacks whose measured tip moved at most STANDSTILL_MM."""
        if tip is not None and self._last_tip is not None and math.dist(tip, self._last_tip) <= STANDSTILL_MM:
            self._still += 1
        else:
            self._still = 0
        self._last_tip = tip
        return self._still >= STANDSTILL_FEEDBACKS

    def timed_out(self, tick: int) -> bool:
        return tick - self.started_tick > self.timeout_ticks


def _braked_step(distance: float, last_step: float, max_step: float, max_change: float) -> float:
    """This tick's step toward a goal ``distance`` away, from ``last_step``: at most
    ``max_step``, at most ``max_change`` from the last, and never more than a stop in time
    allows.  Braking from step s by ``max_change`` a tick covers about s^2 / (2 a) + s / 2,
    so the step is held to the s that covers ``distance``; the last step lands on the goal."""
    a = max_change
    wanted = min(max_step, a * (math.sqrt(0.25 + 2.0 * abs(distance) / a) - 0.5))
    wanted = math.copysign(min(wanted, abs(distance)), distance)
    return max(last_step - a, min(last_step + a, wanted))


def path_residual(path: Sequence[HeldSetpoint], tip_mm: Tip, q: Sequence[float], joint: int | None,
                  a_inv: tuple[Tip, Tip, Tip]) -> float:
    """How far the measured tip ``tip_mm`` (joints ``q``) is from the nearest tip the path
    would have with ``joint`` at its measured value (to first order: dX = -A^-1 dq, A^-1
    given); ``joint`` None: from the path itself.  Along each segment between two kept
    setpoints the nearest point is solved in closed form (the residual is linear in the
    fraction)."""
    d = (0.0, 0.0, 0.0) if joint is None else (-a_inv[0][joint], -a_inv[1][joint], -a_inv[2][joint])
    best = math.inf
    for a, b in zip(path[:-1], path[1:], strict=True):
        # R(f) = tip - P_tip(f) - d (q_j - P_j(f)), P linear from a (f = 0) to b (f = 1).
        e0 = 0.0 if joint is None else q[joint] - a.q[joint]
        e1 = 0.0 if joint is None else b.q[joint] - a.q[joint]
        r0 = [tip_mm[i] - a.tip_mm[i] - d[i] * e0 for i in range(3)]
        r1 = [d[i] * e1 - (b.tip_mm[i] - a.tip_mm[i]) for i in range(3)]
        n1 = r1[0] * r1[0] + r1[1] * r1[1] + r1[2] * r1[2]
        f = 0.0 if n1 == 0.0 else max(0.0, min(1.0, -(r0[0] * r1[0] + r0[1] * r1[1] + r0[2] * r1[2]) / n1))
        best = min(best, math.sqrt(sum((r0[i] + f * r1[i]) ** 2 for i in range(3))))
    return best


def reaction_ticks(cfg: RobotConfig) -> int:
    """Ticks from a drive's fault until a corrected target acts in the drives: the feedback
    period (the fault shows in the next feedback), the drives' demand latency, and one
    more cycle when setpoints go out at the next wake-up (loop.send_policy deadline)."""
    late = 1 if cfg.loop.send_policy is SendPolicy.DEADLINE else 0
    return config_feedback_divisor(cfg) + cfg.drives.demand_latency_syncs + late


class SingleDriveGuard:
    """Near a workspace limit, a speed at which a drive that stops following is caught in time.

    If joint j stops while the others follow the target velocity T, the tip moves at
    T + D_j (A_j . T) (D = dX/dq = -A^-1, A_j row j of A): for this mechanism up to some
    20 times |T| (docs/safety.md).  Nothing can correct that before the reaction time
    (:func:`reaction_ticks`) has passed, so T is scaled (its direction kept) until, for
    every workspace limit and every joint, the tip would stay inside for that long after
    a lag of up to watchdog.tip_deviation_mm that no check notices:
    margin - tip_deviation_mm + t_react * (inward speed) >= 0.  The other drives then
    brake within their max_acceleration (:class:`Compensation`): joint k from |A_k . T|
    takes t_brake = |A_k . T| / a_k, in which the tip goes on at up to half its speed, so
    the reaction time counts t_react + t_brake / 2 (t_brake grows with the scale: the
    scale solves a quadratic).  Far from every limit nothing is scaled.
    """

    def __init__(self, cfg: RobotConfig, solver: TipSolver,
                 workspace_into: Callable[[list[float], float, float, float], None],
                 names: Sequence[str]):
        ws = cfg.limits.workspace
        self.reaction_s = reaction_ticks(cfg) * cfg.timing.setpoint_period_s
        self._a_max = tuple(cfg.limits.joints.max_acceleration[:3])
        # A lag below the deviation limit goes unnoticed: it is taken from the margin first.
        self._undetected_mm = cfg.watchdog.tip_deviation_mm
        self._solver = solver
        self._workspace_into = workspace_into
        self._names = tuple(names)
        self._m = [0.0] * len(names)
        self._gain_of: tuple[Tip, Tip, Tip] | None = None   # the A that _gain was taken from
        self._gain = 0.0
        self._axis = ws.cone_axis
        self._sin, self._cos = math.sin(ws.cone_half_angle_rad), math.cos(ws.cone_half_angle_rad)

    def normal(self, b: int, x: float, y: float, z: float) -> Tip:
        """The inward unit normal of workspace limit ``b`` at a tip (its margin's gradient):
        l_ins min and max, the cone, then the box faces x, y, z (min, max)."""
        if b >= 3:
            return _BOX_NORMALS[b - 3]
        l = math.sqrt(x * x + y * y + z * z)
        if b < 2:
            sign = 1.0 if b == 0 else -1.0
            return (sign * x / l, sign * y / l, sign * z / l)
        a = self._axis
        along = x * a[0] + y * a[1] + z * a[2]
        perp = (x - along * a[0], y - along * a[1], z - along * a[2])
        pn = math.sqrt(perp[0] ** 2 + perp[1] ** 2 + perp[2] ** 2)
        u = (0.0, 0.0, 0.0) if pn == 0.0 else (perp[0] / pn, perp[1] / pn, perp[2] / pn)
        return (self._sin * a[0] - self._cos * u[0], self._sin * a[1] - self._cos * u[1],
                self._sin * a[2] - self._cos * u[2])

    def limit(self, tip: Tip, T: list[float]) -> tuple[float, str] | None:
        """Scale T[0:3] in place; return (scale, what limited it) when it scaled."""
        speed = math.sqrt(T[0] * T[0] + T[1] * T[1] + T[2] * T[2])
        a, inv = self._solver.a_matrix(tip), self._solver.a_inverse(tip)
        if speed == 0.0 or a is None or inv is None:
            return None
        m = self._m
        self._workspace_into(m, *tip)
        # |T + D_j (A_j . T)| <= |T| (1 + |D_j| |A_j|): a limit farther than that for the
        # reaction time cannot be reached (most ticks: every limit).  The gain is kept with
        # the A it was taken from: A changes only when the solver refreshes it, and the
        # gain costs 2.5 us, most of this check on a tick far from every limit.
        if a is not self._gain_of:
            self._gain_of = a
            self._gain = max(math.sqrt(inv[0][j] ** 2 + inv[1][j] ** 2 + inv[2][j] ** 2)
                             * math.sqrt(a[j][0] ** 2 + a[j][1] ** 2 + a[j][2] ** 2) for j in range(3))
        aT = [a[j][0] * T[0] + a[j][1] * T[1] + a[j][2] * T[2] for j in range(3)]
        # The other drives' braking at this T (their deceleration is the joints' max_acceleration).
        brake_s = max(abs(aT[k]) / self._a_max[k] for k in range(3))
        reach = self._undetected_mm + (self.reaction_s + 0.5 * brake_s) * speed * (1.0 + self._gain)
        near = [b for b in range(len(self._names)) if m[b] < reach]
        if not near:
            return None
        best, what = 1.0, ""
        r = self.reaction_s
        for b in near:
            n = self.normal(b, *tip)
            nT = n[0] * T[0] + n[1] * T[1] + n[2] * T[2]
            for j in range(3):
                # The inward speed with joint j stopped: n . (T + D_j (A_j . T)), D_j = -A^-1[:, j].
                inward = nT - (n[0] * inv[0][j] + n[1] * inv[1][j] + n[2] * inv[2][j]) * aT[j]
                if inward < 0.0:
                    # At scale s the tip goes s * inward * (r + s * brake_s / 2) before rest:
                    # the largest s that keeps it within the margin left.
                    room = max(0.0, m[b] - self._undetected_mm) / -inward
                    s = (2.0 * room / (r + math.sqrt(r * r + 2.0 * brake_s * room)))
                    if s < best:
                        best, what = s, (f"{self._names[b]}: {m[b]:.3f} mm from the limit, a stop of "
                                         f"{AXIS_NAMES[j]} would reach it within {self.reaction_s:g} s")
        if best >= 1.0:
            return None
        T[0] *= best
        T[1] *= best
        T[2] *= best
        return best, what


_BOX_NORMALS: tuple[Tip, ...] = ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0),
                                 (0.0, 0.0, 1.0), (0.0, 0.0, -1.0))


WorkspaceMargins = Callable[[float, float, float], float]


class MeasuredTip:
    """The measured pose of one run and its checks (one per watchdog).

    State across ticks: the setpoint history, the last feedback SYNC looked at, the
    latest :class:`MeasuredPose` (``latest``; None before the first feedback) and the
    compensation in progress (``compensation``; None when there is none).
    """

    def __init__(self, cfg: RobotConfig, kinematics: Kinematics, workspace_margin: WorkspaceMargins):
        wd = cfg.watchdog
        t_s = cfg.timing.setpoint_period_s
        self.deviation_limit_mm = wd.tip_deviation_mm
        # The band the tip may lag by is taken from the clearance the commanded tip keeps.
        self.margin_limit_mm = max(0.0, wd.limit_clearance_mm - wd.tip_deviation_mm)
        self.solver = TipSolver(kinematics)
        self.history = SetpointHistory(cfg.drives.demand_latency_syncs)
        self.latest: MeasuredPose | None = None
        self.compensation: Compensation | None = None
        self._workspace_margin = workspace_margin
        self._index = {name: i for i, name in enumerate(AXIS_NAMES)}
        self._nodes = {a.name: a.node_id for a in cfg.drives.axes}
        self._max_step = tuple(v * t_s for v in cfg.limits.joints.max_velocity)
        self._max_step_change = tuple(a * t_s * t_s for a in cfg.limits.joints.max_acceleration)
        self._timeout_ticks = max(1, round(COMPENSATION_TIMEOUT_S / t_s))
        self._last_feedback_tick: int | None = None
        # The measured poses of the last TRACKING_WINDOW_S (at least two feedbacks back).
        feedback_s = config_feedback_divisor(cfg) * t_s
        self._recent: deque[MeasuredPose] = deque(maxlen=1 + max(2, math.ceil(TRACKING_WINDOW_S / feedback_s)))

    def hold(self, setpoint: HeldSetpoint) -> None:
        self.history.hold(setpoint)

    # ------------------------------------------------------------------ one cycle
    def observe(self, tick: int, feedback: Sequence[AxisFeedback]) -> MeasuredVerdict | None:
        """Look at the feedback the loop read at ``tick``; a reason to stop, or None.

        Only feedback of a SYNC not looked at before counts, and only when q1..q3 all
        answered that SYNC (a drive whose feedback stays away is a drive event: feedback
        stale).  A position of NaN is an axis that has not reported since the enable; an
        infinite one quick-stops."""
        if not feedback:
            return None
        q = [math.nan] * 4
        ticks: list[int | None] = [None] * 4
        for fb in feedback:
            if math.isinf(fb.position):
                return MeasuredVerdict(FEEDBACK_INVALID,
                                       f"measured {fb.axis} = {fb.position!r} (node {fb.node_id}): not "
                                       "a finite number", fb.node_id, False)
            i = self._index.get(fb.axis)
            if i is not None and not math.isnan(fb.position):
                q[i], ticks[i] = fb.position, tick - fb.age_ticks
        f = ticks[0]
        if f is None or ticks[1] != f or ticks[2] != f or f == self._last_feedback_tick:
            return None
        self._last_feedback_tick = f
        ref = self.history.followed_at(f)
        if ref is None:
            return None
        try:
            tip = self.solver.solve(q, ref.tip_mm, ref.q)
        except FKError as exc:
            self.latest = MeasuredPose(f, tuple(q), None, ref, math.nan, math.nan)
            return MeasuredVerdict(FEEDBACK_INVALID, f"the measured joints have no tip: {exc}",
                                   None, False)
        pose = MeasuredPose(f, tuple(q), tip, ref, math.dist(tip, ref.tip_mm),
                            self._workspace_margin(*tip))
        self.latest = pose
        self._recent.append(pose)
        if self.compensation is not None:
            return self._compensation_verdict(tick, tip)
        return self._check(pose)

    def _check(self, pose: MeasuredPose) -> MeasuredVerdict | None:
        """The deviation and the workspace margin of a measured pose."""
        tip, ref = pose.tip_mm, pose.reference
        if pose.deviation_mm > self.deviation_limit_mm:
            what = (f"measured tip [{tip[0]:.4f}, {tip[1]:.4f}, {tip[2]:.4f}] mm (SYNC "
                    f"{pose.feedback_tick}) is {pose.deviation_mm:.4f} mm from the commanded tip of "
                    f"tick {ref.tick} (limit watchdog.tip_deviation_mm = {self.deviation_limit_mm:g})")
            return self._lag_verdict(NOT_FOLLOWING, what, pose)
        if pose.margin_mm < self.margin_limit_mm:
            what = (f"measured tip [{tip[0]:.4f}, {tip[1]:.4f}, {tip[2]:.4f}] mm (SYNC "
                    f"{pose.feedback_tick}) is {pose.margin_mm:.4f} mm from a workspace limit "
                    f"(must keep {self.margin_limit_mm:g} = limit_clearance_mm - tip_deviation_mm)")
            return self._lag_verdict(NOT_FOLLOWING, what, pose)
        return None

    def _lag_verdict(self, kind: str, what: str, pose: MeasuredPose) -> MeasuredVerdict:
        """Which drive does not follow: the one whose joint error, taken away, leaves the
        measured tip within half the deviation limit of the commanded one (to first order:
        the deviation plus column j of A^-1 times joint j's error)."""
        j = self.lagging_joint(pose)
        if j is None:
            return MeasuredVerdict(kind, f"{what}; no single drive accounts for it: quick stop",
                                   None, False)
        ref = pose.reference
        axis = AXIS_NAMES[j]
        node = self._nodes.get(axis)
        comp = Compensation(self.history.path(), j, node, pose.feedback_tick, self._max_step,
                            self._max_step_change, self._timeout_ticks)
        if comp.on_path(pose.q[j]) is None:
            return MeasuredVerdict(kind, f"{what}; {axis} (node {node}) does not follow, and the "
                                   "commanded path never had it where it stands: quick stop", node, False)
        self.compensation = comp
        return MeasuredVerdict(kind, f"{what}; {axis} (node {node}) does not follow "
                               f"({pose.q[j] - ref.q[j]:+.6g} from its setpoint): the other drives "
                               "stop on the commanded path where it stands", node, True)

    def lagging_joint(self, pose: MeasuredPose) -> int | None:
        """The joint (0..2) that explains the measured tip alone, or None.

        Joint j explains it when the commanded path has a point (any setpoint kept, or
        between two) whose tip, with joint j moved to where it was measured, is within half
        the deviation limit of the measured tip (:func:`path_residual`), and at most a
        quarter of the measured tip's distance from the path itself; the other joints then
        follow the path, only later by their usual lag.  A measured tip on the path lags
        along it: the drives lag together, and no single one is to blame.  Where more than
        one joint explains it (their tip effects point alike), the one whose measured motion
        over TRACKING_WINDOW_S missed its setpoints' by far the most (twice any other's, at
        the tip) is the one; if none does, no single drive is blamed."""
        inv = self.solver.a_inverse(pose.reference.tip_mm)
        if inv is None or pose.tip_mm is None:
            return None
        path = self.history.path()
        on_path = path_residual(path, pose.tip_mm, pose.q, None, inv)
        if on_path <= 10.0 * TIP_TOLERANCE_MM:
            return None
        rest = [path_residual(path, pose.tip_mm, pose.q, j, inv) for j in range(3)]
        explain = [j for j in range(3)
                   if rest[j] <= 0.5 * self.deviation_limit_mm and rest[j] <= 0.25 * on_path]
        if len(explain) <= 1:
            return explain[0] if explain else None
        miss = self.tracking_miss(inv)
        if miss is None:
            return None
        j = max(explain, key=miss.__getitem__)
        return j if miss[j] > 2.0 * max(miss[k] for k in range(3) if k != j) else None

    def tracking_miss(self, inv: tuple[Tip, Tip, Tip]) -> list[float] | None:
        """Per joint q1..q3, how far (mm at the tip, |column j of A^-1| x the joint's miss)
        its measured motion over the kept window fell short of its setpoints' motion;
        None before the window has two feedbacks."""
        if len(self._recent) < 2:
            return None
        then, now = self._recent[0], self._recent[-1]
        out = []
        for j in range(3):
            commanded = now.reference.q[j] - then.reference.q[j]
            measured = now.q[j] - then.q[j]
            gain = math.sqrt(inv[0][j] ** 2 + inv[1][j] ** 2 + inv[2][j] ** 2)
            out.append(gain * abs(commanded - measured))
        return out

    # ------------------------------------------------------------------ compensation
    def compensation_setpoint(self, tick: int) -> HeldSetpoint | None:
        """This tick's setpoint while compensating, with its tip (None: no compensation, or
        the path has no point for the lagging joint's present position)."""
        comp, pose, held = self.compensation, self.latest, self.history.last
        if comp is None or pose is None or held is None:
            return None
        q = comp.step(held, pose.q[comp.joint])
        if q is None:
            return None
        try:
            tip = self.solver.solve(q, comp.target.tip_mm)
        except FKError:
            return None
        return HeldSetpoint(tick, q, tip)

    def _compensation_verdict(self, tick: int, tip: Tip) -> MeasuredVerdict | None:
        """At rest near the path's setpoint (or out of time): the compensation ends in a quick stop."""
        comp = self.compensation
        still = comp.at_rest(tip)
        target = comp.target
        if still and target is not None and math.dist(tip, target.tip_mm) <= self.deviation_limit_mm:
            return MeasuredVerdict(COMPENSATED,
                                   f"at rest {math.dist(tip, target.tip_mm):.4f} mm from the commanded "
                                   f"path, {AXIS_NAMES[comp.joint]} where it stands: quick stop",
                                   comp.node_id, False)
        if comp.timed_out(tick):
            return MeasuredVerdict(COMPENSATED,
                                   f"not at rest on the commanded path {COMPENSATION_TIMEOUT_S:g} s "
                                   "after the other drives were sent there: quick stop", comp.node_id, False)
        return None

    def end_compensation(self) -> None:
        self.compensation = None
