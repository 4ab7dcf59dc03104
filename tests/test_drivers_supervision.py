"""The drives supervise the master: its heartbeat, their consumer (0x1016), their reaction
(0x6007 = quick stop) and their software position limits (0x607D).

Everything runs on python-can's virtual bus with the real canopen SDO/NMT/EMCY code on
both sides.  The one stand-in is ``DropHeartbeats``, a fault injector between the master
and its bus (like ``MasterBusFaults``) that loses the master's heartbeat frames.
"""

from __future__ import annotations

import dataclasses
import struct
import time
import uuid

import can
import pytest

from athena_hil.config import DEFAULT_CONFIG_PATH, ConfigError, load_config, load_yaml_file, parse_config
from athena_hil.drivers.base import DriveEventKind
from athena_hil.drivers.master import CiA402Drives
from athena_hil.drivers.simsystem import start_simulated_system
from athena_hil.drivers.simulator import DriveSimulator
from athena_hil.drivers.states import PowerState, power_state

CFG = load_config()
T_S = CFG.timing.setpoint_period_s
MASTER = CFG.drives.master_node_id
TIMEOUT_S = CFG.drives.master_heartbeat_timeout_s
NODES = [a.node_id for a in CFG.drives.axes]
Q0 = (50.0, -200.0, 0.9, 0.0)
SW_INTERNAL_LIMIT = 1 << 11
EMCY_HEARTBEAT = 0x8130

# q2 mounted the other way round, with an offset: 0x607D min and max swap.
_axes = list(CFG.drives.axes)
_axes[1] = dataclasses.replace(_axes[1], sign=-1, offset_counts=5000)
CFG_SIGN = dataclasses.replace(CFG, drives=dataclasses.replace(CFG.drives, axes=tuple(_axes)))


def expected_limits(cfg, i: int) -> tuple[int, int]:
    """0x607D by hand: both joint limits to counts, the smaller one is the minimum."""
    a = cfg.drives.axes[i]
    lo, hi = cfg.limits.joints.position[i]
    ends = [round(a.sign * q * a.counts_per_unit) + a.offset_counts for q in (lo, hi)]
    return min(ends), max(ends)


class DropHeartbeats(can.BusABC):
    """Fault injector on the master's side: while ``drop`` is set, the master's heartbeat
    frames are lost (its SYNCs and RPDOs still go).  Counts the heartbeats it forwarded."""

    def __init__(self, inner: can.BusABC, cob_id: int):
        super().__init__(channel="virtual")
        self.inner, self.cob_id = inner, cob_id
        self.drop = False
        self.forwarded = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == self.cob_id:
            if self.drop:
                return
            self.forwarded += 1
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


@pytest.fixture
def stepped_system():
    """(drives, simulator, master bus wrapper, channel), stepped, configured and enabled."""
    made = []

    def make(cfg=CFG, initial_q=Q0):
        channel = f"athena-sup-{uuid.uuid4().hex[:12]}"
        sim_bus = can.Bus(interface="virtual", channel=channel)
        master_bus = DropHeartbeats(can.Bus(interface="virtual", channel=channel),
                                    0x700 + cfg.drives.master_node_id)
        sim = DriveSimulator(cfg, sim_bus, initial_q=initial_q)
        drives = CiA402Drives(cfg, master_bus, peer=sim)
        made.append((drives, sim_bus))
        sim.boot()
        drives.configure()
        drives.enable(0)
        return drives, sim, master_bus, channel

    yield make
    for drives, sim_bus in made:
        drives.close()
        drives.bus.shutdown()
        sim_bus.shutdown()


def ramp(k, v=(20.0, -10.0, 0.2, 0.3)):
    return tuple(q + vi * k * T_S for q, vi in zip(Q0, v, strict=True))


# --------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("cfg", [CFG, CFG_SIGN], ids=["default", "q2_sign_minus_1"])
def test_supervision_objects_read_back_over_an_independent_client(cfg):
    drives, handle = start_simulated_system(cfg, initial_q=Q0)
    try:
        drives.configure()
        with handle.sdo_client() as client:
            for i, node_id in enumerate(NODES):
                node = client(node_id)
                consumer = node.sdo[0x1016][1].raw
                assert consumer >> 16 == MASTER                          # producer node
                assert consumer & 0xFFFF == round(TIMEOUT_S * 1000)      # ms
                assert node.sdo[0x6007].raw == 3                         # quick stop
                limits = (node.sdo[0x607D][1].raw, node.sdo[0x607D][2].raw)
                assert limits == expected_limits(cfg, i)
                assert limits[0] < limits[1]
    finally:
        handle.close()
    if cfg is CFG_SIGN:
        lo, hi = cfg.limits.joints.position[1]
        # q2's maximum (in mm) is the drive's minimum (in counts).
        assert expected_limits(cfg, 1) == (round(-hi * 1000) + 5000, round(-lo * 1000) + 5000)


