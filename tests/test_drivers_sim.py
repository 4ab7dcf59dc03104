"""The CiA 402 master against the virtual-CAN drive simulator (stepped, deterministic).

Everything runs on python-can's virtual bus with the real canopen SDO/NMT/EMCY
code on both sides; nothing is mocked.
"""

import math
import struct

import can
import canopen
import pytest

from athena_hil.config import load_config
from athena_hil.drivers.base import DriveError, DriveEventKind, SetpointRefused
from athena_hil.drivers.faults import FaultSpec, FaultSpecError, format_fault
from athena_hil.drivers.simsystem import start_simulated_system
from athena_hil.drivers.simulator import DriveSimulator
from athena_hil.drivers.states import PowerState, power_state

CFG = load_config()                       # 100 Hz, feedback every SYNC, heartbeat 0.1 s
Q0 = (50.0, -200.0, 0.9, 0.0)
WINDOW = CFG.drives.following_error_window
CPU = [a.counts_per_unit for a in CFG.drives.axes]
NODES = [a.node_id for a in CFG.drives.axes]


@pytest.fixture
def system(request):
    made = []

    def make(cfg=CFG, faults=(), log_path=None, configure=True, enable=True):
        drives, handle = start_simulated_system(cfg, initial_q=Q0, faults=faults, log_path=log_path)
        made.append(handle)
        if configure:
            drives.configure()
        if configure and enable:
            assert drives.enable(0) == pytest.approx(Q0, abs=1e-5)
        return drives, handle

    yield make
    for h in made:
        h.close()


def ramp(k, v=(20.0, -10.0, 0.2, 0.3), t_s=0.01):
    """A smooth-enough test trajectory: constant joint velocities v (axis units/s) from Q0."""
    return tuple(q + vi * k * t_s for q, vi in zip(Q0, v, strict=True))


def run(drives, ticks, q_of=ramp, start=1):
    events = []
    for k in range(start, start + ticks):
        drives.feedback()
        events += drives.poll_events(k)
        drives.write(k, q_of(k))
    return events


def first(events, kind, node=None):
    hits = [e for e in events if e.kind is kind and (node is None or e.node_id == node)]
    assert hits, f"no {kind} event for node {node}: {events}"
    return hits[0]


# --------------------------------------------------------------------------- start-up
def test_sdo_configuration_reads_back_over_an_independent_client(system):
    drives, handle = system()
    with handle.sdo_client() as client:
        for i, node_id in enumerate(NODES):
            node = client(node_id)

            def r(idx, sub=None, node=node):
                return (node.sdo[idx] if sub is None else node.sdo[idx][sub]).raw

            assert r(0x6060) == 8 and r(0x6061) == 8                # CSP
            assert (r(0x60C2, 1), r(0x60C2, 2)) == (10, -3)         # 10 x 10^-3 s = t_s
            assert r(0x6065) == round(WINDOW[i] * CPU[i])           # window in counts
            assert r(0x1017) == 100                                 # ms
            assert r(0x605A) == 6 and r(0x6085) > 0
            assert r(0x1400, 1) == 0x200 + node_id and r(0x1400, 2) == 1
            assert [r(0x1600, s) for s in (0, 1, 2)] == [2, 0x60400010, 0x607A0020]
            assert r(0x1800, 1) == 0x180 + node_id and r(0x1800, 2) == 1   # every SYNC
            assert [r(0x1A00, s) for s in (0, 1, 2)] == [2, 0x60410010, 0x60640020]
            assert r(0x1401, 1) & 0x80000000 and r(0x1801, 1) & 0x80000000  # not used
            assert power_state(r(0x6041)) is PowerState.OPERATION_ENABLED


def test_can_log_shows_the_whole_sequence(system, tmp_path):
    log = tmp_path / "can.log"
    drives, handle = system(log_path=log)
    sent = [ramp(k) for k in range(1, 21)]
    run(drives, 20)
    handle.close()
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log))]

    def index_of(pred, start=0):
        return next(i for i in range(start, len(frames)) if pred(*frames[i]))

    for node in NODES:
        # SDO write of 0x6060 = 8 (expedited, 1 byte) before NMT start of that node.
        sdo = index_of(lambda c, d, node=node: c == 0x600 + node and d[:4] == b"\x2F\x60\x60\x00"
                       and d[4] == 8)
        start = index_of(lambda c, d, node=node: c == 0 and d == bytes([0x01, node]))
        assert sdo < start
        # Then controlwords 0x06, 0x07, 0x0F in that order in its RPDO1s.
        pos = start
        for cw in (0x06, 0x07, 0x0F):
            pos = index_of(lambda c, d, node=node, cw=cw: c == 0x200 + node
                           and struct.unpack_from("<H", d)[0] == cw, pos)
    # The 20 cycles of write(), then close()'s disable: before each SYNC exactly one RPDO1 per
    # drive, whose target is the setpoint of that tick in counts.
    syncs = [i for i, (c, _) in enumerate(frames) if c == 0x080]

    def cycle_rpdos(k):
        """(node, controlword, target) of the RPDO1s between SYNC k - 1 and SYNC k."""
        window = frames[syncs[k - 1] + 1:syncs[k]]
        return sorted((c - 0x200, *struct.unpack("<Hi", d)) for c, d in window if 0x200 < c < 0x280)

    def expected(q, cw):
        return [(n, cw, round(q[i] * CPU[i])) for i, n in enumerate(NODES)]

    first = next(k for k in range(1, len(syncs)) if cycle_rpdos(k) == expected(sent[0], 0x0F))
    for j, q in enumerate(sent):
        assert cycle_rpdos(first + j) == expected(q, 0x0F)
    assert cycle_rpdos(first + len(sent)) == expected(sent[-1], 0x06)    # shutdown, holding


