"""The drives' measured tip: supervised every feedback SYNC, recorded beside the commanded one.

The runs here are ``athena-hil run --sim --fast`` (the in-process CiA 402 simulator on a
virtual bus); a run is judged by what the drives reported: the TPDO1 positions in
``can.log`` through the closed-form FK, and the measured columns of ``trajectory.csv``.
"""

from __future__ import annotations

import itertools
import json
import math
import random
import struct
from pathlib import Path

import can
import numpy as np
import pytest

from athena_hil import config as C
from athena_hil.analysis import plot as plot_mod
from athena_hil.cli.main import main
from athena_hil.core.kinematics import Kinematics
from athena_hil.core.watchdog import HeldSetpoint, StopKind, Watchdog, WatchdogState
from athena_hil.core.watchdog.measured import (
    NOT_FOLLOWING,
    TIP_TOLERANCE_MM,
    Compensation,
    MeasuredTip,
    SingleDriveGuard,
    TipSolver,
    _braked_step,
    reaction_ticks,
)
from athena_hil.drivers.base import AxisFeedback
from athena_hil.drivers.units import axis_scales
from tests.e2e_helpers import rows, run_sim, summary, write_config, write_scenario

CFG = C.load_config()
KIN = Kinematics.from_config(CFG)
WD = CFG.watchdog
(X_LO, X_HI), (Y_LO, Y_HI), (Z_LO, Z_HI) = CFG.limits.workspace.box_mm
T_S = CFG.timing.setpoint_period_s
MEASURED = ("mq1_mm", "mq2_mm", "mq3_rad", "mq4_rad", "mx_mm", "my_mm", "mz_mm", "tip_deviation_mm",
            "feedback_tick")


def workspace_margin(tip) -> float:
    """The measured tip's smallest margin to the configured workspace limits (mm)."""
    return float(plot_mod.workspace_margin_mm(CFG, *(np.asarray(c) for c in tip)))


def bus_tips(run: Path) -> list[tuple[float, float, float]]:
    """FK of the drives' TPDO1 positions in can.log, one tip per SYNC answered by q1..q3."""
    scales = axis_scales(CFG)
    tpdo = {0x180 + s.node_id: i for i, s in enumerate(scales)}
    pos: list[float | None] = [None] * len(scales)
    joints = []
    for m in can.LogReader(str(run / "can.log")):
        if m.is_error_frame:
            continue
        if m.arbitration_id == 0x080 and None not in pos[:3]:
            joints.append(tuple(pos[:3]))
        k = tpdo.get(m.arbitration_id)
        if k is not None and len(m.data) == 6:
            pos[k] = scales[k].from_counts(struct.unpack_from("<Hi", m.data)[1])
    joints.append(tuple(pos[:3]))
    tips = KIN.fk(np.array(sorted(set(joints), key=joints.index)), tip_guess_mm=CFG.initial_tip_mm)
    return [tuple(t) for t in tips]


def _floats(r: dict, *names: str) -> tuple[float, ...]:
    return tuple(float(r[n]) for n in names)


# --------------------------------------------------------------------------- the stalled-drive setup
def slide(tmp_path: Path, start, deflection, fault: str | None, name: str = "run") -> Path:
    """Slide along a box face for 2.5 s from ``start`` (the tip pressed onto the face)."""
    scen = write_scenario(tmp_path / f"{name}.yaml", [(0.0, deflection)], duration_s=2.5,
                          initial_tip_mm=start)
    out = tmp_path / name
    args = ["--scenario", str(scen), "--sim-initial-tip", *map(str, start)]
    if fault:
        args += ["--fault", fault]
    run_sim(out, *args)
    return out


