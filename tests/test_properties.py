"""Property tests of the whole system in simulation.

Each example is a real ``athena-hil run --sim --fast`` (the stepped clock, the virtual CAN
bus, the simulated CiA 402 drives, the recorder process) driven by a random scenario of
60 s at the shipped rates (t_s = 10 ms: 6000 cycles) from a random start pose.  From the
run's own files (trajectory.csv, can.log decoded with python-can's log reader, summary.json)
every cycle must satisfy:

- every setpoint SENT (the RPDO1 target counts on the bus, converted back with the
  drivers' own AxisScale) is inside the joint limits;
- |a| <= a_max on each Cartesian axis (the largest a_max of the staircase);
- |delta q| per cycle of the sent setpoints <= the joint velocity limit * t_s;
- det(A) keeps its sign while running;
- the recording reproduces every cycle: rows == cycles, ticks consecutive, no record lost,
  and every SYNC of the cyclic phase has its row, carrying that row's setpoints.

And a replay of a recorded run sends the same setpoints, bit for bit.

Examples are derandomized (no example database): CI runs the same ones every time.

The stop guarantee for every configuration check-config accepts: the targets handed out near
a limit are the ones the guarantee verified (the creep rule acts before it); a narrow cone
grazed without clearance is never left; encoders too coarse for the clearance are refused;
check-config states the acceleration limit per axis and its vector maximum.
"""

from __future__ import annotations

import itertools
import math
import random
import struct
import tempfile
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st

from athena_hil.config import DEFAULT_CONFIG_PATH as DEFAULT_CONFIG
from athena_hil.config import load_config
from athena_hil.core.kinematics import Kinematics
from athena_hil.core.watchdog import Watchdog
from athena_hil.drivers.units import axis_scales
from tests.e2e_helpers import rows, run_sim, summary, write_scenario

CFG = load_config()
KIN = Kinematics.from_config(CFG)
SCALES = axis_scales(CFG)
T_S = CFG.timing.setpoint_period_s
DURATION_S = 60.0
A_MAX = max(CFG.command.staircase.a_max)
SYNC_ID, RPDO1_BASE = 0x080, 0x200
RPDO1 = struct.Struct("<Hi")        # controlword, target position (counts): the drives' mapping
Q_COLUMNS = ("q1_mm", "q2_mm", "q3_rad", "q4_rad")
X0 = CFG.initial_tip_mm


def cyclic_groups(log: Path) -> list[dict[int, bytes]]:
    """The RPDO1 payloads (node -> data) sent before each SYNC of ``log``, in order."""
    groups, current = [], {}
    with can.LogReader(log) as reader:
        for msg in reader:
            if msg.arbitration_id == SYNC_ID and not msg.is_remote_frame:
                groups.append(current)
                current = {}
            elif RPDO1_BASE < msg.arbitration_id < RPDO1_BASE + 0x80:
                current[msg.arbitration_id - RPDO1_BASE] = bytes(msg.data)
    return groups


def cycle_payloads(run: Path, traj: list[dict]) -> list[dict[int, bytes]]:
    """The SYNC groups of the cyclic phase, one per recorded cycle, matched to the rows:
    each row's setpoints (to counts) are the targets of exactly one SYNC, in order, and
    every SYNC between the first and the last cycle belongs to a row."""
    groups = cycle_groups = cyclic_groups(run / "can.log")
    expected = [[s.to_counts(float(r[c])) for s, c in zip(SCALES, Q_COLUMNS, strict=True)] for r in traj]

    def targets(g):
        return [RPDO1.unpack(g[s.node_id])[1] if s.node_id in g else None for s in SCALES]

    # The cyclic phase starts at the first SYNC whose group carries row 0's setpoints and
    # from there every SYNC carries the next row's.
    for start in range(len(groups) - len(traj) + 1):
        if all(targets(groups[start + k]) == expected[k] for k in range(len(traj))):
            cycle_groups = groups[start:start + len(traj)]
            # outside the cyclic phase: only the enable and disable hand-shakes (and,
            # when setpoints go out on the deadline, the start setpoint's SYNC at wake-up 0)
            assert len(groups) - len(traj) <= 11, (len(groups), len(traj))
            return cycle_groups
    raise AssertionError("no run of consecutive SYNCs carries the recorded setpoints of "
                         f"every row ({len(groups)} SYNCs, {len(traj)} rows)")


