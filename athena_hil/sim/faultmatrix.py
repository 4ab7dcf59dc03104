"""The fault matrix: every fault kind run in simulation, its reaction checked.

Each row is one ``athena-hil run --sim`` (stepped clock, in-process through
:func:`athena_hil.cli.main`, its own run directory) or, for SIGINT/SIGTERM, a
real-time child process that gets the signal.  A row's checks read only what
the run left on disk (``summary.json``, ``trajectory.csv``, ``timing.csv``,
``can.log``), so the matrix checks the same record a person would look at, and
it judges the drives by the bus: every run a row makes also gets the checks of
:func:`athena_hil.sim.matrix_checks.check_run_end` (every drive confirmed
disabled by statusword, the measured tip inside the workspace and at its stop
point, the commanded and measured acceleration per axis and as a vector).

Definitions used in the columns:

- **time to standstill** (``standstill_s``): from the fault (its injection
  time; for rows without one, the watchdog event the row is about: the first
  ``slowdown`` naming the boundary, the stop request of a signal) to the
  standstill.  After a controlled stop, or with no stop, the standstill is the
  end of the last cycle whose commanded tip velocity (trajectory.csv) is not
  zero: the drives follow those setpoints.  After a quick stop the setpoints are
  held and the drives brake on their own (0x6085), so it is measured on the
  drives: the quick stop's cycle plus the SYNC periods until the last SYNC after
  which a drive's TPDO1 position (can.log) still changed.  Without feedback
  after the quick stop, it ends with the cycle of the last RPDO1 target change
  on the bus.
- **max |a| during the stop**, per axis and as a vector: from that event to the
  end of the run; the commanded tip acceleration (trajectory.csv) for controlled
  stops, the tip acceleration of the measured joints (FK of the TPDO1 positions,
  second differences per SYNC) for quick stops, checked against the 0x6085 ramps
  at the tip.  For quick stops the measured joint deceleration is reported too
  and checked against 0x6085 (the joint's ``max_acceleration``).
- **measured tip**: the least distance to the workspace over the run (< 0:
  outside) and the distance from where the drives rest to the commanded stop
  point (``final_commanded_tip_mm``).
- **records lost**: ``summary.json`` ``records.records_lost`` plus any
  difference between trajectory.csv rows and ``cycles``; must be 0.
- **exit status**: every row expects an outcome (``summary.json`` ``outcome``) and
  its exit status: a fault row a fault stop (exit 4), a signal row an operator stop
  (exit 0), a row without a stop a completed run (exit 0), a refused start exit 5,
  a start interrupted by a signal exit 130.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import json
import math
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import can
import yaml

from athena_hil import config as config_mod
from athena_hil.core.kinematics import Kinematics
from athena_hil.shell import outcome as outcome_mod
from athena_hil.shell.loop import quick_stop_hold_ticks
from athena_hil.shell.recorder import RecorderError, read_csv_rows
from athena_hil.sim import matrix_bus
from athena_hil.sim.matrix_checks import (
    EndExpectation,
    MeasuredStop,
    check_quick_stop_accel,
    check_run_end,
    measure_quick_stop,
)

XYZ = ("x", "y", "z")
Q_COLUMNS = ("q1_mm", "q2_mm", "q3_rad", "q4_rad")
FAULT_S = 1.0               # when a row's fault is injected (the robot is cruising then)
FAULT_TICK_TOLERANCE = 1e-9
# "Inside with clearance": the linearised guarantee may use a little of the clearance
# (docs/watchdog.md, the same allowance as tests/test_watchdog.py).
CLEARANCE_USED = 0.2
CW_QUICK_STOP = 0x02
COB_SYNC = 0x080
#: A start interrupted by SIGINT/SIGTERM before the loop's first cycle (no outcome in summary.json).
INTERRUPTED = "interrupted"
# The exit status of ``athena-hil run`` for each outcome a row can expect.
EXIT_OF_OUTCOME = {outcome_mod.COMPLETED: outcome_mod.EXIT_OK,
                   outcome_mod.OPERATOR_STOP: outcome_mod.EXIT_OK,
                   outcome_mod.FAULT_STOP: outcome_mod.EXIT_FAULT_STOP,
                   outcome_mod.REFUSED: outcome_mod.EXIT_REFUSED,
                   INTERRUPTED: outcome_mod.EXIT_INTERRUPTED}
# Overruns in a row the real-time signal rows allow: on a busy machine the loop may stall
# for many periods, and those rows are about the signal, not an overrun stop.
SIGNAL_ROW_OVERRUNS = 1_000_000


# --------------------------------------------------------------------------- rows
@dataclass
class MatrixRow:
    """One line of the matrix (``as_json`` gives the keys of ``--json``)."""
    fault: str
    kind: str
    expected: str
    expected_outcome: str = outcome_mod.FAULT_STOP
    observed: str = ""
    standstill_s: float | None = None
    max_abs_accel_mm_s2: float | None = None
    records_lost: int = 0
    passed: bool = False
    failures: list[str] = field(default_factory=list)
    measured_joint_decel: list[float] | None = None   # per joint, axis units/s^2 (quick stops)
    runtime_s: float = 0.0
    exit_code: int | None = None      # of the row's (first) run
    outcome: str | None = None        # summary.json "outcome" of that run
    # From the drives' measured positions (can.log) over every run of the row:
    margin_mm: float | None = None          # least workspace distance of the measured tip (< 0: outside)
    end_offset_mm: float | None = None      # largest final measured tip to commanded stop point
    max_deviation_mm: float | None = None   # largest measured-to-commanded tip distance (trajectory.csv)
    max_abs_accel_vector_mm_s2: float | None = None   # |a| as a vector (same source as max_abs_accel)
    measured_accel_mm_s2: tuple[float, float] | None = None   # the measured tip, whole run: max |a_i|, max |a|
    disable: str = ""                       # how the drives ended, from the bus
    known_defect: str = ""                  # the product defect the row shows, if any

    def as_json(self) -> dict:
        return {"fault": self.fault, "kind": self.kind, "expected": self.expected,
                "observed": self.observed, "expected_outcome": self.expected_outcome,
                "outcome": self.outcome, "expected_exit": EXIT_OF_OUTCOME[self.expected_outcome],
                "exit_code": self.exit_code, "standstill_s": _round(self.standstill_s),
                "max_abs_accel_mm_s2": _round(self.max_abs_accel_mm_s2),
                "records_lost": self.records_lost, "passed": self.passed,
                "failures": self.failures,
                "measured_joint_decel": (None if self.measured_joint_decel is None
                                         else [_round(a) for a in self.measured_joint_decel]),
                "margin_mm": _round(self.margin_mm), "end_offset_mm": _round(self.end_offset_mm),
                "max_deviation_mm": _round(self.max_deviation_mm),
                "max_abs_accel_vector_mm_s2": _round(self.max_abs_accel_vector_mm_s2),
                "disable": self.disable, "known_defect": self.known_defect or None,
                "measured_accel_mm_s2": (None if self.measured_accel_mm_s2 is None
                                         else [_round(a) for a in self.measured_accel_mm_s2]),
                "runtime_s": round(self.runtime_s, 3)}


def _round(x: float | None, digits: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, digits)


class ExpectedEvent(NamedTuple):
    """An event a row's run must record: its kind, and a text its detail contains ("node N"
    also matches its node_id)."""
    kind: str
    detail: str = ""


@dataclass(frozen=True)
class Case:
    """A row to run: ``run(ctx, workdir, row)`` fills in the row."""
    fault: str
    kind: str
    expected: str
    run: Callable[["Context", Path, MatrixRow], None]
    fast: bool = False          # in the subset the unit tests run
    outcome: str = outcome_mod.FAULT_STOP   # how the row's run must end (summary.json "outcome")
    end: EndExpectation = EndExpectation.CONFIRMED   # what the bus can show of the drives' end
    measured_end: bool = True   # the drives' final measured tip is checked against the commanded stop point
    # How far (mm) the drives' final measured tip may be from the commanded stop point;
    # None: watchdog.tip_deviation_mm (the drives follow the setpoints to the end).
    end_bound: Callable[["Context"], float] | None = None
    known_defect: str = ""      # a product defect this row shows (it fails until the product is fixed)


# --------------------------------------------------------------------------- one run's record
@dataclass
class RunRecord:
    """What a run left on disk, read back."""
    out: Path
    code: int
    stderr: str
    summary: dict | None
    traj: list[dict[str, str]]
    t_s: float

    def col(self, name: str) -> list[float]:
        return [float(r[name]) for r in self.traj]

    @property
    def events(self) -> list[dict]:
        return self.summary["watchdog_events"] if self.summary else []

    def first_event(self, kind: str, detail_contains: str = "") -> dict | None:
        """The first event of ``kind`` whose detail contains ``detail_contains`` (or, for
        "node N", whose node_id is N)."""
        def node_is(e: dict) -> bool:
            return e.get("node_id") is not None and detail_contains.strip() == f"node {e['node_id']}"
        return next((e for e in self.events if e["kind"] == kind
                     and (detail_contains in e["detail"] or node_is(e))), None)

    def states(self) -> list[str]:
        return [r["state"] for r in self.traj]


class Context:
    """The shipped config and its kinematics, and how to run a row."""

    def __init__(self, config_path: Path | str = config_mod.DEFAULT_CONFIG_PATH):
        self.config_path = Path(config_path)
        self.cfg = config_mod.load_config(self.config_path)
        self.kin = Kinematics.from_config(self.cfg)
        self.t_s = self.cfg.timing.setpoint_period_s
        self.a_max = max(self.cfg.command.staircase.a_max)
        self.v_top = self.cfg.command.staircase.levels[-1]
        self.x0 = self.cfg.initial_tip_mm
        self.runs: list[tuple[RunRecord, Path]] = []   # every run made, with its config

    def note_run(self, rec: "RunRecord", config_path: Path | None = None) -> None:
        """Record a run for the checks every run gets (:func:`run_case`)."""
        self.runs.append((rec, Path(config_path) if config_path else self.config_path))

    # -- files
    def write_scenario(self, path: Path, events, duration_s: float, initial_tip_mm=None) -> Path:
        data = {"name": path.stem, "description": "fault matrix", "duration_s": duration_s,
                "events": [{"time_s": t, "deflection": [float(c) for c in d]} for t, d in events]}
        if initial_tip_mm is not None:
            data["initial_tip_mm"] = [float(c) for c in initial_tip_mm]
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    def write_config(self, path: Path, edit: Callable[[dict], None]) -> Path:
        data = yaml.safe_load(self.config_path.read_text())
        edit(data)
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    # -- runs
    def run(self, out: Path, *args: str) -> RunRecord:
        """``athena-hil run --sim --fast --out OUT ARGS`` in-process, output captured."""
        from athena_hil.cli.main import main

        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            code = main(["run", "--sim", "--fast", "--out", str(out), *args])
        rec = read_run(out, code, err.getvalue(), self.t_s)
        self.note_run(rec, args[args.index("--config") + 1] if "--config" in args else None)
        return rec


def read_run(out: Path, code: int, stderr: str, t_s: float) -> RunRecord:
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    traj: list[dict[str, str]] = []
    if (out / "trajectory.csv").exists():
        _, traj = read_csv_rows(out / "trajectory.csv", ("tick", "state"))
    return RunRecord(out, code, stderr, summary, traj, t_s)


# --------------------------------------------------------------------------- measurements
def records_lost(run: RunRecord, fails: list[str]) -> int:
    """records_lost of summary.json plus the rows missing from trajectory.csv."""
    if run.summary is None:
        fails.append("no summary.json")
        return 0
    lost = int(run.summary["records"]["records_lost"])
    missing = run.summary["cycles"] - len(run.traj)
    if lost:
        fails.append(f"{lost} records lost")
    if missing:
        fails.append(f"trajectory.csv has {len(run.traj)} rows for {run.summary['cycles']} cycles")
    return lost + abs(missing)


def last_moving_index(run: RunRecord, start: int = 0) -> int | None:
    """Index of the last row (>= start) with a non-zero commanded tip velocity."""
    vx, vy, vz = run.col("vx_mm_s"), run.col("vy_mm_s"), run.col("vz_mm_s")
    last = None
    for i in range(start, len(vx)):
        if vx[i] or vy[i] or vz[i]:
            last = i
    return last


def max_tip_accel(run: RunRecord, start: int = 0) -> float:
    """max |a| over the axes of the commanded tip acceleration, rows >= start."""
    ax, ay, az = run.col("ax_mm_s2"), run.col("ay_mm_s2"), run.col("az_mm_s2")
    return max((max(abs(ax[i]), abs(ay[i]), abs(az[i])) for i in range(start, len(ax))), default=0.0)


# --------------------------------------------------------------------------- row checks
def _fmt_s(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f} s"


def _expect_event(run: RunRecord, kind: str, at_s: float, bound_s: float, fails: list[str],
                  contains: str = "") -> dict | None:
    ev = run.first_event(kind, contains)
    if ev is None:
        fails.append(f"no {kind} event{f' with {contains!r}' if contains else ''}; events: "
                     f"{sorted({e['kind'] for e in run.events})}")
        return None
    if not at_s - FAULT_TICK_TOLERANCE <= ev["time_s"] <= at_s + bound_s + FAULT_TICK_TOLERANCE:
        fails.append(f"{kind} at {ev['time_s']:.3f} s, expected within [{at_s:g}, {at_s + bound_s:.3f}] s")
    return ev


def check_exit(run: RunRecord, row: MatrixRow) -> None:
    """The run's exit status and summary.json outcome are the row's expected outcome's; the
    first run of a row is the one reported."""
    if row.exit_code is None:
        row.exit_code = run.code
        row.outcome = run.summary.get("outcome") if run.summary else None
    want = EXIT_OF_OUTCOME[row.expected_outcome]
    if run.code != want:
        last = run.stderr.strip().splitlines()[-1:] or ""
        row.failures.append(f"exit {run.code}, expected {want} ({row.expected_outcome}): {last}")
    got = run.summary.get("outcome") if run.summary else None
    if run.summary is not None and got != row.expected_outcome:
        row.failures.append(f"outcome {got!r}, expected {row.expected_outcome!r}")


def _started(run: RunRecord, row: MatrixRow) -> bool:
    """The run ran (a summary and a trajectory) and ended with the row's expected exit status."""
    check_exit(run, row)
    if run.summary is None or not run.traj:
        row.failures.append(f"run failed: exit {run.code}: {run.stderr.strip().splitlines()[-1:] or ''}")
        return False
    return True


