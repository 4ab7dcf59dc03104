"""The fault matrix (athena_hil/faultmatrix.py, tools/fault_matrix.py).

A representative subset runs as separate tests (one drive fault with EMCY, bus-off, a CAN
send error, a HID backlog, a boundary push, foreign frames, a refused SDO configuration);
the whole matrix runs in ``test_full_matrix_passes`` (marked ``fault_matrix``: about 20 s
here, so CI runs it; ``-m 'not fault_matrix'`` leaves it out while developing).
"""

from __future__ import annotations

import json

import pytest

from athena_hil.shell import outcome
from athena_hil.sim import faultmatrix as fm

CTX = fm.Context()
CASES = fm.all_cases(CTX)
FAST = [c for c in CASES if c.fast]
JSON_KEYS = {"fault", "expected", "observed", "standstill_s", "max_abs_accel_mm_s2",
             "records_lost", "passed", "expected_outcome", "outcome", "expected_exit", "exit_code"}
# The hazards the matrix covers, by the kind each row carries.
REQUIRED_KINDS = {
    "emcy", "heartbeat_lost", "stale_tpdo", "following_error", "can_send_error", "bus_off",
    "bus_silence", "spacemouse_unplugged", "spacemouse_backlog", "deflection_nan",
    "deflection_out_of_range", "unreachable_tip", "singularity", "det_sign_change",
    "workspace_box", "workspace_l_ins", "workspace_cone", "kinematic_boundary", "joint_limit",
    "overrun_burst", "sigint", "sigterm", "startup_pose", "unknown_node_frames", "sdo_refused",
}


def test_every_hazard_of_the_issue_has_a_row_and_the_subset_is_representative():
    kinds = {c.kind for c in CASES}
    assert REQUIRED_KINDS <= kinds, REQUIRED_KINDS - kinds
    assert len(kinds) >= 15
    # a drive fault on each node, each box face, both limits of each of q1..q3
    assert {c.fault for c in CASES if c.kind == "emcy"} == {f"emcy@1:{n}" for n in (1, 2, 3, 4)}
    faces = [c.fault for c in CASES if c.kind == "workspace_box"]
    assert len(faces) == 6 and len({f.split(" into ")[1].split()[0] for f in faces}) == 6
    joints = {c.fault.split(" into ")[1] for c in CASES if c.kind == "joint_limit"}
    assert joints == {f"q{k}_{s}" for k in (1, 2, 3) for s in ("min", "max")}
    assert 4 <= len(FAST) <= 8 and len({c.kind for c in FAST}) == len(FAST)


def test_each_row_expects_the_outcome_of_its_kind():
    """A fault row expects a fault stop (exit 4), a signal row an operator stop (exit 0), a
    refused configuration a refused start (exit 5), a boundary push a completed run."""
    by_kind = {}
    for c in CASES:
        by_kind.setdefault(c.kind, set()).add(c.outcome)
    for kind in ("emcy", "heartbeat_lost", "stale_tpdo", "following_error", "can_send_error",
                 "bus_off", "bus_silence", "spacemouse_unplugged", "overrun_burst", "det_sign_change"):
        assert by_kind[kind] == {outcome.FAULT_STOP}, kind
    assert by_kind["sigint"] == by_kind["sigterm"] == {outcome.OPERATOR_STOP}
    assert by_kind["sdo_refused"] == {outcome.REFUSED}
    for kind in ("workspace_box", "joint_limit", "singularity", "unreachable_tip", "startup_pose",
                 "unknown_node_frames", "spacemouse_backlog", "overrun_burst_below_limit"):
        assert by_kind[kind] == {outcome.COMPLETED}, kind
    assert fm.EXIT_OF_OUTCOME == {outcome.COMPLETED: 0, outcome.OPERATOR_STOP: 0,
                                  outcome.FAULT_STOP: outcome.EXIT_FAULT_STOP,
                                  outcome.REFUSED: outcome.EXIT_REFUSED}


@pytest.mark.parametrize("case", FAST, ids=[c.kind for c in FAST])
def test_representative_row_passes(case, tmp_path):
    row = fm.run_case(CTX, case, tmp_path)
    assert row.passed, (row.observed, row.failures)
    assert row.records_lost == 0
    assert row.observed


def test_a_row_whose_reaction_does_not_happen_fails(tmp_path):
    """The checks bite: an undisturbed run checked as if a drive had faulted."""
    def run(ctx, work, row):
        rec = ctx.run(work / "run", "--duration", "0.5")
        fm.check_quick_stop(ctx, rec, row, 0.2, ("drive_emcy", "drive_fault"), 0.02)

    row = fm.run_case(CTX, fm.Case("no fault at all", "negative", "a quick stop", run), tmp_path)
    assert not row.passed
    assert any("no drive_emcy event" in f for f in row.failures)
    assert any("no quick stop" in f for f in row.failures)


