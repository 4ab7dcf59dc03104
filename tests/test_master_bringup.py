"""The CiA 402 master brings drives up and down safely: boot, SDO retries, read before write,
the PDO mapping procedure, unused PDOs, identity, FAULT at start, per-transition timeouts,
the confirmed disable, SYNC without gaps, the clean exit, the following check with the
drives' demand latency, statusword bits 9 and 12.

Everything runs on python-can's virtual bus with the real canopen SDO/NMT/EMCY code on both
sides and the simulated drives (stepped unless a test is about time).  What the simulator
does not model is injected by :class:`LinkFaults`, a stand-in for the cable and the drives'
CAN controllers between the master and its bus (like ``MasterBusFaults``): it loses or
refuses chosen frames and rewrites chosen words, and records what the master sent.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import itertools
import struct
import threading
import time
import uuid
from typing import Callable, Iterator

import can
import canopen
import pytest

from athena_hil.config import DriveIdentity, load_config
from athena_hil.drivers.base import DriveError, DriveEventKind
from athena_hil.drivers.constants import EDS_PATH
from athena_hil.drivers.faults import FaultSpec, PersonalitySpec
from athena_hil.drivers.master import DISABLED_STATES, CiA402Drives
from athena_hil.drivers.monitor import DriveMonitor
from athena_hil.drivers.simsystem import start_simulated_system
from athena_hil.drivers.simulator import DriveSimulator
from athena_hil.drivers.states import PowerState, power_state
from athena_hil.drivers.units import axis_scales

CFG = load_config()
T_S = CFG.timing.setpoint_period_s
Q0 = (50.0, -200.0, 0.9, 0.0)
NODES = [a.node_id for a in CFG.drives.axes]
EMCY_HEARTBEAT = 0x8130


def with_drives(cfg=CFG, **changes):
    return dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, **changes))


# --------------------------------------------------------------------------- the injector
class LinkFaults(can.BusABC):
    """Between the master and its virtual bus: loses or refuses chosen frames, rewrites
    chosen words, and records the master's frames (``sent``: (time.monotonic, id, data))."""

    def __init__(self, inner: can.BusABC):
        super().__init__(channel="virtual")
        self.inner = inner
        self.sent: list[tuple[float, int, bytes]] = []
        self.drives_off = False                 # every frame from the drives is lost
        self.silent_nodes: set[int] = set()     # every frame from these drives is lost
        self.refuse_sends = 0                   # the next N sends raise CanOperationError
        self.drop_rpdo_of: set[int] = set()     # nodes whose RPDO1 is lost on the way
        # node -> the word its RPDO1 carries instead, or None: that RPDO1 is lost
        self.controlword_rewrite: dict[int, Callable[[int], int | None]] = {}
        self.statusword_rewrite: dict[int, Callable[[int], int]] = {}    # node -> new word
        # (node, index, subindex) -> [abort code, how many more]: SDO downloads refused
        self.refuse_download: dict[tuple[int, int, int], list[int]] = {}
        self._injected: collections.deque[can.Message] = collections.deque()

    # the master's side
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.refuse_sends:
            self.refuse_sends -= 1
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available")
        cob, data = msg.arbitration_id, bytes(msg.data)
        self.sent.append((time.monotonic(), cob, data))
        node = cob - 0x200
        if 0x200 < cob <= 0x27F:
            if node in self.drop_rpdo_of:
                return
            if node in self.controlword_rewrite:
                cw, target = struct.unpack("<Hi", data)
                cw = self.controlword_rewrite[node](cw)
                if cw is None:
                    return
                msg = can.Message(arbitration_id=cob, is_extended_id=False,
                                  data=struct.pack("<Hi", cw, target))
        if 0x600 < cob <= 0x67F and self._refused(cob - 0x600, data):
            return
        self.inner.send(msg, timeout)

    def _refused(self, node: int, data: bytes) -> bool:
        if data[0] & 0xE0 != 0x20:                     # not an initiate download
            return False
        index, sub = struct.unpack_from("<HB", data, 1)
        rule = self.refuse_download.get((node, index, sub))
        if rule is None or rule[1] == 0:
            return False
        rule[1] -= 1
        self._injected.append(can.Message(arbitration_id=0x580 + node, is_extended_id=False,
                                          data=struct.pack("<BHBI", 0x80, index, sub, rule[0])))
        return True

    # the drives' side
    def _recv_internal(self, timeout: float | None):
        if self._injected:
            return self._injected.popleft(), False
        msg = self.inner.recv(timeout)
        if msg is None or msg.is_error_frame:
            return msg, False
        if self.drives_off or (msg.arbitration_id & 0x7F) in self.silent_nodes:
            return None, False
        node = msg.arbitration_id - 0x180
        if 0 < node <= 0x7F and node in self.statusword_rewrite and msg.dlc == 6:
            sw, pos = struct.unpack("<Hi", msg.data)
            msg.data = bytearray(struct.pack("<Hi", self.statusword_rewrite[node](sw), pos))
        return msg, False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()

    def downloads(self, after: float = float("-inf")) -> list[tuple[int, int, int]]:
        """(node, index, subindex) of every SDO download the master started after ``after``."""
        return [(cob - 0x600, *struct.unpack_from("<HB", data, 1)) for t, cob, data in self.sent
                if 0x600 < cob <= 0x67F and data[0] & 0xE0 == 0x20 and t > after]

    def requests(self, node: int) -> list[tuple[str, int, int]]:
        """("read" or "write", index, subindex) of every SDO transfer the master started."""
        kinds = {0x20: "write", 0x40: "read"}
        return [(kinds[data[0] & 0xE0], *struct.unpack_from("<HB", data, 1))
                for _, cob, data in self.sent if cob == 0x600 + node and data[0] & 0xE0 in kinds]

    def controlwords(self, node: int) -> list[int]:
        return [struct.unpack_from("<H", data)[0] for _, cob, data in self.sent if cob == 0x200 + node]