def _check_nothing_after(ctx: Context, run: RunRecord, qs_row: int, fails: list[str]) -> None:
    """Bus-off: the last RPDO1 of each node on the bus enables operation at the held setpoint."""
    from athena_hil.drivers.units import axis_scales

    held = [float(run.traj[qs_row][c]) for c in Q_COLUMNS]
    last = {}
    for m in can.LogReader(str(run.out / "can.log")):
        if 0x200 < m.arbitration_id < 0x280 and len(m.data) == 6:
            last[m.arbitration_id] = struct.unpack_from("<Hi", m.data)
    for s, q in zip(axis_scales(ctx.cfg), held, strict=True):
        cw, target = last.get(0x200 + s.node_id, (None, None))
        if cw != 0x0F or target != s.to_counts(q):
            fails.append(f"node {s.node_id}: the last RPDO1 on the bus is {cw, target}, expected "
                         f"(0x0F, {s.to_counts(q)}): the held setpoint")


def check_quick_stop(ctx: Context, run: RunRecord, row: MatrixRow, fault_s: float,
                     kinds: Sequence[str], bound_s: float, *, feedback_after: bool = True,
                     contains: str = "", quick_stop_on_bus: bool = True,
                     also: Sequence[ExpectedEvent] = ()) -> None:
    """A drive-side fault: ``kinds[0]`` detected within ``bound_s`` of the fault, every other
    expected event (``kinds[1:]`` with ``contains``, and ``also``) at or
    after it; quick stop; per node, every RPDO1 from its quick stop on carries the target it
    had before (can.log); the drives at rest (measured) before the hold ends, joint deceleration
    within 0x6085; the measured and the commanded tip acceleration against their bounds."""
    fails = row.failures
    if not _started(run, row):
        return
    row.records_lost = records_lost(run, fails)
    ev = _expect_event(run, kinds[0], fault_s, bound_s, fails, contains)
    end_s = len(run.traj) * ctx.t_s
    for kind, detail in [ExpectedEvent(k, contains) for k in kinds[1:]] + list(also):
        _expect_event(run, kind, fault_s, end_s - fault_s, fails, detail)
    states = run.states()
    qs_row = next((i for i, s in enumerate(states) if s == "QUICK_STOP"), None)
    if qs_row is None:
        fails.append(f"no quick stop (states {sorted(set(states))})")
        row.observed = f"{kinds[0]} at {_fmt_s(ev and ev['time_s'])}; no quick stop"
        return
    reason = run.summary["stop_reason"].split(":")[0]
    same_tick = {e["kind"] for e in run.events if ev is not None and e["tick"] == ev["tick"]}
    if reason not in same_tick:
        fails.append(f"stop reason {run.summary['stop_reason']!r}: not an event of the tick that "
                     f"detected the fault ({sorted(same_tick)})")
    detected = f"{kinds[0]} at {_fmt_s(ev and ev['time_s'])}"
    m = measure_quick_stop(ctx, run.out / "can.log")
    if not quick_stop_on_bus:
        _check_nothing_after(ctx, run, qs_row, fails)
        row.standstill_s = _bus_standstill_s(ctx, run, fault_s)
        _check_bus_standstill(ctx, row, qs_row, fault_s)
        row.observed = (f"{detected}; quick stop at {qs_row * ctx.t_s:.2f} s, could not be sent "
                        f"({run.summary['drive_counters']['send_errors']} sends refused); the last "
                        "setpoints on the bus are the held ones")
        if m is not None:
            fails.append("a quick stop reached the bus through a bus-off controller")
        return
    if m is None:
        fails.append("can.log has no RPDO1 with controlword 0x02 (quick stop)")
        return
    _judge_measured_stop(ctx, run, row, m, qs_row, fault_s, detected, feedback_after)


