"""The checks the fault matrix applies to every run of every row, from the bus and the record.

:func:`check_run_end` is called on each run a row made (:mod:`athena_hil.sim.faultmatrix`
collects them).  It judges what the drives did, read from ``can.log``:

- **disable**: every node that was enabled got a disable controlword after its last enable
  command, and a statusword it sent after that disable shows the power stage off (SWITCH
  ON DISABLED, READY TO SWITCH ON, NOT READY TO SWITCH ON or FAULT), with no enable command
  after it.  A row whose bus cannot carry that (bus-off: the master's frames do not reach
  the bus; bus silence: the drives answer nothing) says so (:class:`EndExpectation`), and
  then ``summary.json`` must report the drives not confirmed with a fault exit;
- **measured tip**: the tip of the drives' TPDO1 positions (exact FK), SYNC by SYNC: it
  never leaves the workspace of the run's config (box, l_ins, cone: signed distance >= 0),
  and the measured joints never leave their limits; at the end it is within
  ``watchdog.tip_deviation_mm`` of the commanded stop point (``final_commanded_tip_mm``);
- **acceleration**: the commanded tip acceleration (trajectory.csv), per axis <= a_max and as
  a vector <= sqrt(3) a_max (a_max is per axis: docs/safety.md).

The quick-stop checks (:func:`quick_stop_accel_bounds`) bound the measured tip
acceleration while the drives brake on their own quick-stop ramp (0x6085).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from athena_hil.sim import matrix_bus

#: Second differences of positions quantised to counts: up to this many counts of error.
QUANT_COUNTS = 4.0
#: The curvature term of the tip acceleration (dD/dt q-dot) and the pose change within a
#: quick stop, as a fraction of the bound from the joint accelerations alone.
CURVATURE_ALLOWANCE = 0.05


class EndExpectation(enum.Enum):
    """What a row's bus can show of the end of its run."""
    CONFIRMED = "every enabled drive confirmed disabled on the bus"
    BUS_OFF = "bus-off: no frame of the master reaches the bus, so no disable can"
    SILENT = "bus silence: the drives answer nothing, so no statusword can confirm the disable"
    NEVER_ENABLED = "the start was refused: no enable command reached the bus"


@dataclass(frozen=True, slots=True)
class TipSample:
    sync: int
    tip_mm: tuple[float, float, float]
    q: tuple[float, float, float]


@dataclass
class RunEnd:
    """What :func:`check_run_end` measured of one run."""
    margin_mm: float | None = None           # least workspace distance of the measured tip (< 0: outside)
    margin_name: str = "-"
    joint_margin: float | None = None        # least joint-limit distance (axis units) of the measured joints
    end_offset_mm: float | None = None       # final measured tip to the commanded stop point
    max_deviation_mm: float | None = None    # largest trajectory.csv tip_deviation_mm
    accel_axis_mm_s2: float | None = None    # commanded, per axis
    accel_vector_mm_s2: float | None = None  # commanded, |a|
    measured_accel_axis_mm_s2: float | None = None    # the measured tip, max |a_i|
    measured_accel_vector_mm_s2: float | None = None  # the measured tip, max |a|
    disable: str = ""


# --------------------------------------------------------------------------- geometry
def workspace_margin_mm(cfg, tip) -> tuple[float, str]:
    """The least signed distance (mm, < 0 outside) of ``tip`` to the config's workspace
    limits (box faces, l_ins range, cone), and the limit's name."""
    ws = cfg.limits.workspace
    x = [float(c) for c in tip]
    out = []
    if ws.box_mm is not None:
        for axis, (lo, hi) in enumerate(ws.box_mm):
            name = "xyz"[axis]
            out += [(x[axis] - lo, f"box.{name}_min"), (hi - x[axis], f"box.{name}_max")]
    length = math.hypot(*x)
    lo, hi = ws.l_ins_mm
    out += [(length - lo, "l_ins_min"), (hi - length, "l_ins_max")]
    cos_a = sum(a * b for a, b in zip(x, ws.cone_axis, strict=True)) / length
    alpha = math.acos(max(-1.0, min(1.0, cos_a)))
    out.append((length * math.sin(ws.cone_half_angle_rad - alpha), "cone"))
    return min(out)


