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
"""

from __future__ import annotations

import math
import random
import struct
import tempfile
from pathlib import Path

import can
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st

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
    expected = [[s.to_counts(float(r[c])) for s, c in zip(SCALES, Q_COLUMNS)] for r in traj]

    def targets(g):
        return [RPDO1.unpack(g[s.node_id])[1] if s.node_id in g else None for s in SCALES]

    # The cyclic phase starts at the first SYNC whose group carries row 0's setpoints and
    # from there every SYNC carries the next row's.
    for start in range(len(groups) - len(traj) + 1):
        if all(targets(groups[start + k]) == expected[k] for k in range(len(traj))):
            cycle_groups = groups[start:start + len(traj)]
            # outside the cyclic phase: only the enable and disable hand-shakes
            assert len(groups) - len(traj) <= 10, (len(groups), len(traj))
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
        assert max(abs(b - a) for a, b in zip(q, q[1:])) <= step, sc.axis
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
    tip = [x + dx for x, dx in zip(X0, offset)]
    scenario = write_scenario(tmp / "random.yaml", evs, duration_s=DURATION_S)
    out = tmp / "run"
    assert run_sim(out, "--scenario", str(scenario), "--sim-initial-tip",
                   *(repr(c) for c in tip)) == 0
    return out


@settings(max_examples=9, deadline=None, derandomize=True, database=None,
          phases=(Phase.explicit, Phase.generate),     # a 2 s example is not worth shrinking
          suppress_health_check=[HealthCheck.too_slow])
@given(events, start_offset)
# full deflection into each face of the workspace box in turn, then back the other way
@example([(10, (1.0, 0.0, 0.0)), (1500, (-1.0, 1.0, 0.0)), (1500, (0.0, -1.0, -1.0)),
          (1500, (1.0, 1.0, 1.0))], (0.0, 0.0, 0.0))
def test_random_hand_over_60_s_keeps_every_invariant(evs, offset):
    tip = [x + dx for x, dx in zip(X0, offset)]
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
    tip = [x + dx for x, dx in zip(X0, offset)]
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