def _bus_standstill_s(ctx: Context, run: RunRecord, fault_s: float) -> float | None:
    """Without feedback: from the fault to the end of the cycle that sent the last RPDO1
    target change on the bus (can.log), after which the setpoints stand still; that target
    is found in trajectory.csv's setpoints to give its tick."""
    from athena_hil.drivers.units import axis_scales

    scales = axis_scales(ctx.cfg)
    bus = matrix_bus.read_bus(run.out / "can.log", [s.node_id for s in scales])
    last = matrix_bus.last_target_change(bus)
    if last is None:
        return None
    k = next(i for i, s in enumerate(scales) if s.node_id == last.node_id)
    ticks = [i for i, r in enumerate(run.traj) if r["sent"] == "1"
             and scales[k].to_counts(float(r[Q_COLUMNS[k]])) == last.target_counts]
    if not ticks:
        raise ValueError(f"the last target change on the bus (node {last.node_id}: {last.target_counts}) "
                         "is no recorded setpoint")
    return max(0.0, (ticks[-1] + 1) * ctx.t_s - fault_s)


def _check_bus_standstill(ctx: Context, row: MatrixRow, qs_row: int, fault_s: float) -> None:
    """Without feedback: the setpoints on the bus stand still from the quick stop's cycle on."""
    latest = (qs_row + 1) * ctx.t_s - fault_s
    if row.standstill_s is None:
        row.failures.append("no setpoint on the bus moved: no standstill to measure")
    elif row.standstill_s > latest + FAULT_TICK_TOLERANCE:
        row.failures.append(f"the setpoints on the bus still changed {row.standstill_s:.3f} s after the fault, "
                            f"after the quick stop's cycle ({latest:.3f} s)")


def _judge_measured_stop(ctx: Context, run: RunRecord, row: MatrixRow, m: MeasuredStop, qs_row: int,
                         fault_s: float, detected: str, feedback_after: bool) -> None:
    fails = row.failures
    fails += m.held_failures()
    limits = ctx.cfg.limits.joints.max_acceleration
    scales_counts = [1.0 / a.counts_per_unit for a in ctx.cfg.drives.axes]
    for k, (a, lim, c) in enumerate(zip(m.joint_decel, limits, scales_counts, strict=True)):
        # two counts of quantisation in a second difference
        if a > lim * 1.02 + 4 * c / ctx.t_s ** 2:
            fails.append(f"q{k + 1} measured deceleration {a:.4g} > 0x6085 {lim:g}")
    check_quick_stop_accel(ctx, m, run, qs_row, fails)
    row.measured_joint_decel = m.joint_decel
    row.max_abs_accel_mm_s2 = m.tip_accel_mm_s2
    row.max_abs_accel_vector_mm_s2 = m.tip_accel_vector_mm_s2
    qs_s = qs_row * ctx.t_s
    if m.silent_nodes and m.after_quick_stop_s is not None:
        detected += f"; node(s) {m.silent_nodes} without feedback"
    if m.after_quick_stop_s is None:
        if feedback_after:
            fails.append("no drive feedback after the quick stop")
        row.standstill_s = _bus_standstill_s(ctx, run, fault_s)
        _check_bus_standstill(ctx, row, qs_row, fault_s)
        row.observed = (f"{detected}; quick stop at {qs_s:.2f} s, targets held on the bus (standstill "
                        f"commanded {_fmt_s(row.standstill_s)} after the fault); no feedback after it "
                        "(the drives' own SYNC/heartbeat-loss reaction stops them)")
        return
    hold_s = quick_stop_hold_ticks(ctx.cfg) * ctx.t_s
    if m.after_quick_stop_s > hold_s:
        fails.append(f"drives still moving {m.after_quick_stop_s:.3f} s after the quick stop "
                     f"(hold {hold_s:g} s, then disable)")
    if len(run.traj) - 1 - qs_row < quick_stop_hold_ticks(ctx.cfg):
        fails.append(f"disabled {len(run.traj) - 1 - qs_row} ticks after the quick stop, "
                     f"before the hold of {quick_stop_hold_ticks(ctx.cfg)} ticks")
    row.standstill_s = qs_s - fault_s + m.after_quick_stop_s
    bounds = m.tip_accel_bounds
    acc = ("-" if m.tip_accel_axes_mm_s2 is None or bounds is None else
           "tip |a_xyz| " + "/".join(f"{a:.0f}" for a in m.tip_accel_axes_mm_s2) + " <= "
           + "/".join(f"{b:.0f}" for b in bounds[0])
           + f", |a| {m.tip_accel_vector_mm_s2:.0f} <= {bounds[1]:.0f} mm/s2")
    row.observed = (f"{detected}; quick stop at {qs_s:.2f} s, targets held on the bus; drives at rest "
                    f"{m.after_quick_stop_s:.2f} s later (TPDO1); max decel q1 {m.joint_decel[0]:.0f}, "
                    f"q2 {m.joint_decel[1]:.0f} mm/s2, q3 {m.joint_decel[2]:.2f} rad/s2; {acc}")


def check_controlled_stop(ctx: Context, run: RunRecord, row: MatrixRow, event_kind: str,
                          at_s: float | None, bound_s: float, contains: str = "") -> None:
    """Detected within bound, controlled stop (setpoints sent throughout), at rest within dt,
    |a| <= a_max, the state STOPPED at the end."""
    fails = row.failures
    if not _started(run, row):
        return
    row.records_lost = records_lost(run, fails)
    ev = (_expect_event(run, event_kind, at_s, bound_s, fails, contains) if at_s is not None
          else run.first_event(event_kind, contains))
    if ev is None:
        if at_s is None:
            fails.append(f"no {event_kind} event")
        return
    states = run.states()
    if "QUICK_STOP" in states:
        fails.append("a quick stop, expected a controlled stop")
    if states[-1] != "STOPPED":
        fails.append(f"last state {states[-1]}, expected STOPPED")
    if not run.summary["stop_reason"].startswith(event_kind):
        fails.append(f"stop reason {run.summary['stop_reason']!r}, expected {event_kind}")
    # sent is 0 only for a cycle whose frames the bus refused
    if sum(r["sent"] != "1" for r in run.traj) > run.summary["drive_counters"].get("send_errors", 0):
        fails.append("a setpoint was not sent")
    k_ev = round(ev["time_s"] / ctx.t_s)
    last = last_moving_index(run, k_ev)
    rest_s = (last + 1) * ctx.t_s if last is not None else ev["time_s"]
    t0 = at_s if at_s is not None else ev["time_s"]
    row.standstill_s = rest_s - t0
    if rest_s - ev["time_s"] > ctx.cfg.timing.accel_time_s + 2 * ctx.t_s:
        fails.append(f"at rest {rest_s - ev['time_s']:.3f} s after the stop, expected within "
                     f"dt = {ctx.cfg.timing.accel_time_s} s")
    row.max_abs_accel_mm_s2 = max_tip_accel(run, k_ev)
    if row.max_abs_accel_mm_s2 > ctx.a_max * (1 + 1e-9):
        fails.append(f"|a| {row.max_abs_accel_mm_s2:.4g} > a_max {ctx.a_max:g}")
    _check_joint_steps(ctx, run, fails)
    row.observed = (f"{event_kind} at {ev['time_s']:.2f} s; controlled stop, at rest "
                    f"{rest_s - ev['time_s']:.2f} s later, STOPPED")


