"""The fault matrix (athena_hil/sim/faultmatrix.py, tools/fault_matrix.py).

A representative subset runs as separate tests (one drive fault with EMCY, bus-off, a CAN
send error, a HID backlog, a boundary push, foreign frames, a refused SDO configuration, a
stalled drive while sliding along the box floor, SIGTERM in the start-up window); the whole
matrix runs in ``test_full_matrix_passes`` (marked ``fault_matrix``: about 80 s here, part
of the default run, so CI runs it; ``-m 'not fault_matrix'`` leaves it out while developing).
The rows that show a product defect (``Case.known_defect``) run in
``test_row_with_a_known_product_defect_fails`` as strict xfails: each fails until the
product is fixed, and then the test says so.

The checks of every row must be able to fail: the tests below feed each one a record that
breaks it (a target changed after a quick stop, a disable removed from can.log, a
statusword that does not confirm, a workspace the measured tip leaves, accelerations above
their bounds, an expected event that did not happen).
"""

from __future__ import annotations

import json
import math

import can
import pytest

from athena_hil.shell import outcome
from athena_hil.sim import faultmatrix as fm
from athena_hil.sim import matrix_bus, matrix_cases, matrix_checks, matrix_hazards

CTX = fm.Context()
CASES = fm.all_cases(CTX)
FAST = [c for c in CASES if c.fast]
DEFECTS = [c for c in CASES if c.known_defect]
JSON_KEYS = {"fault", "expected", "observed", "standstill_s", "max_abs_accel_mm_s2",
             "records_lost", "passed", "expected_outcome", "outcome", "expected_exit", "exit_code",
             "margin_mm", "end_offset_mm", "max_deviation_mm", "max_abs_accel_vector_mm_s2",
             "measured_accel_mm_s2", "disable", "known_defect"}
# The hazards the matrix covers, by the kind each row carries.
REQUIRED_KINDS = {
    "emcy", "heartbeat_lost", "stale_tpdo", "following_error", "can_send_error", "bus_off",
    "bus_silence", "spacemouse_unplugged", "spacemouse_backlog", "deflection_nan",
    "deflection_out_of_range", "unreachable_tip", "singularity", "det_sign_change",
    "workspace_box", "workspace_l_ins", "workspace_cone", "kinematic_boundary", "joint_limit",
    "overrun_burst", "sigint", "sigterm", "startup_pose", "unknown_node_frames", "sdo_refused",
    "sigint_startup", "sigterm_startup",
}


def test_every_hazard_has_a_row_and_the_subset_is_representative():
    kinds = {c.kind for c in CASES}
    assert REQUIRED_KINDS <= kinds, REQUIRED_KINDS - kinds
    assert len(kinds) >= 15
    # a drive fault on each node, each box face, both limits of each of q1..q3
    assert {c.fault for c in CASES if c.kind == "emcy"} == {f"emcy@1:{n}" for n in (1, 2, 3, 4)}
    faces = [c.fault for c in CASES if c.kind == "workspace_box"]
    assert len(faces) == 6 and len({f.split(" into ")[1].split()[0] for f in faces}) == 6
    joints = {c.fault.split(" into ")[1] for c in CASES if c.kind == "joint_limit"}
    assert joints == {f"q{k}_{s}" for k in (1, 2, 3) for s in ("min", "max")}
    assert 4 <= len(FAST) <= 10 and len({c.kind for c in FAST}) == len(FAST)
    # a single-drive fault per slide direction x node x kind, judged on the measured tip
    slides = [c for c in CASES if " sliding " in c.fault]
    assert len(slides) == 6 * 3 * 2
    assert {c.fault.split(" sliding ")[1].split(" along")[0] for c in slides} == {
        f"({d[0]:g}, {d[1]:g})" for d in matrix_cases.slide_directions()}
    assert {c.fault.split("@")[0] for c in slides} == {"rpdo_drop", "following_error"}
    assert {int(c.fault.split(":")[1].split()[0]) for c in slides} == {1, 2, 3}
    # both signals at both points of the start-up window
    startup = [c for c in CASES if c.kind.endswith("_startup")]
    assert sorted(c.fault.split(" (")[1].split(";")[0] for c in startup) == [
        "drives configured, not enabled"] * 2 + ["enable complete, before the loop's first cycle"] * 2
    assert all(c.known_defect == "" or " sliding " in c.fault for c in CASES)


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
    assert by_kind["sigint_startup"] == by_kind["sigterm_startup"] == {fm.INTERRUPTED}
    assert by_kind["sdo_refused"] == {outcome.REFUSED}
    for kind in ("workspace_box", "joint_limit", "singularity", "unreachable_tip", "startup_pose",
                 "unknown_node_frames", "spacemouse_backlog", "overrun_burst_below_limit"):
        assert by_kind[kind] == {outcome.COMPLETED}, kind
    assert fm.EXIT_OF_OUTCOME == {outcome.COMPLETED: 0, outcome.OPERATOR_STOP: 0,
                                  outcome.FAULT_STOP: outcome.EXIT_FAULT_STOP,
                                  outcome.REFUSED: outcome.EXIT_REFUSED,
                                  fm.INTERRUPTED: outcome.EXIT_INTERRUPTED}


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
    rows = fm.run_matrix([c for c in CASES if not c.known_defect], CTX)
    failed = [(r.fault, r.failures) for r in rows if not r.passed]
    assert not failed, failed
    assert sum(r.records_lost for r in rows) == 0
    assert len({r.kind for r in rows}) >= 15
    # every row checked the drives' end on the bus and, where it ran, the measured tip
    assert all(r.disable for r in rows)
    assert all(r.margin_mm is not None for r in rows if r.kind not in ("sdo_refused", "sigint_startup",
                                                                        "sigterm_startup"))
    slides = [r for r in rows if " sliding " in r.fault]
    assert slides and all(r.margin_mm >= 0.0 for r in slides)
    # the bounds docs/safety.md gives per hazard hold on every row
    assert matrix_hazards.bound_failures(CTX, rows) == []


