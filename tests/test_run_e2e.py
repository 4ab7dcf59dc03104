"""`athena-hil run` end to end: loop + watchdog + CiA 402 master + simulated drives over
python-can's virtual bus (stepped clock unless stated), files read back."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
from pathlib import Path

import can
import pytest

from athena_hil import config as C
from athena_hil.cli.main import main
from athena_hil.core.kinematics import Kinematics
from athena_hil.drivers.units import axis_scales
from athena_hil.shell.outcome import EXIT_FAULT_STOP, EXIT_INTERRUPTED, EXIT_REFUSED, EXIT_USAGE_ERROR
from athena_hil.shell.records import TRAJECTORY
from athena_hil.sim.faultmatrix import singularity_approach
from tests.e2e_helpers import (
    column,
    rows,
    run_sim,
    summary,
    tolerant_config,
    wait_for_row,
    write_config,
    write_scenario,
)

CFG = C.load_config()
KIN = Kinematics.from_config(CFG)
T_S = CFG.timing.setpoint_period_s
A_MAX = max(CFG.command.staircase.a_max)


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "run"
    assert run_sim(out) == 0
    return out


def _decode(path: Path):
    return list(can.LogReader(str(path)))


def test_bare_run_reproduces_table1_end_to_end(paper_run):
    s = summary(paper_run)
    start, end = s["start_tip_mm"], s["final_commanded_tip_mm"]
    # The paper's displacements: +3 mm in x, +2 mm in y (Table 1), z as the tool computes.
    assert end[0] - start[0] == pytest.approx(3.0, abs=1e-6)
    assert end[1] - start[1] == pytest.approx(2.0, abs=1e-6)
    assert end[2] - start[2] == pytest.approx(4.502607, abs=1e-5)
    # The drives end there up to their count resolution (FK of their last feedback), and the
    # measured joints are the commanded ones in counts.
    measured = s["final_tip_mm"]
    assert max(abs(a - b) for a, b in zip(measured, end, strict=True)) < 5e-3
    scales = axis_scales(CFG)
    assert [sc.to_counts(q) for sc, q in zip(scales, s["final_q"], strict=True)] == \
        [sc.to_counts(q) for sc, q in zip(scales, s["final_commanded_q"], strict=True)]
    # The start is X0 up to the count resolution of the simulated drives (1 um on q1/q2,
    # 1e-5 rad on q3: a few um at the tip), measured and run through FK for a bumpless start.
    assert max(abs(a - b) for a, b in zip(start, CFG.initial_tip_mm, strict=True)) < 5e-3
    assert s["stop_reason"].startswith("stop_requested: scenario complete")
    assert s["max_abs_accel_mm_s2"] <= A_MAX + 1e-9
    assert s["records"]["records_lost"] == 0
    assert s["overruns"] == 0
    traj = rows(paper_run / "trajectory.csv")
    assert list(traj[0])[:len(TRAJECTORY.columns)] == list(TRAJECTORY.columns)
    assert len(traj) == s["cycles"]
    det = column(traj, "det_A")
    assert all(d < 0 for d in det)  # sgn(det A) constant along the run (the paper's Section 4)


def test_can_log_shows_the_whole_sequence_and_the_setpoints(paper_run):
    msgs = _decode(paper_run / "can.log")
    ids = [m.arbitration_id for m in msgs]
    nodes = [a.node_id for a in CFG.drives.axes]
    # SDO configuration of each node (requests 0x600+n, answers 0x580+n) before NMT start.
    nmt_start = next(i for i, m in enumerate(msgs)
                     if m.arbitration_id == 0 and m.data[0] == 0x01)
    for n in nodes:
        assert 0x600 + n in ids[:nmt_start] and 0x580 + n in ids[:nmt_start]
    # The CiA 402 power sequence per node: controlwords 0x06, 0x07, 0x0F in that order.
    for n in nodes:
        words = [struct.unpack_from("<H", m.data)[0] for m in msgs
                 if m.arbitration_id == 0x200 + n]
        first = [words.index(w) for w in (0x06, 0x07, 0x0F)]
        assert first == sorted(first)
    # The cyclic phase: before each SYNC of the loop exactly one RPDO1 per drive, whose
    # targets are the trajectory's joint setpoints in counts, cycle by cycle.  The bring-up
    # before the loop and the confirmed disable after it send SYNCs of their own.
    traj = rows(paper_run / "trajectory.csv")
    scales = axis_scales(CFG)
    keys = ("q1_mm", "q2_mm", "q3_rad", "q4_rad")
    syncs = [i for i, m in enumerate(msgs) if m.arbitration_id == 0x080]
    blocks = []       # per SYNC: {node: target counts} of the RPDO1s written before it
    for a, b in zip([-1, *syncs[:-1]], syncs, strict=True):
        rpdos = [m for m in msgs[a + 1:b] if 0x200 < m.arbitration_id < 0x280]
        blocks.append({m.arbitration_id - 0x200: struct.unpack_from("<Hi", m.data)[1] for m in rpdos}
                      if len(rpdos) == len(nodes) else None)
    wanted = [{n: sc.to_counts(float(r[k])) for n, sc, k in zip(nodes, scales, keys, strict=True)}
              for r in traj]
    starts = [i for i in range(len(blocks) - len(wanted) + 1) if blocks[i:i + len(wanted)] == wanted]
    assert starts, "the trajectory's setpoints are not the RPDO1s of consecutive SYNCs"


def test_joint_columns_are_the_ikm_of_the_tip_columns(paper_run):
    traj = rows(paper_run / "trajectory.csv")
    for r in traj[::17]:
        q = KIN.ik([float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])])
        assert [float(r["q1_mm"]), float(r["q2_mm"]), float(r["q3_rad"])] == pytest.approx(
            list(q), abs=1e-9)


def test_bumpless_start_from_another_pose(tmp_path):
    out = tmp_path / "run"
    tip = (206.0, 146.0, -104.0)
    assert run_sim(out, "--sim-initial-tip", *map(str, tip), "--duration", "1.0") == 0
    s = summary(out)
    q_start = KIN.ik(tip)
    # The drives stood at IK(tip) rounded to counts (half a count: 5e-4 mm, 5e-6 rad).
    half_count = [0.5 / a.counts_per_unit + 1e-12 for a in CFG.drives.axes[:3]]
    assert all(abs(a - b) <= tol for a, b, tol in zip(s["start_q"][:3], q_start, half_count, strict=True))
    assert s["start_tip_mm"] == pytest.approx(list(tip), abs=5e-3)
    traj = rows(out / "trajectory.csv")
    first = [float(traj[0][k]) for k in ("q1_mm", "q2_mm", "q3_rad", "q4_rad")]
    assert first == pytest.approx(s["start_q"], abs=1e-9)   # first setpoint = actual position
    for k, key in enumerate(("q1_mm", "q2_mm", "q3_rad")):
        q = column(traj, key)
        # No jump: every step within the joint velocity limit, and none at all while the
        # scenario is still at rest (its first event is at 0.1 s).
        assert max(abs(b - a) for a, b in zip(q[:-1], q[1:], strict=True)) <= CFG.limits.joints.max_velocity[k] * T_S
        assert q[:10] == [q[0]] * 10


def test_unreachable_start_pose_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_sim(out, "--sim-initial-tip", "200", "150", "-300") == EXIT_USAGE_ERROR
    err = capsys.readouterr().err
    assert "unreachable" in err and "Traceback" not in err
    assert not out.exists()     # an argument that cannot be: nothing started


def test_start_pose_outside_the_limits_is_refused_with_pose_and_limit(tmp_path, capsys):
    """Drives found outside the limits: the bumpless start refuses (exit 5); what the start
    wrote (the bus traffic of the start-up) stays, marked refused."""
    out = tmp_path / "run"
    # Reachable, but outside the placeholder box (x <= 215 mm).
    assert run_sim(out, "--sim-initial-tip", "216", "150", "-100") == EXIT_REFUSED
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if " error: " in line]
    assert len(lines) == 1 and "Traceback" not in err
    assert "start refused" in lines[0] and "refusing to enable" in lines[0] and "box.x_max" in lines[0]
    s = summary(out)
    assert s["outcome"] == "refused" and s["stop_category"] == "pose" and s["exit_code"] == EXIT_REFUSED
    assert "box.x_max" in s["refused"] and s["first_fault"] is None
    assert not (out / "trajectory.csv").exists()


def test_a_start_interrupted_after_the_enable_leaves_an_ended_summary(tmp_path, monkeypatch, capsys):
    """SIGINT as the enable completes (raised where the signal handler raises it during the
    start; the fault matrix sends the real signal to a child run): exit 130, and the start's
    summary.json is replaced by an ended one that says so and that stats recognises."""
    from athena_hil.shell import run as run_mod

    enable = run_mod.enable_drives

    def enable_then_interrupt(*args, **kwargs):
        enable(*args, **kwargs)
        raise KeyboardInterrupt("SIGINT during the start")

    monkeypatch.setattr(run_mod, "enable_drives", enable_then_interrupt)
    out = tmp_path / "run"
    assert run_sim(out) == EXIT_INTERRUPTED
    s = summary(out)
    assert (s["ended"], s["outcome"], s["stop_category"], s["exit_code"]) == (
        True, "operator_stop", "start", EXIT_INTERRUPTED)
    assert s["interrupted"] == "SIGINT during the start" and s["first_fault"] is None
    assert s["drives_stop"]["all_confirmed"], s["drives_stop"]
    assert s["start_q"] and s["rate_hz"]        # the start's own facts are kept
    capsys.readouterr()
    assert main(["stats", str(out)]) == EXIT_USAGE_ERROR
    assert "start was interrupted (SIGINT during the start)" in capsys.readouterr().err


@pytest.mark.parametrize("deflection,name", [
    ([1.0, 0, 0], "box.x_max"), ([-1.0, 0, 0], "box.x_min"),
    ([0, 1.0, 0], "box.y_max"), ([0, 0, -1.0], "box.z_min"),
])
def test_full_deflection_into_a_boundary_stays_inside_and_ends_at_rest(tmp_path, deflection, name):
    scen = write_scenario(tmp_path / "push.yaml", [(0.1, deflection)], duration_s=6.0)
    out = tmp_path / "run"
    assert run_sim(out, "--scenario", str(scen)) == 0
    s = summary(out)
    traj = rows(out / "trajectory.csv")
    axis = "xyz"[[abs(c) for c in deflection].index(1.0)]
    lo, hi = CFG.limits.workspace.box_mm["xyz".index(axis)]
    pos = column(traj, f"{axis}_mm")
    clearance = CFG.watchdog.limit_clearance_mm
    assert all(lo + clearance - 1e-9 <= p <= hi - clearance + 1e-9 for p in pos)
    assert s["max_abs_accel_mm_s2"] <= A_MAX + 1e-9
    v = column(traj, f"v{axis}_mm_s")
    assert v[-1] == 0.0
    kinds = [e["kind"] for e in s["watchdog_events"]]
    assert "slowdown" in kinds
    assert any(name in e["detail"] for e in s["watchdog_events"] if e["kind"] == "slowdown")
    # Stopped by the boundary, well before the scenario's end, and held there at rest.
    rest = next(i for i in range(len(v)) if all(x == 0.0 for x in v[i:i + 50]) and i > 20)
    assert rest * T_S < 5.0


def test_singularity_approach_stops_before_det_stop(tmp_path):
    direction, warn, stop = singularity_approach(KIN, CFG.initial_tip_mm,
                                                 CFG.kinematics.q3_row_length_mm)
    cfg_path = write_config(tmp_path / "robot.yaml", lambda d: d["watchdog"].update(
        det_warn=warn, det_stop=stop))
    scen = write_scenario(tmp_path / "sing.yaml", [(0.1, direction)], duration_s=6.0)
    out = tmp_path / "run"
    assert run_sim(out, "--config", str(cfg_path), "--scenario", str(scen)) == 0
    s = summary(out)
    traj = rows(out / "trajectory.csv")
    det_n = [abs(x) for x in column(traj, "det_A_normalised")]
    assert min(det_n) >= stop                  # never below det_stop
    assert s["max_abs_accel_mm_s2"] <= A_MAX + 1e-9
    assert any("det" in e["detail"] for e in s["watchdog_events"])


@pytest.mark.parametrize("fault,kind,bound_s", [
    ("emcy@1.0:2", "drive_emcy", T_S),   # seen with the answer to the next SYNC
    ("heartbeat_stop@1.0:3", "drive_heartbeat_lost", 1.5 * CFG.drives.heartbeat_producer_s + 0.1),
    ("tpdo_stop@1.0:1", "drive_feedback_stale", 4 * T_S),
    ("following_error@1.3:2", "drive_not_following", None),  # bound: see below
    ("bus_silence@1.0", "drive_feedback_stale", 4 * T_S),
])
def test_each_drive_fault_stops_within_its_bound(tmp_path, fault, kind, bound_s):
    out = tmp_path / "run"
    assert run_sim(out, "--fault", fault) == EXIT_FAULT_STOP
    s = summary(out)
    at_s = float(fault.split("@")[1].split(":")[0])
    ev = next(e for e in s["watchdog_events"] if e["kind"] == kind)
    # the outcome names the first fault: the first event of the tick that saw this one
    # (a stalled motor's EMCY 0x8611 comes with its following error)
    assert s["outcome"] == "fault_stop" and s["exit_code"] == EXIT_FAULT_STOP
    first_of_tick = next(e for e in s["watchdog_events"] if e["tick"] == ev["tick"])
    assert s["first_fault"] == {k: first_of_tick[k] for k in ("kind", "node_id", "tick", "detail")}
    assert s["first_fault"]["kind"] in (kind, "drive_emcy")
    assert s["stop_category"] == "drive"
    node = int(fault.split(":")[1]) if ":" in fault else None
    assert node is None or s["first_fault"]["node_id"] == node
    traj = rows(out / "trajectory.csv")
    if bound_s is None:
        # A stalled motor: its measured tip leaves the commanded one within a few ticks,
        # while its joint error is still well inside the 0x6065 window (the drive's own check).
        bound_s = 5 * T_S
        seen, sent_before = traj[ev["tick"]], traj[ev["tick"] - 1]   # rows are ticks
        lag = abs(float(seen["mq2_mm"]) - float(sent_before["q2_mm"]))
        assert 0.0 < lag < CFG.drives.following_error_window[1] / 2
    assert at_s - 1e-9 <= ev["time_s"] <= at_s + bound_s + 1e-9
    # The stop latched on the first event of that tick (an EMCY comes with its fault).
    same_tick = [e["kind"] for e in s["watchdog_events"] if e["tick"] == ev["tick"]]
    assert s["stop_reason"].split(":")[0] in same_tick
    stop_row = next(i for i, r in enumerate(traj) if r["state"] in ("QUICK_STOP", "STOPPING"))
    # After the stop latched no new setpoint moves the robot (quick stop holds, sends nothing).
    if traj[stop_row]["state"] == "QUICK_STOP":
        held = [tuple(r[k] for k in ("q1_mm", "q2_mm", "q3_rad")) for r in traj[stop_row:]]
        assert len(set(held)) == 1
    assert s["records"]["records_lost"] == 0


def test_frames_from_an_unknown_node_change_nothing(tmp_path, paper_run):
    """A foreign node on the bus (id 0x7F) talks during the run: its frames are counted and
    logged; the run is identical to the undisturbed one."""
    from athena_hil.drivers import simsystem as sim_mod

    original = sim_mod.start_simulated_system

    def with_foreign_node(*args, **kwargs):
        drives, handle = original(*args, **kwargs)
        foreign = handle.open_bus()
        write = drives.write

        def write_and_chatter(tick, q, dq=None):
            write(tick, q, dq)
            if tick % 50 == 25:   # its TPDO1, EMCY and an SDO request, between our cycles
                for cob, data in ((0x1FF, b"\x37\x02\x00\x00\x00\x00"), (0x0FF, b"\x10" * 8),
                                  (0x67F, b"\x40\x41\x60\x00\x00\x00\x00\x00")):
                    foreign.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

        drives.write = write_and_chatter
        return drives, handle

    sim_mod.start_simulated_system = with_foreign_node
    try:
        out = tmp_path / "run"
        assert run_sim(out) == 0
    finally:
        sim_mod.start_simulated_system = original
    s = summary(out)
    assert s["drive_counters"]["unexpected_frames"] == 3 * 6   # 6 bursts of 3 frames
    ref = summary(paper_run)
    assert s["final_tip_mm"] == ref["final_tip_mm"]
    kinds = [e["kind"] for e in s["watchdog_events"]]
    # Each foreign CAN id is reported once (later frames only counted), and nothing else changes.
    assert kinds.count("drive_unexpected_frame") == 3
    assert [k for k in kinds if k != "drive_unexpected_frame"] == [
        e["kind"] for e in ref["watchdog_events"]]
    assert rows(out / "trajectory.csv") == rows(paper_run / "trajectory.csv")
    logged = {m.arbitration_id for m in _decode(out / "can.log")}
    assert {0x1FF, 0x0FF, 0x67F} <= logged


@pytest.mark.parametrize("count,stops", [(CFG.watchdog.max_consecutive_overruns, True),
                                          (CFG.watchdog.max_consecutive_overruns - 1, False)])
def test_overrun_burst_stops_the_robot(tmp_path, count, stops):
    """Each stalled cycle takes 3 periods: the 2 deadlines it misses are skipped, never caught up."""
    out = tmp_path / "run"
    assert run_sim(out, "--fault", f"overrun@1.0={count}") == (EXIT_FAULT_STOP if stops else 0)
    s = summary(out)
    assert s["outcome"] == ("fault_stop" if stops else "completed")
    assert s["stop_category"] == ("overruns" if stops else "scenario")
    assert s["overruns"] == count
    assert s["skipped_deadlines"] == 2 * count
    timing = rows(out / "timing.csv")
    deadlines = [int(r["deadline_ns"]) for r in timing]
    period_ns = round(T_S * 1e9)
    gaps = [b - a for a, b in zip(deadlines[:-1], deadlines[1:], strict=True)]
    assert all(g % period_ns == 0 and g >= period_ns for g in gaps)
    assert sum(g // period_ns - 1 for g in gaps) == 2 * count
    assert s["stop_reason"].startswith("overruns") == stops


@pytest.mark.realtime
@pytest.mark.slow
def test_sigint_during_motion_stops_within_a_max_and_leaves_complete_files(tmp_path):
    """Real time (not stepped): a child `athena-hil run --sim` gets SIGINT mid-motion.

    On a busy machine the real-time loop may overrun: its config allows any number of
    overruns in a row (the test is about the signal), and the signal goes out once the
    trajectory shows the tip moving, however long that takes."""
    out = tmp_path / "run"
    scen = write_scenario(tmp_path / "long.yaml", [(0.1, [0.0, 0.0, 0.9])], duration_s=30.0)
    cfg = tolerant_config(tmp_path / "robot.yaml")
    proc = subprocess.Popen([sys.executable, "-m", "athena_hil", "run", "--sim", "--config", str(cfg),
                             "--scenario", str(scen), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_for_row(proc, out / "trajectory.csv", lambda r: float(r["vz_mm_s"]) > 9.0, 60)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr.decode()
    s = summary(out)
    assert s["stop_reason"] == "stop_requested: SIGINT"
    assert s["outcome"] == "operator_stop" and s["stop_category"] == "operator"
    assert s["max_abs_accel_mm_s2"] <= A_MAX + 1e-9
    traj = rows(out / "trajectory.csv")
    assert len(traj) == s["cycles"] and s["records"]["records_lost"] == 0
    vz = column(traj, "vz_mm_s")
    assert max(vz) > 9.0 and vz[-1] == 0.0
    assert traj[-1]["state"] == "STOPPED"
    assert (out / "can.log").stat().st_size > 0
    events = rows(out / "events.csv")
    assert any(e["kind"] == "stop_requested" for e in events)


def test_without_sim_a_missing_space_mouse_refuses_before_any_bus_traffic(tmp_path, capsys):
    out = tmp_path / "run"
    # No space mouse can be opened on a CI machine (no device; often no hidapi either).
    assert main(["run", "--out", str(out)]) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert "space mouse" in err and "Traceback" not in err
    assert not out.exists()   # nothing was started, nothing left behind


def test_without_sim_drives_that_do_not_answer_are_named(tmp_path, capsys):
    """The configured bus (here a virtual one with nobody on it) has no drives: refused."""
    cfg = write_config(tmp_path / "robot.yaml", lambda d: (
        d["bus"].update(interface="virtual", channel=f"empty-{os.getpid()}"),
        d["drives"].update(sdo_timeout_s=0.05)))
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--input", "scenario", "--out", str(out)]) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert "node 1 (q1)" in err and "no SDO answer" in err and "Traceback" not in err
    # The run directory keeps the bus log of the start: the SDO requests nobody answered.
    assert summary(out)["outcome"] == "refused"
    assert " 601#40" in (out / "can.log").read_text()