def judge(run: Path, node: int) -> None:
    """The checks of a single-drive fault during a slide: the measured tip (bus and record)
    never leaves the workspace; the drive is named; the drives end at rest on the path."""
    s = summary(run)
    assert s["exit_code"] == 4 and s["first_fault"]["kind"] == NOT_FOLLOWING, s["first_fault"]
    assert s["first_fault"]["node_id"] == node
    worst = min(workspace_margin(t) for t in bus_tips(run))
    assert worst > 0.0, f"the measured tip left the workspace by {-worst:.3f} mm"
    traj = rows(run / "trajectory.csv")
    recorded = [_floats(r, "mx_mm", "my_mm", "mz_mm") for r in traj]
    # the bus saw every row's tip (the record's to the solver's tolerance)
    assert min(workspace_margin(t) for t in recorded) >= worst - 10 * TIP_TOLERANCE_MM
    # At rest on the commanded path: the last rows repeat the final measured tip, which is
    # within the deviation limit of the setpoint the drives were told to hold.
    assert recorded[-1] == recorded[-5] == tuple(s["final_tip_mm"])
    assert math.dist(s["final_tip_mm"], s["final_commanded_tip_mm"]) < WD.tip_deviation_mm
    kinds = [e["kind"] for e in s["watchdog_events"]]
    assert "measured_compensated" in kinds and traj[-1]["state"] == "QUICK_STOP"


@pytest.mark.parametrize("fault", ["rpdo_drop@1.2:3", "following_error@1.2:3"])
def test_the_issue_slide_along_the_floor_keeps_the_measured_tip_inside(tmp_path, fault):
    """The tip slides along the box floor at its clearance, deflection (0, 1, -1) from
    (200, 137, -113), and q3 stops following at 1.2 s."""
    run = slide(tmp_path, (200.0, 137.0, -113.0), (0.0, 1.0, -1.0), fault)
    judge(run, 3)
    traj = rows(run / "trajectory.csv")
    # The tip did slide along the floor at its clearance before the fault.
    at_fault = traj[round(1.2 / T_S)]
    assert float(at_fault["z_mm"]) < Z_LO + WD.limit_clearance_mm + 0.5
    assert float(at_fault["vy_mm_s"]) > 1.0


def _slides():
    """Against the floor in three directions, and each other face once (start 2 mm from it)."""
    c = (200.0, 150.0, -97.5)
    for face, axis, sign, along, s in (("z_min", 2, -1, 0, 1), ("z_min", 2, -1, 1, 1),
                                       ("z_min", 2, -1, 1, -1), ("z_max", 2, 1, 0, 1),
                                       ("z_max", 2, 1, 1, -1), ("x_max", 0, 1, 1, 1),
                                       ("x_min", 0, -1, 1, 1), ("y_max", 1, 1, 0, 1)):
        lo, hi = CFG.limits.workspace.box_mm[axis]
        start, d = list(c), [0.0, 0.0, 0.0]
        start[axis] = hi - 2.0 if sign > 0 else lo + 2.0
        a_lo, a_hi = CFG.limits.workspace.box_mm[along]
        start[along] = a_lo + 6.0 if s > 0 else a_hi - 6.0
        d[axis], d[along] = float(sign), float(s)
        yield pytest.param(tuple(start), tuple(d), id=f"{face}/{'+-'[s < 0]}{'xyz'[along]}")


@pytest.mark.slow
@pytest.mark.parametrize("start, deflection", list(_slides()))
def test_every_single_drive_fault_in_every_slide_keeps_the_measured_tip_inside(tmp_path, start,
                                                                               deflection):
    for kind, node in itertools.product(("rpdo_drop", "following_error"), (1, 2, 3)):
        judge(slide(tmp_path, start, deflection, f"{kind}@1.2:{node}", f"{kind}{node}"), node)


def test_a_slide_without_fault_runs_to_the_end(tmp_path):
    run = slide(tmp_path, (200.0, 137.0, -113.0), (0.0, 1.0, -1.0), None)
    s = summary(run)
    assert s["exit_code"] == 0 and s["outcome"] == "completed"
    devs = [float(r["tip_deviation_mm"]) for r in rows(run / "trajectory.csv")]
    assert max(devs) < WD.tip_deviation_mm / 2           # tracking stays well inside the limit


