"""Watchdog: closed loop with the real command mapper, smoother and kinematics (no CAN).

Every boundary test pushes at full deflection into one boundary and checks, at
every tick, that the tip never gets past the boundary minus (most of) its
clearance, that |a| <= a_max, that the tip ends at rest inside while the push
goes on, and that the event names the boundary.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from athena_hil.config import load_config
from athena_hil.core.command import CommandMapper
from athena_hil.core.cycle import Cycle, CycleInput
from athena_hil.core.kinematics import Kinematics, UnreachableError
from athena_hil.core.smoothing import Smoother
from athena_hil.core.watchdog import DRIVE_REACTIONS, StopKind, Watchdog, WatchdogState, drive_reaction
from athena_hil.drivers.base import DriveEvent, DriveEventKind

CFG = load_config()
KIN = Kinematics.from_config(CFG)
X0 = CFG.initial_tip_mm
A_TOP = max(CFG.command.staircase.a_max)
CLEAR = CFG.watchdog.limit_clearance_mm
# "Inside with clearance": the linearised guarantee may use a little of the clearance.
CLEAR_USED = 0.2 * CLEAR


def _with(cfg=CFG, *, joints=None, box=..., l_ins=None, half_deg=None, det=None, vmax=None):
    lim = cfg.limits
    ws = lim.workspace
    ws = dataclasses.replace(
        ws, box_mm=ws.box_mm if box is ... else box,
        l_ins_mm=l_ins or ws.l_ins_mm,
        cone_half_angle_rad=math.radians(half_deg) if half_deg else ws.cone_half_angle_rad)
    jl = lim.joints
    jl = dataclasses.replace(jl, position=joints or jl.position, max_velocity=vmax or jl.max_velocity)
    out = dataclasses.replace(cfg, limits=dataclasses.replace(lim, workspace=ws, joints=jl))
    if det:
        out = dataclasses.replace(out, watchdog=dataclasses.replace(
            cfg.watchdog, det_warn=det[0], det_stop=det[1]))
    return out


# Workspace and joint limits out of the way, so the kinematic boundaries bind.
OPEN = _with(box=None, l_ins=(1.0, 399.0), half_deg=89.0,
             joints=((-500.0, 500.0), (-500.0, 500.0), (-3.1, 3.1), (-3.1, 3.1)),
             vmax=(1e3, 1e3, 1e2, 1e2))


@dataclasses.dataclass
class Run:
    wd: Watchdog
    smoother: Smoother
    tips: list            # (x, y, z) per tick
    vels: list            # (vx, vy, vz) per tick
    accels: list          # (ax, ay, az) per tick
    joints: list          # JointState per tick
    scales: list
    states: list


def closed_loop(cfg, deflection, seconds, tip0=X0, *, wd=None, kin=None, run=None,
                stale=lambda t: False):
    """The loop's stages 2-6 at t_s through the core's Cycle: a sample every u ticks, then
    map, scale, smooth, IKM, check."""
    kin = kin or (KIN if cfg.kinematics == CFG.kinematics else Kinematics.from_config(cfg))
    if run is None:
        cycle = Cycle(cfg, kin, tip0, watchdog=wd)
        run = Run(cycle.watchdog, cycle.smoother, [], [], [], [], [], [])
        run.cycle = cycle
        run.k = 0
    t_s, u = cfg.timing.setpoint_period_s, cfg.timing.ticks_per_input
    for _ in range(round(seconds / t_s)):
        k = run.k
        sample = _deflection4(deflection(k * t_s)) if k % u == 0 else None
        res = run.cycle.step(CycleInput(k, sample, input_stale=stale(k * t_s)))
        out = res.output
        run.tips.append((out.x_mm, out.y_mm, out.z_mm))
        run.vels.append((out.vx_mm_s, out.vy_mm_s, out.vz_mm_s))
        run.accels.append((out.ax_mm_s2, out.ay_mm_s2, out.az_mm_s2))
        run.joints.append(res.joint_state)
        run.scales.append(res.targets.scale)
        run.states.append(run.wd.state)
        run.k += 1
    return run


def _deflection4(d) -> tuple[float, float, float, float]:
    """A test's (x, y, z) or (x, y, z, twist) deflection as the four channels a sample has."""
    d = tuple(d)
    return d + (0.0,) * (4 - len(d))