@dataclasses.dataclass
class System:
    drives: CiA402Drives
    sim: DriveSimulator
    link: LinkFaults
    channel: str

    @contextlib.contextmanager
    def client(self) -> Iterator[Callable[[int], canopen.RemoteNode]]:
        """An independent SDO client on the channel (the simulator serves meanwhile)."""
        net = canopen.Network(can.Bus(interface="virtual", channel=self.channel))
        notifier = can.Notifier(net.bus, net.listeners, timeout=0.01)
        try:
            with self.sim.serve_in_background():
                yield lambda node_id: net.add_node(node_id, str(EDS_PATH))
        finally:
            notifier.stop(1.0)
            net.bus.shutdown()

    def states(self) -> list[PowerState]:
        return [d.state for d in self.sim.drives]


@pytest.fixture
def system():
    made = []

    def make(cfg=CFG, faults=(), personalities=(), boot=True, initial_q=Q0):
        channel = f"athena-bringup-{uuid.uuid4().hex[:12]}"
        sim_bus = can.Bus(interface="virtual", channel=channel)
        sim = DriveSimulator(cfg, sim_bus, faults=faults, personalities=personalities,
                             initial_q=initial_q)
        link = LinkFaults(can.Bus(interface="virtual", channel=channel))
        drives = CiA402Drives(cfg, link, peer=sim)
        made.append((drives, sim_bus))
        if boot:
            sim.boot()
        return System(drives, sim, link, channel)

    yield make
    for drives, sim_bus in made:
        drives.close()
        drives.bus.shutdown()
        sim_bus.shutdown()


def run(drives, ticks, start=1, q=Q0):
    events = []
    for k in range(start, start + ticks):
        drives.feedback()
        events += drives.poll_events(k)
        drives.write(k, q)
    return events


def assert_all_disabled(s: System, report, by_pdo: bool = True):
    """The report says every drive is disabled, the simulated drives are, and (``by_pdo``)
    the master's latest feedback shows it."""
    assert report is not None and report.all_confirmed, report
    assert all(state in DISABLED_STATES for state in s.states()), s.states()
    if by_pdo:
        assert all(power_state(f.statusword) in DISABLED_STATES for f in s.drives.feedback())


