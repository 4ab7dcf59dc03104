"""The rows a run records, one named record per file; the CSV headers are their fields.

``trajectory.csv`` begins with the columns that the design contract fixes, in its
order (tip, joints, det(A), scale, state); the columns that replay and the
reliability tools need follow, then what the drives reported: their measured joints
and the tip of those (NaN until the first feedback), beside the commanded ones.  A
column cannot drift from its value: the header is the record's field list, and each
row is built by keyword.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from athena_hil.core.cycle import CycleResult
from athena_hil.core.watchdog import MeasuredPose, WatchdogEvent, WatchdogState
from athena_hil.shell.recorder import StreamSpec

_NAN = math.nan


class TrajectoryRow(NamedTuple):
    """One cycle of ``trajectory.csv``: the smoothed tip, the joint setpoint the drives hold,
    its IKM velocities and accelerations, what the watchdog decided, and the drives' latest
    feedback (``mq*``, the SYNC it answered ``feedback_tick``) with its tip (``m*_mm``) and
    that tip's distance from the commanded tip the drives were following."""
    time_s: float
    x_mm: float
    y_mm: float
    z_mm: float
    vx_mm_s: float
    vy_mm_s: float
    vz_mm_s: float
    ax_mm_s2: float
    ay_mm_s2: float
    az_mm_s2: float
    q1_mm: float
    q2_mm: float
    q3_rad: float
    q4_rad: float
    dq1_mm_s: float
    dq2_mm_s: float
    dq3_rad_s: float
    ddq1_mm_s2: float
    ddq2_mm_s2: float
    ddq3_rad_s2: float
    det_A: float
    scale: float
    state: str
    tick: int
    dq4_rad_s: float
    ddq4_rad_s2: float
    det_A_normalised: float
    sent: int                  # 1: a new setpoint went out this cycle
    input_sampled: int         # 1: a new input sample was mapped this cycle
    in_x: float
    in_y: float
    in_z: float
    in_twist: float
    target_vx_mm_s: float
    target_vy_mm_s: float
    target_vz_mm_s: float
    mq1_mm: float              # measured joints: the latest feedback the loop read this cycle
    mq2_mm: float
    mq3_rad: float
    mq4_rad: float
    mx_mm: float               # the tip of the measured q1..q3 (NaN: none)
    my_mm: float
    mz_mm: float
    tip_deviation_mm: float    # |measured tip - commanded tip of SYNC feedback_tick - latency|
    feedback_tick: int         # the SYNC the measured joints answered (-1: no feedback yet)

    @classmethod
    def of(cls, result: CycleResult, *, time_s: float, state: WatchdogState,
           q_held: tuple[float, ...], sent: bool, deflection) -> "TrajectoryRow":
        """The row of one cycle: ``state`` the watchdog's state at its end, ``q_held`` the
        setpoint the drives hold after it (the one sent, or the last one when nothing was
        sent), ``deflection`` the input sample in force."""
        out, js, tg = result.output, result.joint_state, result.targets.targets
        if js is None:
            dq1 = dq2 = dq3 = ddq1 = ddq2 = ddq3 = det = det_n = _NAN
        else:
            dq1, dq2, dq3 = js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s
            ddq1, ddq2, ddq3 = js.ddq1_mm_s2, js.ddq2_mm_s2, js.ddq3_rad_s2
            det, det_n = js.det_A, js.det_A_normalised
        # Positional, in the order of the fields: a row by keyword costs twice as much
        # (2.3 against 1.1 us, once per cycle); tests/test_records.py checks the order.
        return cls(
            time_s, out.x_mm, out.y_mm, out.z_mm,
            out.vx_mm_s, out.vy_mm_s, out.vz_mm_s,
            out.ax_mm_s2, out.ay_mm_s2, out.az_mm_s2,
            q_held[0], q_held[1], q_held[2], q_held[3],
            dq1, dq2, dq3, ddq1, ddq2, ddq3, det,
            result.targets.scale, state.name, result.tick,
            out.dq4_rad_s, out.ddq4_rad_s2, det_n,
            int(sent), int(result.sampled),
            deflection[0], deflection[1], deflection[2], deflection[3],
            tg[0][0], tg[1][0], tg[2][0],
            *_measured_columns(result.measured))


def _measured_columns(m: MeasuredPose | None) -> tuple:
    """mq1_mm..mq4_rad, mx_mm..mz_mm, tip_deviation_mm, feedback_tick of a measured pose."""
    if m is None:
        return _NO_FEEDBACK
    mx, my, mz = m.tip_mm if m.tip_mm is not None else _NAN3
    return (*m.q, mx, my, mz, m.deviation_mm, m.feedback_tick)


_NAN3 = (_NAN, _NAN, _NAN)
_NO_FEEDBACK = (_NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, -1)


class TimingRow(NamedTuple):
    """One cycle of ``timing.csv``: CLOCK_MONOTONIC nanoseconds, -1 where not applicable.
    ``sent_ns`` and ``frames_sent`` are those of the cycle's setpoint (or quick stop):
    written at the wake-up of ``sync_deadline_ns``, the cycle's own deadline under
    ``loop.send_policy: after_compute``, the next wake-up's under ``deadline``."""
    tick: int
    deadline_ns: int
    wake_ns: int
    compute_done_ns: int
    sent_ns: int               # the cycle's RPDOs and SYNC written
    frames_sent: int
    input_sampled: int
    input_change_ns: int       # when the sampled input last changed (-1: not sampled, unknown)
    input_age_ns: int          # age of the sampled input at the sample (-1: not sampled, unknown)
    reports_drained: int       # HID reports read for this sample (0 when not sampled)
    sync_deadline_ns: int      # the deadline of the wake-up whose SYNC carried the cycle's setpoint


class EventRow(NamedTuple):
    """One watchdog or drive event of ``events.csv``."""
    tick: int
    time_s: float
    kind: str
    detail: str

    @classmethod
    def of(cls, event: WatchdogEvent, period_s: float) -> "EventRow":
        return cls(event.tick, event.tick * period_s, event.kind, event.detail)


TRAJECTORY = StreamSpec("trajectory.csv", TrajectoryRow._fields)
TIMING = StreamSpec("timing.csv", TimingRow._fields)
EVENTS = StreamSpec("events.csv", EventRow._fields)
#: The streams of a run, in the order of the indices below.
STREAMS = (TRAJECTORY, TIMING, EVENTS)
TRAJECTORY_STREAM, TIMING_STREAM, EVENTS_STREAM = range(len(STREAMS))