def push(cfg, direction, seconds=6.0, tip0=X0):
    """Full deflection along ``direction`` for all but the last 0.5 s of the run... and then
    still pushing: the tip must be at rest at the end while deflected."""
    return closed_loop(cfg, lambda t: direction, seconds, tip0)


def _common(run: Run, boundary: str):
    """The checks every boundary push shares."""
    a_peak = max(max(abs(c) for c in a) for a in run.accels)
    assert a_peak <= A_TOP * (1 + 1e-9), a_peak
    sm = run.smoother
    assert sm.at_rest, [ax.v for ax in sm.axes]            # at rest while still pushing
    assert all(s in (WatchdogState.RUNNING, WatchdogState.SLOWING) for s in run.states), \
        {s.name for s in run.states}
    assert run.states[-1] is WatchdogState.SLOWING
    names = [e.detail for e in run.wd.events if e.kind == "slowdown"]
    assert any(d.startswith(boundary + ":") for d in names), names
    assert min(run.scales) < 1.0


# --------------------------------------------------------------------------- workspace
@pytest.mark.parametrize("axis, sign", [(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)])
def test_full_deflection_into_each_box_face_stops_inside(axis, sign):
    d = [0.0, 0.0, 0.0]
    d[axis] = float(sign)
    run = push(CFG, tuple(d), 4.0)
    lo, hi = CFG.limits.workspace.box_mm[axis]
    coords = [p[axis] for p in run.tips]
    if sign > 0:
        assert max(coords) <= hi - CLEAR + CLEAR_USED
        assert coords[-1] > hi - CLEAR - 2.0          # it did go up to the face
    else:
        assert min(coords) >= lo + CLEAR - CLEAR_USED
        assert coords[-1] < lo + CLEAR + 2.0
    # box faces are planes: the other coordinates are untouched
    for other in {0, 1, 2} - {axis}:
        assert all(p[other] == X0[other] for p in run.tips)
    _common(run, f"box.{'xyz'[axis]}_{'max' if sign > 0 else 'min'}")


def _radial(sign):
    l = math.sqrt(sum(c * c for c in X0))
    return tuple(sign * c / l for c in X0)


@pytest.mark.parametrize("sign, name", [(1, "l_ins_max"), (-1, "l_ins_min")])
def test_full_deflection_along_the_instrument_stops_inside_the_l_ins_range(sign, name):
    cfg = _with(box=None)
    run = push(cfg, tuple(1.6 * c for c in _radial(sign)), 6.0)   # clamped to [-1, 1]
    lo, hi = cfg.limits.workspace.l_ins_mm
    l_ins = [math.sqrt(sum(c * c for c in p)) for p in run.tips]
    if sign > 0:
        assert max(l_ins) <= hi - CLEAR + CLEAR_USED
        assert l_ins[-1] > hi - CLEAR - 1.0
    else:
        assert min(l_ins) >= lo + CLEAR - CLEAR_USED
        assert l_ins[-1] < lo + CLEAR + 1.0
    _common(run, name)


def test_full_deflection_toward_the_cone_stops_inside_and_slides():
    cfg = _with(box=None, l_ins=(100.0, 390.0), half_deg=5.0)
    run = push(cfg, (0.0, 0.0, 1.0), 6.0)
    axis = np.array(cfg.limits.workspace.cone_axis)
    half = cfg.limits.workspace.cone_half_angle_rad
    dist = []
    for p in run.tips:
        p = np.array(p)
        alpha = math.acos(np.dot(p, axis) / np.linalg.norm(p))
        dist.append(np.linalg.norm(p) * math.sin(half - alpha))    # distance to the cone surface
    assert min(dist) >= CLEAR - CLEAR_USED
    assert dist[-1] < CLEAR + 1.0
    _common(run, "cone")


# --------------------------------------------------------------------------- kinematic boundaries
def _ray_distance(kin, p, u, name, reach=60.0):
    """Distance from p along unit u to where kinematic margin ``name`` reaches 0 (bisection)."""
    lo, hi = 0.0, reach
    assert kin.margins(tuple(np.add(p, np.multiply(hi, u))))[name] <= 0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if kin.margins(tuple(np.add(p, np.multiply(mid, u))))[name] > 0:
            lo = mid
        else:
            hi = mid
    return lo