# --------------------------------------------------------------------------- boot
def test_drives_that_boot_after_the_master_started_are_waited_for(system):
    s = system(boot=False)
    s.link.drives_off = True                         # not powered yet: not a frame from them

    def power_on():
        s.link.drives_off = False
        s.sim.boot()                                 # boot-up of every node now

    timer = threading.Timer(1.0, power_on)
    started = time.monotonic()
    timer.start()
    try:
        s.drives.configure()
    finally:
        timer.cancel()
    assert time.monotonic() - started >= 1.0
    assert s.drives.enable(0) == pytest.approx(Q0, abs=1e-5)


def test_drives_up_before_the_master_answer_its_sdo_read_instead_of_a_boot_up(system):
    s = system()
    s.link.recv(0.05)                                 # the boot-up messages are gone
    while s.link.recv(0) is not None:
        pass
    s.drives.configure()
    assert not any(e.is_set() for e in s.drives._booted)
    assert s.drives.enable(0) == pytest.approx(Q0, abs=1e-5)


def test_drives_that_never_boot_are_named_after_the_boot_timeout(system):
    s = system(cfg=with_drives(CFG, boot_timeout_s=0.3, sdo_timeout_s=0.05), boot=False)
    s.link.drives_off = True
    started = time.monotonic()
    with pytest.raises(DriveError) as err:
        s.drives.configure()
    assert 0.3 <= time.monotonic() - started < 2.0
    text = str(err.value)
    assert text.startswith("node 1 (q1), node 2 (q2), node 3 (q3), node 4 (q4): no boot-up message")
    assert "no SDO answer" in text and "drives.boot_timeout_s = 0.3 s" in text and "\n" not in text


def test_a_node_left_stopped_is_brought_to_pre_operational_first(system):
    s = system()
    s.drives.configure()
    s.drives.close()                                   # NMT stop: STOPPED answers no SDO
    again = CiA402Drives(CFG, can.Bus(interface="virtual", channel=s.channel), peer=s.sim)
    try:
        again.configure()
        assert again.enable(0) == pytest.approx(Q0, abs=1e-5)
    finally:
        again.close()
        again.bus.shutdown()


# --------------------------------------------------------------------------- SDO and the configuration
def test_a_lost_sdo_answer_is_retried_and_the_mapping_is_complete(system):
    s = system(personalities=[PersonalitySpec("lost_sdo_answer", 2, 0x1A00)])
    s.drives.configure()
    assert s.drives.counters["sdo_no_answer"] == 1
    with s.client() as client:
        node = client(2)
        assert [node.sdo[0x1A00][k].raw for k in (0, 1, 2)] == [2, 0x60410010, 0x60640020]
        assert node.sdo[0x1800][1].raw == 0x182
    assert s.drives.enable(0) == pytest.approx(Q0, abs=1e-5)


def test_without_retries_a_lost_answer_refuses_the_start_and_leaves_the_pdo_invalid(system):
    s = system(cfg=with_drives(CFG, sdo_retries=0, sdo_timeout_s=0.05),
               personalities=[PersonalitySpec("lost_sdo_answer", 2, 0x1A00)])
    with pytest.raises(DriveError, match=r"node 2 \(q2\): mapping TPDO1 \(0x1800\) failed 1 time"
                                         r".*no SDO answer within 0.05 s.*left invalid"):
        s.drives.configure()
    with s.client() as client:
        assert client(2).sdo[0x1800][1].raw & 0x80000000      # invalid, never half mapped


def _unmap_tpdo1(s: System, node: int) -> None:
    """TPDO1 of ``node`` invalid and mapped otherwise (velocity actual second), so the plan
    has to map it again."""
    with s.client() as client:
        d = client(node)
        d.sdo[0x1800][1].raw = 0x80000180 + node
        d.sdo[0x1A00][0].raw = 0
        d.sdo[0x1A00][2].raw = 0x606C0020