def check_invariants(run: Path) -> None:
    s = summary(run)
    traj = rows(run / "trajectory.csv")
    timing = rows(run / "timing.csv")
    # -- the recording reproduces every cycle
    assert s["records"]["records_lost"] == 0 and s["records"]["error"] is None
    assert len(traj) == len(timing) == s["cycles"]
    assert [int(r["tick"]) for r in traj] == list(range(len(traj)))
    assert [int(r["tick"]) for r in timing] == list(range(len(timing)))
    assert s["cycles"] >= round(DURATION_S / T_S)
    # a random hand stays clear of a quick stop: the run ends by its controlled stop
    assert s["stop_reason"].endswith("scenario complete"), s["stop_reason"]
    payloads = cycle_payloads(run, traj)
    # -- the setpoints sent: inside the joint limits, steps within the velocity limit
    sent = [[s_.from_counts(RPDO1.unpack(g[s_.node_id])[1]) for s_ in SCALES] for g in payloads]
    for i, sc in enumerate(SCALES):
        lo, hi = sc.limits
        half_count = 0.5 / sc.counts_per_unit
        q = [row[i] for row in sent]
        assert lo - half_count <= min(q) and max(q) <= hi + half_count, sc.axis
        step = CFG.limits.joints.max_velocity[i] * T_S + 1.0 / sc.counts_per_unit
        assert max(abs(b - a) for a, b in itertools.pairwise(q)) <= step, sc.axis
    # -- |a| <= a_max per Cartesian axis, every cycle
    for col in ("ax_mm_s2", "ay_mm_s2", "az_mm_s2"):
        assert max(abs(float(r[col])) for r in traj) <= A_MAX * (1 + 1e-9), col
    # -- det(A) keeps its sign while running
    signs = {math.copysign(1.0, float(r["det_A"])) for r in traj
             if r["state"] == "RUNNING" and math.isfinite(float(r["det_A"]))}
    assert len(signs) == 1, signs


LEVELS = (-1.0, -0.8, -0.3, 0.0, 0.0, 0.3, 0.8, 1.0)
deflection = st.one_of(st.sampled_from(LEVELS), st.floats(-1.0, 1.0))
events = st.lists(st.tuples(st.integers(5, 400),       # gap to the previous event, in ticks
                            st.tuples(deflection, deflection, deflection)),
                  min_size=5, max_size=40)
start_offset = st.tuples(*(st.floats(-6.0, 6.0) for _ in range(3)))     # mm around X0


def _scenario_events(draw):
    out, tick = [], 0
    for gap, d in draw:
        tick += gap
        if tick * T_S > DURATION_S - 1.0:
            break
        out.append((round(tick * T_S, 2), list(d)))
    return out


def _run(tmp: Path, evs, offset) -> Path:
    tip = [x + dx for x, dx in zip(X0, offset, strict=True)]
    scenario = write_scenario(tmp / "random.yaml", evs, duration_s=DURATION_S)
    out = tmp / "run"
    assert run_sim(out, "--scenario", str(scenario), "--sim-initial-tip",
                   *(repr(c) for c in tip)) == 0
    return out


@pytest.mark.slow
@settings(max_examples=9, deadline=None, derandomize=True, database=None,
          phases=(Phase.explicit, Phase.generate),     # a 2 s example is not worth shrinking
          suppress_health_check=[HealthCheck.too_slow])
@given(events, start_offset)
# full deflection into each face of the workspace box in turn, then back the other way
@example([(10, (1.0, 0.0, 0.0)), (1500, (-1.0, 1.0, 0.0)), (1500, (0.0, -1.0, -1.0)),
          (1500, (1.0, 1.0, 1.0))], (0.0, 0.0, 0.0))