@pytest.mark.parametrize("name, tip0, deflection", [
    ("E3", X0, (1.0, 0.75, -0.5)),                  # about along X0's direction, ~16 mm out
    ("E3", X0, (0.0, 1.0, 0.0)),                    # +y, ~20 mm
    ("h", (200.0, 0.0, -100.0), (0.0, 0.0, 1.0)),   # +z from y = 0, ~9 mm
])
def test_full_deflection_into_a_kinematic_boundary_stops_a_margin_before_it(name, tip0, deflection):
    run = push(OPEN, deflection, 5.0, tip0)
    end = np.array(run.tips[-1])
    u = (end - np.array(tip0)) / np.linalg.norm(end - np.array(tip0))
    margin_mm = OPEN.watchdog.kinematic_margin_mm
    for p in run.tips[::10] + run.tips[-1:]:
        assert _ray_distance(KIN, p, u, name) >= 0.9 * margin_mm
    assert _ray_distance(KIN, end, u, name) < margin_mm + 1.0
    _common(run, f"kinematic.{name}")


# --------------------------------------------------------------------------- joint limits
@pytest.mark.parametrize("k, side", [(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)])
def test_full_deflection_into_a_joint_limit_stops_inside(k, side):
    q0 = KIN.ik(X0)
    row = KIN.jacobian(X0)[k] * -1.0              # dq_k/dX (A = -dQ/dX)
    # full deflection on every axis whose motion moves q_k toward the limit
    deflection = tuple(float(np.sign(side * r)) if abs(r) > 0.2 * np.abs(row).max() else 0.0
                       for r in row)
    width = (4.0, 4.0, 0.04)[k]
    position = list(OPEN.limits.joints.position)
    position[k] = (q0[k] - width, q0[k] + width / 2) if side > 0 else (q0[k] - width / 2, q0[k] + width)
    cfg = _with(OPEN, joints=tuple(position))
    run = push(cfg, deflection, 5.0)
    lo, hi = position[k]
    q = np.array([(js.q1_mm, js.q2_mm, js.q3_rad)[k] for js in run.joints])
    clear_q = CLEAR * np.linalg.norm(row)         # the tip clearance in joint units
    if side > 0:
        assert q.max() <= hi - 0.8 * clear_q
        assert q[-1] > hi - clear_q - 0.5 * width
    else:
        assert q.min() >= lo + 0.8 * clear_q
        assert q[-1] < lo + clear_q + 0.5 * width
    _common(run, f"q{k + 1}_{'max' if side > 0 else 'min'}")


# --------------------------------------------------------------------------- away, sliding
def test_motion_away_from_a_boundary_is_never_scaled_even_at_the_boundary():
    run = push(CFG, (1.0, 0.0, 0.0), 3.0)
    assert run.smoother.at_rest and run.tips[-1][0] > 213.0
    n = len(run.scales)
    closed_loop(CFG, lambda t: (-1.0, 0.0, 0.0), 1.5, run=run)
    away = run.scales[n:]
    assert away and all(s == 1.0 for s in away)
    assert run.states[-1] is WatchdogState.RUNNING
    assert any(e.kind == "slowdown_end" for e in run.wd.events)


def test_diagonal_push_into_a_face_slides_along_it():
    run = push(CFG, (1.0, 0.0, -0.5), 2.5, tip0=(212.0, 140.0, -90.0))   # l_ins stays < 279
    xs = [p[0] for p in run.tips]
    zs = [p[2] for p in run.tips]
    assert max(xs) <= 215.0 - CLEAR + CLEAR_USED
    # x is held at the face while z keeps moving at the commanded 5 mm/s
    assert zs[-1] < -90.0 - 5.0
    assert run.smoother.axes[0].v == 0.0 and run.smoother.axes[2].v == -5.0


# --------------------------------------------------------------------------- singularity
def test_singularity_approach_slows_and_stops_before_det_stop():
    cfg = _with(OPEN, det=(0.17, 0.12))
    tip0 = (200.0, 150.0, 100.0)                 # normalised |det A| ~ 0.19, falling along +z
    run = push(cfg, (0.0, 0.0, 1.0), 5.0, tip0)
    dets = [abs(js.det_A_normalised) for js in run.joints]
    assert min(dets) > 0.12
    assert dets[-1] < 0.17                       # it went into the warning band
    # scaled below det_warn, before the rest
    first_low = next(i for i, d in enumerate(dets) if d < 0.17)
    assert min(run.scales[first_low:]) < 1.0
    _common(run, "det_A")
    assert not any(e.kind == "singularity" for e in run.wd.events)


