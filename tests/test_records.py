"""trajectory.csv's row: every column comes from the value of its own name.

``TrajectoryRow.of`` builds the row positionally (it runs once per cycle); these tests feed
it a cycle whose every value is distinct and check each column by name against where it
must come from, so a column out of order fails here.
"""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import pytest

from athena_hil.core.watchdog import WatchdogState
from athena_hil.core.watchdog.measured import HeldSetpoint, MeasuredPose
from athena_hil.shell.records import TrajectoryRow

_COUNTER = itertools.count(1)


def _distinct(*names: str) -> SimpleNamespace:
    """An object whose named attributes are distinct floats (n + 0.25)."""
    return SimpleNamespace(**{n: next(_COUNTER) + 0.25 for n in names})


def _cycle(measured: MeasuredPose | None) -> SimpleNamespace:
    out = _distinct("x_mm", "y_mm", "z_mm", "vx_mm_s", "vy_mm_s", "vz_mm_s", "ax_mm_s2",
                    "ay_mm_s2", "az_mm_s2", "dq4_rad_s", "ddq4_rad_s2")
    js = _distinct("dq1_mm_s", "dq2_mm_s", "dq3_rad_s", "ddq1_mm_s2", "ddq2_mm_s2",
                   "ddq3_rad_s2", "det_A", "det_A_normalised")
    targets = SimpleNamespace(scale=0.625, targets=((11.5, 0.0), (12.5, 0.0), (13.5, 0.0), (0.0, 0.0)))
    return SimpleNamespace(tick=417, sampled=True, output=out, joint_state=js, targets=targets,
                           measured=measured)


def _pose() -> MeasuredPose:
    ref = HeldSetpoint(415, (1.0, 2.0, 3.0, 4.0), (201.0, 136.0, -112.0))
    return MeasuredPose(415, (21.5, 22.5, 23.5, 24.5), (31.5, 32.5, 33.5), ref, 0.0375, 5.5)


def _row(result, **kw) -> TrajectoryRow:
    args = dict(time_s=4.17, state=WatchdogState.SLOWING, q_held=(41.5, 42.5, 43.5, 44.5),
                sent=True, deflection=(0.125, -0.25, 0.5, -0.75))
    args.update(kw)
    return TrajectoryRow.of(result, **args)


def test_every_column_comes_from_its_namesake():
    result = _cycle(_pose())
    row = _row(result)
    out, js = result.output, result.joint_state
    for name in ("x_mm", "y_mm", "z_mm", "vx_mm_s", "vy_mm_s", "vz_mm_s", "ax_mm_s2", "ay_mm_s2",
                 "az_mm_s2", "dq4_rad_s", "ddq4_rad_s2"):
        assert getattr(row, name) == getattr(out, name), name
    for name in ("dq1_mm_s", "dq2_mm_s", "dq3_rad_s", "ddq1_mm_s2", "ddq2_mm_s2", "ddq3_rad_s2",
                 "det_A", "det_A_normalised"):
        assert getattr(row, name) == getattr(js, name), name
    assert (row.time_s, row.tick, row.state, row.scale) == (4.17, 417, "SLOWING", 0.625)
    assert (row.q1_mm, row.q2_mm, row.q3_rad, row.q4_rad) == (41.5, 42.5, 43.5, 44.5)
    assert (row.sent, row.input_sampled) == (1, 1)
    assert (row.in_x, row.in_y, row.in_z, row.in_twist) == (0.125, -0.25, 0.5, -0.75)
    assert (row.target_vx_mm_s, row.target_vy_mm_s, row.target_vz_mm_s) == (11.5, 12.5, 13.5)
    assert (row.mq1_mm, row.mq2_mm, row.mq3_rad, row.mq4_rad) == (21.5, 22.5, 23.5, 24.5)
    assert (row.mx_mm, row.my_mm, row.mz_mm) == (31.5, 32.5, 33.5)
    assert (row.tip_deviation_mm, row.feedback_tick) == (0.0375, 415)
    assert len(row) == len(TrajectoryRow._fields)


@pytest.mark.parametrize("measured", [None, _pose()._replace(tip_mm=None)])
def test_missing_feedback_and_a_tipless_pose_are_nan(measured):
    result = _cycle(measured)
    result.joint_state = None
    row = _row(result, sent=False)
    assert row.sent == 0
    for name in ("dq1_mm_s", "ddq3_rad_s2", "det_A", "det_A_normalised", "mx_mm", "my_mm", "mz_mm"):
        assert math.isnan(getattr(row, name)), name
    if measured is None:
        assert row.feedback_tick == -1
        assert all(math.isnan(v) for v in (row.mq1_mm, row.mq4_rad, row.tip_deviation_mm))
    else:
        assert (row.mq1_mm, row.mq4_rad, row.feedback_tick) == (21.5, 24.5, 415)