@pytest.mark.fault_matrix
@pytest.mark.skipif(not DEFECTS, reason="no row shows a known product defect")
@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.xfail(strict=True, reason=c.known_defect),
                                               id=c.fault.split(" along")[0]) for c in DEFECTS]
                         or [pytest.param(None, id="none")])
def test_row_with_a_known_product_defect_fails(case, tmp_path):
    row = fm.run_case(CTX, case, tmp_path)
    assert row.passed, (row.observed, row.failures)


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


# --------------------------------------------------------------------------- the checks can fail
@pytest.fixture(scope="module")
def emcy_run(tmp_path_factory):
    """A cruise along +z with EMCY on node 2 at 1 s: quick stop, then disable (stepped)."""
    work = tmp_path_factory.mktemp("emcy")
    return CTX.run(work / "run", "--scenario", str(fm._moving_scenario(CTX, work)), "--fault", "emcy@1:2")


def _rewrite_log(src, dst, change):
    """can.log ``src`` to ``dst`` with ``change(i, msg)`` -> msg or None (dropped) per frame."""
    with can.Logger(str(dst)) as out:
        for i, m in enumerate(can.LogReader(str(src))):
            m = change(i, m)
            if m is not None:
                out.on_message_received(m)


def _copy_run(rec, tmp_path, change):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(rec.out, out)
    (out / "can.log").unlink()
    _rewrite_log(rec.out / "can.log", out / "can.log", change)
    return fm.read_run(out, rec.code, rec.stderr, CTX.t_s)


def _node_commands(rec, node):
    return matrix_bus.read_bus(rec.out / "can.log", [1, 2, 3, 4]).nodes[node].commands


def test_the_unchanged_log_passes_every_check(emcy_run):
    fails: list[str] = []
    end = matrix_checks.check_run_end(CTX, emcy_run, matrix_checks.EndExpectation.CONFIRMED, fails,
                                      end_bound_mm=fm.single_drive_end_bound(CTX, 2 * CTX.t_s))
    assert fails == [] and end.margin_mm > 0 and end.disable.startswith("4/4 enabled")
    m = fm.measure_quick_stop(CTX, emcy_run.out / "can.log")
    assert m.targets_held and m.held_failures() == []
    assert [h.quick_stop_sync is not None for h in m.held] == [True] * 4


def test_a_target_changed_after_the_quick_stop_fails_for_that_node(emcy_run, tmp_path):
    qs = next(c for c in _node_commands(emcy_run, 1) if c.controlword == 0x02)
    later = [c for c in _node_commands(emcy_run, 1) if c.index > qs.index and c.target_counts is not None]
    bad_index = later[2].index

    def change(i, m):
        if i == bad_index:
            data = bytearray(m.data)
            data[2:6] = (later[2].target_counts + 5).to_bytes(4, "little", signed=True)
            m.data = data
        return m
    rec = _copy_run(emcy_run, tmp_path, change)
    m = fm.measure_quick_stop(CTX, rec.out / "can.log")
    assert not m.targets_held
    assert m.held_failures() == [f"node 1: RPDO1 at SYNC {later[2].sync} after its quick stop carries target "
                                 f"{later[2].target_counts + 5}, the last before it was {qs.target_counts} (1 such)"]
    row = fm.MatrixRow("emcy", "emcy", "-")
    fm.check_quick_stop(CTX, rec, row, 1.0, ("drive_emcy",), 2 * CTX.t_s, contains="node 2")
    assert any(f.startswith("node 1: RPDO1 at SYNC") for f in row.failures), row.failures