@pytest.mark.parametrize("expected", [outcome.FAULT_STOP, outcome.OPERATOR_STOP, outcome.REFUSED])
def test_a_row_whose_run_ends_otherwise_than_expected_fails_on_its_exit_status(tmp_path, expected):
    """The exit status is checked per row: a completed run does not pass as a fault stop,
    an operator stop or a refused start, even where every other check would pass."""
    def run(ctx, work, row):
        rec = ctx.run(work / "run", "--duration", "0.3")
        fm.check_exit(rec, row)

    case = fm.Case("undisturbed", "negative", "-", run, outcome=expected)
    row = fm.run_case(CTX, case, tmp_path)
    assert not row.passed and row.exit_code == 0 and row.outcome == outcome.COMPLETED
    want = fm.EXIT_OF_OUTCOME[expected]
    if want != 0:
        assert any(f.startswith(f"exit 0, expected {want} ({expected})") for f in row.failures), row.failures
    assert f"outcome 'completed', expected {expected!r}" in row.failures
    ok = fm.run_case(CTX, fm.Case("undisturbed", "negative", "-", run, outcome=outcome.COMPLETED),
                     tmp_path / "ok")
    assert ok.passed and ok.failures == []


def test_a_missing_record_row_counts_as_lost(tmp_path):
    rec = CTX.run(tmp_path / "run", "--duration", "0.3")
    fails: list[str] = []
    assert fm.records_lost(rec, fails) == 0 and fails == []
    rec.traj.pop()
    assert fm.records_lost(rec, fails) == 1
    assert "rows for" in fails[0]


def test_an_exception_in_a_row_is_a_failed_row_not_a_crash(tmp_path):
    def run(ctx, work, row):
        raise RuntimeError("broken row")

    row = fm.run_case(CTX, fm.Case("raises", "negative", "-", run), tmp_path)
    assert not row.passed and row.failures == ["RuntimeError: broken row"]


def test_json_output_has_the_required_keys(capsys):
    code = fm.main(["--json", "--only", "sdo_refuse", "--only", "emcy@1:3"])
    rows = json.loads(capsys.readouterr().out)
    assert code == 0
    assert [r["fault"] for r in rows] == ["emcy@1:3", "sdo_refuse@0:3=0x6065"]
    for r in rows:
        assert JSON_KEYS <= set(r)
        assert isinstance(r["passed"], bool) and r["passed"]
        assert r["records_lost"] == 0
        assert r["standstill_s"] is None or r["standstill_s"] >= 0
    emcy, sdo = rows
    assert (emcy["exit_code"], emcy["expected_exit"], emcy["outcome"]) == (4, 4, "fault_stop")
    assert (sdo["exit_code"], sdo["expected_exit"], sdo["outcome"]) == (5, 5, "refused")
    # quick stop: the drives brake on their own within the loop's hold before disable
    assert 0 < emcy["standstill_s"] <= (fm.quick_stop_hold_ticks(CTX.cfg) + 2) * CTX.t_s
    assert len(emcy["measured_joint_decel"]) == 4


def test_table_lists_every_column_and_a_summary(tmp_path):
    rows = [fm.run_case(CTX, next(c for c in CASES if c.kind == "sdo_refused"), tmp_path)]
    table = fm.format_table(rows)
    header = table.splitlines()[0]
    for col in ("fault", "expected reaction", "observed reaction", "time to standstill",
                "max \\|a\\|", "records lost", "exit (outcome)", "passed"):
        assert col in header
    assert table.splitlines()[-1].startswith("1 rows, 1 fault kinds, 1 passed, 0 failed")
    assert "| 5 (refused) |" in table.splitlines()[2]


@pytest.mark.fault_matrix
@pytest.mark.slow
def test_full_matrix_passes():
    rows = fm.run_matrix(CASES, CTX)
    failed = [(r.fault, r.failures) for r in rows if not r.passed]
    assert not failed, failed
    assert sum(r.records_lost for r in rows) == 0
    assert len({r.kind for r in rows}) >= 15


def test_the_quick_stop_hold_covers_the_slowest_joints_braking(tmp_path):
    """With q2 braking at 100 mm/s^2 from max_velocity 50 mm/s (0.5 s), the loop keeps SYNC
    going 0.5 s + 2 ticks after the quick stop, not the default 0.2 s, before disabling."""
    path = CTX.write_config(tmp_path / "robot.yaml", lambda d: d["limits"]["joints"].update(
        max_acceleration=[500.0, 100.0, 10.0, 20.0]))
    ctx = fm.Context(path)
    assert fm.quick_stop_hold_ticks(CTX.cfg) == round(0.2 / CTX.t_s)
    assert fm.quick_stop_hold_ticks(ctx.cfg) == round(0.5 / CTX.t_s) + 2
    scen = ctx.write_scenario(tmp_path / "move.yaml", [(0.1, (0.0, 0.0, 0.9))], 3.0)
    rec = ctx.run(tmp_path / "run", "--config", str(path), "--scenario", str(scen),
                  "--fault", "emcy@1.0:1")
    row = fm.MatrixRow("emcy", "emcy", "-")
    fm.check_quick_stop(ctx, rec, row, 1.0, ("drive_emcy", "drive_fault"), 2 * CTX.t_s,
                        contains="node 1")
    assert not row.failures, row.failures
    qs_row = rec.states().index("QUICK_STOP")
    assert len(rec.traj) - 1 - qs_row == fm.quick_stop_hold_ticks(ctx.cfg)