def _check_joint_steps(ctx: Context, run: RunRecord, fails: list[str]) -> None:
    vmax = ctx.cfg.limits.joints.max_velocity
    for k, name in enumerate(Q_COLUMNS):
        q = run.col(name)
        if not all(math.isfinite(v) for v in q):
            fails.append(f"{name}: a non-finite setpoint was recorded")
            continue
        step = max((abs(b - a) for a, b in itertools.pairwise(q)), default=0.0)
        if step > vmax[k] * ctx.t_s * (1 + 1e-9):
            fails.append(f"{name}: a step of {step:.4g} per cycle > max_velocity x t_s")


# --------------------------------------------------------------------------- the cases
def _moving_scenario(ctx: Context, work: Path, duration_s: float = 3.0, deflection=(0.0, 0.0, 0.9),
                     name: str = "move") -> Path:
    """Cruising at the top level from X0 (+z: the box face is 20 mm away)."""
    return ctx.write_scenario(work / f"{name}.yaml", [(0.1, deflection)], duration_s)


def _moving_joint(ctx: Context, direction=(0.0, 0.0, 1.0)) -> int:
    """The joint (index) that runs out of its following-error window first when the tip
    cruises along ``direction`` from X0 (dq = -A v)."""
    rows = -ctx.kin.jacobian(ctx.x0)
    v = [ctx.v_top * c for c in direction]
    windows = ctx.cfg.drives.following_error_window
    rates = [abs(sum(rows[k][i] * v[i] for i in range(3))) / windows[k] for k in range(3)]
    return max(range(3), key=rates.__getitem__)


def _drive_fault_case(spec: str, kind: str, expected: str, event: str, bound: Callable[[Context], float],
                      feedback_after: bool = True, fast: bool = False, moving_node: bool = False,
                      quick_stop_on_bus: bool = True, end: EndExpectation = EndExpectation.CONFIRMED,
                      measured_end: bool = True, single_drive: bool = False,
                      events: Sequence[str] = (), also: Sequence[ExpectedEvent] = ()) -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        text = spec
        if moving_node:
            node = ctx.cfg.drives.axes[_moving_joint(ctx)].node_id
            text = spec.replace("NODE", str(node))
            row.fault = row.fault.replace("NODE", str(node))
        rec = ctx.run(work / "run", "--scenario", str(_moving_scenario(ctx, work)), "--fault", text)
        check_quick_stop(ctx, rec, row, FAULT_S, (event, *events), bound(ctx),
                         feedback_after=feedback_after, quick_stop_on_bus=quick_stop_on_bus, also=also,
                         contains=f"node {text.split(':')[1].split('=')[0]}" if ":" in text else "")
    end_bound = (lambda ctx: single_drive_end_bound(ctx, bound(ctx))) if single_drive else None
    return Case(spec, kind, expected, run, fast, end=end, measured_end=measured_end, end_bound=end_bound)


def single_drive_end_bound(ctx: Context, detect_s: float, direction=(0.0, 0.0, 1.0)) -> float:
    """A drive that stops on its own fault (FAULT REACTION on 0x6085) stops where it is; the
    others follow their setpoints until their quick stop acts, one SYNC after the detection
    (within ``detect_s``).  Meanwhile the tip moves by that joint's column of D = dX/dq times
    its rate: |D_:j| |dq_j/dt| (detect_s + t_s) for the worst joint, cruising at the top level
    along ``direction``, added to the lag the watchdog accepts (tip_deviation_mm)."""
    import numpy as np

    from athena_hil.sim.matrix_checks import tip_per_joint

    d = tip_per_joint(ctx.kin, ctx.x0)
    dq = -np.asarray(ctx.kin.jacobian(ctx.x0)) @ (ctx.v_top * np.asarray(direction, dtype=float))
    worst = max(float(np.linalg.norm(d[:, j])) * abs(float(dq[j])) for j in range(3))
    return ctx.cfg.watchdog.tip_deviation_mm + worst * (detect_s + ctx.t_s)


def _every_node(kind: str) -> list[ExpectedEvent]:
    """The event ``kind`` for each axis node of the shipped config (1..4)."""
    return [ExpectedEvent(kind, f"node {n} ") for n in (1, 2, 3, 4)]


def _stale_bound(ctx: Context) -> float:
    from athena_hil.drivers.busload import config_feedback_divisor as feedback_divisor
    return (ctx.cfg.drives.feedback_stale_periods * feedback_divisor(ctx.cfg) + 2) * ctx.t_s


def _lag_bound(ctx: Context) -> float:
    """A moving joint that stops following: its measured tip leaves watchdog.tip_deviation_mm
    after that much of its motion at the tip, seen within the reaction time (docs/safety.md 3.6)."""
    import numpy as np

    from athena_hil.core.watchdog.measured import reaction_ticks

    k = _moving_joint(ctx)
    rows = -ctx.kin.jacobian(ctx.x0)
    dq = abs(sum(rows[k][i] * ctx.v_top * d for i, d in enumerate((0.0, 0.0, 1.0))))
    tip_rate = float(np.linalg.norm(np.linalg.inv(rows)[:, k])) * dq
    return ctx.cfg.watchdog.tip_deviation_mm / tip_rate + (reaction_ticks(ctx.cfg) + 1) * ctx.t_s


def _hb_bound(ctx: Context) -> float:
    hb = ctx.cfg.drives.heartbeat_producer_s
    return 1.5 * hb + hb + 2 * ctx.t_s


def drive_cases() -> list[Case]:
    """The drive-side faults: quick stop."""
    two = lambda ctx: 2 * ctx.t_s   # noqa: E731  (the answer to the next SYNC, then the poll)
    cases = []
    for node in (1, 2, 3, 4):
        cases.append(_drive_fault_case(
            f"emcy@{FAULT_S:g}:{node}", "emcy",
            "EMCY + FAULT on that node within 2 ticks; quick stop, targets held, at rest within the hold",
            "drive_emcy", two, fast=node == 2, single_drive=True, events=("drive_fault",)))
    cases += [
        _drive_fault_case(f"heartbeat_stop@{FAULT_S:g}:3", "heartbeat_lost",
                          "HEARTBEAT_LOST within 1.5 x 0x1017 (+ one beat); quick stop",
                          "drive_heartbeat_lost", _hb_bound),
        _drive_fault_case(f"tpdo_stop@{FAULT_S:g}:1", "stale_tpdo",
                          "FEEDBACK_STALE within 3 feedback periods; quick stop (the node's final "
                          "position is not on the bus: no end point)",
                          "drive_feedback_stale", _stale_bound, measured_end=False),
        _drive_fault_case(f"tpdo_delay@{FAULT_S:g}:2", "late_tpdo",
                          "TPDOs 5 SYNCs late: FEEDBACK_STALE within 3 feedback periods; quick stop",
                          "drive_feedback_stale", _stale_bound),
        _drive_fault_case(f"following_error@{FAULT_S:g}:NODE", "following_error",
                          "stalled motor of a moving joint: its measured tip off the commanded one "
                          "(drive_not_following); the others stop on the path; quick stop",
                          "drive_not_following", _lag_bound, moving_node=True,
                          events=("measured_compensated",)),
        _drive_fault_case(f"rpdo_drop@{FAULT_S:g}:NODE", "rpdo_lost",
                          "a moving joint's drive ignores RPDOs: its measured tip off the commanded one "
                          "(drive_not_following); the others stop on the path; quick stop",
                          "drive_not_following", _lag_bound, moving_node=True,
                          events=("measured_compensated",)),
        _drive_fault_case(f"position_limit@{FAULT_S:g}:1", "drive_position_limit",
                          "drive's own position limit (EMCY 0x8612): FAULT within 2 ticks; quick stop",
                          "drive_emcy", two, single_drive=True, events=("drive_fault",)),
        _drive_fault_case(f"bus_off@{FAULT_S:g}", "bus_off",
                          "BUS_OFF within 2 ticks; quick stop commanded (it cannot reach the "
                          "drives: their own SYNC/heartbeat-loss reaction must stop them)",
                          "drive_bus_off", two, feedback_after=False, fast=True,
                          quick_stop_on_bus=False, end=EndExpectation.BUS_OFF, measured_end=False,
                          also=[ExpectedEvent("drive_send_error")] + _every_node("drive_feedback_stale")),
        _drive_fault_case(f"bus_silence@{FAULT_S:g}", "bus_silence",
                          "FEEDBACK_STALE on every node within 3 feedback periods; quick stop",
                          "drive_feedback_stale", _stale_bound, feedback_after=False,
                          end=EndExpectation.SILENT, measured_end=False,
                          also=_every_node("drive_feedback_stale") + _every_node("drive_heartbeat_lost")),
    ]
    return cases