def test_a_mapping_step_refused_once_restarts_the_procedure_from_invalidation(system):
    s = system()
    _unmap_tpdo1(s, 3)
    s.link.refuse_download[(3, 0x1A00, 2)] = [0x08000022, 1]   # device state, once
    s.drives.configure()
    steps = [r for r in s.link.requests(3) if r[1] in (0x1800, 0x1A00)]
    refused = steps.index(("write", 0x1A00, 2))
    # After the refusal the procedure starts again from invalidation: the COB-ID is read first
    # (still invalid from the first attempt, so not written again), the count (0) likewise,
    # then the entry is written again, the count, and the COB-ID is validated last.
    again = steps[refused + 1:]
    assert again[0] == ("read", 0x1800, 1)
    writes = [r for r in again if r[0] == "write"]
    assert writes[0] == ("write", 0x1A00, 2) and writes[-1] == ("write", 0x1800, 1)
    assert ("write", 0x1A00, 0) in writes
    assert s.drives.configure_counts[2].pdo_restarts == 1
    with s.client() as client:
        assert [client(3).sdo[0x1A00][k].raw for k in (0, 1, 2)] == [2, 0x60410010, 0x60640020]


def test_a_mapping_that_never_completes_is_left_invalid(system):
    s = system(cfg=with_drives(CFG, sdo_retries=1))
    _unmap_tpdo1(s, 3)
    s.link.refuse_download[(3, 0x1A00, 2)] = [0x08000022, 100]
    with pytest.raises(DriveError, match=r"node 3 \(q3\): mapping TPDO1 \(0x1800\) failed 2 time"
                                         r".*abort 0x08000022 .*the TPDO1 is left invalid"):
        s.drives.configure()
    with s.client() as client:
        assert client(3).sdo[0x1800][1].raw & 0x80000000


def test_read_before_write_a_second_configuration_writes_nothing(system):
    s = system()
    s.drives.configure()
    assert s.link.downloads()                      # the drives' defaults differ somewhere
    mark = time.monotonic()
    s.drives.configure()
    assert s.link.downloads(after=mark) == []
    assert s.drives.configure_counts[0].written == 0 and s.drives.configure_counts[0].kept > 0


def test_a_read_only_0x1014_holding_the_wanted_value_is_no_error(system):
    s = system(personalities=[PersonalitySpec("emcy_cob_id_const")])
    s.drives.configure()
    assert not [d for d in s.link.downloads() if d[1] == 0x1014]
    assert s.drives.enable(0) == pytest.approx(Q0, abs=1e-5)


def test_a_refused_write_of_a_value_that_differs_is_an_error_naming_it(system):
    s = system()
    with s.client() as client:
        client(2).sdo[0x1014].raw = 0x80000082        # EMCY invalid: not what the plan wants
    s.link.refuse_download[(2, 0x1014, 0)] = [0x06010002, 100]
    with pytest.raises(DriveError, match=r"node 2 \(q2\): SDO write 0x1014 COB-ID EMCY = 0x82 refused"
                                         r" by the drive: abort 0x06010002 \(attempt to write a "
                                         r"read-only object\); it holds 0x80000082"):
        s.drives.configure()


def test_the_device_bit_30_of_tpdo_cob_ids_is_kept(system):
    s = system(personalities=[PersonalitySpec("no_rtr")])
    s.drives.configure()
    assert s.drives.enable(0) == pytest.approx(Q0, abs=1e-5)
    assert run(s.drives, 5) == []                  # TPDO1 comes: mapped and valid
    with s.client() as client:
        for n in NODES:
            assert client(n).sdo[0x1800][1].raw == 0x40000180 + n       # valid, bit 30 kept


def test_factory_tpdos_are_invalidated_and_send_nothing(system):
    s = system(personalities=[PersonalitySpec("factory_tpdos")])
    s.drives.configure()
    with s.client() as client:
        for n in NODES:
            for comm in (0x1801, 0x1802, 0x1803, 0x1401, 0x1402, 0x1403):
                assert client(n).sdo[comm][1].raw & 0x80000000, (n, hex(comm))
    s.drives.enable(0)
    before = s.drives.counters["unexpected_frames"]
    for k in range(1, 41):                           # 0.4 s: four event timer periods
        s.drives.write(k, Q0)
        s.drives.feedback()
        time.sleep(0.005)
    assert s.drives.counters["unexpected_frames"] == before