def test_random_hand_over_60_s_keeps_every_invariant(evs, offset):
    tip = [x + dx for x, dx in zip(X0, offset, strict=True)]
    if Watchdog(CFG, KIN).check_pose(tip):
        return      # a start pose outside the limits is refused (tests/test_run_e2e.py)
    with tempfile.TemporaryDirectory() as tmp:
        check_invariants(_run(Path(tmp), _scenario_events(evs), offset))


def test_replay_sends_the_same_setpoints_bit_for_bit(tmp_path):
    rng = random.Random(20261214)
    evs = [(rng.randrange(5, 300), tuple(rng.choice(LEVELS + (rng.uniform(-1, 1),))
                                          for _ in range(3))) for _ in range(20)]
    offset = (2.0, -1.5, 1.0)
    original = _run(tmp_path, _scenario_events(evs), offset)
    replayed = tmp_path / "replayed"
    tip = [x + dx for x, dx in zip(X0, offset, strict=True)]
    # the same start pose; the replay ends where the original's stop began, by itself
    assert run_sim(replayed, "--input", "replay", "--replay", str(original), "--sim-initial-tip",
                   *(repr(c) for c in tip)) == 0
    a, b = rows(original / "trajectory.csv"), rows(replayed / "trajectory.csv")
    assert len(a) == len(b)
    assert summary(replayed)["final_tip_mm"] == summary(original)["final_tip_mm"]
    assert [[r[c] for c in Q_COLUMNS] for r in a] == [[r[c] for c in Q_COLUMNS] for r in b]
    assert cycle_payloads(original, a) == cycle_payloads(replayed, b)
    # and the payloads are not all the same (the run moved)
    assert len({tuple(sorted(g.items())) for g in cycle_payloads(original, a)}) > 100