def _raw_drives():
    return load_yaml_file(DEFAULT_CONFIG_PATH)


@pytest.mark.parametrize("key,value,says", [
    ("master_node_id", 3, "not used by the axes"),
    ("master_node_id", 128, "1..127"),
    ("master_heartbeat_timeout_s", 0.1, "more than drives.heartbeat_producer_s"),
    ("master_heartbeat_timeout_s", 0.3005, "whole number of ms"),
])
def test_bad_supervision_keys_are_refused_naming_the_key(key, value, says):
    data = _raw_drives()
    data["drives"][key] = value
    with pytest.raises(ConfigError, match=f"drives.{key}.*{says}"):
        parse_config(data, "test.yaml")


def test_the_timeout_defaults_to_three_producer_periods():
    data = _raw_drives()
    del data["drives"]["master_heartbeat_timeout_s"]
    data["drives"]["heartbeat_producer_s"] = 0.05
    assert parse_config(data, "t.yaml").drives.master_heartbeat_timeout_s == pytest.approx(0.15)


# --------------------------------------------------------------------------- the heartbeat
@pytest.mark.parametrize("producer_s", [0.1, 0.05])
def test_master_heartbeat_in_the_can_log_at_its_period(tmp_path, producer_s):
    cfg = dataclasses.replace(CFG, drives=dataclasses.replace(CFG.drives,
                                                              heartbeat_producer_s=producer_s))
    every = round(producer_s / T_S)
    log = tmp_path / "can.log"
    drives, handle = start_simulated_system(cfg, initial_q=Q0, log_path=log)
    try:
        drives.configure()
        drives.enable(0)
        enable_syncs = drives.counters["sync_sent"]
        for k in range(1, 46):
            drives.feedback()
            assert drives.poll_events(k) == []          # the drives stay enabled throughout
            drives.write(k, ramp(k))
    finally:
        handle.close()                                  # + the cycle of the disable
    sent = drives.counters["heartbeats_sent"]
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log))]
    beats = [i for i, (c, _) in enumerate(frames) if c == 0x700 + MASTER]
    assert all(frames[i][1] == b"\x05" for i in beats)            # NMT OPERATIONAL
    assert len(beats) == sent
    syncs_before = [sum(1 for c, _ in frames[:i] if c == 0x080) for i in beats]
    # Enable's first cycle carries one, then every `every` SYNCs, one cadence from the first
    # enable SYNC through the 45 writes to close()'s disable.
    total_syncs = sum(1 for c, _ in frames if c == 0x080)
    assert total_syncs > enable_syncs + 45
    assert syncs_before == list(range(0, total_syncs, every))


# --------------------------------------------------------------------------- the drives' reaction
def test_a_dead_master_is_quick_stopped_by_every_drive_in_real_time():
    drives, handle = start_simulated_system(CFG, initial_q=Q0, stepped=False)
    listener = handle.open_bus()
    try:
        drives.configure()
        drives.enable(0)
        for k in range(1, 21):              # moving: 20 mm/s on q1
            drives.feedback()
            drives.poll_events(k)
            drives.write(k, ramp(k))
            time.sleep(T_S)
        died = time.monotonic()
        # The master is dead from here on: not one more frame, and nobody reads its bus.
        sim = handle.simulator
        deadline = died + TIMEOUT_S + 1.0
        while time.monotonic() < deadline:
            with sim._lock:
                states = [d.state for d in sim.drives]
                at_rest = all(d.velocity == 0.0 for d in sim.drives)
            if all(s is PowerState.QUICK_STOP_ACTIVE for s in states) and at_rest:
                break
            time.sleep(0.02)
        assert states == [PowerState.QUICK_STOP_ACTIVE] * 4
        assert at_rest
        emcy = set()
        while (msg := listener.recv(0)) is not None:
            if 0x080 < msg.arbitration_id < 0x100 and msg.data[:2] == struct.pack("<H", EMCY_HEARTBEAT):
                emcy.add(msg.arbitration_id - 0x080)
        assert emcy == set(NODES)
    finally:
        handle.close()