# --------------------------------------------------------------------------- cyclic
def test_setpoints_followed_within_the_window(system):
    drives, _ = system()
    worst = [0.0] * 4
    for k in range(1, 151):
        fb = drives.feedback()
        assert drives.poll_events(k) == []
        if k > 1:       # the feedback of SYNC k-1 against the target of tick k-1
            for i, f in enumerate(fb):
                assert f.operation_enabled and f.age_ticks == 0
                worst[i] = max(worst[i], abs(f.position - ramp(k - 1)[i]))
        drives.write(k, ramp(k))
    assert all(w < win for w, win in zip(worst, WINDOW, strict=True))
    assert worst[0] > 0      # the motor model lags: the check is not vacuous
    hold = ramp(150)
    for k in range(151, 201):
        drives.write(k, hold)
    assert [f.position for f in drives.feedback()] == pytest.approx(hold, abs=2e-3)


def test_refused_setpoint_sends_nothing(system):
    drives, handle = system()
    run(drives, 3)
    sent, syncs = drives.counters["frames_sent"], handle.simulator.sync_count
    for bad in [(50.0, -200.0, math.nan, 0.0), (150.0, -200.0, 0.9, 0.0)]:
        with pytest.raises(SetpointRefused):
            drives.write(4, bad)
    assert drives.counters["frames_sent"] == sent
    handle.simulator.service(4)
    assert handle.simulator.sync_count == syncs
    refused = drives.poll_events(4)
    assert [(e.kind, e.node_id) for e in refused] == [(DriveEventKind.LIMIT_REFUSED, 3),
                                                      (DriveEventKind.LIMIT_REFUSED, 1)]


def test_stepped_runs_are_identical():
    def one_run():
        drives, handle = start_simulated_system(
            CFG, initial_q=Q0, faults=[FaultSpec("following_error", 30, 2)])
        try:
            drives.configure()
            drives.enable(0)
            trace = []
            for k in range(1, 60):
                trace.append(tuple(f.position for f in drives.feedback()))
                trace.append(tuple((e.kind, e.node_id, e.tick) for e in drives.poll_events(k)))
                drives.write(k, ramp(k))
            return trace
        finally:
            handle.close()

    assert one_run() == one_run()


# --------------------------------------------------------------------------- faults
AT = 20
HB_TICKS = CFG.drives.heartbeat_producer_s / CFG.timing.setpoint_period_s   # 10