# --------------------------------------------------------------------------- the records
@pytest.fixture(scope="module")
def emcy_run(tmp_path_factory) -> Path:
    """Table 1 with an EMCY (a drive fault: quick stop) at 0.5 s, while x cruises at v1."""
    out = tmp_path_factory.mktemp("measured") / "run"
    assert run_sim(out, "--fault", "emcy@0.5:2") == 4
    return out


def test_trajectory_records_the_drives_measured_joints_and_tip(emcy_run):
    traj = rows(emcy_run / "trajectory.csv")
    assert all(name in traj[0] for name in MEASURED)
    bus = {tuple(round(c, 6) for c in t) for t in bus_tips(emcy_run)}
    for r in traj[::7]:
        q = _floats(r, "mq1_mm", "mq2_mm", "mq3_rad")
        tip = _floats(r, "mx_mm", "my_mm", "mz_mm")
        # the tip of the measured joints, solved to the tolerance, is one the bus shows
        assert np.allclose(KIN.fk(q, tip_guess_mm=tip), tip, atol=10 * TIP_TOLERANCE_MM)
        assert any(math.dist(tip, b) < 1e-5 for b in bus), tip
        assert int(r["feedback_tick"]) < max(1, int(r["tick"]))
    # the deviation is from the setpoint the drives were following (demand latency back)
    lat = CFG.drives.demand_latency_syncs
    for r in traj[50:100:10]:
        ref = traj[int(r["feedback_tick"]) - lat]
        d = math.dist(_floats(r, "mx_mm", "my_mm", "mz_mm"), _floats(ref, "x_mm", "y_mm", "z_mm"))
        assert float(r["tip_deviation_mm"]) == pytest.approx(d, abs=1e-9)


def test_after_a_quick_stop_the_rows_show_the_drives_to_standstill(emcy_run):
    traj = rows(emcy_run / "trajectory.csv")
    s = summary(emcy_run)
    stop = next(i for i, r in enumerate(traj) if r["state"] == "QUICK_STOP")
    measured = [_floats(r, "mq1_mm", "mq2_mm", "mq3_rad") for r in traj[stop:]]
    assert len(set(measured)) > 1                         # the drives moved after the quick stop
    assert measured[-1] == measured[-10]                  # and were at rest before the run ended
    assert list(measured[-1]) == s["final_q"][:3]
    assert s["final_tip_mm"] == list(_floats(traj[-1], "mx_mm", "my_mm", "mz_mm"))
    # the commanded end is the setpoint the drives hold, and its tip
    held = _floats(traj[-1], "q1_mm", "q2_mm", "q3_rad", "q4_rad")
    assert tuple(s["final_commanded_q"]) == held
    assert np.allclose(KIN.ik(s["final_commanded_tip_mm"]), held[:3], atol=1e-9)


def test_a_refused_frame_records_sent_0_and_is_no_lag(tmp_path):
    """A cycle whose frames the bus refused sent nothing: its row says so, and the drives,
    holding the setpoint before it, are compared with that one (no false lag at 9 mm/s)."""
    scen = write_scenario(tmp_path / "cruise.yaml", [(0.1, (0.0, 0.0, 0.9))], duration_s=2.0)
    out = tmp_path / "run"
    assert run_sim(out, "--scenario", str(scen), "--fault", "send_error@1") == 4
    traj = rows(out / "trajectory.csv")
    s = summary(out)
    refused = [r for r in traj if r["state"] == "RUNNING" and r["sent"] == "0"]
    # On the deadline the frames of wake-up 101 (1.01 s, the first refused) carry cycle 100's
    # setpoint; the drives' count has the start setpoint of wake-up 0 besides the rows'.
    assert [int(r["tick"]) for r in refused] == [round(1.0 / T_S)]
    assert sum(r["sent"] == "1" for r in traj) + 1 == s["drive_counters"]["setpoints_sent"]
    assert s["first_fault"]["kind"] == "drive_send_error" and traj[-1]["state"] == "STOPPED"
    assert max(float(r["tip_deviation_mm"]) for r in traj) < WD.tip_deviation_mm