def test_the_identity_is_compared_when_the_config_names_it(system):
    s = system(cfg=with_drives(CFG, identity=DriveIdentity(0x0, 0x402)))
    s.drives.configure()
    s = system(cfg=with_drives(CFG, identity=DriveIdentity(0x9A, 0x30924)))
    with pytest.raises(DriveError, match=r"node 1 \(q1\): identity 0x1018 reports vendor id "
                                         r"0x00000000, product code 0x00000402; expected vendor id "
                                         r"0x0000009A, product code 0x00030924 \(drives.identity\)"):
        s.drives.configure()


# --------------------------------------------------------------------------- enable
def test_a_drive_in_fault_at_start_is_refused_naming_its_error_code(system):
    s = system(personalities=[PersonalitySpec("power_on_fault", 2, 0x3220)])
    s.drives.configure()
    with pytest.raises(DriveError) as err:
        s.drives.enable(0)
    text = str(err.value)
    assert text.startswith("node 2 (q2): in FAULT (statusword 0x")
    assert "error code 0x603F = 0x3220" in text and "error register 0x1001 = 0x" in text
    assert "--fault-reset" in text and "every drive disabled, confirmed by statusword" in text
    assert all(cw != 0x0F for n in NODES for cw in s.link.controlwords(n))   # nothing enabled
    assert_all_disabled(s, s.drives.stop_report)
    assert s.drives.enable(0, fault_reset=True) == pytest.approx(Q0, abs=1e-5)
    assert s.states() == [PowerState.OPERATION_ENABLED] * 4
    # The FAULT the reset cleared (and its EMCY) is not passed on to the loop as a new one.
    assert s.drives.poll_events(0) == []
    assert run(s.drives, 5) == []


def test_a_drive_under_local_control_is_refused_before_any_enable_command(system):
    s = system()
    s.link.statusword_rewrite[4] = lambda sw: sw & ~0x0200            # bit 9 (remote) = 0
    s.drives.configure()
    with pytest.raises(DriveError, match=r"node 4 \(q4\): statusword 0x0[0-9A-F]{3} has bit 9 "
                                         r"\(remote\) = 0: the drive is under local control"):
        s.drives.enable(0)
    assert all(cw in (0x00, 0x06) for n in NODES for cw in s.link.controlwords(n))


def test_a_slow_first_enable_within_the_state_timeout_completes(system):
    s = system(personalities=[PersonalitySpec("slow_enable", 3, 800)])
    s.drives.configure()
    assert s.drives.enable(0) == pytest.approx(Q0, abs=1e-5)
    assert s.drives.counters["sync_sent"] >= 0.8 / T_S           # stepped: 0.8 s of SYNCs
    assert s.states() == [PowerState.OPERATION_ENABLED] * 4


def test_an_enable_slower_than_the_timeout_names_the_transition_and_disables_every_drive(system):
    s = system(cfg=with_drives(CFG, state_timeout_s=0.3),
               personalities=[PersonalitySpec("slow_enable", 3, 5000)])
    s.drives.configure()
    with pytest.raises(DriveError) as err:
        s.drives.enable(0)
    text = str(err.value)
    assert text.startswith("node 3 (q3): still SWITCHED ON (statusword 0x")
    assert "after controlword 0x0F, expected OPERATION ENABLED (drives.state_timeout_s = 0.3 s)" in text
    assert text.endswith("every drive disabled, confirmed by statusword (nodes 1, 2, 3, 4)")
    # Nodes 1, 2 and 4 had reached OPERATION ENABLED: none is left enabled or quick-stopped.
    assert_all_disabled(s, s.drives.stop_report)
    for n in (1, 2, 4):
        words = s.link.controlwords(n)
        assert 0x0F in words and words[-1] in (0x06, 0x00)