def _controlled_case(fault: str, kind: str, expected: str, args: Callable[[Context, Path], list[str]],
                     event: str, bound: Callable[[Context], float], at_s: float | None = FAULT_S,
                     fast: bool = False, contains: str = "") -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        rec = ctx.run(work / "run", *args(ctx, work))
        check_controlled_stop(ctx, rec, row, event, at_s, bound(ctx), contains)
    return Case(fault, kind, expected, run, fast)


def _sim_mouse(ctx: Context, work: Path, fault: str | None, events=None,
               duration_s: float = 3.0) -> list[str]:
    """Arguments of a run whose hand is the simulated space mouse (with ``fault`` if given)."""
    scen = ctx.write_scenario(work / "hand.yaml", events or [(0.1, (0.0, 0.0, 0.9))], duration_s)
    return ["--input", "sim-spacemouse", "--scenario", str(scen)] + (["--fault", fault] if fault else [])


def controlled_cases() -> list[Case]:
    t = lambda n: (lambda ctx: n * ctx.t_s)   # noqa: E731
    return [
        _controlled_case(f"send_error@{FAULT_S:g}", "can_send_error",
                         "SEND_ERROR (no SYNC that cycle); controlled stop, |a| <= a_max, at rest within dt",
                         lambda ctx, w: ["--scenario", str(_moving_scenario(ctx, w)),
                                         "--fault", f"send_error@{FAULT_S:g}"],
                         "drive_send_error", t(3), fast=True),
        _controlled_case(f"hid_unplug@{FAULT_S:g} (sim-spacemouse)", "spacemouse_unplugged",
                         "space mouse lost at the next sample; controlled stop (latched)",
                         lambda ctx, w: _sim_mouse(ctx, w, f"hid_unplug@{FAULT_S:g}"),
                         "input_fault", lambda ctx: ctx.cfg.timing.input_period_s + ctx.t_s,
                         contains="space mouse lost"),
        _controlled_case(f"overrun@{FAULT_S:g}=N (N = max_consecutive_overruns)", "overrun_burst",
                         "N overruns in a row: controlled stop; deadlines skipped, not caught up",
                         lambda ctx, w: ["--scenario", str(_moving_scenario(ctx, w)), "--fault",
                                         f"overrun@{FAULT_S:g}={ctx.cfg.watchdog.max_consecutive_overruns}"],
                         "overruns", lambda ctx: (ctx.cfg.watchdog.max_consecutive_overruns + 1) * ctx.t_s),
    ]


# ---- rows with their own checks
def case_overrun_below_limit() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        n = ctx.cfg.watchdog.max_consecutive_overruns - 1
        rec = ctx.run(work / "run", "--scenario", str(_moving_scenario(ctx, work)),
                      "--fault", f"overrun@{FAULT_S:g}={n}")
        fails = row.failures
        if not _started(rec, row):
            return
        row.records_lost = records_lost(rec, fails)
        s = rec.summary
        if s["overruns"] != n or s["skipped_deadlines"] != 2 * n:
            fails.append(f"overruns {s['overruns']}, skipped {s['skipped_deadlines']}; expected {n}, {2 * n}")
        if not s["stop_reason"].startswith("stop_requested: scenario complete"):
            fails.append(f"stop reason {s['stop_reason']!r}")
        row.max_abs_accel_mm_s2 = max_tip_accel(rec)
        row.observed = (f"{s['overruns']} overruns, {s['skipped_deadlines']} deadlines skipped; "
                        "no stop, scenario completed")
    return Case(f"overrun@{FAULT_S:g}=N-1", "overrun_burst_below_limit",
                "N-1 overruns: counted, deadlines skipped, no stop", run, outcome=outcome_mod.COMPLETED)


def case_hid_backlog() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        release = FAULT_S
        events = [(0.1, (0.0, 0.0, 0.9)), (release, (0.0, 0.0, 0.0))]
        n = 1000
        rec = ctx.run(work / "run", *_sim_mouse(ctx, work, f"hid_backlog@{release:g}={n}", events))
        ref = ctx.run(work / "ref", *_sim_mouse(ctx, work, None, events))
        fails = row.failures
        if not (_started(rec, row) and _started(ref, row)):
            return
        row.records_lost = records_lost(rec, fails)
        _, timing = read_csv_rows(rec.out / "timing.csv", ("tick", "reports_drained"))
        k = round(release / ctx.t_s)
        drained = int(timing[k]["reports_drained"])
        if drained < n:
            fails.append(f"the sample at the release drained {drained} reports, expected >= {n}")
        cols = ("x_mm", "y_mm", "z_mm", "vz_mm_s", *Q_COLUMNS)
        if [[r[c] for c in cols] for r in rec.traj] != [[r[c] for c in cols] for r in ref.traj]:
            fails.append("the trajectory differs from the run without the backlog")
        last = last_moving_index(rec, k)
        rest_s = (last + 1) * ctx.t_s if last is not None else release
        row.standstill_s = rest_s - release
        if row.standstill_s > ctx.cfg.timing.accel_time_s + ctx.t_s:
            fails.append(f"still moving {row.standstill_s:.3f} s after the hand let go")
        if rec.first_event("input_fault"):
            fails.append("an input fault for a backlog the drain can take")
        row.max_abs_accel_mm_s2 = max_tip_accel(rec, k)
        row.observed = (f"{drained} reports drained in one sample; at rest {row.standstill_s:.2f} s "
                        "after the release; trajectory = the run without backlog")
    return Case(f"hid_backlog@{FAULT_S:g}=1000 (sim-spacemouse)", "spacemouse_backlog",
                "1000 queued reports drained in one sample: no motion after the hand lets go", run,
                fast=True, outcome=outcome_mod.COMPLETED)


def case_hid_overrange() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        # 0.4 is level 1 (5 mm/s); x4 = 1.6, clamped to 1: the top level, never more.
        rec = ctx.run(work / "run", *_sim_mouse(ctx, work, "hid_overrange@0.5=4",
                                               [(0.1, (0.0, 0.0, 0.4))], duration_s=2.0))
        fails = row.failures
        if not _started(rec, row):
            return
        row.records_lost = records_lost(rec, fails)
        s = rec.summary
        in_z = [float(r["in_z"]) for r in rec.traj if r["input_sampled"] == "1"]
        if max(in_z) <= 1.0:
            fails.append("no out-of-range deflection reached the mapper")
        if s["input_clamped"] < 1:
            fails.append("no clamped value counted")
        vmax = max(abs(v) for v in rec.col("vz_mm_s"))
        if vmax > ctx.v_top * (1 + 1e-12):
            fails.append(f"|vz| {vmax:g} above the top level {ctx.v_top:g}")
        if not s["stop_reason"].startswith("stop_requested: scenario complete"):
            fails.append(f"stop reason {s['stop_reason']!r}")
        _check_joint_steps(ctx, rec, fails)
        row.max_abs_accel_mm_s2 = max_tip_accel(rec)
        row.observed = (f"deflection up to {max(in_z):.2f}: {s['input_clamped']} values clamped and "
                        f"counted; |v| <= {vmax:g} mm/s (top level)")
    return Case("hid_overrange@0.5=4 (sim-spacemouse)", "deflection_out_of_range",
                "clamped to [-1, 1] and counted: at most the top level, no stop", run, outcome=outcome_mod.COMPLETED)


