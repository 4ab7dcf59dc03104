"""Drive personalities: the NAME[:NODE][=PARAM] text, what each does to a simulated drive
(frame by frame on :mod:`tests.sim_bench`, without the master), and the way in through
``athena-hil sim-drives --personality`` and ``start_simulated_system(personalities=...)``."""

import itertools
import struct
import threading
import time

import can
import canopen
import pytest

from athena_hil.cli.main import main
from athena_hil.drivers.constants import EDS_PATH
from athena_hil.drivers.faults import (
    PERSONALITIES,
    DriveTraits,
    PersonalitySpec,
    PersonalitySpecError,
    drive_traits,
    format_personality,
    parse_personality,
    parse_personality_for_config,
)
from athena_hil.drivers.simsystem import start_simulated_system
from athena_hil.drivers.simulator import DriveSimulator
from athena_hil.drivers.states import PowerState, power_state
from tests.sim_bench import CFG, NODES, SimBench, emcy_codes, tpdo1

N = 2


@pytest.fixture
def bench():
    made = []

    def make(*texts, **kwargs):
        b = SimBench(personalities=[parse_personality(t, NODES) for t in texts], **kwargs)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


# --------------------------------------------------------------------------- the text
@pytest.mark.parametrize("text,spec", [
    ("no_rtr", PersonalitySpec("no_rtr")),
    ("boot_delay:2", PersonalitySpec("boot_delay", 2)),
    ("boot_delay:2=2500", PersonalitySpec("boot_delay", 2, 2500)),
    ("power_on_fault=0x3210", PersonalitySpec("power_on_fault", None, 0x3210)),
    (" slow_sdo : 4 = 50 ", PersonalitySpec("slow_sdo", 4, 50)),
])
def test_personality_text_round_trips(text, spec):
    assert parse_personality(text, NODES) == spec
    assert parse_personality(format_personality(spec), NODES) == spec
    assert parse_personality_for_config(text, CFG) == spec


@pytest.mark.parametrize("text,problem", [
    ("", r"personality '': expected NAME\[:NODE\]\[=PARAM\], e.g. boot_delay:2=2500"),
    ("reboot", r"unknown personality 'reboot'; known personalities: boot_delay, "),
    ("boot_delay:9", r"node 9 is not a configured drive \(nodes: \[1, 2, 3, 4\]\)"),
    ("boot_delay:x", r"node 'x' is not an integer"),
    ("boot_delay:", r"no node after ':', expected a node id"),
    ("boot_delay=fast", r"parameter 'fast' is not a whole number"),
    ("boot_delay=0", r"parameter 0 is out of range; expected the boot time in ms, a whole number "
                     r"in 1\.\.60000 \(default 2000\)"),
    ("no_rtr=1", r"no_rtr takes no parameter"),
    ("lost_sdo_answer=0x0100", r"parameter 0x0100 is out of range"),
])
def test_a_bad_personality_is_refused_in_one_line(text, problem):
    with pytest.raises(PersonalitySpecError, match=problem) as err:
        parse_personality(text, NODES)
    assert "\n" not in str(err.value)
    assert err.value.subject.startswith("personality ")


def test_every_personality_describes_itself_and_its_default_is_valid():
    assert len(PERSONALITIES) == 10
    for name, kind in PERSONALITIES.items():
        assert kind.summary and kind.describe().startswith(kind.summary)
        if kind.parameter is not None:
            assert kind.parameter.problem(kind.parameter.default) is None
            assert PersonalitySpec(name).value == kind.parameter.default
        else:
            assert PersonalitySpec(name).value is None


def test_traits_combine_per_node_and_a_personality_counts_once_per_drive():
    specs = [parse_personality(t, NODES) for t in ("boot_delay=1500", "no_rtr:2", "slow_sdo:3=40")]
    assert drive_traits(1, specs) == DriveTraits(boot_time_s=1.5)
    assert drive_traits(2, specs) == DriveTraits(boot_time_s=1.5, rtr_allowed=False)
    assert drive_traits(3, specs) == DriveTraits(boot_time_s=1.5, sdo_delay_s=0.04)
    with pytest.raises(PersonalitySpecError, match="boot_delay is also given as 'boot_delay=1500' "
                                                   "for node 2; expected each personality once"):
        drive_traits(2, specs + [PersonalitySpec("boot_delay", 2, 10)])


def test_the_simulator_refuses_a_personality_for_a_node_it_does_not_have():
    bus = can.Bus(interface="virtual", channel="personality-refused")
    try:
        with pytest.raises(PersonalitySpecError, match=r"personality 'no_rtr:9': node 9 is not a "
                                                       r"simulated drive \(nodes: \[1, 2, 3, 4\]\)"):
            DriveSimulator(CFG, bus, personalities=[PersonalitySpec("no_rtr", 9)])
    finally:
        bus.shutdown()