def test_a_disable_that_did_not_reach_the_bus_fails(emcy_run, tmp_path):
    disables = {c.index for c in _node_commands(emcy_run, 3) if matrix_bus.is_disable_controlword(c.controlword)}
    assert disables
    rec = _copy_run(emcy_run, tmp_path, lambda i, m: None if i in disables else m)
    fails: list[str] = []
    matrix_checks.check_run_end(CTX, rec, matrix_checks.EndExpectation.CONFIRMED, fails, measured_end=False)
    assert len(fails) == 1 and "node 3: no disable controlword after its last enable" in fails[0], fails


def test_a_disable_no_statusword_confirms_fails(emcy_run, tmp_path):
    bus = matrix_bus.read_bus(emcy_run.out / "can.log", [1, 2, 3, 4])
    first_disable = min(c.index for c in bus.nodes[4].commands if matrix_bus.is_disable_controlword(c.controlword))
    later = {a.index for a in bus.nodes[4].answers if a.index > first_disable}
    rec = _copy_run(emcy_run, tmp_path, lambda i, m: None if i in later else m)
    fails: list[str] = []
    matrix_checks.check_run_end(CTX, rec, matrix_checks.EndExpectation.CONFIRMED, fails, measured_end=False)
    # the quick stop had already brought it to SWITCH ON DISABLED: only a statusword after the
    # disable command counts as its confirmation
    assert fails == ["not confirmed disabled on the bus: node 4: disable sent, no statusword confirms it "
                     "(last state SWITCH ON DISABLED (statusword 0x0250))"]


def test_the_end_expectations_that_do_not_hold_fail(emcy_run):
    never: list[str] = []
    matrix_checks.check_run_end(CTX, emcy_run, matrix_checks.EndExpectation.NEVER_ENABLED, never,
                                measured_end=False)
    assert never == ["an enable command reached the bus: ['node 1', 'node 2', 'node 3', 'node 4']"]
    off: list[str] = []
    matrix_checks.check_run_end(CTX, emcy_run, matrix_checks.EndExpectation.BUS_OFF, off, measured_end=False)
    assert off == [f"{matrix_checks.EndExpectation.BUS_OFF.value}, yet summary.json drives_stop says all confirmed"]


def test_a_measured_tip_outside_the_workspace_or_off_its_stop_point_fails(emcy_run, tmp_path):
    """The same run judged against a box whose top is below where the drives went."""
    z_top = max(emcy_run.col("mz_mm")) - 1.0      # 1 mm below the drives' highest measured tip
    path = CTX.write_config(tmp_path / "robot.yaml", lambda d: d["limits"]["workspace"]["box_mm"].update(
        z=[-115.0, z_top]))
    fails: list[str] = []
    end = matrix_checks.check_run_end(fm.Context(path), emcy_run, matrix_checks.EndExpectation.CONFIRMED, fails,
                                      end_bound_mm=1e-4)
    assert end.margin_mm < -0.9 and end.margin_name == "box.z_max"
    assert any(f.startswith("the measured tip left the workspace: ") and "beyond box.z_max" in f for f in fails)
    assert any(f.startswith("the drives' measured tip ended ") and "(bound 0.0001 mm)" in f for f in fails)


def test_accelerations_above_their_bounds_fail(emcy_run):
    rec = fm.read_run(emcy_run.out, emcy_run.code, emcy_run.stderr, CTX.t_s)
    rec.traj[50]["az_mm_s2"] = str(1.5 * CTX.a_max)
    fails: list[str] = []
    matrix_checks.check_commanded_accel(CTX, rec, fails)
    assert fails == [f"commanded |a_i| {1.5 * CTX.a_max:.4g} mm/s2 > a_max {CTX.a_max:g}"]
    m = fm.measure_quick_stop(CTX, emcy_run.out / "can.log")
    (bx, by, bz), bv = m.tip_accel_bounds
    assert m.tip_accel_vector_mm_s2 <= bv and all(a <= b for a, b in zip(m.tip_accel_axes_mm_s2, (bx, by, bz),
                                                                          strict=True))
    # each axis within its bound, the vector not: the vector bound is checked on its own
    m.tip_accel_axes_mm_s2, m.tip_accel_vector_mm_s2 = (0.99 * bx, 0.99 * by, 0.99 * bz), 1.01 * bv
    qs_row = emcy_run.states().index("QUICK_STOP")
    fails = []
    matrix_checks.check_quick_stop_accel(CTX, m, emcy_run, qs_row, fails)
    assert len(fails) == 1 and fails[0].startswith("measured tip |a| ") and "as a vector" in fails[0]
    m.tip_accel_axes_mm_s2 = (0.5 * bx, 1.01 * by, 0.5 * bz)
    fails = []
    matrix_checks.check_quick_stop_accel(CTX, m, emcy_run, qs_row, fails)
    assert any(f.startswith("measured tip |a_y| ") for f in fails), fails