# --------------------------------------------------------------------- every accepted config
def _grazing_cone(cfg, tip_radius_in_mm: float, angle_rad: float, deflection_mix):
    """A start ``tip_radius_in_mm`` inside the cone's surface at X0's distance along its axis,
    at ``angle_rad`` around it, and a deflection mostly along the surface, partly out."""
    import numpy as np

    ws = cfg.limits.workspace
    a = np.array(ws.cone_axis) / np.linalg.norm(ws.cone_axis)
    u = np.cross(a, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(a, u)
    radial = math.cos(angle_rad) * u + math.sin(angle_rad) * w
    along = float(np.array(X0) @ a)
    start = along * a + (along * math.tan(ws.cone_half_angle_rad) - tip_radius_in_mm) * radial
    tangent, out, axial = deflection_mix
    d = np.cross(a, radial) * tangent + radial * out + a * axial
    return tuple(float(c) for c in start), tuple(float(c) for c in d / np.abs(d).max())


def _narrow_cone(clearance_mm: float):
    import dataclasses

    ws = dataclasses.replace(CFG.limits.workspace, box_mm=None, cone_half_angle_rad=math.radians(5.0))
    return dataclasses.replace(CFG, limits=dataclasses.replace(CFG.limits, workspace=ws),
                               watchdog=dataclasses.replace(CFG.watchdog, limit_clearance_mm=clearance_mm))


def test_the_targets_handed_out_near_a_limit_are_the_ones_verified():
    """The creep rule (a scaled target below 5 % of the lowest level is rest) acts before the
    stop guarantee, never after it: in slides along a 5 degree cone, every tick whose targets
    the guarantee checked hands out the targets it accepted (zeroing a slow axis after the
    check lets grazing the cone end 4 um outside with no clearance)."""
    import random

    from athena_hil.core.cycle import Cycle, CycleInput
    from athena_hil.core.watchdog import stop_predictor

    cfg = _narrow_cone(0.02)
    checked: list = []
    real_failing = stop_predictor.StopPredictor.failing

    def recording(self, smoother, T, *args):
        failing = real_failing(self, smoother, T, *args)
        checked.append((tuple(T[:3]), not failing))
        return failing

    rng = random.Random(3)
    stop_predictor.StopPredictor.failing = recording
    try:
        guaranteed = 0
        for _ in range(12):
            start, d = _grazing_cone(cfg, rng.uniform(0.3, 3.0), rng.uniform(0.0, 2 * math.pi),
                                     (rng.uniform(-1, 1), rng.uniform(0.0, 0.7), rng.uniform(-0.3, 0.3)))
            cycle = Cycle(cfg, KIN, start)
            for k in range(300):
                checked.clear()
                r = cycle.step(CycleInput(k, (*d, 0.0) if k % 10 == 0 else None))
                accepted = [T for T, ok in checked if ok]
                handed_out = tuple(t[0] for t in r.targets.targets[:3])
                if checked and any(handed_out):
                    guaranteed += 1
                    assert accepted and handed_out == accepted[-1], (k, handed_out, checked)
    finally:
        stop_predictor.StopPredictor.failing = real_failing
    assert guaranteed > 1000


def test_grazing_a_narrow_cone_without_clearance_never_leaves_it():
    """With limit_clearance_mm 0 (ideal encoders: check-config refuses 0 with real ones),
    slides along a 5 degree cone stay inside it (a creep rule after the check: 4 um out)."""
    import numpy as np

    from athena_hil.core.cycle import Cycle, CycleInput

    cfg = _narrow_cone(0.0)
    ws = cfg.limits.workspace
    a = np.array(ws.cone_axis) / np.linalg.norm(ws.cone_axis)
    for angle in np.linspace(0.0, 2 * math.pi, 8, endpoint=False):
        for out in (0.05, 0.15, 0.3, 0.6):
            start, d = _grazing_cone(cfg, 1.5, float(angle), (1.0, out, 0.0))
            cycle = Cycle(cfg, KIN, start)
            for k in range(400):
                sample = ((*d, 0.0) if k < 300 else (0.0,) * 4) if k % 10 == 0 else None
                o = cycle.step(CycleInput(k, sample)).output
                p = np.array((o.x_mm, o.y_mm, o.z_mm))
                length, along = np.linalg.norm(p), p @ a
                margin = (math.sin(ws.cone_half_angle_rad) * along
                          - math.cos(ws.cone_half_angle_rad) * math.sqrt(max(0.0, length ** 2 - along ** 2)))
                assert margin >= -1e-9, (angle, out, k, margin)


def test_check_config_refuses_encoders_too_coarse_for_the_clearance(tmp_path, capsys):
    """Rounding the setpoints to whole counts moves the tip; with 1 count/mm on q1 and q2 the
    counts on the bus can be 0.52 mm outside box.z_max with the tip 0.58 mm inside.
    check-config refuses a resolution whose Jacobian bound over the workspace is not below
    the clearance, and prints the bound of one it accepts."""
    import json

    from athena_hil.cli.main import EXIT_USAGE_ERROR, main
    from athena_hil.config import setpoint_resolution_tip_mm
    from tests.e2e_helpers import write_config

    def coarse(data):
        for axis in data["drives"]["axes"][:2]:
            axis["counts_per_unit"] = 1.0

    path = write_config(tmp_path / "coarse.yaml", coarse)
    assert main(["check-config", str(path)]) == EXIT_USAGE_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "watchdog.limit_clearance_mm" in err[0] and "counts_per_unit" in err[0], err
    assert main(["check-config", "--json", str(DEFAULT_CONFIG)]) == 0
    derived = json.loads(capsys.readouterr().out)["derived"]
    assert derived["setpoint_resolution_tip_mm"] == pytest.approx(setpoint_resolution_tip_mm(CFG))
    assert 0.0 < derived["setpoint_resolution_tip_mm"] < CFG.watchdog.limit_clearance_mm


def test_check_config_states_the_acceleration_limit_per_axis_and_its_vector_maximum(capsys):
    """a_max is per axis: a diagonal deflection accelerates the tip at up to sqrt(3) a_max as
    a vector (104 mm/s^2 with 60 per axis).  check-config says so and prints both."""
    import json

    from athena_hil.cli.main import main

    assert main(["check-config", "--json", str(DEFAULT_CONFIG)]) == 0
    limits = json.loads(capsys.readouterr().out)["derived"]["acceleration_limits"]
    assert limits["limit"].startswith("per axis")
    assert limits["per_axis_mm_s2"] == A_MAX
    assert limits["vector_max_mm_s2"] == pytest.approx(math.sqrt(3.0) * A_MAX)