def _state_at(tip, v=(0.0, 0.0, 0.0)):
    return KIN.joint_state(*tip, *v, 0.0, 0.0, 0.0)


def _out(tip=X0, v=(0.0, 0.0, 0.0), q4=(0.0, 0.0, 0.0)):
    return (*tip, *v, 0.0, 0.0, 0.0, *q4)


def test_det_sign_change_is_a_controlled_stop():
    wd = Watchdog(CFG, KIN)
    js = _state_at(X0)
    assert wd.check_joints(0, _out(), js).send
    flipped = dataclasses.replace(js, det_A=-js.det_A, det_A_normalised=-js.det_A_normalised)
    dec = wd.check_joints(1, _out(), flipped)
    assert dec.send and dec.state is WatchdogState.STOPPING and dec.stop is StopKind.CONTROLLED
    assert [e.kind for e in dec.events] == ["det_sign_change"]


def test_det_below_det_stop_is_a_controlled_stop():
    wd = Watchdog(CFG, KIN)
    js = _state_at(X0)
    low = dataclasses.replace(js, det_A_normalised=math.copysign(0.01, js.det_A_normalised))
    dec = wd.check_joints(0, _out(), low)
    assert dec.send and dec.state is WatchdogState.STOPPING
    assert "0.01" in dec.events[0].detail and dec.events[0].kind == "singularity"


# --------------------------------------------------------------------------- non-finite values
def test_nan_in_the_joint_state_is_never_sent_and_quick_stops():
    wd = Watchdog(CFG, KIN)
    js = dataclasses.replace(_state_at(X0), q2_mm=math.nan)
    dec = wd.check_joints(0, _out(), js)
    assert not dec.send and dec.state is WatchdogState.QUICK_STOP
    assert "q2_mm = nan" in dec.events[0].detail
    # latched: a good setpoint afterwards is not sent either
    assert not wd.check_joints(1, _out(), _state_at(X0)).send


def test_nan_in_the_tip_holds_the_setpoint_and_quick_stops():
    wd = Watchdog(CFG, KIN)
    sm = Smoother(CFG.timing, X0, False)
    sm.axes[1].p = math.nan                      # a corrupted smoother state
    dec = wd.scale_targets(0, sm, CommandMapper(CFG.command).map((1.0, 0.0, 0.0)))
    assert dec.state is WatchdogState.QUICK_STOP and dec.stop is StopKind.QUICK
    assert all(v == 0.0 for v, _ in dec.targets)
    assert "y_mm = nan" in dec.events[0].detail
    assert not wd.check_joints(0, _out(), _state_at(X0)).send


def test_ikm_error_is_never_sent():
    wd = Watchdog(CFG, KIN)
    far = (500.0, 0.0, 0.0)
    with pytest.raises(UnreachableError) as info:
        KIN.joint_state(*far, 0, 0, 0, 0, 0, 0)
    dec = wd.check_joints(0, _out(far), None, info.value)
    assert not dec.send and dec.state is WatchdogState.QUICK_STOP
    assert dec.events[0].kind == "unreachable"


def test_joint_speed_above_its_limit_is_a_controlled_stop():
    wd = Watchdog(CFG, KIN)
    js = dataclasses.replace(_state_at(X0), dq3_rad_s=2.0 * CFG.limits.joints.max_velocity[2])
    dec = wd.check_joints(0, _out(), js)
    assert dec.send and dec.state is WatchdogState.STOPPING
    assert dec.events[0].kind == "joint_velocity_limit" and "dq3" in dec.events[0].detail


# --------------------------------------------------------------------------- input
def _cruise(wd=None, seconds=1.0):
    """Moving at 10 mm/s in +y, away from every boundary."""
    run = closed_loop(CFG, lambda t: (0.0, 1.0, 0.0), seconds, tip0=(200.0, 140.0, -100.0), wd=wd)
    assert run.smoother.axes[1].v == 10.0
    return run


