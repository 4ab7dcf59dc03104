"""The master and the simulator in real time: in-process on the virtual bus (receive
thread), and as separate endpoints on SocketCAN vcan0 where the kernel has it."""

import threading
import time

import can
import pytest

from athena_hil.config import load_config
from athena_hil.drivers.base import DriveEventKind
from athena_hil.drivers.faults import FaultSpec
from athena_hil.drivers.master import CiA402Drives
from athena_hil.drivers.simsystem import start_simulated_system
from athena_hil.drivers.simulator import DriveSimulator
from athena_hil.drivers.states import PowerState, power_state

CFG = load_config()
Q0 = (50.0, -200.0, 0.9, 0.0)
T_S = CFG.timing.setpoint_period_s


def _paced_run(drives, ticks, start=1):
    """The loop's part in real time: one cycle per t_s on absolute deadlines."""
    events = []
    t0 = time.monotonic()
    for k in range(start, start + ticks):
        time.sleep(max(0.0, t0 + (k - start) * T_S - time.monotonic()))
        drives.feedback()
        events += drives.poll_events(k)
        drives.write(k, tuple(q + 0.01 * k for q in Q0[:2]) + Q0[2:])
    return events


def test_in_process_real_time_simulator_thread():
    drives, handle = start_simulated_system(CFG, initial_q=Q0, stepped=False,
                                            faults=[FaultSpec("emcy", 30, 4)])
    try:
        drives.configure()
        assert drives.enable(0) == pytest.approx(Q0, abs=1e-5)
        events = _paced_run(drives, 40)
        emcy = [e for e in events if e.kind is DriveEventKind.EMCY]
        # The fault tick is taken from the master's SYNC tick, so it lands on tick 30;
        # the master sees it at its next poll (thread scheduling may add a tick).
        assert [e.node_id for e in emcy] == [4] and 30 <= emcy[0].tick <= 32
        fb = drives.feedback()
        assert fb[3].fault and all(f.operation_enabled for f in fb[:3])
    finally:
        handle.close()


def _vcan0_reason():
    try:
        bus = can.Bus(interface="socketcan", channel="vcan0")
    except (OSError, can.CanError, ImportError, ValueError) as exc:
        return f"SocketCAN vcan0 cannot be opened here ({exc}); see docs/drives.md for the set-up"
    bus.shutdown()
    return None


VCAN0_MISSING = _vcan0_reason()


@pytest.mark.skipif(VCAN0_MISSING is not None, reason=VCAN0_MISSING or "")
def test_socketcan_vcan0_master_and_simulator():
    cfg = CFG
    sim_bus = can.Bus(interface="socketcan", channel="vcan0")
    sim = DriveSimulator(cfg, sim_bus, initial_q=Q0)
    stop = threading.Event()
    sim.boot()
    thread = threading.Thread(target=sim.serve_forever, args=(stop,), daemon=True)
    thread.start()
    drives = CiA402Drives(cfg, can.Bus(interface="socketcan", channel="vcan0"), own_bus=True)
    try:
        drives.configure()
        assert drives.enable(0) == pytest.approx(Q0, abs=1e-5)
        assert _paced_run(drives, 30) == []
        assert all(power_state(f.statusword) is PowerState.OPERATION_ENABLED
                   for f in drives.feedback())
    finally:
        drives.close()
        stop.set()
        thread.join()
        sim_bus.shutdown()


def _await_boot_up(bus, node_ids, timeout_s=10.0):
    """Wait for the boot-up message (0x700 + node, 0x00) of every node: the simulator in the
    other thread is then on the bus, so the master's first SDO request is not sent into the void."""
    waiting, deadline = set(node_ids), time.monotonic() + timeout_s
    while waiting and time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id - 0x700 in waiting and bytes(msg.data) == b"\x00":
            waiting.discard(msg.arbitration_id - 0x700)
    assert not waiting, f"no boot-up from nodes {sorted(waiting)} within {timeout_s} s"


def test_sim_drives_command_serves_a_master(capsys):
    from athena_hil.cli.main import main

    channel = f"sim-drives-test-{time.monotonic_ns()}"
    master_bus = can.Bus(interface="virtual", channel=channel)    # before the simulator boots
    rc = []
    thread = threading.Thread(target=lambda: rc.append(main(
        ["sim-drives", "--interface", "virtual", "--channel", channel, "--duration-s", "1.5",
         "--initial-q", *map(str, Q0), "--fault", "tpdo_stop@0.2:2"])))
    thread.start()
    drives = CiA402Drives(CFG, master_bus, own_bus=True)
    try:
        _await_boot_up(master_bus, [a.node_id for a in CFG.drives.axes])
        drives.configure()
        assert drives.enable(0) == pytest.approx(Q0, abs=1e-5)
        events = _paced_run(drives, 40)
        # Fault ticks count the simulator's SYNCs (enable sent some): it stops within the run.
        assert [e.node_id for e in events if e.kind is DriveEventKind.FEEDBACK_STALE] == [2]
    finally:
        drives.close()
        thread.join()
    assert rc == [0]
    assert "SYNCs served" in capsys.readouterr().err


def test_sim_drives_command_refuses_bad_fault(capsys):
    from athena_hil.cli.main import main

    assert main(["sim-drives", "--interface", "virtual", "--fault", "emcy@1:9"]) == 2
    assert "node 9 is not a configured drive" in capsys.readouterr().err