def test_the_timeout_is_per_transition_not_for_the_whole_sequence(system):
    # Each of the three transitions of node 2 held back 0.2 s by its lost controlwords:
    # 0.6 s in all, longer than the 0.3 s timeout, which no single transition exceeds.
    s = system(cfg=with_drives(CFG, state_timeout_s=0.3))
    held = {"word": None, "since": 0}

    def slow(cw):
        if cw != held["word"]:
            held["word"], held["since"] = cw, 0
        held["since"] += 1
        return cw if held["since"] > 20 else None       # the first 20 of each word are lost

    s.link.controlword_rewrite[2] = slow
    s.drives.configure()
    assert s.drives.enable(0) == pytest.approx(Q0, abs=1e-5)
    assert s.states()[1] is PowerState.OPERATION_ENABLED
    assert s.drives.counters["sync_sent"] > 3 * 20


def test_operation_enabled_counts_only_with_bit_12(system):
    s = system(cfg=with_drives(CFG, state_timeout_s=0.2))
    s.link.statusword_rewrite[1] = lambda sw: sw & ~0x1000             # never "follows"
    s.drives.configure()
    with pytest.raises(DriveError, match=r"node 1 \(q1\): still OPERATION ENABLED \(statusword "
                                         r"0x0237\) .* expected statusword bit 12 \(drive follows "
                                         r"the command value\) = 1 in CSP"):
        s.drives.enable(0)
    assert_all_disabled(s, s.drives.stop_report)


# --------------------------------------------------------------------------- supervision
def test_bits_9_and_12_are_supervised_every_feedback(system):
    s = system()
    s.drives.configure()
    s.drives.enable(0)
    assert run(s.drives, 5) == []
    s.link.statusword_rewrite[3] = lambda sw: sw & ~0x1000
    events = run(s.drives, 5, start=6)
    errors = [e for e in events if e.kind is DriveEventKind.STATE_ERROR]
    # The feedback of SYNC 5, read at tick 6, is the first without bit 12; once per episode.
    assert [(e.node_id, e.tick) for e in errors] == [(3, 5)]
    assert "bit 12 (drive follows the command value) = 0" in errors[0].detail


def _monitor(latency):
    scales = axis_scales(CFG)
    return DriveMonitor(scales, CFG.drives.following_error_window, T_S, 1, None,
                        demand_latency_syncs=latency)


@pytest.mark.parametrize("latency", [1, 2])
def test_the_following_check_allows_the_demand_latency_and_trips_on_a_real_error(latency):
    # q1 at 60 mm/s (0.6 mm a SYNC): a drive `latency` SYNCs behind is 0.6 * latency mm off the
    # target of the same SYNC, more than the 1 mm window at latency 2.
    v, sw = 0.6, 0x1237
    for checked, expect_trip in ((latency, False), (0, latency >= 2)):
        m = _monitor(checked)
        m.set_expect_enabled(True)
        for k in range(40):
            m.on_target(k, (50.0 + v * k, -200.0, 0.9, 0.0))
            if k >= latency:
                m.on_feedback(0, k, sw, 50.0 + v * (k - latency))
        kinds = [e.kind for e in m.take_events()]
        assert (DriveEventKind.FOLLOWING_ERROR in kinds) is expect_trip, (checked, kinds)
    # A real following error (the drive stops at tick 20) trips with the latency allowed for.
    m = _monitor(latency)
    m.set_expect_enabled(True)
    for k in range(40):
        m.on_target(k, (50.0 + v * k, -200.0, 0.9, 0.0))
        if k >= latency:
            m.on_feedback(0, k, sw, 50.0 + v * (min(k, 20) - latency))
    trips = [e for e in m.take_events() if e.kind is DriveEventKind.FOLLOWING_ERROR]
    assert len(trips) == 1 and 20 < trips[0].tick <= 20 + 3
    assert f"(tick {trips[0].tick - latency})" in trips[0].detail


