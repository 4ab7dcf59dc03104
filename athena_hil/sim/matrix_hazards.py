"""The hazards of the fault matrix, each with its bounds in tip space derived from the config,
and the worst the matrix measured (``tools/fault_matrix.py --hazards``, docs/safety.md §4).

Two bounds per hazard, both on the drives' measured tip (FK of their TPDO1 positions in
can.log), both checked on every row of the hazard by the full-matrix test:

- ``end_bound``: how far the tip the drives come to rest at may be from the commanded stop
  point (``summary.json`` ``final_commanded_tip_mm``, the setpoints they hold);
- ``workspace_bound``: how close to a workspace limit the measured tip may come (mm, signed:
  0 is on the limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from athena_hil.sim.matrix_checks import tip_per_joint


@dataclass(frozen=True, slots=True)
class Hazard:
    name: str
    kinds: tuple[str, ...]
    detect_bound: Callable[[object], float]     # largest measured-to-commanded tip distance, mm
    detect_derivation: str
    end_bound: Callable[[object], float]        # final measured tip to the commanded stop point, mm
    end_derivation: str
    workspace_bound: Callable[[object], float] = lambda ctx: 0.0
    workspace_derivation: str = "inside"
    # kinds whose recorded deviation is not a tip excursion (late feedback compared as timely)
    deviation_not_judged: tuple[str, ...] = ()


def worst_joint_tip_rate(ctx, tip, v_mm_s: Sequence[float]) -> float:
    """max_j |D_:j| |dq_j/dt| (mm/s) at ``tip`` for the tip velocity ``v_mm_s``: how fast the
    tip leaves the commanded one when joint j stops and the others go on."""
    d = tip_per_joint(ctx.kin, tip)
    dq = -np.asarray(ctx.kin.jacobian(tip)) @ np.asarray(v_mm_s, dtype=float)
    return max(float(np.linalg.norm(d[:, j])) * abs(float(dq[j])) for j in range(3))


def _stopped_drive_bound(ctx) -> float:
    """A drive that faults brakes where it is (0x6085); the others follow their setpoints
    until their quick stop acts: within 2 ticks of the fault plus one SYNC, cruising at the
    top level along +z from X0."""
    return ctx.cfg.watchdog.tip_deviation_mm + worst_joint_tip_rate(ctx, ctx.x0, (0.0, 0.0, ctx.v_top)) * 3 * ctx.t_s


def _not_following_bound(ctx) -> float:
    """A drive that stops following is seen once the measured tip is tip_deviation_mm off; a
    corrected target acts reaction_ticks later (plus the cycle of the verdict), the tip moving
    at the worst joint's rate meanwhile: cruising along +z from X0, or sliding at the top level
    along the floor at its clearance in each of the matrix's six directions."""
    from athena_hil.core.watchdog.measured import reaction_ticks
    from athena_hil.sim.matrix_cases import slide_directions, slide_start

    rates = [worst_joint_tip_rate(ctx, ctx.x0, (0.0, 0.0, ctx.v_top))]
    floor_z = ctx.cfg.limits.workspace.box_mm[2][0] + ctx.cfg.watchdog.limit_clearance_mm
    for d in slide_directions():
        x, y, _ = slide_start(d)
        rates.append(worst_joint_tip_rate(ctx, (x, y, floor_z), (ctx.v_top * d[0], ctx.v_top * d[1], 0.0)))
    return ctx.cfg.watchdog.tip_deviation_mm + max(rates) * (reaction_ticks(ctx.cfg) + 1) * ctx.t_s


def _followed(ctx) -> float:
    return ctx.cfg.watchdog.tip_deviation_mm


def _followed_detect(ctx) -> float:
    """The measured-tip supervision stops at the first feedback more than tip_deviation_mm off;
    the tip moves at most one period at the top level (as a vector) past it."""
    return ctx.cfg.watchdog.tip_deviation_mm + math.sqrt(3) * ctx.v_top * ctx.t_s


_FOLLOWED_DETECT = "tip_deviation_mm + sqrt(3) v_top t_s: the supervision stops at the first feedback beyond it"
_FOLLOWED_END = "tip_deviation_mm: the drives follow the setpoints to rest"

