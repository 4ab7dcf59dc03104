"""loop.send_policy: under ``deadline`` each wake-up first sends the frames computed in the
cycle before, then computes; under ``after_compute`` a cycle's frames go out after its
compute.  The setpoints are the same sequence, one period later; the start, the end and
the stops are the same; the statistics count the extra period."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import NamedTuple

import pytest

from athena_hil.analysis.stats import analyse_run
from athena_hil.cli.main import main
from athena_hil.config import SendPolicy, load_config
from athena_hil.shell.loop import quick_stop_hold_ticks
from tests.e2e_helpers import rows, run_sim, summary, tolerant_config, write_config

SYNC_ID = 0x080
RPDO1_IDS = range(0x201, 0x280)
CW_QUICK_STOP = 0x02
CW_ENABLE_OPERATION = 0x0F


class Frame(NamedTuple):
    can_id: int
    data: bytes


def can_frames(run: Path) -> list[Frame]:
    """Every frame of a run's can.log, in order (candump lines: (time) channel id#data)."""
    out = []
    for line in (run / "can.log").read_text().splitlines():
        cob, _, data = line.split()[2].partition("#")
        out.append(Frame(int(cob, 16), bytes.fromhex(data.rstrip(" R"))))
    return out


def rpdo1(frames: list[Frame]) -> list[Frame]:
    return [f for f in frames if f.can_id in RPDO1_IDS]


def controlword(f: Frame) -> int:
    return struct.unpack_from("<H", f.data)[0]


def policy_config(tmp_path: Path, policy: SendPolicy) -> Path:
    return write_config(tmp_path / f"{policy.value}.yaml",
                        lambda d: d["loop"].__setitem__("send_policy", policy.value))


def stepped_runs(tmp_path: Path, *args: str) -> dict[SendPolicy, Path]:
    """The same stepped run under both policies."""
    out = {}
    for policy in SendPolicy:
        run = tmp_path / policy.value
        code = run_sim(run, "--config", str(policy_config(tmp_path, policy)), *args)
        assert code in (0, 4), (policy, code)
        out[policy] = run
    return out


def one_period_later(after: list[Frame], deadline: list[Frame], n_drives: int) -> None:
    """``deadline`` is ``after`` with one more group of n_drives frames where the loop
    starts: a repeat of the group before it (the start setpoint the drives hold)."""
    assert len(deadline) == len(after) + n_drives
    p = next((i for i, (a, d) in enumerate(zip(after, deadline, strict=False)) if a != d), len(after))
    p -= p % n_drives
    assert deadline[p:p + n_drives] == deadline[p - n_drives:p]
    assert deadline[:p] + deadline[p + n_drives:] == after


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def test_the_shipped_default_is_deadline(cfg):
    assert cfg.loop.send_policy is SendPolicy.DEADLINE


def test_the_setpoints_sent_are_the_same_sequence_one_period_later(tmp_path, cfg):
    runs = stepped_runs(tmp_path, "--duration", "2")
    n = len(cfg.drives.axes)
    after, deadline = (can_frames(runs[p]) for p in (SendPolicy.AFTER_COMPUTE, SendPolicy.DEADLINE))
    one_period_later(rpdo1(after), rpdo1(deadline), n)
    # One more SYNC: the start setpoint's at wake-up 0; the heartbeat and the disable as ever.
    assert sum(f.can_id == SYNC_ID for f in deadline) == sum(f.can_id == SYNC_ID for f in after) + 1
    # The last setpoint the loop computed went out before the disable, under both policies.
    last = [[f for f in rpdo1(frames) if controlword(f) == CW_ENABLE_OPERATION][-n:]
            for frames in (after, deadline)]
    assert last[0] == last[1]
    # What the cycle computed and checked is the same, bit for bit (the feedback answered
    # the same setpoints): every column, but which SYNC the first feedback answered (the
    # enable's under after_compute, wake-up 0's start setpoint under deadline).
    ta, td = rows(runs[SendPolicy.AFTER_COMPUTE] / "trajectory.csv"), rows(runs[SendPolicy.DEADLINE] / "trajectory.csv")
    assert len(ta) == len(td) > 200
    assert ta[1:] == td[1:]
    assert {k for k in ta[0] if ta[0][k] != td[0][k]} <= {"feedback_tick"}
    sa, sd = summary(runs[SendPolicy.AFTER_COMPUTE]), summary(runs[SendPolicy.DEADLINE])
    for key in ("cycles", "stop_reason", "final_commanded_q", "final_q", "setpoints_sent"):
        assert sa.get(key) == sd.get(key), key
    assert (sa["send_policy"], sd["send_policy"]) == ("after_compute", "deadline")