def test_a_drive_with_extra_demand_latency_runs_without_a_following_error(system):
    s = system(cfg=with_drives(CFG, demand_latency_syncs=2),
               personalities=[PersonalitySpec("demand_latency", None, 1)])
    s.drives.configure()
    q = s.drives.enable(0)
    events = []
    for k in range(1, 120):                       # q1 at 44 mm/s
        s.drives.feedback()
        events += s.drives.poll_events(k)
        s.drives.write(k, (q[0] + 0.44 * min(k, 100), *q[1:]))
    assert events == []


# --------------------------------------------------------------------------- stops
def test_a_refused_frame_at_the_disable_is_retried_and_the_disable_confirmed(system):
    s = system()
    s.drives.configure()
    s.drives.enable(0)
    run(s.drives, 10)
    s.link.refuse_sends = 1
    s.drives.disable()
    report = s.drives.stop_report
    assert_all_disabled(s, report)
    assert s.drives.counters["send_errors"] == 1
    assert report.describe() == "every drive disabled, confirmed by statusword (nodes 1, 2, 3, 4)"


def test_quick_stop_then_disable_both_confirmed(system):
    s = system()
    s.drives.configure()
    s.drives.enable(0)
    run(s.drives, 10)
    s.link.refuse_sends = 1                       # the quick stop's own frame is refused
    s.drives.quick_stop()
    run(s.drives, 10, start=11)                   # later writes repeat 0x02
    assert s.states() == [PowerState.QUICK_STOP_ACTIVE] * 4
    s.drives.disable()
    report = s.drives.stop_report
    assert_all_disabled(s, report)
    assert report.quick_stop_tick == 10
    assert all(n.quick_stop_tick is not None and 10 < n.quick_stop_tick <= 13 for n in report.nodes)
    assert all(s.link.controlwords(n)[-1] == 0x00 for n in NODES)   # disable voltage from QUICK STOP


def test_a_drive_whose_rpdos_are_lost_is_disabled_by_sdo_and_confirmed_by_sdo(system):
    s = system(cfg=with_drives(CFG, state_timeout_s=0.2))
    s.drives.configure()
    s.drives.enable(0)
    run(s.drives, 10)
    s.link.drop_rpdo_of.add(2)                    # its RPDOs are lost from here on
    s.drives.disable()
    report = s.drives.stop_report
    assert_all_disabled(s, report, by_pdo=False)
    node2 = report.nodes[1]
    assert "disabled by an SDO write of 0x6040, confirmed by an SDO read of 0x6041" in node2.escalation
    assert node2.state.startswith("READY TO SWITCH ON")
    assert (2, 0x6040, 0) in s.link.downloads()
    assert all(n.escalation is None for n in report.nodes if n.node_id != 2)


def test_a_drive_that_never_confirms_the_disable_gets_nmt_stop_and_is_reported(system):
    s = system(cfg=with_drives(CFG, state_timeout_s=0.2, sdo_timeout_s=0.05))
    s.drives.configure()
    s.drives.enable(0)
    run(s.drives, 10)
    s.link.drop_rpdo_of.add(2)                    # its RPDOs are lost, and so is all it sends
    s.link.silent_nodes.add(2)
    s.drives.disable()
    report = s.drives.stop_report
    assert not report.all_confirmed
    assert [n.node_id for n in report.unconfirmed] == [2]
    assert "none by SDO either; NMT stop sent" in report.unconfirmed[0].escalation
    assert report.describe().startswith("node 2 (q2) NOT confirmed disabled: last OPERATION ENABLED")
    assert (0x000, bytes([0x02, 2])) in [(cob, data) for _, cob, data in s.link.sent]
    assert s.sim.drives[1].nmt_state == 4                           # STOPPED
    assert all(s.sim.drives[i].state in DISABLED_STATES for i in (0, 2, 3))


def test_close_sends_nmt_stop_to_every_drive_after_the_confirmed_disable(system):
    s = system()
    s.drives.configure()
    s.drives.enable(0)
    run(s.drives, 5)
    s.drives.close()
    assert_all_disabled(s, s.drives.stop_report)
    tail = [(cob, data) for _, cob, data in s.link.sent][-4:]
    assert tail == [(0x000, bytes([0x02, n])) for n in NODES]
    assert [d.nmt_state for d in s.sim.drives] == [4] * 4