# --------------------------------------------------------------------------- what each does
def test_boot_delay_at_power_on_and_reset_node_not_at_reset_communication(bench):
    b = bench("boot_delay:2=300", boot=False)
    t0 = time.monotonic()
    b.sim.boot()

    def await_boot_up(timeout_s):
        with b.sim.serve_in_background():
            deadline = time.monotonic() + timeout_s
            while (0x702, b"\x00") not in b.received():
                if time.monotonic() > deadline:
                    return None
                time.sleep(0.005)
        return time.monotonic()

    assert await_boot_up(2.0) - t0 >= 0.3
    assert (0x702, b"\x00") in b.nmt(0x82, N)                  # reset communication: at once
    t2 = time.monotonic()
    b.nmt(0x81, N)                                              # reset node: the boot time again
    assert await_boot_up(2.0) - t2 >= 0.3


def test_slow_enable_delays_the_first_enable_only(bench):
    b = bench("slow_enable:2=300")
    b.operational(N)
    b.cycle(N, 0x06)
    b.cycle(N, 0x07)
    cycles = 0
    while b.drive(N).state is not PowerState.OPERATION_ENABLED:
        assert b.drive(N).state is PowerState.SWITCHED_ON
        b.cycle(N, 0x0F)
        cycles += 1
        assert cycles < 100
    assert 29 <= cycles <= 31                                   # 300 ms of 10 ms periods
    b.cycle(N, 0x07)
    b.cycle(N, 0x0F)
    assert b.drive(N).state is PowerState.OPERATION_ENABLED     # the second one at once


def test_power_on_fault_until_a_fault_reset(bench):
    b = bench("power_on_fault:2")
    frames = b.received()
    assert frames.index((0x702, b"\x00")) < frames.index(next(f for f in frames if f.cob == 0x082))
    assert emcy_codes(frames, N) == [0x3220] and emcy_codes(frames, 1) == []
    assert next(f for f in frames if f.cob == 0x082).data[2] == 0x05       # generic + voltage
    assert power_state(b.read(N, 0x6041)) is PowerState.FAULT
    assert (b.read(N, 0x603F), b.read(N, 0x1001)) == (0x3220, 0x05)
    b.write(N, 0x6040, None, 0x80)                              # the rising edge of bit 7
    assert power_state(b.read(N, 0x6041)) is PowerState.SWITCH_ON_DISABLED
    assert (b.read(N, 0x603F), b.read(N, 0x1001)) == (0, 0)
    b.operational(N)
    b.cycle(N, 0x00)
    b.enable(N)


def test_no_rtr_keeps_bit_30_of_every_tpdo_cob_id(bench):
    b = bench("no_rtr:2")
    assert b.read(N, 0x1800, 1) == 0x40000182 and b.read(1, 0x1800, 1) == 0x181
    assert b.read(N, 0x1803, 1) == 0xC0000482
    assert b.abort_of(N, 0x1800, 1, 0x80000182) == 0x06090030
    assert b.abort_of(N, 0x1800, 1, 0xC0000182) is None         # invalidated, bit 30 kept
    assert b.abort_of(N, 0x1800, 2, 252) == 0x06090030          # no RTR transmission types
    assert b.abort_of(N, 0x1800, 1, 0x40000182) is None
    b.operational(N)
    b.send(0x182, remote=True)
    assert [f for f in b.step() if f.cob == 0x182] == []        # a remote frame is not answered


def test_emcy_cob_id_const_refuses_every_write_of_0x1014(bench):
    b = bench("emcy_cob_id_const:2")
    assert b.read(N, 0x1014) == 0x82
    assert b.abort_of(N, 0x1014, None, 0x82) == 0x06010002      # even its own value
    assert b.abort_of(1, 0x1014, None, 0x81) is None
    b.drive(N).fault(0x5441)
    assert emcy_codes(b.step(), N) == [0x5441]


def test_factory_tpdos_are_on_and_event_driven(bench):
    b = bench("factory_tpdos:2")
    assert [b.read(N, 0x1802, s) for s in (1, 2, 5)] == [0x382, 255, 100]
    assert [b.read(N, 0x1803, s) for s in (1, 2, 5)] == [0x482, 255, 100]
    assert b.read(1, 0x1802, 1) == 0x80000381
    b.operational(N)
    steps = [b.step(sync=True) for _ in range(40)]              # at rest: the event timer
    for cob in (0x382, 0x482):
        sent = [k for k, frames in enumerate(steps) if any(f.cob == cob for f in frames)]
        assert [later - earlier for earlier, later in itertools.pairwise(sent)] == [10, 10, 10]
    b.write(N, 0x1802, 1, 0x80000382)
    assert [f for f in b.step(sync=True) + b.step(sync=True) if f.cob == 0x382] == []


def test_demand_latency_acts_later_than_the_next_sync(bench):
    b = bench("demand_latency:2=2")
    for n in (1, N):
        b.operational(n)
        b.enable(n)
    p1, p2 = b.drive(1).position_counts(), b.drive(N).position_counts()
    targets = []
    for _ in range(4):
        b.step((0x201, struct.pack("<Hi", 0x0F, p1 + 500)), (0x202, struct.pack("<Hi", 0x0F, p2 + 500)),
               sync=True)
        targets.append((b.drive(1).target - p1, b.drive(N).target - p2))
    assert targets == [(500, 0), (500, 0), (500, 500), (500, 500)]


