"""Fault-matrix rows judged on the drives' measured tip: single-drive faults while the tip
slides along the box floor, and SIGINT/SIGTERM in the start-up window.

**Sliding along the floor.**  The hand pushes the tip into the floor (z deflection -1) and
along it, so the tip slides at ``limit_clearance_mm`` above ``box.z_min``; at 1.2 s one drive
stops following (``rpdo_drop``: it ignores its RPDOs; ``following_error``: its motor stalls).
Six slide directions, 60 degrees apart in the floor's plane, starting from +y (the slide of
docs/safety.md §3.6), times q1..q3.  q4 (the instrument's roll) has no row:
it does not move the tip, and with the twist channel off it is never commanded to move.
The row passes when the drives' measured tip (FK of their TPDO1 positions) never leaves the
workspace (signed distance >= 0 mm; the least distance is the row's ``margin_mm``), the
stalled drive is detected by the measured-tip supervision, the others stop on the commanded
path where it stands, and the run ends in a fault stop with every drive confirmed disabled.

**Signals during start-up.**  :mod:`athena_hil.sim.matrix_startup` sends the signal from
inside the child run after its handlers are installed, either with the drives configured but
not enabled, or with the enable complete and the loop not yet started.  Expected: the start
is interrupted (exit 130, "interrupted by Ctrl-C before a run's loop began"), and on the bus
every drive that was enabled was disabled and confirmed by statusword, with no enable after.
The run's summary.json says so: ended, ``operator_stop`` of category ``start``, exit 130, and
(after the enable) every drive confirmed disabled.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

from athena_hil.shell import outcome as outcome_mod
from athena_hil.sim import faultmatrix as fm
from athena_hil.sim.matrix_checks import EndExpectation, tip_per_joint

SLIDE_FAULT_S = 1.2
SLIDE_DURATION_S = 3.0
SLIDE_START_Z_MM = -113.0       # 2 mm above box.z_min: the push brings it down to the clearance
# The slides cross this point of the floor near the fault; off the box's centre (200, 150)
# toward the RCM, so that every start keeps some 4 mm from l_ins_max at the floor's depth.
SLIDE_CENTRE_MM = (198.0, 146.0)
SLIDE_KINDS = ("rpdo_drop", "following_error")
SLIDE_NODES = (1, 2, 3)
SIGNAL_POINTS = ("configured", "enabled")
# Rows that show a defect of the product, by (kind, node, direction), with the defect: they
# fail until it is fixed (tests/test_fault_matrix.py runs them as strict xfails).
KNOWN_DEFECTS: dict[tuple[str, int, tuple[float, float]], str] = {}


def slide_directions() -> list[tuple[float, float]]:
    """Six unit directions in the floor's plane, 60 degrees apart, from +y."""
    return [(round(math.cos(math.radians(90 + 60 * k)), 3) + 0.0, round(math.sin(math.radians(90 + 60 * k)), 3) + 0.0)
            for k in range(6)]


def slide_start(direction: tuple[float, float]) -> tuple[float, float, float]:
    """Where a slide starts: 6 mm before SLIDE_CENTRE_MM against the direction; +y starts at
    (200, 137), the slide of docs/safety.md §3.6."""
    if direction == (0.0, 1.0):
        return (200.0, 137.0, SLIDE_START_Z_MM)
    back = 6.0
    return (SLIDE_CENTRE_MM[0] - back * direction[0], SLIDE_CENTRE_MM[1] - back * direction[1], SLIDE_START_Z_MM)


def _slide_detect_bound(ctx: fm.Context, rec: fm.RunRecord, joint: int, fault_s: float) -> float:
    """The measured tip of a joint that stops moves off the commanded one at |D_:j| |dq_j/dt|;
    it leaves watchdog.tip_deviation_mm after tip_deviation_mm / that rate, and the verdict acts
    within the reaction time (plus one cycle for the event)."""
    from athena_hil.core.watchdog.measured import reaction_ticks

    k = round(fault_s / ctx.t_s)
    name = ("dq1_mm_s", "dq2_mm_s", "dq3_rad_s")[joint]
    tips = fm._tips(rec)
    react_s = (reaction_ticks(ctx.cfg) + 1) * ctx.t_s

    def tip_rate(i: int) -> float:
        i = min(i, len(rec.traj) - 1)
        gain = float((tip_per_joint(ctx.kin, tips[i]) ** 2).sum(axis=0)[joint] ** 0.5)
        return gain * abs(float(rec.traj[i][name]))

    # The watchdog may slow the command after the fault (near a limit): the deviation grows
    # at the slowest rate of the ticks until the bound taken at the fault's rate.
    first = tip_rate(k)
    if first == 0.0:
        return math.inf
    ticks = math.ceil((ctx.cfg.watchdog.tip_deviation_mm / first + react_s) / ctx.t_s)
    slowest = min(tip_rate(i) for i in range(k, k + ticks + 1))
    if slowest == 0.0:
        return math.inf
    return ctx.cfg.watchdog.tip_deviation_mm / slowest + react_s