def test_timing_rows_say_which_deadline_sent_each_setpoint(tmp_path, cfg):
    runs = stepped_runs(tmp_path, "--duration", "1")
    ta = rows(runs[SendPolicy.AFTER_COMPUTE] / "timing.csv")
    td = rows(runs[SendPolicy.DEADLINE] / "timing.csv")
    assert all(r["sync_deadline_ns"] == r["deadline_ns"] for r in ta)
    # deadline: the next wake-up's; the last cycle's went out at one more wake-up, on time.
    period = int(td[1]["deadline_ns"]) - int(td[0]["deadline_ns"])
    assert all(int(r["sync_deadline_ns"]) == int(r["deadline_ns"]) + period for r in td)
    assert all(int(r["compute_done_ns"]) <= int(r["sync_deadline_ns"]) <= int(r["sent_ns"]) for r in td)
    # Each row counts its own cycle's frames: RPDO1 per drive and SYNC (and a heartbeat when due).
    n = len(cfg.drives.axes)
    for table in (ta, td):
        assert {int(r["frames_sent"]) for r in table} == {n + 1, n + 2}


def test_a_quick_stop_goes_out_at_the_next_deadline_and_is_held_as_long(tmp_path, cfg):
    """A drive fault: the quick stop is the SYNC right after the fault's under both policies,
    held for quick_stop_hold_ticks SYNCs more, then the disable."""
    runs = stepped_runs(tmp_path, "--duration", "2", "--fault", "emcy@0.5:1")
    hold = quick_stop_hold_ticks(cfg)
    counts = {}
    for policy, run in runs.items():
        frames = can_frames(run)
        emcy = next(i for i, f in enumerate(frames) if f.can_id == 0x081)
        quick = [i for i, f in enumerate(frames) if f.can_id == 0x201 and controlword(f) == CW_QUICK_STOP]
        syncs = [i for i, f in enumerate(frames) if f.can_id == SYNC_ID]
        counts[policy] = (sum(emcy < s < quick[0] for s in syncs),
                          sum(quick[0] < s < quick[-1] for s in syncs) + 1, len(syncs))
        assert counts[policy][:2] == (0, hold + 1), policy
        # The cycle that quick-stopped is recorded with the deadline its SYNC went out at,
        # and the run ends quick_stop_hold_ticks cycles after it.
        traj, timing = rows(run / "trajectory.csv"), rows(run / "timing.csv")
        k = next(i for i, r in enumerate(traj) if r["state"] == "QUICK_STOP")
        sent_at = timing[k + 1]["deadline_ns"] if policy is SendPolicy.DEADLINE else timing[k]["deadline_ns"]
        assert timing[k]["sync_deadline_ns"] == sent_at
        assert len(traj) == len(timing) == k + hold + 1
    assert counts[SendPolicy.AFTER_COMPUTE] == counts[SendPolicy.DEADLINE]


def test_the_input_delay_counts_one_more_period(tmp_path):
    """Stepped: every input change reaches the bus exactly t_s later under deadline, and the
    statistics match each cycle's frames to the SYNC that carried them."""
    runs = stepped_runs(tmp_path, "--duration", "3", "--scenario", "input-steps")
    ra, rd = (analyse_run(runs[p]) for p in (SendPolicy.AFTER_COMPUTE, SendPolicy.DEADLINE))
    assert (ra.scalars["send_policy"], rd.scalars["send_policy"]) == ("after_compute", "deadline")
    da, dd = ra.records["input_delay_ms"], rd.records["input_delay_ms"]
    assert len(da.samples_ns) == len(dd.samples_ns) >= 10
    period_ns = round(summary(runs[SendPolicy.DEADLINE])["setpoint_period_s"] * 1e9)
    assert [d - a for a, d in zip(da.samples_ns, dd.samples_ns, strict=True)] == [period_ns] * len(da.samples_ns)
    assert rd.scalars["input_delay_unmatched"] == 0 and "sent_ns" in rd.scalars["input_delay_source"]


def test_a_real_time_run_sends_each_sync_at_the_wake_up_before_the_compute(tmp_path):
    """Real time, 100 Hz: every SYNC of the bus lies between its wake-up and the end of that
    wake-up's compute, and the deadline-to-SYNC time is the send's, not the compute's."""
    run = tmp_path / "rt"
    config = tolerant_config(tmp_path / "tolerant.yaml")
    assert main(["run", "--sim", "--duration", "1", "--config", str(config), "--out", str(run)]) == 0
    timing = rows(run / "timing.csv")
    for a, b in zip(timing, timing[1:], strict=False):
        if a["sync_deadline_ns"] == b["deadline_ns"]:
            assert int(b["wake_ns"]) <= int(a["sent_ns"]) <= int(b["compute_done_ns"])
    report = analyse_run(run)
    assert report.scalars["send_policy"] == "deadline"
    assert report.scalars["sync_outside_cycle_window"] == 0
    assert report.scalars["sync_frames_cyclic"] == len(timing) + 1    # and the start setpoint's
    assert report.scalars["input_delay_unmatched"] == 0
    # The SYNC does not wait for the compute: from its deadline it is written sooner than the
    # compute of its wake-up is done (medians: a loaded machine delays some wake-ups).
    sync_delay, compute = (report.records[n].stats()["median"] for n in ("sync_delay_us", "compute_us"))
    assert sync_delay < compute
    json.dumps(report.as_dict(), allow_nan=False)