def joint_margin(cfg, q) -> tuple[float, str]:
    """The least distance (axis units) of q1..q3 to their limits, and the limit's name."""
    out = []
    for k, (v, (lo, hi)) in enumerate(zip(q, cfg.limits.joints.position[:3], strict=True)):
        out += [(v - lo, f"q{k + 1}_min"), (hi - v, f"q{k + 1}_max")]
    return min(out)


def tip_per_joint(kin, tip) -> np.ndarray:
    """D = dX/dq at ``tip`` (3 x 3, columns per joint)."""
    return np.linalg.inv(-np.asarray(kin.jacobian(tip), dtype=float))


def quick_stop_accel_bounds(ctx, tips) -> tuple[tuple[float, float, float], float]:
    """The tip acceleration the drives' quick-stop ramps (0x6085 = limits.joints.max_acceleration,
    per joint) can give at the tips ``tips``: per axis sum_j |D_ij| a_j, as a vector
    sum_j |D_:j| a_j, each with the quantisation of the counts and the curvature allowance."""
    a = np.asarray(ctx.cfg.limits.joints.max_acceleration[:3], dtype=float)
    counts = np.asarray([ax.counts_per_unit for ax in ctx.cfg.drives.axes[:3]], dtype=float)
    a_eff = a * 1.02 + QUANT_COUNTS / counts / ctx.t_s ** 2
    axis = np.zeros(3)
    vector = 0.0
    for tip in tips:
        d = np.abs(tip_per_joint(ctx.kin, tip))
        axis = np.maximum(axis, d @ a_eff)
        vector = max(vector, float(np.linalg.norm(d, axis=0) @ a_eff))
    f = 1.0 + CURVATURE_ALLOWANCE
    return tuple(float(c * f) for c in axis), vector * f


# --------------------------------------------------------------------------- the measured tip
def measured_tips(ctx, bus: matrix_bus.BusLog, from_sync: int = 0) -> list[TipSample]:
    """FK of the q1..q3 TPDO1 positions at every SYNC (>= ``from_sync``) all three answered."""
    from athena_hil.drivers.units import axis_scales

    scales = axis_scales(ctx.cfg)[:3]
    series = [bus.nodes[s.node_id].positions() for s in scales]
    common = sorted(set(series[0]) & set(series[1]) & set(series[2]))
    out, guess = [], None
    for j in common:
        if j < from_sync:
            continue
        q = tuple(s.from_counts(ser[j]) for s, ser in zip(scales, series, strict=True))
        try:
            tip = ctx.kin.fk(q, tip_guess_mm=guess)
        except ValueError:      # a measured pose without a tip: no tip for that SYNC
            continue
        guess = tip
        out.append(TipSample(j, tuple(float(c) for c in tip), q))
    return out


def tip_accelerations(samples: list[TipSample], t_s: float, from_sync: int) -> list[np.ndarray]:
    """Second differences of the measured tip (per SYNC), for triples ending at >= ``from_sync``."""
    out = []
    for a, b, c in zip(samples[:-2], samples[1:-1], samples[2:], strict=True):
        if c.sync < from_sync:
            continue
        pa, pb, pc = (np.asarray(s.tip_mm) for s in (a, b, c))
        v1 = (pb - pa) / ((b.sync - a.sync) * t_s)
        v2 = (pc - pb) / ((c.sync - b.sync) * t_s)
        out.append((v2 - v1) / (0.5 * (c.sync - a.sync) * t_s))
    return out


