"""Every drive personality through the two-process path: ``athena-hil sim-drives --personality``
in one process, ``athena-hil run`` on the hardware path (no ``--sim``) in another, over
python-can-remote (:mod:`tests.hil`).

Each run either completes (exit 0, the paper's end tip of Table 1) or refuses in one line
naming the node and the reason, with every drive disabled; after every clean exit no drive
raises the heartbeat EMCY 0x8130.  What is checked on the bus comes from the harness's frame
monitor, a third participant: the master's controlwords, the drives' statuswords, NMT and EMCY.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time

import pytest

from athena_hil.cli.main import main
from athena_hil.drivers.master import DISABLED_STATES
from athena_hil.drivers.states import power_state
from athena_hil.shell.outcome import EXIT_INTERRUPTED, EXIT_OK, EXIT_REFUSED
from tests.e2e_helpers import summary
from tests.hil import BENCH_FEEDBACK_STALE_PERIODS, BENCH_MASTER_HEARTBEAT_TIMEOUT_S, hil_bench

pytestmark = [pytest.mark.realtime, pytest.mark.slow]

TABLE1 = ("--input", "scenario", "--scenario", "paper-table1")
NODES = (1, 2, 3, 4)
EMCY_HEARTBEAT = 0x8130
#: After the master's exit: the drives' consumer time on the bench, twice.
AFTER_EXIT_S = 2 * BENCH_MASTER_HEARTBEAT_TIMEOUT_S
#: The SYNC watchdog of the ``sync_watchdog`` drives, in SYNC periods: the bench's stall
#: tolerance (:data:`tests.hil.BENCH_FEEDBACK_STALE_PERIODS`), so that a stall of the shared
#: host's relay does not read as a master that paused its SYNC.  A master that leaves an enabled
#: drive without SYNC for longer, at the start-up, in the loop or in the stop, still faults it.
SYNC_WATCHDOG_PERIODS = BENCH_FEEDBACK_STALE_PERIODS


@pytest.fixture(scope="module")
def sim_end_tip(tmp_path_factory):
    """The end tip of Table 1 on the in-process stepped simulator (``run --sim --fast``):
    (commanded, measured)."""
    out = tmp_path_factory.mktemp("sim") / "run"
    assert main(["run", "--sim", "--fast", "--out", str(out), *TABLE1]) == 0
    done = summary(out)
    return done["final_commanded_tip_mm"], done["final_tip_mm"]


def _last_controlwords(frames) -> dict[int, int]:
    words = {}
    for f in frames:
        if 0x200 < f.arbitration_id <= 0x200 + max(NODES) and len(f.data) == 6:
            words[f.arbitration_id - 0x200] = struct.unpack_from("<H", f.data)[0]
    return words


def _last_states(frames) -> dict[int, object]:
    states = {}
    for f in frames:
        if 0x180 < f.arbitration_id <= 0x180 + max(NODES) and len(f.data) == 6:
            states[f.arbitration_id - 0x180] = power_state(struct.unpack_from("<H", f.data)[0])
    return states


def _nmt_stopped(frames) -> set[int]:
    return {f.data[1] for f in frames if f.arbitration_id == 0 and f.data[:1] == b"\x02"}


#: The monitor is another client of the remote bus: on a loaded machine the frames the master
#: saw before its exit can reach the monitor a little later.  Its view is awaited, bounded.
MONITOR_SETTLE_S = 3.0


def _assert_every_drive_disabled(bench, touched: bool = True) -> None:
    """Every drive's last statusword on the bus is a disabled state; the drives that were sent
    controlwords got a disable last; every drive got NMT stop."""
    def settled(frames) -> bool:
        states = _last_states(frames)
        return (all(states.get(n) in DISABLED_STATES for n in NODES)
                and _nmt_stopped(frames) == set(NODES))
    bench.monitor.wait_for(settled, MONITOR_SETTLE_S)
    frames = bench.monitor.frames()
    states = _last_states(frames)
    assert all(states.get(n) in DISABLED_STATES for n in NODES), (states, bench.diagnostics())
    words = _last_controlwords(frames)
    if touched:
        assert set(words) == set(NODES), words
    assert all(w in (0x00, 0x06) for w in words.values()), (words, bench.diagnostics())
    assert _nmt_stopped(frames) == set(NODES), bench.diagnostics()


def _no_heartbeat_emcy_after(bench, result) -> None:
    time.sleep(AFTER_EXIT_S)
    late = bench.monitor.emcy(code=EMCY_HEARTBEAT, after_s=result.started_s)
    assert late == [], bench.diagnostics()


def _completes(bench, sim_end_tip, *args: str):
    result = bench.run_master(*TABLE1, *args)
    assert result.returncode == EXIT_OK, (f"exit {result.returncode}\nstdout:\n{result.stdout}\n"
                                          f"stderr:\n{result.stderr}\n{bench.diagnostics()}")
    done = result.summary()
    assert done["outcome"] == "completed" and done["mode"] == "hardware real-time"
    commanded, measured = sim_end_tip
    # The commanded path is the paper's, cycle for cycle; the drives' measured end, read from
    # the last feedback over a busy bus, within 0.01 mm of the stepped run's.
    assert done["final_commanded_tip_mm"] == pytest.approx(commanded, abs=1e-6)
    assert done["final_tip_mm"] == pytest.approx(measured, abs=0.01)
    assert done["drives_stop"]["all_confirmed"], done["drives_stop"]
    assert bench.sim.alive(), bench.diagnostics()
    _assert_every_drive_disabled(bench)
    _no_heartbeat_emcy_after(bench, result)
    return result


def _refuses(bench, *args: str, says: tuple[str, ...], touched: bool = True):
    result = bench.run_master(*TABLE1, *args)
    assert result.returncode == EXIT_REFUSED, (f"exit {result.returncode}\nstdout:\n{result.stdout}\n"
                                               f"stderr:\n{result.stderr}\n{bench.diagnostics()}")
    lines = [line for line in result.stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for needle in says:
        assert needle in lines[0], (needle, lines[0])
    assert "every drive disabled, confirmed by statusword" in lines[0]
    _assert_every_drive_disabled(bench, touched)
    return result


# --------------------------------------------------------------------------- completes
def _latency(syncs: int):
    """The config edit for drives with ``syncs`` SYNCs of demand latency in all."""
    return lambda data: data["drives"].update(demand_latency_syncs=syncs)


@pytest.mark.parametrize("personality,edit", [
    ("slow_enable:3=800", None),        # commutation / brake release of one axis: 0.8 s
    ("no_rtr", None),                   # TPDO COB-ID bit 30 fixed to 1
    ("emcy_cob_id_const", None),        # 0x1014 read-only
    ("factory_tpdos", None),            # TPDO3/TPDO4 valid and event-driven at power-on
    # One more SYNC of demand latency, every drive: drives.demand_latency_syncs says so.
    ("demand_latency=1", _latency(2)),
    # faults when SYNC is missing for SYNC_WATCHDOG_PERIODS + 0.5 periods while enabled
    (f"sync_watchdog={SYNC_WATCHDOG_PERIODS}", None),
    ("lost_sdo_answer:2", None),        # the first answer of the TPDO1 mapping is lost
    ("slow_sdo=50", None),              # every SDO answer 50 ms late
], ids=lambda v: v if isinstance(v, str) else "")
def test_a_personality_run_completes_table1(tmp_path, sim_end_tip, personality, edit):
    with hil_bench(tmp_path, sim_args=["--personality", personality], edit_config=edit) as bench:
        result = _completes(bench, sim_end_tip)
        if personality == "factory_tpdos":
            started = next(f.t_s for f in bench.monitor.frames()
                           if f.arbitration_id == 0 and f.data[:1] == b"\x01")    # NMT start
            late = [f for f in bench.monitor.frames(after_s=started)
                    if 0x380 < f.arbitration_id <= 0x384 or 0x480 < f.arbitration_id <= 0x484]
            assert late == [], bench.diagnostics()
        if personality.startswith("lost_sdo_answer"):
            assert result.summary()["drive_counters"]["sdo_no_answer"] >= 1


def test_drives_that_boot_after_the_master_started_complete_table1(tmp_path, sim_end_tip):
    with hil_bench(tmp_path, sim_args=["--personality", "boot_delay=2000"],
                   wait_for_boot=False) as bench:
        result = _completes(bench, sim_end_tip)
        assert bench.monitor.boot_ups() == set(NODES)
        assert result.ended_s - result.started_s > 2.0


def test_every_personality_at_once_completes_table1(tmp_path, sim_end_tip):
    every = ["boot_delay:1=1500", "slow_enable:2=800", "no_rtr", "emcy_cob_id_const",
             "factory_tpdos", "demand_latency=1", f"sync_watchdog:4={SYNC_WATCHDOG_PERIODS}",
             "lost_sdo_answer:4", "slow_sdo:1=20"]
    args = [a for p in every for a in ("--personality", p)]
    with hil_bench(tmp_path, sim_args=args, wait_for_boot=False, edit_config=_latency(2)) as bench:
        _completes(bench, sim_end_tip)


# --------------------------------------------------------------------------- refuses
def test_a_fault_at_power_on_is_refused_naming_node_and_error_code(tmp_path):
    with hil_bench(tmp_path, sim_args=["--personality", "power_on_fault:2=0x3220"]) as bench:
        _refuses(bench, says=("node 2 (q2): in FAULT", "0x603F = 0x3220", "0x1001", "--fault-reset"),
                 touched=True)
        assert 0x0F not in {w for w in _last_controlwords(bench.monitor.frames()).values()}


def test_a_fault_at_power_on_is_reset_with_fault_reset(tmp_path, sim_end_tip):
    with hil_bench(tmp_path, sim_args=["--personality", "power_on_fault:2=0x3220"]) as bench:
        _completes(bench, sim_end_tip, "--fault-reset")


def test_an_enable_slower_than_the_state_timeout_is_refused_with_every_drive_disabled(tmp_path):
    with hil_bench(tmp_path, sim_args=["--personality", "slow_enable:3=4000"]) as bench:
        _refuses(bench, says=("node 3 (q3): still SWITCHED ON", "after controlword 0x0F",
                              "expected OPERATION ENABLED", "drives.state_timeout_s = 2 s"))
        # Nodes 1, 2 and 4 were enabled before node 3 timed out: none is left powered.
        enabled = {f.arbitration_id - 0x180 for f in bench.monitor.frames()
                   if 0x180 < f.arbitration_id <= 0x184 and len(f.data) == 6
                   and power_state(struct.unpack_from("<H", f.data)[0]).name == "OPERATION_ENABLED"}
        assert enabled == {1, 2, 4}


# --------------------------------------------------------------------------- signals during the start
# The signal's KeyboardInterrupt is raised wherever the start-up is; landing inside the
# python-can-remote client's websocket write, it can cut a frame in half and corrupt the
# stream (a datagram interface such as SocketCAN has no such state). Such a run is made
# once more; any other failure counts. A start-up that takes signals only at defined points
# would remove the cause (docs/drives.md, known limits).
_REMOTE_STREAM_CUT = "can_remote"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_during_the_enable_ends_with_every_drive_disabled(tmp_path, sig):
    for attempt in range(2):
        if _signal_during_enable(tmp_path / f"try{attempt}", sig, last=attempt == 1):
            break


def _signal_during_enable(tmp_path, sig, last: bool) -> bool:
    """One run signalled during its enable; False (try again) only for the stream cut above."""
    tmp_path.mkdir()
    with hil_bench(tmp_path, sim_args=["--personality", "slow_enable=1500"]) as bench:
        out = tmp_path / "run"
        cmd = [sys.executable, "-m", "athena_hil.cli.main", "run", "--config", str(bench.config_path),
               "--out", str(out), *TABLE1]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            # Wait until the enable sequence has begun (a controlword 0x07 on the bus), then signal.
            assert bench.monitor.wait_for(lambda frames: any(
                0x200 < f.arbitration_id <= 0x204 and f.data[:1] == b"\x07" for f in frames), 30.0)
            proc.send_signal(sig)
            _, stderr = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        if (not last and proc.returncode != EXIT_INTERRUPTED and _REMOTE_STREAM_CUT in stderr
                and "UnicodeDecodeError" in stderr):
            return False
        assert proc.returncode == EXIT_INTERRUPTED, stderr
        assert "interrupted" in stderr and "Traceback" not in stderr
        _assert_every_drive_disabled(bench)
        return True