def case_nan_replay() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        t_s = ctx.t_s
        u = ctx.cfg.timing.ticks_per_input
        n_ticks, nan_from, nan_to = 300, round(FAULT_S / t_s), round(1.9 / t_s)
        lines = ["time_s,tick,input_sampled,in_x,in_y,in_z,in_twist"]
        bad = 0
        for k in range(n_ticks + 1):
            if k % u:
                lines.append(f"{k * t_s!r},{k},0,,,,")
                continue
            x, y, z = "0.0", "0.0", ("0.9" if 10 <= k < 250 else "0.0")
            if nan_from <= k < nan_to:
                z = "nan"
                bad += 1
                if k < nan_from + 30:
                    y = "inf"
                    bad += 1
            lines.append(f"{k * t_s!r},{k},1,{x},{y},{z},0.0")
        src = work / "corrupt"
        src.mkdir()
        (src / "trajectory.csv").write_text("\n".join(lines) + "\n")
        rec = ctx.run(work / "run", "--input", "replay", "--replay", str(src))
        fails = row.failures
        if not _started(rec, row):
            return
        row.records_lost = records_lost(rec, fails)
        s = rec.summary
        if s["input_non_finite"] != bad:
            fails.append(f"{s['input_non_finite']} non-finite values counted, {bad} given")
        if rec.first_event("non_finite") or "QUICK_STOP" in rec.states():
            fails.append("a non-finite setpoint or stop")
        if not all(r["sent"] == "1" for r in rec.traj):
            fails.append("a setpoint was not sent")
        _check_joint_steps(ctx, rec, fails)
        vz = rec.col("vz_mm_s")
        rest = next((k for k in range(nan_from, nan_to) if all(v == 0.0 for v in vz[k:nan_to])), None)
        row.standstill_s = None if rest is None else rest * t_s - FAULT_S
        if row.standstill_s is None or row.standstill_s > ctx.cfg.timing.accel_time_s + t_s:
            fails.append(f"z not at rest within dt of its deflection becoming NaN "
                         f"({row.standstill_s} s)")
        row.max_abs_accel_mm_s2 = max_tip_accel(rec, nan_from)
        row.observed = (f"{s['input_non_finite']} NaN/inf values zeroed and counted; z at rest "
                        f"{_fmt_s(row.standstill_s)} later, resumes on valid input; every setpoint "
                        "finite and sent")
    return Case(f"replay with NaN/inf deflections from {FAULT_S:g} s", "deflection_nan",
                "NaN/inf zeroed (that axis to rest through the smoother), counted; never a setpoint",
                run, outcome=outcome_mod.COMPLETED)


def case_hid_silent() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        rec = ctx.run(work / "run", *_sim_mouse(ctx, work, f"hid_silent@{FAULT_S:g}"))
        fails = row.failures
        if not _started(rec, row):
            return
        row.records_lost = records_lost(rec, fails)
        timeout = ctx.cfg.watchdog.input_timeout_s
        bound = timeout + ctx.cfg.timing.input_period_s + ctx.t_s
        ev = _expect_event(rec, "input_stale", FAULT_S, bound, fails)
        if ev is None:
            return
        k = round(ev["time_s"] / ctx.t_s)
        states = rec.states()
        if any(s != "PAUSED" for s in states[k:-2]):
            fails.append("not PAUSED after the input went stale")
        last = last_moving_index(rec, k)
        rest_s = (last + 1) * ctx.t_s if last is not None else ev["time_s"]
        row.standstill_s = rest_s - FAULT_S
        if rest_s - ev["time_s"] > ctx.cfg.timing.accel_time_s + ctx.t_s:
            fails.append("not at rest within dt of the pause")
        row.max_abs_accel_mm_s2 = max_tip_accel(rec, k)
        row.observed = (f"input_stale at {ev['time_s']:.2f} s; paused, at rest "
                        f"{rest_s - ev['time_s']:.2f} s later")
    return Case(f"hid_silent@{FAULT_S:g} (sim-spacemouse)", "spacemouse_silent",
                "no report while deflected for input_timeout_s: pause (targets 0), at rest within dt", run,
                outcome=outcome_mod.COMPLETED)


def case_start_pose() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        tip = (206.0, 146.0, -104.0)
        rec = ctx.run(work / "run", "--sim-initial-tip", *map(str, tip), "--duration", "1.0")
        fails = row.failures
        if not _started(rec, row):
            return
        row.records_lost = records_lost(rec, fails)
        s = rec.summary
        first = [float(rec.traj[0][c]) for c in Q_COLUMNS]
        jump = max(abs(a - b) for a, b in zip(first, s["start_q"], strict=True))
        if jump > 1e-9:
            fails.append(f"first setpoint differs from the measured position by {jump:g}")
        if max(abs(a - b) for a, b in zip(s["start_tip_mm"], tip, strict=True)) > 5e-3:
            fails.append(f"start tip {s['start_tip_mm']} is not the drives' pose {tip}")
        if max(abs(a - b) for a, b in zip(s["start_tip_mm"], ctx.x0, strict=True)) < 1.0:
            fails.append("the start pose was not different from X0")
        _check_joint_steps(ctx, rec, fails)
        row.max_abs_accel_mm_s2 = max_tip_accel(rec)
        row.observed = (f"drives at tip {[round(c, 3) for c in s['start_tip_mm']]}; first setpoint "
                        f"= measured q (|diff| {jump:.1g}); no jump")
    return Case("--sim-initial-tip 206 146 -104", "startup_pose",
                "bumpless: first setpoint = the measured position, no step above max_velocity x t_s", run,
                outcome=outcome_mod.COMPLETED)


def case_foreign_frames() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        rec = ctx.run(work / "run", "--fault", "foreign_frames@0.5")
        ref = ctx.run(work / "ref")
        fails = row.failures
        if not (_started(rec, row) and _started(ref, row)):
            return
        row.records_lost = records_lost(rec, fails)
        n = rec.summary["drive_counters"]["unexpected_frames"]
        if n < 3:
            fails.append(f"{n} unexpected frames counted")
        kinds = [e["kind"] for e in rec.events]
        if kinds.count("drive_unexpected_frame") != 3:
            fails.append(f"{kinds.count('drive_unexpected_frame')} unexpected-frame events, expected "
                         "one per foreign CAN id (3)")
        if [k for k in kinds if k != "drive_unexpected_frame"] != [e["kind"] for e in ref.events]:
            fails.append("other events differ from the undisturbed run")
        if rec.traj != ref.traj:
            fails.append("trajectory.csv differs from the undisturbed run")
        row.max_abs_accel_mm_s2 = max_tip_accel(rec)
        row.observed = (f"{n} foreign frames counted, 3 events (one per id); trajectory identical "
                        "to the undisturbed run")
    return Case("foreign_frames@0.5 (node 0x7F)", "unknown_node_frames",
                "counted and logged once per id; nothing else changes (= undisturbed run)", run,
                fast=True, outcome=outcome_mod.COMPLETED)


def case_sdo_refuse() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        out = work / "run"
        rec = ctx.run(out, "--fault", "sdo_refuse@0:3=0x6065")
        fails = row.failures
        msg = rec.stderr.strip().splitlines()[-1] if rec.stderr.strip() else ""
        check_exit(rec, row)
        if "node 3" not in msg or "0x6065" not in msg or "Traceback" in rec.stderr:
            fails.append(f"the refusal does not name node 3 and 0x6065: {msg!r}")
        if rec.traj or (out / "timing.csv").exists():
            fails.append("a run was recorded")
        if rec.summary is not None and "0x6065" not in rec.summary.get("refused", ""):
            fails.append(f"summary.json does not say why the start was refused: {rec.summary}")
        moved = []
        if (out / "can.log").exists():
            moved = [m for m in can.LogReader(str(out / "can.log"))
                     if 0x200 < m.arbitration_id < 0x280 or m.arbitration_id == COB_SYNC]
        if moved:
            fails.append(f"{len(moved)} RPDO/SYNC frames sent after a refused configuration")
        row.observed = f"refused (exit {rec.code}): {msg[:90]}; no RPDO, no SYNC on the bus"
    return Case("sdo_refuse@0:3=0x6065", "sdo_refused",
                "the run refuses to start, names node 3 and 0x6065; nothing sent to move", run,
                fast=True, outcome=outcome_mod.REFUSED, end=EndExpectation.NEVER_ENABLED)