HAZARDS: tuple[Hazard, ...] = (
    Hazard("a drive faults (EMCY, its own position limit) and brakes on its own",
           ("emcy", "drive_position_limit"), _stopped_drive_bound,
           "tip_deviation_mm + max_j \\|D_:j\\| \\|dq_j\\| x 3 t_s: the faulty joint stops at the fault, the "
           "others follow until their quick stop acts (detected within 2 ticks, acts at the next SYNC); "
           "top level along +z from X0", _stopped_drive_bound, "the same: the drives rest where that left them"),
    Hazard("a drive stops following (stalled motor, RPDOs ignored), cruising or sliding along the floor",
           ("following_error", "rpdo_lost"), _not_following_bound,
           "tip_deviation_mm + max_j \\|D_:j\\| \\|dq_j\\| x (reaction_ticks + 1) t_s: seen at "
           "tip_deviation_mm, corrected reaction_ticks later; the worst of the +z cruise and the six floor "
           "slides at the top level", _followed,
           "tip_deviation_mm: the others stop on the commanded path where the stopped joint stands"),
    Hazard("communication: heartbeat, TPDOs stale or late, bus-off, bus silence, a refused frame",
           ("heartbeat_lost", "stale_tpdo", "late_tpdo", "bus_off", "bus_silence", "can_send_error"),
           _followed_detect, _FOLLOWED_DETECT, _followed, _FOLLOWED_END, deviation_not_judged=("late_tpdo",)),
    Hazard("input and timing: space mouse lost, silent, flooded, out of range, NaN; overruns; foreign frames; "
           "start pose; det(A) sign; singularity; unreachable tip; refused start; SIGINT/SIGTERM in the loop "
           "and in the start-up window",
           ("spacemouse_unplugged", "spacemouse_silent", "spacemouse_backlog", "deflection_out_of_range",
            "deflection_nan", "overrun_burst", "overrun_burst_below_limit", "unknown_node_frames", "startup_pose",
            "det_sign_change", "singularity", "unreachable_tip", "sigint", "sigterm", "sigint_startup",
            "sigterm_startup", "sdo_refused"), _followed_detect, _FOLLOWED_DETECT, _followed, _FOLLOWED_END),
    Hazard("the hand pushes into a workspace limit (box faces, l_ins, cone)",
           ("workspace_box", "workspace_l_ins", "workspace_cone"), _followed_detect, _FOLLOWED_DETECT,
           _followed, _FOLLOWED_END,
           lambda ctx: ctx.cfg.watchdog.limit_clearance_mm - ctx.cfg.watchdog.tip_deviation_mm,
           "limit_clearance_mm - tip_deviation_mm: the measured-limit rule"),
    Hazard("the hand pushes into a kinematic boundary or a joint limit (workspace opened)",
           ("kinematic_boundary", "joint_limit"), _followed_detect, _FOLLOWED_DETECT, _followed, _FOLLOWED_END),
)


def hazard_of(kind: str) -> Hazard | None:
    return next((h for h in HAZARDS if kind in h.kinds), None)


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def hazard_table(ctx, rows) -> str:
    """Markdown: per hazard, its bounds and the worst the rows measured."""
    lines = ["| hazard | rows (failed) | detection bound mm | largest measured deviation mm | end bound mm | "
             "worst measured end offset mm | workspace bound mm | least measured distance mm |",
             "|---|---|---|---|---|---|---|---|"]
    for h in HAZARDS:
        rs = [r for r in rows if r.kind in h.kinds]
        if not rs:
            continue
        ends = [r.end_offset_mm for r in rs if r.end_offset_mm is not None]
        devs = [r.max_deviation_mm for r in rs if r.max_deviation_mm is not None
                and r.kind not in h.deviation_not_judged]
        margins = [r.margin_mm for r in rs if r.margin_mm is not None]
        failed = sum(not r.passed for r in rs)
        lines.append(f"| {h.name} | {len(rs)} ({failed}) | **{h.detect_bound(ctx):.3f}**: {h.detect_derivation} | "
                     f"{_fmt(max(devs, default=None))} | **{h.end_bound(ctx):.3f}**: {h.end_derivation} | "
                     f"{_fmt(max(ends, default=None))} | **{h.workspace_bound(ctx):.3f}**: "
                     f"{h.workspace_derivation} | {_fmt(min(margins, default=None))} |")
    missing = sorted({r.kind for r in rows} - {k for h in HAZARDS for k in h.kinds})
    if missing:
        lines.append(f"kinds without a hazard: {missing}")
    return "\n".join(lines)


def bound_failures(ctx, rows) -> list[str]:
    """Every row whose measured deviation, end offset or workspace distance is beyond its hazard's bound."""
    out = []
    for r in rows:
        h = hazard_of(r.kind)
        if h is None:
            out.append(f"{r.fault}: kind {r.kind!r} has no hazard")
            continue
        if (r.max_deviation_mm is not None and r.kind not in h.deviation_not_judged
                and r.max_deviation_mm > h.detect_bound(ctx)):
            out.append(f"{r.fault}: measured deviation {r.max_deviation_mm:.4g} mm > {h.detect_bound(ctx):.4g}")
        if r.end_offset_mm is not None and r.end_offset_mm > h.end_bound(ctx):
            out.append(f"{r.fault}: ended {r.end_offset_mm:.4g} mm from the commanded stop point > "
                       f"{h.end_bound(ctx):.4g}")
        if r.margin_mm is not None and r.margin_mm < h.workspace_bound(ctx):
            out.append(f"{r.fault}: {r.margin_mm:.4g} mm from the workspace < {h.workspace_bound(ctx):.4g}")
    return out