def test_sync_watchdog_faults_an_enabled_drive_without_sync(bench):
    b = bench("sync_watchdog:2=2")
    for n in (1, N):
        b.operational(n)
    for _ in range(10):
        b.step()                                                # disabled: no SYNC is fine
    assert b.drive(N).state is PowerState.SWITCH_ON_DISABLED
    for n in (1, N):
        b.enable(n)
    for _ in range(50):
        b.cycle(N, 0x0F)                                        # a SYNC every period: no fault
    assert b.drive(N).state is PowerState.OPERATION_ENABLED
    frames = b.step() + b.step()                                # 2 periods without SYNC
    assert b.drive(N).state is PowerState.OPERATION_ENABLED
    frames += b.step()                                          # 3: more than 2.5
    assert emcy_codes(frames, N) == [0x8100] and emcy_codes(frames, 1) == []
    assert b.drive(N).state in (PowerState.FAULT_REACTION_ACTIVE, PowerState.FAULT)
    assert b.drive(1).state is PowerState.OPERATION_ENABLED


def test_lost_sdo_answer_loses_the_first_answer_only(bench):
    b = bench("lost_sdo_answer:2=0x6065")
    with pytest.raises(canopen.SdoCommunicationError):
        b.write(N, 0x6065, None, 777)
    assert b.read(N, 0x6065) == 777                             # carried out all the same
    b.write(N, 0x6065, None, 778)
    assert b.read(N, 0x6065) == 778


def test_slow_sdo_answers_late(bench):
    b = bench("slow_sdo:2=150")
    t0 = time.monotonic()
    assert b.read(N, 0x1000) == 0x00020192
    assert time.monotonic() - t0 >= 0.15
    t0 = time.monotonic()
    b.read(1, 0x1000)
    assert time.monotonic() - t0 < 0.15


# --------------------------------------------------------------------------- the ways in
def test_start_simulated_system_gives_the_drives_their_personalities():
    drives, handle = start_simulated_system(CFG, personalities=[PersonalitySpec("no_rtr", 3),
                                                                PersonalitySpec("slow_sdo")])
    try:
        traits = {d.node_id: d.traits for d in handle.simulator.drives}
        assert traits[3] == DriveTraits(rtr_allowed=False, sdo_delay_s=0.02)
        assert traits[1] == DriveTraits(sdo_delay_s=0.02)
    finally:
        handle.close()


def test_sim_drives_refuses_a_bad_personality_in_one_line(capsys):
    assert main(["sim-drives", "-i", "virtual", "--personality", "boot_delay:9"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("athena-hil sim-drives: error: --personality: personality 'boot_delay:9': "
                   "node 9 is not a configured drive (nodes: [1, 2, 3, 4])")


def test_sim_drives_runs_the_personalities_it_is_given():
    channel = f"sim-drives-personality-{time.monotonic_ns()}"
    bus = can.Bus(interface="virtual", channel=channel)       # before the simulator boots
    net = canopen.Network(bus)
    notifier = can.Notifier(bus, net.listeners, timeout=0.01)
    rc = []
    thread = threading.Thread(target=lambda: rc.append(main(
        ["sim-drives", "-i", "virtual", "-c", channel, "--duration-s", "1.5",
         "--personality", "power_on_fault:3=0x3210", "--personality", "no_rtr"])))
    seen = []
    notifier.add_listener(lambda msg: seen.append(msg.arbitration_id))
    thread.start()
    try:
        deadline = time.monotonic() + 5.0
        while not {0x701, 0x702, 0x703, 0x704} <= set(seen):
            assert time.monotonic() < deadline, "no boot-up of every node"
            time.sleep(0.01)
        node3, node1 = net.add_node(3, str(EDS_PATH)), net.add_node(1, str(EDS_PATH))
        assert power_state(node3.sdo[0x6041].raw) is PowerState.FAULT
        assert node3.sdo[0x603F].raw == 0x3210
        assert power_state(node1.sdo[0x6041].raw) is PowerState.SWITCH_ON_DISABLED
        assert node1.sdo[0x1800][1].raw == 0x40000181
    finally:
        thread.join()
        notifier.stop(1.0)
        bus.shutdown()
    assert rc == [0]


def test_feedback_of_a_strict_drive_is_sampled_at_its_sync(bench):
    """The default drive, for comparison with demand_latency: the TPDO of a SYNC shows the
    position before that SYNC's target acts."""
    b = bench()
    b.operational(N)
    b.enable(N)
    p = b.drive(N).position_counts()
    first = tpdo1(b.cycle(N, 0x0F, p + 500), N)
    assert first == [(PowerState.OPERATION_ENABLED, p)]