# --------------------------------------------------------------------------- real time
def test_sync_runs_at_its_period_from_the_first_enable_command_to_the_final_disable():
    drives, handle = start_simulated_system(CFG, initial_q=Q0, stepped=False)
    listener = handle.open_bus()
    try:
        drives.configure()
        q = drives.enable(0)
        time.sleep(0.1)                           # the run's start-up between enable and loop
        period_ns = round(T_S * 1e9)
        first = drives.hand_over(time.monotonic_ns() + period_ns)
        for k in range(30):
            delay = (first + k * period_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            drives.feedback()
            drives.poll_events(k)
            drives.write(k, q)
        drives.disable()
        assert drives.stop_report.all_confirmed
        time.sleep(0.05)
        frames = []
        while (msg := listener.recv(0)) is not None:
            frames.append(msg)
    finally:
        handle.close()
    syncs = [m.timestamp for m in frames if m.arbitration_id == 0x080]
    first_enable = next(m.timestamp for m in frames
                        if 0x200 < m.arbitration_id < 0x280 and m.data[0] == 0x06)
    last_disable = max(m.timestamp for m in frames
                       if 0x200 < m.arbitration_id < 0x280 and m.data[0] in (0x06, 0x00))
    first_disable = next(m.timestamp for m in frames if m.timestamp > first_enable
                         and 0x200 < m.arbitration_id < 0x280 and m.data[0] in (0x06, 0x00))
    window = [t for t in syncs if first_enable <= t <= last_disable + T_S]
    gaps = [b - a for a, b in itertools.pairwise(window)]
    assert len(window) > 30 + 10
    # No gap: without the keeper one of 0.1 s (the test's own start-up), and with it the
    # period; a busy machine (this one runs other tests) delays a few single SYNCs.
    assert max(gaps) < 0.09, max(gaps)
    assert sum(g > 1.5 * T_S for g in gaps) <= 3, gaps
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(T_S, abs=0.2 * T_S)
    # The disable's SYNC comes on the grid, not right after the loop's last one.
    before = max(t for t in syncs if t < first_disable)
    after = min(t for t in syncs if t > first_disable)
    assert after - before > 0.5 * T_S, after - before
    assert not [m for m in frames if m.arbitration_id == 0x080 and m.timestamp > last_disable + T_S]


def test_no_heartbeat_emcy_after_a_clean_exit():
    drives, handle = start_simulated_system(CFG, initial_q=Q0, stepped=False)
    listener = handle.open_bus()
    try:
        drives.configure()
        q = drives.enable(0)
        period_ns = round(T_S * 1e9)
        first = drives.hand_over(time.monotonic_ns() + period_ns)
        for k in range(20):
            delay = (first + k * period_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            drives.write(k, q)
        drives.disable()
        time.sleep(0.5)                           # longer than the consumer time, heartbeat kept
        drives.close()
        closed = time.time()
        time.sleep(2 * CFG.drives.master_heartbeat_timeout_s + 0.2)
        frames = []
        while (msg := listener.recv(0)) is not None:
            frames.append(msg)
    finally:
        handle.close()
    emcy = [m for m in frames if 0x080 < m.arbitration_id <= 0x0FF
            and struct.unpack_from("<H", m.data)[0] == EMCY_HEARTBEAT]
    assert emcy == []
    stops = [m for m in frames if m.arbitration_id == 0 and m.data[0] == 0x02]
    assert sorted(m.data[1] for m in stops) == NODES and all(m.timestamp <= closed for m in stops)


def test_a_faulted_start_with_the_simulator_ends_with_fault_reset(system):
    s = system(faults=[FaultSpec("emcy", 0, 3)])
    s.drives.configure()
    with pytest.raises(DriveError, match=r"node 3 \(q3\): in FAULT .*error code 0x603F = 0x2310"):
        s.drives.enable(0)
    s.drives.enable(0, fault_reset=True)
    assert s.states() == [PowerState.OPERATION_ENABLED] * 4