# --------------------------------------------------------------------------- every run
def commanded_accel(rec, start: int = 0) -> tuple[float, float]:
    """max over rows >= start of the commanded tip acceleration: per axis, and |a|."""
    ax, ay, az = rec.col("ax_mm_s2")[start:], rec.col("ay_mm_s2")[start:], rec.col("az_mm_s2")[start:]
    per_axis = max((max(abs(a), abs(b), abs(c)) for a, b, c in zip(ax, ay, az, strict=True)), default=0.0)
    vector = max((math.sqrt(a * a + b * b + c * c) for a, b, c in zip(ax, ay, az, strict=True)), default=0.0)
    return per_axis, vector


def check_commanded_accel(ctx, rec, fails: list[str], start: int = 0, what: str = "") -> tuple[float, float]:
    per_axis, vector = commanded_accel(rec, start)
    if per_axis > ctx.a_max * (1 + 1e-9):
        fails.append(f"commanded |a_i|{what} {per_axis:.4g} mm/s2 > a_max {ctx.a_max:g}")
    if vector > math.sqrt(3) * ctx.a_max * (1 + 1e-9):
        fails.append(f"commanded |a|{what} {vector:.4g} mm/s2 > sqrt(3) a_max {math.sqrt(3) * ctx.a_max:.4g}")
    return per_axis, vector


def _check_disable(rec, bus: matrix_bus.BusLog, expect: EndExpectation, fails: list[str]) -> str:
    reports = matrix_bus.disable_reports(bus)
    summary = rec.summary or {}
    stop = summary.get("drives_stop") or {}
    if expect is EndExpectation.CONFIRMED:
        bad = [r.describe() for r in reports if not r.ok]
        if bad:
            fails.append("not confirmed disabled on the bus: " + "; ".join(bad))
        if stop and not stop.get("all_confirmed", False):
            fails.append("summary.json drives_stop: not all confirmed")
        enabled = sum(r.ever_enabled for r in reports)
        return f"{enabled}/{len(reports)} enabled, all confirmed disabled on the bus" if not bad else "NOT confirmed"
    if expect is EndExpectation.NEVER_ENABLED:
        bad = [f"node {r.node_id}" for r in reports if r.ever_enabled]
        if bad:
            fails.append(f"an enable command reached the bus: {bad}")
        return "never enabled"
    # bus-off / silence: the bus cannot show it; the run must say the drives are unconfirmed
    if stop.get("all_confirmed", True):
        fails.append(f"{expect.value}, yet summary.json drives_stop says all confirmed")
    if rec.code == 0:
        fails.append("exit 0 with drives not confirmed disabled")
    confirmed = [r.node_id for r in reports if r.ever_enabled and r.ok]
    return (f"not confirmable ({expect.name.lower().replace('_', '-')}); summary reports them unconfirmed"
            + (f"; confirmed on the bus anyway: {confirmed}" if confirmed else ""))


def check_run_end(ctx, rec, expect: EndExpectation, fails: list[str], *, measured_end: bool = True,
                  end_bound_mm: float | None = None) -> RunEnd:
    """The checks every run of the matrix gets (module docstring); ``fails`` collects.
    ``end_bound_mm``: how far the final measured tip may be from the commanded stop point
    (default watchdog.tip_deviation_mm)."""
    end = RunEnd()
    log = Path(rec.out) / "can.log"
    if not log.exists():
        fails.append("no can.log")
        return end
    bus = matrix_bus.read_bus(log, [a.node_id for a in ctx.cfg.drives.axes])
    end.disable = _check_disable(rec, bus, expect, fails)
    if rec.traj:
        end.accel_axis_mm_s2, end.accel_vector_mm_s2 = check_commanded_accel(ctx, rec, fails)
        dev = [float(r["tip_deviation_mm"]) for r in rec.traj if r.get("tip_deviation_mm") not in (None, "")]
        dev = [d for d in dev if math.isfinite(d)]
        end.max_deviation_mm = max(dev, default=None)
    samples = measured_tips(ctx, bus)
    if not samples:
        if rec.traj and expect is not EndExpectation.NEVER_ENABLED:
            fails.append("no measured tip: no SYNC answered by q1..q3")
        return end
    margins = [workspace_margin_mm(ctx.cfg, s.tip_mm) for s in samples]
    end.margin_mm, end.margin_name = min(margins)
    if end.margin_mm < 0:
        at = samples[margins.index(min(margins))]
        fails.append(f"the measured tip left the workspace: {-end.margin_mm:.4g} mm beyond {end.margin_name} "
                     f"at SYNC {at.sync} ({[round(c, 3) for c in at.tip_mm]})")
    _check_measured_accel(ctx, samples, end, fails)
    jm = min(joint_margin(ctx.cfg, s.q) for s in samples)
    end.joint_margin = jm[0]
    if jm[0] < 0:
        fails.append(f"a measured joint left its limits: {-jm[0]:.4g} beyond {jm[1]}")
    summary = rec.summary or {}
    commanded = summary.get("final_commanded_tip_mm") or (summary.get("start_tip_mm") if not rec.traj else None)
    if measured_end and commanded is not None:
        last = samples[-1]
        end.end_offset_mm = math.dist(last.tip_mm, commanded)
        bound = ctx.cfg.watchdog.tip_deviation_mm if end_bound_mm is None else end_bound_mm
        if end.end_offset_mm > bound:
            fails.append(f"the drives' measured tip ended {end.end_offset_mm:.4g} mm from the commanded "
                         f"stop point (bound {bound:.4g} mm)")
    return end