# --------------------------------------------------------------------------- the parts
def test_the_solver_is_the_closed_form_fk_from_a_nearby_commanded_tip():
    """Newton steps from the commanded tip reach the tip of the measured joints; the closed
    form (Kinematics.fk) is needed only where a step leaves the reachable set."""
    rng = random.Random(3)
    for reach_mm in (0.5, 3.0):
        solver, solved = TipSolver(KIN), 0
        while solved < 200:
            tip = (rng.uniform(X_LO, X_HI), rng.uniform(Y_LO, Y_HI), rng.uniform(Z_LO, Z_HI))
            off = tuple(c + rng.uniform(-reach_mm, reach_mm) for c in tip)
            if not (KIN.reachable(tip) and KIN.reachable(off)):
                continue
            q = KIN.ik(off)
            got = solver.solve(q, tip)       # the tip whose IKM is q: ``off`` itself
            assert math.dist(got, off) < 10 * TIP_TOLERANCE_MM
            solved += 1
        assert solver.fallbacks <= 4


def _feedback(q, age: int = 1) -> tuple[AxisFeedback, ...]:
    return tuple(AxisFeedback(f"q{i + 1}", i + 1, v, None, 0x1237, False, True, age)
                 for i, v in enumerate(q))


def _held(tick: int, tip) -> HeldSetpoint:
    ps = KIN.point_state(*tip)
    return HeldSetpoint(tick, (ps.q1_mm, ps.q2_mm, ps.q3_rad, 0.0), tuple(tip))


def _path(mt: MeasuredTip, ticks: int, v=(0.0, 10.0, 0.0), start=(200.0, 150.0, -100.0)):
    for k in range(ticks):
        mt.hold(_held(k, tuple(s + vi * k * T_S for s, vi in zip(start, v, strict=True))))


def test_the_commanded_tip_compared_is_the_one_of_the_demand_latency_back():
    mt = MeasuredTip(CFG, KIN, lambda x, y, z: 10.0)
    _path(mt, 20)
    lat = CFG.drives.demand_latency_syncs
    f = 15
    followed = mt.history.followed_at(f)
    assert followed.tick == f - lat
    assert mt.observe(f + 1, _feedback(followed.q)) is None
    assert mt.latest.deviation_mm == pytest.approx(0.0, abs=10 * TIP_TOLERANCE_MM)
    # the same feedback read again (no new SYNC) is not looked at twice
    assert mt.observe(f + 2, _feedback(followed.q, age=2)) is None and mt.latest.feedback_tick == f


def test_a_lag_of_one_drive_names_it_and_stops_the_others_on_the_path():
    mt = MeasuredTip(CFG, KIN, lambda x, y, z: 10.0)
    f = 25
    _path(mt, f + 2)                             # the setpoints sent up to the cycle reading SYNC f
    q = list(mt.history.followed_at(f).q)
    q[2] = mt.history.path()[20].q[2]          # q3 stands where it was 4 ticks before
    verdict = mt.observe(f + 1, _feedback(q))
    assert verdict.kind == NOT_FOLLOWING and verdict.node_id == 3 and verdict.compensate
    where_q3_stands = mt.history.path()[20]
    target = mt.compensation_setpoint(f + 1)
    # the others go back to the path's setpoint where q3 stands, tick 20's (braking first,
    # within their limits), and end there, on its tip
    assert target.q[2] == q[2]
    assert np.allclose(mt.compensation.target.q, where_q3_stands.q, atol=1e-9)
    for tick in range(f + 2, f + 400):
        mt.hold(target)
        target = mt.compensation_setpoint(tick)
        assert target.q[2] == q[2]
    assert np.allclose(target.q, where_q3_stands.q, atol=1e-9)
    assert math.dist(target.tip_mm, where_q3_stands.tip_mm) < 10 * TIP_TOLERANCE_MM