def test_stale_input_goes_to_zero_through_the_smoother_and_resumes_on_neutral():
    run = _cruise(seconds=0.6)
    n0 = len(run.tips)
    stale_until = 0.6 + 1.0
    closed_loop(CFG, lambda t: (0.0, 1.0, 0.0), 1.0, run=run, stale=lambda t: t < stale_until)
    ticks_to_rest = next(i for i, v in enumerate(run.vels[n0:], 1) if v == (0.0, 0.0, 0.0))
    assert ticks_to_rest <= CFG.timing.ticks_per_accel
    assert all(s is WatchdogState.PAUSED for s in run.states[n0:])
    assert max(max(abs(c) for c in a) for a in run.accels) <= A_TOP
    # fresh but deflected: still paused; fresh and neutral: following again
    closed_loop(CFG, lambda t: (0.0, 1.0, 0.0), 0.3, run=run)
    assert run.states[-1] is WatchdogState.PAUSED and run.smoother.at_rest
    closed_loop(CFG, lambda t: (0.0, 0.0, 0.0), 0.1, run=run)
    closed_loop(CFG, lambda t: (0.0, 1.0, 0.0), 0.5, run=run)
    assert run.states[-1] is WatchdogState.RUNNING and run.smoother.axes[1].v > 0
    kinds = [e.kind for e in run.wd.events]
    assert kinds.count("input_stale") == 1 and kinds.count("input_resumed") == 1


def test_input_fault_is_a_latched_controlled_stop():
    run = _cruise(seconds=0.6)
    mapped = run.cycle.mapper.map((0.0, 1.0, 0.0))
    k = run.k
    dec = run.wd.scale_targets(k, run.smoother, mapped, input_fault="space mouse lost: read failed")
    assert dec.state is WatchdogState.STOPPING and dec.stop is StopKind.CONTROLLED
    assert all(v == 0.0 for v, _ in dec.targets)
    assert dec.targets[1][1] == CFG.command.staircase.a_max[1]     # the a_max of the level left
    run.smoother.set_targets(dec.targets)
    for _ in range(CFG.timing.ticks_per_accel + 1):
        run.smoother.step()
        k += 1
        dec = run.wd.scale_targets(k, run.smoother, mapped)
    assert dec.state is WatchdogState.STOPPED
    assert run.wd.stop_reason.startswith("input_fault: space mouse lost")


# --------------------------------------------------------------------------- drive events
EXPECTED_REACTION = {
    # the drive does not follow, or may not: quick stop
    DriveEventKind.FAULT: StopKind.QUICK,
    DriveEventKind.HEARTBEAT_LOST: StopKind.QUICK,
    DriveEventKind.FEEDBACK_STALE: StopKind.QUICK,
    DriveEventKind.FOLLOWING_ERROR: StopKind.QUICK,
    DriveEventKind.BUS_OFF: StopKind.QUICK,
    DriveEventKind.STATE_ERROR: StopKind.QUICK,
    DriveEventKind.LIMIT_REFUSED: StopKind.QUICK,
    # the drives still follow: controlled stop
    DriveEventKind.EMCY: StopKind.CONTROLLED,
    DriveEventKind.SEND_ERROR: StopKind.CONTROLLED,
    # nothing wrong with the drives
    DriveEventKind.UNEXPECTED_FRAME: StopKind.NONE,
}


def test_every_drive_event_kind_has_a_stated_reaction():
    assert set(DRIVE_REACTIONS) == set(DriveEventKind)


@pytest.mark.parametrize("kind", list(DriveEventKind))
def test_each_drive_event_gives_its_stop(kind):
    run = _cruise(seconds=0.6)
    mapped = run.cycle.mapper.map((0.0, 1.0, 0.0))
    ev = DriveEvent(kind, 2, "q2", run.k, f"node 2 (q2): injected {kind.value}")
    dec = run.wd.scale_targets(run.k, run.smoother, mapped, drive_events=[ev])
    expected = EXPECTED_REACTION[kind]
    assert drive_reaction(kind) is expected
    assert dec.events[0].kind == f"drive_{kind.value}" and "node 2" in dec.events[0].detail
    state = {StopKind.QUICK: WatchdogState.QUICK_STOP, StopKind.CONTROLLED: WatchdogState.STOPPING,
             StopKind.NONE: WatchdogState.RUNNING}[expected]
    assert dec.state is state and dec.stop is expected
    js = _state_at(run.tips[-1], (0.0, 10.0, 0.0))
    assert run.wd.check_joints(run.k, _out(run.tips[-1], (0.0, 10.0, 0.0)), js).send \
        is (expected is not StopKind.QUICK)
    if expected is StopKind.NONE:
        assert dec.targets[1][0] == 10.0
    else:
        assert all(v == 0.0 for v, _ in dec.targets)