# ---- kinematics: forced det(A) sign change
class DetSignFlipKinematics(Kinematics):
    """The real kinematics, except that det(A) changes sign where the tip's x exceeds
    ``flip_x_mm``: a fault no real geometry produces without passing |det A| = 0, so it is
    forced here (fault matrix only)."""

    flip_x_mm = math.inf

    def joint_state(self, x_mm, y_mm, z_mm, *rest):
        js = super().joint_state(x_mm, y_mm, z_mm, *rest)
        if x_mm > self.flip_x_mm:
            js = dataclasses.replace(js, det_A=-js.det_A, det_A_normalised=-js.det_A_normalised)
        return js


@contextlib.contextmanager
def _kinematics_class(cls):
    from athena_hil.shell import run as run_mod

    saved = run_mod.Kinematics
    run_mod.Kinematics = cls
    try:
        yield
    finally:
        run_mod.Kinematics = saved


def case_det_flip() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        flip_x = ctx.x0[0] + 3.0
        cls = type("DetFlipAt", (DetSignFlipKinematics,), {"flip_x_mm": flip_x})
        scen = ctx.write_scenario(work / "x.yaml", [(0.1, (1.0, 0.0, 0.0))], 3.0)
        with _kinematics_class(cls):
            rec = ctx.run(work / "run", "--scenario", str(scen))
        check_controlled_stop(ctx, rec, row, "det_sign_change", None, 0.0)
        if rec.traj:
            x = rec.col("x_mm")
            k = next((i for i, v in enumerate(x) if v > flip_x), None)
            ev = rec.first_event("det_sign_change")
            if k is None or ev is None or round(ev["time_s"] / ctx.t_s) != k:
                row.failures.append("det_sign_change not at the first setpoint past the flip")
    return Case("det(A) sign forced to flip at x > X0.x + 3 mm", "det_sign_change",
                "det_sign_change at the first such setpoint; controlled stop, at rest within dt", run)


def singularity_approach(kin, tip_mm, q3_row_length_mm: float):
    """A full-deflection direction along the axis that lowers |det A| fastest at ``tip_mm``,
    and det_warn/det_stop moved up to just below the normalised |det A| there (the paper's
    neighbourhood is far from any singularity, so the thresholds come to it instead)."""
    h = 1.0
    grad = [(abs(kin.det_a([*tip_mm[:i], tip_mm[i] + h, *tip_mm[i + 1:]]))
             - abs(kin.det_a([*tip_mm[:i], tip_mm[i] - h, *tip_mm[i + 1:]]))) / (2 * h)
            for i in range(3)]
    i = max(range(3), key=lambda j: abs(grad[j]))
    direction = [0.0, 0.0, 0.0]
    direction[i] = -math.copysign(1.0, grad[i])
    det0 = float(abs(kin.det_a(tip_mm)) * q3_row_length_mm)
    return direction, round(det0 - 0.01, 4), round(det0 - 0.02, 4)


def case_singularity() -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        direction, warn, stop = singularity_approach(ctx.kin, ctx.x0,
                                                     ctx.cfg.kinematics.q3_row_length_mm)
        cfg = ctx.write_config(work / "robot.yaml",
                               lambda d: d["watchdog"].update(det_warn=warn, det_stop=stop))
        scen = ctx.write_scenario(work / "sing.yaml", [(0.1, direction)], 6.0)
        rec = ctx.run(work / "run", "--config", str(cfg), "--scenario", str(scen))
        fails = row.failures
        if not _started(rec, row):
            return
        row.records_lost = records_lost(rec, fails)
        det = [abs(v) for v in rec.col("det_A_normalised")]
        if min(det) < stop:
            fails.append(f"|det A| {min(det):.5f} < det_stop {stop}")
        ev = rec.first_event("slowdown", "det_A")
        if ev is None:
            fails.append("no slowdown naming det_A")
        if rec.first_event("singularity") or "QUICK_STOP" in rec.states():
            fails.append("the hard stop at det_stop triggered: the scaling should rest before it")
        _boundary_rest(ctx, rec, row, ev, fails)
        row.observed = (f"slowed by det_A at {_fmt_s(ev and ev['time_s'])}; min |det A| "
                        f"{min(det):.4f} (det_stop {stop}, det_warn {warn}); at rest, pushing")
    return Case("singularity approach (det_warn/det_stop raised near X0)", "singularity",
                "speed scaled in the det band; at rest before det_stop, never below it", run,
                outcome=outcome_mod.COMPLETED)


# ---- boundaries: athena_hil/sim/matrix_boundaries.py
def _tips(rec: RunRecord) -> list[tuple[float, float, float]]:
    return list(zip(rec.col("x_mm"), rec.col("y_mm"), rec.col("z_mm"), strict=True))



def _boundary_rest(ctx: Context, rec: RunRecord, row: MatrixRow, ev: dict | None, fails: list[str]) -> None:
    """At rest at the end while still pushing, |a| <= a_max, the final tip inside every limit;
    standstill from the first slowdown event."""
    last = last_moving_index(rec)
    if last is not None and last >= len(rec.traj) - 3:
        fails.append("still moving at the end of the push")
    row.max_abs_accel_mm_s2 = max_tip_accel(rec)
    if row.max_abs_accel_mm_s2 > ctx.a_max * (1 + 1e-9):
        fails.append(f"|a| {row.max_abs_accel_mm_s2:.4g} > a_max {ctx.a_max:g}")
    if ev is not None and last is not None:
        row.standstill_s = (last + 1) * ctx.t_s - ev["time_s"]
    if not rec.summary["stop_reason"].startswith("stop_requested: scenario complete"):
        fails.append(f"stop reason {rec.summary['stop_reason']!r}, expected the scenario's end")
    _check_joint_steps(ctx, rec, fails)