def test_a_lag_of_all_drives_along_the_path_is_no_single_drive():
    mt = MeasuredTip(CFG, KIN, lambda x, y, z: 10.0)
    _path(mt, 30)
    lagging = mt.history.path()[18].q           # every joint 6 ticks behind: 0.6 mm back on the path
    verdict = mt.observe(26, _feedback(lagging))
    assert verdict.kind == NOT_FOLLOWING and not verdict.compensate and verdict.node_id is None
    assert "no single drive" in verdict.detail


def test_the_measured_tip_near_a_limit_stops_and_an_infinite_position_quick_stops():
    mt = MeasuredTip(CFG, KIN, lambda x, y, z: WD.limit_clearance_mm - WD.tip_deviation_mm - 0.01)
    _path(mt, 10, v=(0.0, 0.0, 0.0))
    verdict = mt.observe(5, _feedback(mt.history.followed_at(4).q))
    assert verdict.kind == NOT_FOLLOWING and "from a workspace limit" in verdict.detail
    wd = Watchdog(CFG, KIN)
    wd.hold_setpoint(_held(0, CFG.initial_tip_mm))
    wd.observe_feedback(1, _feedback((math.inf, 0.0, 0.0, 0.0)))
    assert wd.state is WatchdogState.QUICK_STOP and wd.stop_kind is StopKind.QUICK
    assert wd.stop_event.kind == "drive_feedback_invalid" and "q1 = inf" in wd.stop_event.detail
    # NaN: an axis that has not reported yet; nothing to judge, nothing stops
    wd = Watchdog(CFG, KIN)
    wd.hold_setpoint(_held(0, CFG.initial_tip_mm))
    assert wd.observe_feedback(1, _feedback((math.nan,) * 4)) is None
    assert wd.state is WatchdogState.RUNNING


def test_near_a_face_the_slide_is_slowed_so_a_stopping_drive_is_caught_in_time():
    wd = Watchdog(CFG, KIN)
    guard = SingleDriveGuard(CFG, TipSolver(KIN), wd._bounds.workspace_into,
                             wd._bounds.names[:wd._bounds.box_end])
    assert guard.reaction_s == reaction_ticks(CFG) * T_S
    far = [0.0, 10.0, 0.0]
    assert guard.limit((200.0, 150.0, -100.0), far) is None and far == [0.0, 10.0, 0.0]
    tip = (200.0, 150.0, Z_LO + WD.limit_clearance_mm)
    T = [0.0, 10.0, 0.0]
    scale, what = guard.limit(tip, T)
    assert 0.0 < scale < 1.0 and T[1] == pytest.approx(10.0 * scale) and what.startswith("box.z_min")
    # with the slowed command, no single joint stopping takes the tip past the floor in time
    a, inv = guard._solver.a_matrix(tip), guard._solver.a_inverse(tip)
    A, D = np.array(a), -np.array(inv)
    v = np.array(T)
    for j in range(3):
        v_j = v + D[:, j] * (A[j] @ v)            # joint j stopped, the others following
        margin = tip[2] - Z_LO
        assert margin - WD.tip_deviation_mm + guard.reaction_s * min(0.0, v_j[2]) >= -1e-12