@pytest.mark.parametrize("spec,kind,node,bound", [
    # EMCY at once: the same tick or the next.
    (FaultSpec("emcy", AT, 3, 0x5441), DriveEventKind.EMCY, 3, 1),
    (FaultSpec("emcy", AT, 3), DriveEventKind.FAULT, 3, 1),
    # Heartbeat lost within 1.5 x producer time (+ 1 tick: ages are counted at ticks).
    (FaultSpec("heartbeat_stop", AT, 2), DriveEventKind.HEARTBEAT_LOST, 2, 1.5 * HB_TICKS + 1),
    # Stale feedback within 3 feedback periods (+ 1 tick).
    (FaultSpec("tpdo_stop", AT, 4), DriveEventKind.FEEDBACK_STALE, 4, 3 + 1),
    (FaultSpec("tpdo_delay", AT, 1, 5), DriveEventKind.FEEDBACK_STALE, 1, 3 + 1),
    (FaultSpec("bus_silence", AT), DriveEventKind.FEEDBACK_STALE, 1, 3 + 1),
    (FaultSpec("bus_silence", AT), DriveEventKind.HEARTBEAT_LOST, 4, 1.5 * HB_TICKS + 1),
    # The drive's own following error: EMCY 0x8611 and statusword bit 13 -> within the time
    # the ramp needs to run away by one window (20 mm/s vs 1 mm: 5 ticks) + lag + 1.
    (FaultSpec("following_error", AT, 1), DriveEventKind.FOLLOWING_ERROR, 1, 8),
    # Dropped RPDOs: the drive holds its old target; the master sees |target - actual| grow.
    (FaultSpec("rpdo_drop", AT, 1), DriveEventKind.FOLLOWING_ERROR, 1, 8),
    (FaultSpec("position_limit", AT, 3), DriveEventKind.EMCY, 3, 1),
])
def test_injected_fault_detected_within_bound(system, spec, kind, node, bound):
    drives, _ = system(faults=[spec])
    before = run(drives, AT - 1)
    assert before == []
    events = run(drives, 40, start=AT)
    hit = first(events, kind, node)
    assert AT <= hit.tick <= AT + bound, hit
    assert f"node {node}" in hit.detail
    if spec.kind == "emcy":
        assert first(events, DriveEventKind.EMCY, 3).emcy_code == spec.value
    if spec.kind == "following_error":
        assert first(events, DriveEventKind.EMCY, 1).emcy_code == 0x8611
        assert drives.feedback()[0].fault
    if spec.kind == "position_limit":
        assert hit.emcy_code == 0x8612
    # Only the faulted node reports (bus silence: every node).
    assert {e.node_id for e in events} <= ({node} if spec.node_id else set(NODES))


def test_stale_bound_scales_with_feedback_divisor_at_1khz(system):
    cfg = CFG.with_rate(1000.0)           # TPDOs every 2nd SYNC
    drives, _ = system(cfg=cfg, faults=[FaultSpec("tpdo_stop", 200, 2)])
    q = lambda k: ramp(k, t_s=0.001)
    assert run(drives, 199, q) == []
    events = run(drives, 20, q, start=200)
    hit = first(events, DriveEventKind.FEEDBACK_STALE, 2)
    assert 200 + 3 * 2 - 1 <= hit.tick <= 200 + 3 * 2 + 1     # 3 feedback periods of 2 ticks


def test_sdo_refusal_names_node_and_object(system):
    drives, _ = system(faults=[FaultSpec("sdo_refuse", 0, 3, 0x6065)], configure=False)
    with pytest.raises(DriveError, match=r"node 3 \(q3\): SDO write 0x6065 following error window.*"
                                         r"abort 0x08000020"):
        drives.configure()


@pytest.mark.parametrize("spec,problem", [
    (FaultSpec("emcy", 5, 9), r"node 9 is not a simulated drive \(nodes: \[1, 2, 3, 4\]\)"),
    (FaultSpec("foreign_frames", 5, None, CFG.drives.master_node_id),
     r"foreign node 126, expected a node id in 1\.\.127 that is neither a drive"),
    (FaultSpec("foreign_frames", 5, None, 2), "foreign node 2, expected"),
    (FaultSpec("send_error", 5), "send_error acts on the master's CAN adapter"),
])
def test_simulator_refuses_a_fault_it_cannot_inject(spec, problem):
    bus = can.Bus(interface="virtual", channel="refuse-test")
    try:
        sim = DriveSimulator(CFG, bus)     # no master adapter: a bus fault has nothing to act on
        with pytest.raises(FaultSpecError, match=problem) as err:
            sim.inject(spec)
        assert err.value.subject == f"fault {format_fault(spec, CFG.timing.setpoint_period_s)}"
        assert sim.pending_faults == []
    finally:
        bus.shutdown()


def test_enable_refuses_a_faulted_drive_unless_asked_to_reset(system):
    drives, _ = system(faults=[FaultSpec("emcy", 0, 2)], enable=False)
    with pytest.raises(DriveError, match=r"node 2 \(q2\): in FAULT .*expected SWITCH ON DISABLED"):
        drives.enable(0)
    q = drives.enable(0, fault_reset=True)
    assert q == pytest.approx(Q0, abs=1e-5)
    assert all(f.operation_enabled for f in drives.feedback())


# --------------------------------------------------------------------------- stop
def _statuswords_read_back(handle):
    """The statusword of every drive, read by SDO over an independent client: what the drives
    are in, whatever the master saw last."""
    with handle.sdo_client() as client:
        return [client(n).sdo[0x6041].raw for n in NODES]