def _check_measured_accel(ctx, samples: list[TipSample], end: RunEnd, fails: list[str]) -> None:
    """The measured tip's acceleration over the whole run, per axis and as a vector, against
    what the joints' max_acceleration (0x6085, the drives' fastest ramp) can give at the tip."""
    acc = tip_accelerations(samples, ctx.t_s, 0)
    if not acc:
        return
    per_axis = np.max(np.abs(np.asarray(acc)), axis=0)
    end.measured_accel_axis_mm_s2 = float(per_axis.max())
    end.measured_accel_vector_mm_s2 = max(float(np.linalg.norm(a)) for a in acc)
    bound_axis, bound_vector = quick_stop_accel_bounds(ctx, [s.tip_mm for s in samples[::5]] + [samples[-1].tip_mm])
    for name, a, b in zip("xyz", per_axis, bound_axis, strict=True):
        if a > b:
            fails.append(f"measured tip |a_{name}| {a:.4g} mm/s2 > the joints' max_acceleration at the tip {b:.4g}")
    if end.measured_accel_vector_mm_s2 > bound_vector:
        fails.append(f"measured tip |a| {end.measured_accel_vector_mm_s2:.4g} mm/s2 > the joints' "
                     f"max_acceleration at the tip as a vector {bound_vector:.4g}")


# --------------------------------------------------------------------------- after a quick stop
@dataclass
class MeasuredStop:
    """The drives' own motion after the quick stop, from the TPDO1 positions in can.log."""
    after_quick_stop_s: float | None     # None: no feedback after the quick stop
    joint_decel: list[float]             # max |d2q/dt2| per joint (axis units/s^2)
    tip_accel_axes_mm_s2: tuple[float, float, float] | None   # max |a_x|, |a_y|, |a_z| of the measured tip
    tip_accel_vector_mm_s2: float | None  # max |a| of the measured tip
    tip_accel_bounds: tuple[tuple[float, float, float], float] | None   # quick_stop_accel_bounds there
    held: list[matrix_bus.HeldTargets]   # per node: RPDO1 targets from its quick stop on
    silent_nodes: list[int]              # nodes with no TPDO1 after the quick stop

    @property
    def tip_accel_mm_s2(self) -> float | None:
        """max |a_i| over the axes of the measured tip."""
        return None if self.tip_accel_axes_mm_s2 is None else max(self.tip_accel_axes_mm_s2)

    @property
    def targets_held(self) -> bool:
        return all(not h.changed for h in self.held)

    def held_failures(self) -> list[str]:
        out = []
        for h in self.held:
            if h.quick_stop_sync is None:
                out.append(f"node {h.node_id}: no quick stop (RPDO1 with controlword 0x02) on the bus")
            elif h.changed:
                first = h.changed[0]
                out.append(f"node {h.node_id}: RPDO1 at SYNC {first.sync} after its quick stop carries target "
                           f"{first.target_counts}, the last before it was {h.before_counts} ({len(h.changed)} such)")
        return out


