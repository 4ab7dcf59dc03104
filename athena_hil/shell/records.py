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
        out, js, tg, m = result.output, result.joint_state, result.targets.targets, result.measured
        if js is None:
            dq1 = dq2 = dq3 = ddq1 = ddq2 = ddq3 = det = det_n = _NAN
        else:
            dq1, dq2, dq3 = js.dq1_mm_s, js.dq2_mm_s, js.dq3_rad_s
            ddq1, ddq2, ddq3 = js.ddq1_mm_s2, js.ddq2_mm_s2, js.ddq3_rad_s2
            det, det_n = js.det_A, js.det_A_normalised
        return cls(
            time_s=time_s, x_mm=out.x_mm, y_mm=out.y_mm, z_mm=out.z_mm,
            vx_mm_s=out.vx_mm_s, vy_mm_s=out.vy_mm_s, vz_mm_s=out.vz_mm_s,
            ax_mm_s2=out.ax_mm_s2, ay_mm_s2=out.ay_mm_s2, az_mm_s2=out.az_mm_s2,
            q1_mm=q_held[0], q2_mm=q_held[1], q3_rad=q_held[2], q4_rad=q_held[3],
            dq1_mm_s=dq1, dq2_mm_s=dq2, dq3_rad_s=dq3,
            ddq1_mm_s2=ddq1, ddq2_mm_s2=ddq2, ddq3_rad_s2=ddq3, det_A=det,
            scale=result.targets.scale, state=state.name, tick=result.tick,
            dq4_rad_s=out.dq4_rad_s, ddq4_rad_s2=out.ddq4_rad_s2, det_A_normalised=det_n,
            sent=int(sent), input_sampled=int(result.sampled),
            in_x=deflection[0], in_y=deflection[1], in_z=deflection[2], in_twist=deflection[3],
            target_vx_mm_s=tg[0][0], target_vy_mm_s=tg[1][0], target_vz_mm_s=tg[2][0],
            **_measured_columns(m))


def _measured_columns(m: MeasuredPose | None) -> dict:
    if m is None:
        return _NO_FEEDBACK
    mx, my, mz = m.tip_mm if m.tip_mm is not None else _NAN3
    return dict(mq1_mm=m.q[0], mq2_mm=m.q[1], mq3_rad=m.q[2], mq4_rad=m.q[3], mx_mm=mx, my_mm=my,
                mz_mm=mz, tip_deviation_mm=m.deviation_mm, feedback_tick=m.feedback_tick)


_NAN3 = (_NAN, _NAN, _NAN)
_NO_FEEDBACK = dict(mq1_mm=_NAN, mq2_mm=_NAN, mq3_rad=_NAN, mq4_rad=_NAN, mx_mm=_NAN, my_mm=_NAN,
                    mz_mm=_NAN, tip_deviation_mm=_NAN, feedback_tick=-1)


class TimingRow(NamedTuple):
    """One cycle of ``timing.csv``: CLOCK_MONOTONIC nanoseconds, -1 where not applicable."""
    tick: int
    deadline_ns: int
    wake_ns: int
    compute_done_ns: int
    sent_ns: int
    frames_sent: int
    input_sampled: int
    input_change_ns: int       # when the sampled input last changed (-1: not sampled, unknown)
    input_age_ns: int          # age of the sampled input at the sample (-1: not sampled, unknown)
    reports_drained: int       # HID reports read for this sample (0 when not sampled)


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