# --------------------------------------------------------------------------- check-config
def test_check_config_refuses_a_lag_nobody_sees_within_the_clearance(tmp_path, capsys):
    effect = C.window_tip_effect_mm(CFG)
    assert effect > WD.limit_clearance_mm            # the shipped window alone would not do
    bad = write_config(tmp_path / "bad.yaml", lambda d: d["watchdog"].update(tip_deviation_mm=0.6))
    assert main(["check-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "drives.following_error_window" in err and "tip_deviation_mm = 0.6" in err
    assert f"{effect:.3g} mm (Jacobian bound over the workspace)" in err
    # a window whose lag stays inside the clearance at the tip is enough on its own
    tight = write_config(tmp_path / "tight.yaml", lambda d: (
        d["watchdog"].update(tip_deviation_mm=0.6),
        d["drives"].update(following_error_window=[0.005, 0.005, 0.0002, 0.05])))
    assert C.window_tip_effect_mm(C.load_config(tight)) <= WD.limit_clearance_mm
    assert main(["check-config", str(tight)]) == 0


def test_the_window_bound_is_the_maximum_over_the_workspace():
    """The 13-point grid finds the maximum a 4x finer grid finds within 2 %, over the tips the
    watchdog lets the tip reach (kinematic_margin_mm from the reachability boundary, where
    A^-1 grows without bound)."""
    ws = CFG.limits.workspace
    axes = [np.linspace(lo, hi, 49) for lo, hi in ws.box_mm]
    tips = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    lengths = np.linalg.norm(tips, axis=-1)
    tips = tips[(lengths >= ws.l_ins_mm[0]) & (lengths <= ws.l_ins_mm[1])
                & (tips @ np.array(ws.cone_axis) >= lengths * math.cos(ws.cone_half_angle_rad))]
    ok = KIN.reachable(tips)
    for d in itertools.product((-1.0, 0.0, 1.0), repeat=3):
        if any(d):
            ok &= KIN.reachable(tips + WD.kinematic_margin_mm * np.array(d) / np.linalg.norm(d))
    d = np.linalg.inv(KIN.jacobian(tips[ok]))
    fine = (np.linalg.norm(d, axis=-2) * np.array(CFG.drives.following_error_window[:3])).sum(-1).max()
    bound = C.window_tip_effect_mm(CFG)
    assert fine * 0.98 <= bound <= fine


# --------------------------------------------------------------------------- stats and plot
def test_stats_and_plot_show_the_measured_tip_beside_the_commanded_one(emcy_run, capsys):
    s = summary(emcy_run)
    assert main(["stats", str(emcy_run)]) == 0
    table = capsys.readouterr().out
    line = next(x for x in table.splitlines() if x.startswith("final tip: measured"))
    assert f"{s['final_tip_mm'][0]:.4f}" in line and f"{s['final_commanded_tip_mm'][0]:.4f}" in line
    assert main(["stats", "--json", str(emcy_run)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["final_tip_mm"] == s["final_tip_mm"]
    assert report["final_commanded_tip_mm"] == s["final_commanded_tip_mm"]
    dev = [float(r["tip_deviation_mm"]) for r in rows(emcy_run / "trajectory.csv")]
    assert report["tip_deviation_mm"]["max"] == pytest.approx(max(dev), abs=1e-6)
    run = plot_mod.load_run(emcy_run)
    fig = plot_mod.draw(run)
    xy = next(ax for ax in fig.axes if ax.get_title().startswith("tip x-y"))
    assert "measured tip (drives' feedback)" in [t.get_text() for t in xy.get_legend().get_texts()]
    q3 = next(ax for ax in fig.axes if ax.get_title().startswith("q3_rad against"))
    assert "mq3_rad (measured)" in [t.get_text() for t in q3.get_legend().get_texts()]
    text = "\n".join(plot_mod.summary_lines(run))
    assert "final tip: measured [" in text and "commanded [" in text


def test_a_config_without_the_key_gets_the_default(tmp_path):
    path = write_config(tmp_path / "old.yaml", lambda d: d["watchdog"].pop("tip_deviation_mm"))
    assert C.load_config(path).watchdog.tip_deviation_mm == C.WatchdogConfig.tip_deviation_mm
    bad = write_config(tmp_path / "bad.yaml", lambda d: d["watchdog"].update(tip_deviation_mm=0))
    with pytest.raises(C.ConfigError, match="watchdog.tip_deviation_mm"):
        C.load_config(bad)


# --------------------------------------------------------------------------- the compensating stop
def test_a_braked_step_keeps_its_limits_and_lands_on_the_goal():
    """From any step (toward the goal or away from it), the steps stay within max_step,
    change by at most max_change a tick, and end at rest exactly on the goal."""
    rng = random.Random(5)
    for _ in range(300):
        max_step, max_change = rng.uniform(0.01, 1.0), rng.uniform(1e-4, 0.05)
        step = rng.uniform(-max_step, max_step)
        pos, goal = 0.0, rng.uniform(-20.0, 20.0)
        for _tick in range(20_000):
            new = _braked_step(goal - pos, step, max_step, max_change)
            assert abs(new) <= max_step + 1e-12
            assert abs(new - step) <= max_change * (1 + 1e-9) + 1e-15
            step, pos = new, pos + new
            if pos == goal and step == 0.0:
                break
        else:
            raise AssertionError(f"not at rest on the goal {goal} (at {pos}, step {step})")


def _straight_path(q_start, q_step, ticks):
    return [HeldSetpoint(t, tuple(a + t * d for a, d in zip(q_start, q_step, strict=True)),
                         (0.0, 0.0, float(t))) for t in range(ticks)]


def test_the_others_brake_together_then_return_in_step_within_their_limits():
    """q1 stops; q2..q4 were moving on.  They first come to rest in the same tick, then go
    back to the path where q1 stands on a straight joint line (the same fraction of the way
    each tick), their steps within max_velocity x t_s and changing by at most
    max_acceleration x t_s^2 per tick."""
    max_step, max_change = (0.5, 0.5, 0.03, 0.06), (0.05, 0.05, 0.001, 0.002)
    path = _straight_path((10.0, -180.0, 1.10, 0.0), (0.05, 0.2, 0.004, 0.006), 40)
    comp = Compensation(path, 0, 1, 39, max_step, max_change, 100)
    q_lagging = path[20].q[0]           # q1 stood still since tick 20
    held, steps, rest_ticks = path[-1], [], []
    for tick in range(40, 400):
        q = comp.step(held, q_lagging)
        step = [b - a for a, b in zip(held.q, q, strict=True)]
        steps.append(step)
        if all(s == 0.0 for s in step[1:]):
            rest_ticks.append(tick)
        held = HeldSetpoint(tick, q, held.tip_mm)
    goal = path[20].q
    assert held.q == pytest.approx(goal, abs=1e-12)
    first = [path[-1].q[k] - path[-2].q[k] for k in range(4)]
    for k in (1, 2, 3):
        seq = [first[k]] + [s[k] for s in steps]
        assert max(abs(s) for s in seq) <= max_step[k] + 1e-12
        assert max(abs(b - a) for a, b in zip(seq[:-1], seq[1:], strict=True)) <= max_change[k] * (1 + 1e-9)
    # braking: the joints reach rest in the same tick
    brake = next(i for i, s in enumerate(steps) if all(abs(v) < 1e-15 for v in s[1:]))
    assert all(abs(steps[brake - 1][k]) > 0 for k in (1, 2, 3))
    # returning: each tick every joint covers the same fraction of the way still left
    back = [s for s in steps[brake + 1:] if any(s[1:])]
    assert back
    pos = list(path[-1].q)
    for s in steps[:brake + 1]:
        pos = [p + d for p, d in zip(pos, s, strict=True)]
    for s in back:
        fractions = [s[k] / (goal[k] - pos[k]) for k in (1, 2, 3)]
        assert max(fractions) - min(fractions) < 1e-9
        pos = [p + d for p, d in zip(pos, s, strict=True)]