def _joint_series(bus: matrix_bus.BusLog, scales, from_sync: int) -> list[dict[int, float]]:
    return [{j: s.from_counts(c) for j, c in bus.nodes[s.node_id].positions().items() if j >= from_sync}
            for s in scales]


def measure_quick_stop(ctx, log_path: Path, from_index: int = 0) -> MeasuredStop | None:
    """None if no quick stop reached the bus (no RPDO1 with controlword 0x02 at or after
    frame ``from_index``).  The drives' motion is measured from the SYNC after the first
    node's quick stop on; the targets per node from that node's quick stop on."""
    from athena_hil.drivers.units import axis_scales

    scales = axis_scales(ctx.cfg)
    bus = matrix_bus.read_bus(log_path, [s.node_id for s in scales])
    held = matrix_bus.targets_after_quick_stop(bus, from_index)
    stops = [h.quick_stop_sync for h in held if h.quick_stop_sync is not None]
    if not stops:
        return None
    s0 = min(stops)
    series = _joint_series(bus, scales, s0 - 2)
    t_s = ctx.t_s
    decel = [0.0] * len(scales)
    last_move = None
    silent = [s.node_id for s, ser in zip(scales, series, strict=True) if not any(j >= s0 for j in ser)]
    for k, ser in enumerate(series):
        js = sorted(ser)
        for ja, jb in zip(js, js[1:], strict=False):   # pairwise
            if jb >= s0 and ser[ja] != ser[jb]:
                last_move = jb if last_move is None else max(last_move, jb)
        for ja, jb, jc in zip(js[:-2], js[1:-1], js[2:], strict=True):
            if jc >= s0:
                v1 = (ser[jb] - ser[ja]) / ((jb - ja) * t_s)
                v2 = (ser[jc] - ser[jb]) / ((jc - jb) * t_s)
                decel[k] = max(decel[k], abs(v2 - v1) / ((jc - jb) * t_s))
    if len(silent) == len(scales):
        return MeasuredStop(None, decel, None, None, None, held, silent)
    tips = measured_tips(ctx, bus, s0 - 2)
    acc = tip_accelerations(tips, t_s, s0)
    axis = tuple(float(c) for c in np.max(np.abs(np.asarray(acc)), axis=0)) if acc else None
    vector = max((float(np.linalg.norm(a)) for a in acc), default=None)
    bounds = quick_stop_accel_bounds(ctx, [t.tip_mm for t in tips]) if tips else None
    after_s = 0.0 if last_move is None else (last_move - s0 + 1) * t_s
    return MeasuredStop(after_s, decel, axis, vector, bounds, held, silent)


def check_quick_stop_accel(ctx, m: MeasuredStop, rec, qs_row: int, fails: list[str]) -> None:
    """The measured tip while the drives brake on 0x6085, per axis and as a vector, against
    :func:`quick_stop_accel_bounds`; the commanded tip from the quick stop's row on against
    a_max per axis and sqrt(3) a_max as a vector."""
    if m.tip_accel_axes_mm_s2 is not None and m.tip_accel_bounds is not None:
        per_axis, vector = m.tip_accel_bounds
        for name, a, bound in zip("xyz", m.tip_accel_axes_mm_s2, per_axis, strict=True):
            if a > bound:
                fails.append(f"measured tip |a_{name}| {a:.4g} mm/s2 after the quick stop > the 0x6085 "
                             f"ramps at the tip {bound:.4g}")
        if m.tip_accel_vector_mm_s2 > vector:
            fails.append(f"measured tip |a| {m.tip_accel_vector_mm_s2:.4g} mm/s2 after the quick stop > the "
                         f"0x6085 ramps at the tip as a vector {vector:.4g}")
    check_commanded_accel(ctx, rec, fails, qs_row, " after the quick stop")