# ---- SIGINT / SIGTERM: real time, a child process
def _wait_for_cruise(proc: subprocess.Popen, path: Path, v_mm_s: float, timeout_s: float) -> str | None:
    """Wait until the running child's trajectory shows |vz| >= ``v_mm_s``; None when it
    does, else what went wrong (the child ended, or ``timeout_s`` passed)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return f"the run ended (exit {proc.returncode}) before it was cruising"
        try:
            _, rows = read_csv_rows(path, ("tick", "vz_mm_s"))
        except RecorderError:         # not written yet
            rows = []
        if any(abs(float(r["vz_mm_s"])) >= v_mm_s for r in rows[-50:]):
            return None
        time.sleep(0.02)
    return f"not cruising at {v_mm_s:g} mm/s within {timeout_s:g} s"


def case_signal(sig: signal.Signals) -> Case:
    def run(ctx: Context, work: Path, row: MatrixRow) -> None:
        out = work / "run"
        scen = _moving_scenario(ctx, work, duration_s=30.0)
        cfg = ctx.write_config(work / "robot.yaml", lambda d: d["watchdog"].update(
            max_consecutive_overruns=SIGNAL_ROW_OVERRUNS))
        proc = subprocess.Popen([sys.executable, "-m", "athena_hil", "run", "--sim", "--config",
                                 str(cfg), "--scenario", str(scen), "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        problem = _wait_for_cruise(proc, out / "trajectory.csv", 0.9 * ctx.v_top, 60.0)
        if problem is not None:
            row.failures.append(problem)
        proc.send_signal(sig)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
            row.failures.append(f"the run did not end within 30 s of {sig.name}")
        rec = read_run(out, proc.returncode, err.decode(errors="replace"), ctx.t_s)
        ctx.note_run(rec, cfg)
        check_controlled_stop(ctx, rec, row, "stop_requested", None, 0.0, contains=sig.name)
        if rec.summary and rec.summary["stop_reason"] != f"stop_requested: {sig.name}":
            row.failures.append(f"stop reason {rec.summary['stop_reason']!r}")
        if rec.traj and max(rec.col("vz_mm_s")) < 0.9 * ctx.v_top:
            row.failures.append("the robot was not cruising when the signal came")
    return Case(f"{sig.name} to a real-time run --sim (child process)", sig.name.lower(),
                "controlled stop (stop_requested), at rest within dt, files complete", run,
                outcome=outcome_mod.OPERATOR_STOP)


def all_cases(ctx: Context) -> list[Case]:
    """Every row of the matrix, in the order printed."""
    from athena_hil.sim.matrix_boundaries import _boundary_case, boundaries, case_unreachable

    cases = drive_cases()
    cases += controlled_cases()
    cases += [case_overrun_below_limit(), case_hid_backlog(), case_hid_overrange(), case_nan_replay(),
              case_hid_silent(), case_unreachable(), case_singularity(), case_det_flip()]
    cases += [_boundary_case(b) for b in boundaries(ctx)]
    cases += [case_signal(signal.SIGINT), case_signal(signal.SIGTERM), case_start_pose(),
              case_foreign_frames(), case_sdo_refuse()]
    from athena_hil.sim.matrix_cases import slide_cases, startup_signal_cases

    cases += startup_signal_cases() + slide_cases()
    return cases


# --------------------------------------------------------------------------- running
def run_case(ctx: Context, case: Case, workdir: Path) -> MatrixRow:
    """Run one case in its own directory; an exception is a failed row, not a crash."""
    row = MatrixRow(case.fault, case.kind, case.expected, case.outcome, known_defect=case.known_defect)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ctx.runs.clear()
    try:
        case.run(ctx, workdir, row)
        check_every_run(ctx, case, row)
    except Exception as exc:   # a broken row must not hide the others
        row.failures.append(f"{type(exc).__name__}: {exc}")
        row.observed = row.observed or f"error: {type(exc).__name__}: {exc}"
    row.runtime_s = time.perf_counter() - t0
    row.passed = not row.failures and row.records_lost == 0
    return row


def check_every_run(ctx: Context, case: Case, row: MatrixRow) -> None:
    """The checks of :func:`athena_hil.sim.matrix_checks.check_run_end` on every run the row
    made (a failure names the run's directory when the row made more than one); the row
    reports the worst of its runs."""
    runs = list(ctx.runs)
    if not runs:
        row.failures.append("the row made no run")
        return
    contexts: dict[Path, Context] = {}
    for rec, config_path in runs:
        rctx = ctx if config_path == ctx.config_path else contexts.setdefault(config_path, Context(config_path))
        fails: list[str] = []
        end = check_run_end(rctx, rec, case.end, fails, measured_end=case.measured_end,
                            end_bound_mm=None if case.end_bound is None else case.end_bound(rctx))
        prefix = f"{Path(rec.out).name}: " if len(runs) > 1 else ""
        row.failures += [prefix + f for f in fails]
        row.margin_mm = _least(row.margin_mm, end.margin_mm)
        row.end_offset_mm = _most(row.end_offset_mm, end.end_offset_mm)
        row.max_deviation_mm = _most(row.max_deviation_mm, end.max_deviation_mm)
        if row.max_abs_accel_mm_s2 is None:
            row.max_abs_accel_mm_s2 = end.accel_axis_mm_s2
        row.max_abs_accel_vector_mm_s2 = _most(row.max_abs_accel_vector_mm_s2, end.accel_vector_mm_s2)
        row.disable = row.disable or end.disable
        if end.measured_accel_axis_mm_s2 is not None:
            old = row.measured_accel_mm_s2 or (0.0, 0.0)
            row.measured_accel_mm_s2 = (max(old[0], end.measured_accel_axis_mm_s2),
                                        max(old[1], end.measured_accel_vector_mm_s2))


def _least(a: float | None, b: float | None) -> float | None:
    return b if a is None else a if b is None else min(a, b)


def _most(a: float | None, b: float | None) -> float | None:
    return b if a is None else a if b is None else max(a, b)


def run_matrix(cases: Sequence[Case] | None = None, ctx: Context | None = None,
               workdir: Path | None = None, keep: bool = False,
               progress: Callable[[MatrixRow], None] | None = None) -> list[MatrixRow]:
    """Run the cases (default: all) each in a temp directory; returns the rows."""
    ctx = ctx or Context()
    cases = all_cases(ctx) if cases is None else cases
    with contextlib.ExitStack() as stack:
        if workdir is None:
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="fault-matrix-"))) \
                if not keep else Path(tempfile.mkdtemp(prefix="fault-matrix-"))
        rows = []
        for i, case in enumerate(cases):
            row = run_case(ctx, case, workdir / f"{i:02d}-{_slug(case.kind)}")
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text)[:40]


# --------------------------------------------------------------------------- output
COLUMNS = ("fault", "expected reaction", "observed reaction", "time to standstill",
           "max \\|a\\| mm/s2 (axis / vector)", "measured tip: least distance to the workspace mm",
           "measured end to commanded stop mm", "drives at the end (bus)", "records lost", "exit (outcome)",
           "passed")


def _fmt_mm(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def format_table(rows: Sequence[MatrixRow]) -> str:
    """A plain-text (Markdown) table of the rows, then the failures of failed rows."""
    def cells(r: MatrixRow) -> list[str]:
        acc = "-" if r.max_abs_accel_mm_s2 is None else f"{r.max_abs_accel_mm_s2:.1f}"
        if r.max_abs_accel_vector_mm_s2 is not None:
            acc += f" / {r.max_abs_accel_vector_mm_s2:.1f}"
        exit_text = "-" if r.exit_code is None else f"{r.exit_code} ({r.outcome or 'no summary'})"
        return [r.fault, r.expected, r.observed, _fmt_s(r.standstill_s), acc, _fmt_mm(r.margin_mm),
                _fmt_mm(r.end_offset_mm), r.disable or "-", str(r.records_lost), exit_text,
                "yes" if r.passed else "NO"]
    lines = ["| # | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for i, r in enumerate(rows, 1):
        lines.append(f"| {i} | " + " | ".join(c.replace("|", "\\|") for c in cells(r)) + " |")
    failed = [(i, r) for i, r in enumerate(rows, 1) if not r.passed]
    for i, r in failed:
        defect = f" [known product defect: {r.known_defect}]" if r.known_defect else ""
        lines.append(f"row {i} ({r.fault}) FAILED{defect}: " + "; ".join(r.failures))
    kinds = {r.kind for r in rows}
    known = sum(bool(r.known_defect) for _, r in failed)
    lines.append(f"{len(rows)} rows, {len(kinds)} fault kinds, {len(rows) - len(failed)} passed, "
                 f"{len(failed)} failed ({known} of them known product defects); "
                 f"records lost: {sum(r.records_lost for r in rows)}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``tools/fault_matrix.py [--json] [--hazards] [--only TEXT ...] [--fast] [--list] [--keep]``."""
    import argparse

    p = argparse.ArgumentParser(description="Run every fault kind in simulation and check the reaction "
                                            "(exit 1 if any row fails).")
    p.add_argument("--json", action="store_true", help="print the rows as a JSON list")
    p.add_argument("--hazards", action="store_true",
                   help="after the table, per hazard: its bounds in tip space and the worst the rows measured")
    p.add_argument("--only", action="append", default=[], metavar="TEXT",
                   help="only rows whose fault or kind contains TEXT (repeatable)")
    p.add_argument("--fast", action="store_true", help="only the representative subset the tests run")
    p.add_argument("--list", action="store_true", help="list the rows, run nothing")
    p.add_argument("--keep", action="store_true", help="keep the run directories (path printed)")
    args = p.parse_args(argv)
    ctx = Context()
    cases = all_cases(ctx)
    if args.fast:
        cases = [c for c in cases if c.fast]
    if args.only:
        cases = [c for c in cases if any(t in c.fault or t in c.kind for t in args.only)]
    if args.list:
        for c in cases:
            print(f"{c.kind:28s} {c.fault}")
        return 0
    if not cases:
        print("fault_matrix: no row matches", file=sys.stderr)
        return 2
    t0 = time.perf_counter()

    def progress(row: MatrixRow) -> None:
        if not args.json:
            print(f"{'ok  ' if row.passed else 'FAIL'} {row.runtime_s:6.2f} s  {row.fault}",
                  file=sys.stderr)

    workdir = Path(tempfile.mkdtemp(prefix="fault-matrix-")) if args.keep else None
    rows = run_matrix(cases, ctx, workdir=workdir, progress=progress)
    elapsed = time.perf_counter() - t0
    if args.json:
        print(json.dumps([r.as_json() for r in rows], indent=2))
    else:
        print(format_table(rows))
        if args.hazards:
            from athena_hil.sim.matrix_hazards import hazard_table

            print(hazard_table(ctx, rows))
        print(f"runtime: {elapsed:.1f} s" + (f"; run directories in {workdir}" if workdir else ""))
    return 0 if all(r.passed for r in rows) else 1


if __name__ == "__main__":   # pragma: no cover
    sys.exit(main())


_MOVED = {"Boundary", "boundaries", "case_unreachable"}


def __getattr__(name: str):
    """The boundary rows live in :mod:`athena_hil.sim.matrix_boundaries`; their public names
    stay importable from here."""
    if name in _MOVED:
        from athena_hil.sim import matrix_boundaries

        return getattr(matrix_boundaries, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