def slide_case(kind: str, node: int, direction: tuple[float, float]) -> fm.Case:
    spec = f"{kind}@{SLIDE_FAULT_S:g}:{node}"
    start = slide_start(direction)

    def run(ctx: fm.Context, work: Path, row: fm.MatrixRow) -> None:
        scen = ctx.write_scenario(work / "slide.yaml", [(0.0, (direction[0], direction[1], -1.0))],
                                  SLIDE_DURATION_S, initial_tip_mm=start)
        rec = ctx.run(work / "run", "--scenario", str(scen), "--fault", spec)
        if not rec.traj:
            fm.check_exit(rec, row)
            row.failures.append(f"run failed: exit {rec.code}")
            return
        joint = next(i for i, a in enumerate(ctx.cfg.drives.axes) if a.node_id == node)
        bound = _slide_detect_bound(ctx, rec, joint, SLIDE_FAULT_S)
        fm.check_quick_stop(ctx, rec, row, SLIDE_FAULT_S, ("drive_not_following", "measured_compensated"),
                            bound, contains=f"node {node}")
        ff = (rec.summary or {}).get("first_fault") or {}
        if ff.get("node_id") != node:
            row.failures.append(f"first fault {ff.get('kind')} on node {ff.get('node_id')}, expected node {node}")
    return fm.Case(f"{spec} sliding ({direction[0]:g}, {direction[1]:g}) along box.z_min from "
                   f"{[round(c, 1) for c in start]}", kind if kind == "following_error" else "rpdo_lost",
                   "measured tip never outside the workspace (distance >= 0 mm); drive_not_following on "
                   "that node; the others stop on the path; quick stop; fault exit", run,
                   fast=(kind, node, direction) == ("rpdo_drop", 3, (0.0, 1.0)),
                   known_defect=KNOWN_DEFECTS.get((kind, node, direction), ""))


def slide_cases() -> list[fm.Case]:
    return [slide_case(kind, node, d) for d in slide_directions() for kind in SLIDE_KINDS for node in SLIDE_NODES]


def startup_signal_case(sig: str, point: str) -> fm.Case:
    def run(ctx: fm.Context, work: Path, row: fm.MatrixRow) -> None:
        out = work / "run"
        cmd = [sys.executable, "-m", "athena_hil.sim.matrix_startup", sig, point, "--",
               "--sim", "--out", str(out), "--duration", "2"]
        try:
            proc = subprocess.run(cmd, capture_output=True, timeout=60)
        except subprocess.TimeoutExpired:
            row.failures.append(f"the run did not end within 60 s of {sig} ({point})")
            return
        err = proc.stderr.decode(errors="replace")
        rec = fm.read_run(out, proc.returncode, err, ctx.t_s)
        ctx.note_run(rec)
        row.exit_code, row.outcome = proc.returncode, (rec.summary or {}).get("outcome")
        if proc.returncode != outcome_mod.EXIT_INTERRUPTED:
            row.failures.append(f"exit {proc.returncode}, expected {outcome_mod.EXIT_INTERRUPTED} "
                                f"(interrupted before the loop): {err.strip().splitlines()[-1:]}")
        if "Traceback" in err:
            row.failures.append("a traceback on stderr")
        if rec.traj:
            row.failures.append(f"{len(rec.traj)} cycles recorded: the loop ran")
        row.failures.extend(_interrupted_summary_failures(rec.summary, point))
        row.observed = f"exit {proc.returncode}; {err.strip().splitlines()[-1] if err.strip() else ''}"
    end = EndExpectation.NEVER_ENABLED if point == "configured" else EndExpectation.CONFIRMED
    what = ("drives configured, not enabled" if point == "configured"
            else "enable complete, before the loop's first cycle")
    return fm.Case(f"{sig} in the start-up window ({what}; real time, child process)",
                   f"{sig.lower()}_startup",
                   "start interrupted: exit 130; every enabled drive disabled and confirmed on the bus, "
                   "no enable left", run, outcome=fm.INTERRUPTED, end=end, measured_end=False,
                   fast=(sig, point) == ("SIGTERM", "enabled"))


def _interrupted_summary_failures(summary: dict | None, point: str) -> list[str]:
    """What the summary.json of an interrupted start must say: ended, an operator stop of the
    start with exit 130 and, once the drives were enabled, every one confirmed disabled."""
    if summary is None:
        return ["no summary.json: the start's own was not left"]
    want = {"ended": True, "outcome": outcome_mod.OPERATOR_STOP, "stop_category": "start",
            "exit_code": outcome_mod.EXIT_INTERRUPTED}
    failures = [f"summary.json {key} = {summary.get(key)!r}, expected {value!r}"
                for key, value in want.items() if summary.get(key) != value]
    stop = summary.get("drives_stop")
    if point == "enabled" and not (stop and stop.get("all_confirmed")):
        failures.append(f"summary.json drives_stop {stop!r}: not every drive confirmed disabled")
    return failures


def startup_signal_cases() -> list[fm.Case]:
    return [startup_signal_case(sig, point) for point in SIGNAL_POINTS for sig in ("SIGINT", "SIGTERM")]