def test_lost_heartbeat_with_syncs_going_on_quick_stops_by_sync_count(stepped_system):
    drives, sim, bus, _ = stepped_system()
    limit = round(TIMEOUT_S / T_S)                    # 30 SYNCs, each one period
    every = drives.heartbeat_every
    # One beat every `every` SYNCs from enable's first: the last one of enable, in loop ticks
    # (write k is SYNC number enable_syncs + k - 1).
    enable_syncs = drives.counters["sync_sent"]
    last_beat_k = (enable_syncs - 1) // every * every - enable_syncs + 1
    events, positions = [], []
    for k in range(1, 120):
        before = bus.forwarded
        bus.drop = k >= 15
        drives.feedback()
        events += drives.poll_events(k)
        drives.write(k, ramp(k))                      # 0x0F and moving targets, throughout
        if bus.forwarded > before:
            last_beat_k = k
        silent = k - last_beat_k
        states = [d.state for d in sim.drives]
        if silent <= limit:
            assert states == [PowerState.OPERATION_ENABLED] * 4, (k, silent)
        else:
            # One SYNC past the consumer time, and for good (the 0x0F does not re-enable).
            assert states == [PowerState.QUICK_STOP_ACTIVE] * 4, (k, silent)
            positions.append([d.position for d in sim.drives])
    assert 15 - every <= last_beat_k < 15
    emcy = [e for e in events if e.kind is DriveEventKind.EMCY and e.emcy_code == EMCY_HEARTBEAT]
    assert sorted(e.node_id for e in emcy) == NODES
    assert any(e.kind is DriveEventKind.STATE_ERROR for e in events)   # the master sees it too
    # Braked on 0x6085 and at rest although the targets kept moving.
    assert all(d.velocity == 0.0 for d in sim.drives)
    assert positions[-1] == positions[-20]


def test_after_the_reaction_disable_and_enable_recover_once_the_heartbeat_is_back(stepped_system):
    drives, sim, bus, _ = stepped_system()
    bus.drop = True
    for k in range(1, 40):
        drives.write(k, Q0)
    assert [d.state for d in sim.drives] == [PowerState.QUICK_STOP_ACTIVE] * 4
    bus.drop = False
    drives.disable()                                  # 0x00 after 0x0F: disable voltage
    q = drives.enable(40)
    assert [d.state for d in sim.drives] == [PowerState.OPERATION_ENABLED] * 4
    for k in range(41, 41 + 2 * round(TIMEOUT_S / T_S)):
        drives.write(k, q)
    assert [d.state for d in sim.drives] == [PowerState.OPERATION_ENABLED] * 4


# --------------------------------------------------------------------------- 0x607D in the drive
def _crafted(bus, node, target, cycles, sim, k0):
    """``cycles`` SYNCs, each after an RPDO1 (enable operation, ``target``) from another
    participant: the master itself refuses such setpoints."""
    for j in range(cycles):
        bus.send(can.Message(arbitration_id=0x200 + node, data=struct.pack("<Hi", 0x0F, target),
                             is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        sim.service(k0 + j)


@pytest.mark.parametrize("i", [0, 1], ids=["q1", "q2_sign_minus_1"])
def test_a_target_beyond_0x607D_is_limited_by_the_drive(stepped_system, i):
    a = CFG_SIGN.drives.axes[i]
    _, q_hi = CFG_SIGN.limits.joints.position[i]
    near = list(Q0)
    near[i] = q_hi - 0.2                             # 0.2 mm inside: the step fits the window
    drives, sim, _, channel = stepped_system(CFG_SIGN, initial_q=near)
    other = can.Bus(interface="virtual", channel=channel)
    try:
        d = sim.drives[i]
        lo, hi = expected_limits(CFG_SIGN, i)
        beyond = round(a.sign * (q_hi + 5.0) * a.counts_per_unit) + a.offset_counts
        edge = hi if a.sign > 0 else lo               # where the joint maximum is, in counts
        assert not lo <= beyond <= hi
        # 20 cycles: less than the consumer time, as the master sends no heartbeat meanwhile.
        _crafted(other, a.node_id, beyond, 20, sim, 1)
        assert d.state is PowerState.OPERATION_ENABLED             # limited, not faulted
        assert d.statusword() & SW_INTERNAL_LIMIT
        assert d.target == edge
        assert d.position == pytest.approx(edge, abs=1.0)         # it went to the limit, no further
        assert lo - 1e-6 <= d.position <= hi + 1e-6
        inside = edge - a.sign * 100
        _crafted(other, a.node_id, inside, 1, sim, 21)
        assert not d.statusword() & SW_INTERNAL_LIMIT and d.target == inside
    finally:
        other.shutdown()


def test_a_drive_standing_beyond_0x607D_is_held_not_pulled_to_the_limit(stepped_system):
    lo, hi = CFG.limits.joints.position[0]
    outside = hi + 0.01 * (hi - lo)                  # inside the 2 % hardware margin
    start = round(outside * CFG.drives.axes[0].counts_per_unit)
    drives, sim, _, _ = stepped_system(initial_q=(outside,) + Q0[1:])
    d = sim.drives[0]
    # Enabling holds the measured position, beyond the limit: held there, bit 11 set.
    assert d.state is PowerState.OPERATION_ENABLED and d.statusword() & SW_INTERNAL_LIMIT
    assert d.position == pytest.approx(start, abs=0.5)
    for k in range(1, 30):
        drives.write(k, (hi,) + Q0[1:])              # the master sends the limit itself
    assert power_state(d.statusword()) is PowerState.OPERATION_ENABLED
    assert not d.statusword() & SW_INTERNAL_LIMIT    # commanded inward: it follows
    assert d.position == pytest.approx(hi * CFG.drives.axes[0].counts_per_unit, abs=2.0)