def test_quick_stop_overrides_a_controlled_stop_but_not_the_reverse():
    wd = Watchdog(CFG, KIN)
    sm = Smoother(CFG.timing, X0, False)
    zero = CommandMapper(CFG.command).map((0.0, 0.0, 0.0))
    wd.request_stop(0, "SIGINT")
    send = DriveEvent(DriveEventKind.SEND_ERROR, None, None, 0, "tx buffer full")
    fault = DriveEvent(DriveEventKind.FAULT, 1, "q1", 1, "node 1 (q1): drive fault")
    assert wd.scale_targets(0, sm, zero, drive_events=[send]).state is WatchdogState.STOPPED
    assert wd.scale_targets(1, sm, zero, drive_events=[fault]).state is WatchdogState.QUICK_STOP
    assert wd.stop_reason == "stop_requested: SIGINT"


# --------------------------------------------------------------------------- overruns, stops
def test_n_overruns_in_a_row_stop_and_n_minus_1_do_not():
    n = CFG.watchdog.max_consecutive_overruns
    run = _cruise(seconds=0.3)
    mapped = run.cycle.mapper.map((0.0, 1.0, 0.0))
    dec = run.wd.scale_targets(run.k, run.smoother, mapped, overruns_in_a_row=n - 1)
    assert dec.state is WatchdogState.RUNNING and dec.targets[1][0] == 10.0
    dec = run.wd.scale_targets(run.k + 1, run.smoother, mapped, overruns_in_a_row=n)
    assert dec.state is WatchdogState.STOPPING and f"{n} loop overruns" in dec.events[0].detail


def test_controlled_stop_reaches_rest_within_dt_with_a_max_and_stays_latched():
    run = _cruise(seconds=0.6)
    run.wd.request_stop(run.k, "scenario complete")
    n0 = len(run.tips)
    closed_loop(CFG, lambda t: (0.0, 1.0, 0.0), 0.5, run=run)
    states = run.states[n0:]
    assert WatchdogState.STOPPED in states
    stopped_at = states.index(WatchdogState.STOPPED)
    assert stopped_at <= CFG.timing.ticks_per_accel + 1
    assert all(s is WatchdogState.STOPPED for s in states[stopped_at:])
    assert max(max(abs(c) for c in a) for a in run.accels[n0:]) <= A_TOP
    assert run.tips[-1] == run.tips[n0 + stopped_at]


def test_events_are_taken_once_and_all_are_kept():
    wd = Watchdog(CFG, KIN)
    wd.request_stop(3, "operator")
    taken = wd.take_events()
    assert [(e.tick, e.kind, e.detail) for e in taken] == [(3, "stop_requested", "operator")]
    assert wd.take_events() == [] and len(wd.events) == 1


def test_check_pose_names_the_violated_limit():
    wd = Watchdog(CFG, KIN)
    assert wd.check_pose(X0) == ()
    problems = wd.check_pose((216.0, 150.0, -100.0))
    assert any("box.x_max" in p and "-1" in p for p in problems), problems
    assert wd.check_pose((500.0, 0.0, 0.0))      # unreachable: the kinematics' message


# --------------------------------------------------------------------------- random pushes
STEP = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.integers(1, 8))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps=st.lists(STEP, min_size=2, max_size=6),
       corner=st.tuples(st.sampled_from([-1, 1]), st.sampled_from([-1, 1]), st.sampled_from([-1, 1])))
def test_random_deflections_near_a_corner_never_cross(steps, corner):
    box = CFG.limits.workspace.box_mm
    # start 2 mm inside a corner of the box (clipped into the l_ins range by the watchdog's own check)
    tip0 = tuple((hi - 3.0) if s > 0 else (lo + 3.0) for s, (lo, hi) in zip(corner, box, strict=True))
    wd = Watchdog(CFG, KIN)
    if wd.check_pose(tip0):
        tip0 = X0
    schedule = []
    t = 0.0
    for x, y, z, tenths in steps:
        schedule.append((t, (x, y, z)))
        t += tenths * 0.1
    run = closed_loop(CFG, lambda now: [d for t0, d in schedule if t0 <= now][-1], t + 0.6, tip0, wd=wd)
    lo_l, hi_l = CFG.limits.workspace.l_ins_mm
    for p in run.tips:
        for c, (lo, hi) in zip(p, box, strict=True):
            assert lo + CLEAR - CLEAR_USED <= c <= hi - CLEAR + CLEAR_USED
        l = math.sqrt(sum(c * c for c in p))
        assert lo_l + CLEAR - CLEAR_USED <= l <= hi_l - CLEAR + CLEAR_USED
    assert max(max(abs(c) for c in a) for a in run.accels) <= A_TOP * (1 + 1e-9)
    assert all(s in (WatchdogState.RUNNING, WatchdogState.SLOWING) for s in run.states)


