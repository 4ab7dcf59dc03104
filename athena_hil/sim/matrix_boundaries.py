"""The fault matrix's boundary rows: a push at full deflection into each workspace face, the
l_ins range, the cone, each kinematic boundary reachable from the start pose and both limits
of q1..q3 (narrowed around X0 in a config copy), and a push toward an unreachable tip.  Each
passes when the tip never comes closer than the clearance, rests inside while the hand still
pushes, and |a| <= a_max (:func:`athena_hil.sim.faultmatrix._boundary_rest`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from athena_hil.core.kinematics import Kinematics
from athena_hil.shell import outcome as outcome_mod
from athena_hil.sim.faultmatrix import (
    CLEARANCE_USED,
    Q_COLUMNS,
    XYZ,
    Case,
    Context,
    MatrixRow,
    RunRecord,
    _boundary_rest,
    _fmt_s,
    _started,
    _tips,
    records_lost,
)


def _open_config(data: dict, joint: int | None = None, joint_range=None) -> None:
    """Workspace and joint limits out of the way, so that kinematic (or one joint's) limits
    bind (as tests/test_watchdog.py's OPEN)."""
    lim = data["limits"]
    lim["workspace"].pop("box_mm", None)
    lim["workspace"]["l_ins_mm"] = [1.0, 399.0]
    lim["workspace"]["cone_half_angle_deg"] = 89.0
    j = lim["joints"]
    j.update(q1_mm=[-500.0, 500.0], q2_mm=[-500.0, 500.0], q3_rad=[-3.1, 3.1], q4_rad=[-3.1, 3.1])
    j["max_velocity"] = [1e3, 1e3, 1e2, 1e2]
    if joint is not None:
        j[("q1_mm", "q2_mm", "q3_rad")[joint]] = [float(c) for c in joint_range]


@dataclass(frozen=True)
class Boundary:
    """A push at full deflection into one boundary."""
    name: str                     # the watchdog's boundary name (slowdown detail prefix)
    direction: tuple[float, float, float]
    start_tip: tuple[float, float, float] | None
    edit: Callable[[dict], None] | None
    distance: Callable[["Context", RunRecord], list[float]]   # to the limit, per row (mm or joint units)
    clearance: Callable[["Context"], float]
    fast: bool = False
    duration_s: float = 6.0


def _box_distance(axis: int, side: int):
    def dist(ctx: Context, rec: RunRecord) -> list[float]:
        lo, hi = ctx.cfg.limits.workspace.box_mm[axis]
        return [(hi - c) if side > 0 else (c - lo) for c in rec.col(f"{XYZ[axis]}_mm")]
    return dist


def _l_ins_distance(side: int):
    def dist(ctx: Context, rec: RunRecord) -> list[float]:
        lo, hi = ctx.cfg.limits.workspace.l_ins_mm
        return [(hi - math.hypot(*p)) if side > 0 else (math.hypot(*p) - lo) for p in _tips(rec)]
    return dist


def _cone_distance(half_deg: float):
    def dist(ctx: Context, rec: RunRecord) -> list[float]:
        axis = ctx.cfg.limits.workspace.cone_axis
        half = math.radians(half_deg)
        out = []
        for p in _tips(rec):
            l = math.hypot(*p)
            alpha = math.acos(max(-1.0, min(1.0, sum(a * b for a, b in zip(p, axis, strict=True)) / l)))
            out.append(l * math.sin(half - alpha))
        return out
    return dist


def _ray_distance(kin: Kinematics, p, u, name: str, reach_mm: float = 60.0) -> float:
    """Distance from p along unit u to where kinematic margin ``name`` reaches 0 (bisection)."""
    at = lambda s: kin.margins(tuple(pi + s * ui for pi, ui in zip(p, u, strict=True)))[name]   # noqa: E731
    if at(reach_mm) > 0:
        return math.inf
    lo, hi = 0.0, reach_mm
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if at(mid) > 0 else (lo, mid)
    return lo


def _kinematic_distance(name: str):
    def dist(ctx: Context, rec: RunRecord) -> list[float]:
        tips = _tips(rec)
        start, end = tips[0], tips[-1]
        d = [e - s for s, e in zip(start, end, strict=True)]
        n = math.hypot(*d) or 1.0
        u = [c / n for c in d]
        return [_ray_distance(ctx.kin, p, u, name) for p in tips[::10] + tips[-1:]]
    return dist


def _joint_distance(k: int, side: int, lo_hi):
    def dist(ctx: Context, rec: RunRecord) -> list[float]:
        lo, hi = lo_hi
        return [(hi - q) if side > 0 else (q - lo) for q in rec.col(Q_COLUMNS[k])]
    return dist


def boundaries(ctx: Context) -> list[Boundary]:
    """Every workspace face, the l_ins range, the cone, each kinematic boundary reachable from
    the start pose, both limits of q1..q3 (narrowed around X0 in a config copy)."""
    clear = lambda c: c.cfg.watchdog.limit_clearance_mm    # noqa: E731
    x0 = ctx.x0
    out = []
    box = ctx.cfg.limits.workspace.box_mm
    if box is not None:
        for axis in range(3):
            for side in (1, -1):
                d = [0.0, 0.0, 0.0]
                d[axis] = float(side)
                # +x from X0 meets l_ins_max first (|X| grows fastest): start lower in y, z.
                start = (200.0, 140.0, -95.0) if (axis, side) == (0, 1) else None
                out.append(Boundary(f"box.{XYZ[axis]}_{'max' if side > 0 else 'min'}", tuple(d),
                                    start, None, _box_distance(axis, side), clear,
                                    fast=(axis, side) == (0, 1), duration_s=4.0))
    radial = [c / math.hypot(*x0) for c in x0]
    no_box = lambda d: d["limits"]["workspace"].pop("box_mm", None)    # noqa: E731
    for side, name in ((1, "l_ins_max"), (-1, "l_ins_min")):
        # 1.6 x the radial unit, clamped: the tests' push along the instrument
        defl = tuple(max(-1.0, min(1.0, 1.6 * side * c)) for c in radial)
        out.append(Boundary(name, defl, None, no_box, _l_ins_distance(side), clear))

    def cone_cfg(d):
        no_box(d)
        d["limits"]["workspace"].update(l_ins_mm=[100.0, 390.0], cone_half_angle_deg=5.0)
    out.append(Boundary("cone", (0.0, 0.0, 1.0), None, cone_cfg, _cone_distance(5.0), clear))
    kin_clear = lambda c: c.cfg.watchdog.kinematic_margin_mm    # noqa: E731
    for name, start, defl in (("E3", None, (1.0, 0.75, -0.5)), ("E3", None, (0.0, 1.0, 0.0)),
                              ("h", (200.0, 0.0, -100.0), (0.0, 0.0, 1.0))):
        out.append(Boundary(f"kinematic.{name}", defl, start, _open_config, _kinematic_distance(name),
                            kin_clear, duration_s=5.0))
    q0 = ctx.kin.ik(x0)
    jac = -ctx.kin.jacobian(x0)          # dq/dX (A = -dQ/dX)
    for k in range(3):
        row = jac[k]
        big = max(abs(r) for r in row)
        for side in (1, -1):
            defl = tuple(float(math.copysign(1.0, side * r)) if abs(r) > 0.2 * big else 0.0 for r in row)
            width = (4.0, 4.0, 0.04)[k]
            rng = ((q0[k] - width, q0[k] + width / 2) if side > 0 else (q0[k] - width / 2, q0[k] + width))
            rng = tuple(round(float(c), 6) for c in rng)
            clear_q = (lambda kk: lambda c: c.cfg.watchdog.limit_clearance_mm
                       * math.hypot(*(-c.kin.jacobian(c.x0))[kk]))(k)
            out.append(Boundary(f"q{k + 1}_{'max' if side > 0 else 'min'}", defl, None,
                                functools.partial(_open_config, joint=k, joint_range=rng),
                                _joint_distance(k, side, rng), clear_q, duration_s=5.0))
    return out


def _boundary_kind(name: str) -> str:
    if name.startswith(("box.", "l_ins", "cone")):
        return "workspace_" + name.split(".")[0].replace("_min", "").replace("_max", "")
    if name.startswith("kinematic."):
        return "kinematic_boundary"
    return "joint_limit"


def _boundary_case(b: Boundary) -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        args = []
        cfg_ctx = ctx
        if b.edit is not None:
            path = ctx.write_config(work / "robot.yaml", b.edit)
            args += ["--config", str(path)]
            cfg_ctx = Context(path)
        scen = ctx.write_scenario(work / "push.yaml", [(0.1, b.direction)], b.duration_s)
        args += ["--scenario", str(scen)]
        if b.start_tip is not None:
            args += ["--sim-initial-tip", *map(str, b.start_tip)]
        rec = ctx.run(work / "run", *args)
        fails = row.failures
        if not _started(rec, row):
            return
        row.records_lost = records_lost(rec, fails)
        ev = rec.first_event("slowdown", b.name + ":")
        if ev is None:
            fails.append(f"no slowdown naming {b.name}; slowdowns: "
                         f"{[e['detail'].split(':')[0] for e in rec.events if e['kind'] == 'slowdown']}")
        dist = b.distance(cfg_ctx, rec)
        clear = b.clearance(cfg_ctx)
        need = (1.0 - CLEARANCE_USED) * clear
        if min(dist) < need:
            fails.append(f"came {min(dist):.4g} from {b.name}, expected >= {need:.4g} "
                         f"(clearance {clear:.4g})")
        if dist[-1] > clear + 2.0 * max(1.0, clear):
            fails.append(f"ended {dist[-1]:.4g} from {b.name}: did not reach it")
        from athena_hil.core.watchdog import Watchdog

        wd = Watchdog(cfg_ctx.cfg, cfg_ctx.kin)
        end = _tips(rec)[-1]
        problems = wd.check_pose(end, float(rec.traj[-1]["q4_rad"]))
        if problems:
            fails.append(f"final tip outside the limits: {problems[0]}")
        _boundary_rest(cfg_ctx, rec, row, ev, fails)
        row.observed = (f"slowed by {b.name} at {_fmt_s(ev and ev['time_s'])}; closest "
                        f"{min(dist):.3f} (clearance {clear:.3g}); at rest {dist[-1]:.3f} inside")
    unit = "rad" if b.name.startswith("q3") else "mm"
    start = f" from {list(b.start_tip)}" if b.start_tip else ""
    return Case(f"full deflection {tuple(round(c, 2) for c in b.direction)} into {b.name}{start}",
                _boundary_kind(b.name),
                f"never past the clearance ({unit}); at rest inside while pushing; |a| <= a_max",
                run, b.fast, outcome=outcome_mod.COMPLETED)


def case_unreachable() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        path = ctx.write_config(work / "robot.yaml", _open_config)
        cctx = Context(path)
        target = tuple(1.3 * c for c in ctx.x0)          # beyond E3 along the instrument
        d = [t - s for s, t in zip(ctx.x0, target, strict=True)]
        n = max(abs(c) for c in d)
        defl = tuple(c / n for c in d)
        scen = ctx.write_scenario(work / "far.yaml", [(0.1, defl)], 6.0)
        rec = ctx.run(work / "run", "--config", str(path), "--scenario", str(scen))
        fails = row.failures
        if not _started(rec, row):
            return
        row.records_lost = records_lost(rec, fails)
        tips = _tips(rec)
        if any(not cctx.kin.diagnose(p).reachable for p in tips[::5] + tips[-1:]):
            fails.append("a setpoint tip was not reachable")
        end = tips[-1]
        u = [c / math.hypot(*d) for c in d]
        lo, hi = 0.0, 200.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            p = tuple(e + mid * c for e, c in zip(end, u, strict=True))
            lo, hi = (mid, hi) if cctx.kin.diagnose(p).reachable else (lo, mid)
        margin = cctx.cfg.watchdog.kinematic_margin_mm
        if lo < (1.0 - CLEARANCE_USED) * margin:
            fails.append(f"rest {lo:.3f} mm from unreachability along the push, expected >= "
                         f"{(1 - CLEARANCE_USED) * margin:.3f}")
        ev = next((e for e in rec.events if e["kind"] == "slowdown"), None)
        if ev is None:
            fails.append("no slowdown")
        _boundary_rest(cctx, rec, row, ev, fails)
        name = ev["detail"].split(":")[0] if ev else "?"
        row.observed = (f"slowed by {name}; at rest {lo:.2f} mm before unreachability along the "
                        f"push (kinematic margin {margin:g} mm)")
    return Case("scenario toward an unreachable tip (1.3 x X0; workspace limits opened)",
                "unreachable_tip", "stops inside, reachable, >= kinematic_margin_mm from the boundary",
                run, outcome=outcome_mod.COMPLETED)