def test_quick_stop_then_disable(system):
    drives, handle = system()
    run(drives, 30)
    drives.quick_stop()
    # The loop keeps writing (a moving target): the drives ignore it and come to rest.  A
    # synchronous TPDO is sampled at its SYNC, so the quick stop shows from the next one on.
    positions = []
    for k in range(31, 61):
        drives.write(k, ramp(k))
        fb = drives.feedback()
        assert all(power_state(f.statusword) is PowerState.QUICK_STOP_ACTIVE for f in fb), k
        positions.append([f.position for f in fb])
    assert positions[-1] == positions[-2]
    assert positions[-1][0] < ramp(60)[0] - 1.0
    assert all(f.statusword & 0x20 == 0 for f in drives.feedback())   # bit 5: quick stop active
    drives.disable()      # after a quick stop: disable voltage (0x00)
    assert drives.poll_events(61) == []
    assert [power_state(sw) for sw in _statuswords_read_back(handle)] == [PowerState.SWITCH_ON_DISABLED] * 4


def test_disable_from_operation_enabled(system):
    drives, handle = system()
    run(drives, 10)
    drives.disable()      # shutdown (0x06)
    assert drives.poll_events(11) == []
    assert [power_state(sw) for sw in _statuswords_read_back(handle)] == [PowerState.READY_TO_SWITCH_ON] * 4


# --------------------------------------------------------------------------- foreign frames
def test_frames_from_unknown_nodes_change_nothing_and_are_counted(system):
    drives, handle = system()
    run(drives, 5)
    reference = drives.feedback()
    intruder = handle.open_bus()
    foreign = [
        can.Message(arbitration_id=0x185, data=struct.pack("<Hi", 0x0218, 123456), is_extended_id=False),
        can.Message(arbitration_id=0x705, data=b"\x00", is_extended_id=False),
        can.Message(arbitration_id=0x085, data=bytes(8), is_extended_id=False),   # EMCY node 5
        can.Message(arbitration_id=0x185, data=struct.pack("<Hi", 0x0218, 1), is_extended_id=False),
        can.Message(arbitration_id=0x181, data=b"\x18\x02", is_extended_id=False),  # node 1, short
        can.Message(arbitration_id=0x181, data=bytes(6), is_extended_id=True),
    ]
    for m in foreign:
        intruder.send(m)
    fb = drives.feedback()
    assert fb == reference
    events = drives.poll_events(5)
    assert drives.counters["unexpected_frames"] == 6
    assert all(e.kind is DriveEventKind.UNEXPECTED_FRAME for e in events)
    assert len(events) == 4               # one event per CAN id (0x185 twice, 0x181 std + ext)
    # The cycle goes on unchanged.
    assert run(drives, 5, start=6) == []


def test_velocity_feedforward_and_feedback_pdos(system, tmp_path):
    import dataclasses
    cfg = dataclasses.replace(CFG, drives=dataclasses.replace(
        CFG.drives, velocity_feedforward=True, velocity_feedback=True))
    log = tmp_path / "can.asc"
    drives, handle = system(cfg=cfg, log_path=log)
    v = (20.0, -10.0, 0.2, 0.3)
    worst = 0.0
    for k in range(1, 80):
        fb = drives.feedback()
        assert drives.poll_events(k) == []
        if k > 10:      # after the start from rest (a velocity step, acceleration-limited)
            # The feedback of SYNC k - 1 is sampled at that SYNC: it shows the target of SYNC
            # k - 2, the one the drive has moved to since (the standard's one SYNC of latency).
            worst = max(worst, abs(fb[0].position - ramp(k - 2)[0]))
        drives.write(k, ramp(k), v)
    assert [f.velocity for f in drives.feedback()] == pytest.approx(v, rel=1e-3)
    # With the feed-forward the steady lag of the ramp (v / (2 pi 30 Hz) = 0.11 mm without) vanishes.
    assert worst < 0.01
    handle.close()
    frames = [m for m in can.LogReader(str(log))]
    rpdo2 = [m for m in frames if m.arbitration_id == 0x301]
    assert struct.unpack("<i", bytes(rpdo2[-2].data))[0] == round(v[0] * CPU[0])


def test_simulated_drive_refuses_what_it_cannot_do(system):
    drives, handle = system()
    with handle.sdo_client() as client:
        node = client(1)
        with pytest.raises(canopen.SdoAbortedError) as mode:
            node.sdo[0x6060].raw = 1                       # profile position: not offered
        # A mapping entry by the CiA 301 procedure: TPDO1 invalid, its count 0, then the entry.
        node.sdo[0x1800][1].raw = 0x80000181
        node.sdo[0x1A00][0].raw = 0
        with pytest.raises(canopen.SdoAbortedError) as missing:
            node.sdo[0x1A00][1].raw = 0x60770010           # torque actual: no such object here
        with pytest.raises(canopen.SdoAbortedError) as not_mappable:
            node.sdo[0x1A00][1].raw = 0x60650020           # following error window: PDOMapping=0
    assert mode.value.code == 0x06090030
    assert missing.value.code == 0x06020000 and not_mappable.value.code == 0x06040041