def test_a_persisting_condition_is_recorded_once_while_stopping():
    wd = Watchdog(CFG, KIN)
    fast = dataclasses.replace(_state_at(X0), dq1_mm_s=2.0 * CFG.limits.joints.max_velocity[0])
    for k in range(5):
        wd.check_joints(k, _out(), fast)
    sm = Smoother(CFG.timing, X0, False)
    zero = CommandMapper(CFG.command).map((0.0, 0.0, 0.0))
    for k in range(5):
        wd.scale_targets(k, sm, zero, input_fault="space mouse lost: device closed")
    kinds = [e.kind for e in wd.events]
    assert kinds.count("joint_velocity_limit") == 1 and kinds.count("input_fault") == 1


def test_a_controlled_stop_that_does_not_reach_rest_escalates_to_a_quick_stop():
    """The smoother is told to stop but (as if a stage were stuck) is never stepped: after
    stop_timeout_ticks the watchdog escalates to a CiA 402 quick stop."""
    wd = Watchdog(CFG, KIN)
    sm = Smoother(CFG.timing, X0, q4_channel=False)
    sm.set_targets([(5.0, 30.0), (0.0, 0.0), (0.0, 0.0)])
    sm.step()                                   # moving: not at rest
    rest = [(0.0, 30.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)]
    wd.request_stop(0, "test")
    k = 0
    while wd.state is WatchdogState.STOPPING and k < 10 * wd.stop_timeout_ticks:
        k += 1
        wd.scale_targets(k, sm, rest)
    assert wd.state is WatchdogState.QUICK_STOP
    assert k == wd.stop_timeout_ticks + 1
    assert any(e.kind == "stop_timeout" for e in wd.events)


def test_zeroed_and_clamped_deflections_are_reported_once_per_episode():
    mapper = CommandMapper(CFG.command)
    wd = Watchdog(CFG, KIN)
    for k, d in enumerate([(math.nan, 0, 0), (math.nan, 0, 0), (0.2, 0, 0), (0, math.inf, 1.7),
                           (0, 0, 1.5)]):
        wd.input_hygiene(k, mapper.map(d))
    kinds = [(e.tick, e.kind) for e in wd.events]
    assert kinds == [(0, "input_non_finite"), (3, "input_non_finite"), (3, "input_clamped")]
    assert "x" in wd.events[0].detail and "y" in wd.events[1].detail and "z" in wd.events[2].detail
    assert wd.state is WatchdogState.RUNNING      # reported, not a stop: the mapping made them safe


class _BusyKinematics(Kinematics):
    """The real kinematics, used by someone else between the watchdog's calls: before each
    joint_state it evaluates another tip, so no decision may rest on what it computed last."""

    def joint_state(self, x_mm, y_mm, z_mm, *rest):
        with contextlib.suppress(UnreachableError):
            super().joint_state(x_mm + 7.0, y_mm - 3.0, z_mm + 1.0, *rest)
        super().margin_values(x_mm - 2.0, y_mm, z_mm)
        return super().joint_state(x_mm, y_mm, z_mm, *rest)


@pytest.mark.parametrize("tip0, deflection", [(X0, (0.0, 1.0, 0.0)),                   # E3
                                              ((200.0, 0.0, -100.0), (0.0, 0.0, 1.0))])  # h
def test_decisions_do_not_depend_on_other_uses_of_the_kinematics(tip0, deflection):
    quiet = push(OPEN, deflection, 3.0, tip0)
    busy = closed_loop(OPEN, lambda t: deflection, 3.0, tip0, kin=_BusyKinematics.from_config(OPEN))
    assert busy.tips == quiet.tips and busy.scales == quiet.scales
    assert [(e.tick, e.kind, e.detail) for e in busy.wd.events] == \
        [(e.tick, e.kind, e.detail) for e in quiet.wd.events]
    assert min(quiet.scales) < 1.0           # a kinematic boundary did limit the push