def test_every_expected_event_is_checked_not_only_the_first(emcy_run):
    row = fm.MatrixRow("emcy", "emcy", "-")
    fm.check_quick_stop(CTX, emcy_run, row, 1.0, ("drive_emcy", "drive_fault"), 2 * CTX.t_s, contains="node 2",
                        also=[fm.ExpectedEvent("drive_fault", "node 2 ")])
    assert row.failures == []
    row = fm.MatrixRow("emcy", "emcy", "-")
    fm.check_quick_stop(CTX, emcy_run, row, 1.0, ("drive_emcy", "drive_fault"), 2 * CTX.t_s, contains="node 2",
                        also=[fm.ExpectedEvent("drive_heartbeat_lost", "node 1 ")])
    assert len(row.failures) == 1 and row.failures[0].startswith("no drive_heartbeat_lost event with 'node 1 '")


def test_every_kind_has_a_hazard_and_its_bounds_are_derived_from_the_config(tmp_path):
    assert {c.kind for c in CASES} <= {k for h in matrix_hazards.HAZARDS for k in h.kinds}
    for h in matrix_hazards.HAZARDS:
        assert h.detect_bound(CTX) >= h.end_bound(CTX) >= CTX.cfg.watchdog.tip_deviation_mm
    # the bounds follow the config: a larger tip_deviation_mm moves each by as much
    path = CTX.write_config(tmp_path / "robot.yaml", lambda d: d["watchdog"].update(tip_deviation_mm=0.25))
    wide = fm.Context(path)
    for h in matrix_hazards.HAZARDS:
        assert h.end_bound(wide) == pytest.approx(h.end_bound(CTX) + 0.1)
    row = fm.MatrixRow("emcy@1:3", "emcy", "-", end_offset_mm=2.0, margin_mm=-0.01)
    assert matrix_hazards.bound_failures(CTX, [row]) == [
        f"emcy@1:3: ended 2 mm from the commanded stop point > {matrix_hazards.HAZARDS[0].end_bound(CTX):.4g}",
        "emcy@1:3: -0.01 mm from the workspace < 0"]


def test_the_slide_starts_are_inside_the_workspace_on_the_floor():
    for d in matrix_cases.slide_directions():
        start = matrix_cases.slide_start(d)
        assert math.isclose(math.hypot(*d), 1.0, rel_tol=1e-3)
        margin, name = matrix_checks.workspace_margin_mm(CTX.cfg, start)
        assert margin == pytest.approx(2.0) and name.startswith("box.")
        floor = (start[0], start[1], CTX.cfg.limits.workspace.box_mm[2][0] + CTX.cfg.watchdog.limit_clearance_mm)
        assert matrix_checks.workspace_margin_mm(CTX.cfg, floor)[0] == pytest.approx(
            CTX.cfg.watchdog.limit_clearance_mm)


def test_the_commanded_tip_after_a_quick_stop_is_the_tip_of_the_held_setpoints(emcy_run):
    """From the quick stop on, the setpoints on the bus are held (checked above); the record's
    commanded tip must be their tip, at rest, not a motion nobody commands."""
    k = emcy_run.states().index("QUICK_STOP")
    held = [float(emcy_run.traj[k][c]) for c in ("q1_mm", "q2_mm", "q3_rad")]
    held_tip = CTX.kin.fk(held)
    worst = max(math.dist(held_tip, p) for p in fm._tips(emcy_run)[k:])
    assert worst < 1e-6, f"the commanded tip is {worst:.3f} mm from the tip of the held setpoints"
    assert all(float(r["vz_mm_s"]) == 0.0 for r in emcy_run.traj[k + 1:])


def test_setpoints_on_the_bus_moving_after_the_quick_stop_fail_a_row_without_feedback():
    qs_row = 100
    row = fm.MatrixRow("bus_off@1", "bus_off", "-", standstill_s=(qs_row + 1) * CTX.t_s - 1.0)
    fm._check_bus_standstill(CTX, row, qs_row, 1.0)
    assert row.failures == []
    row.standstill_s += CTX.t_s
    fm._check_bus_standstill(CTX, row, qs_row, 1.0)
    assert row.failures == ["the setpoints on the bus still changed 0.020 s after the fault, after the quick "
                            "stop's cycle (0.010 s)"]
