"""The drive simulator against CiA 301 and CiA 402, frame by frame, without the master.

Each test says what a conformant device does and checks the simulator does it: NMT states and
resets, the heartbeat producer and consumer, the 0x6007 reaction, parameters acting when
written, the PDO mapping procedure and transmission types, the controlword and target by SDO,
the CiA 402 transition table, the SDO abort codes, and the EDS agreeing with the simulator on
every object's access and mappability.  The bench is :mod:`tests.sim_bench`.
"""

import configparser
import itertools
import struct
import time

import canopen
import pytest

from athena_hil.drivers.constants import EDS_PATH
from athena_hil.drivers.faults import FaultSpec, PersonalitySpec
from athena_hil.drivers.states import PowerState, power_state
from tests.sim_bench import NODES, SimBench, emcy_codes, tpdo1

N = 2                                   # the node most tests look at


@pytest.fixture
def bench():
    made = []

    def make(**kwargs):
        b = SimBench(**kwargs)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


def _state(b, node=N):
    return power_state(b.read(node, 0x6041))


# --------------------------------------------------------------------------- NMT
def test_boot_up_message_then_pre_operational(bench):
    b = bench(boot=False)
    assert b.received() == []
    b.sim.boot()
    boot_ups = [f for f in b.received() if 0x700 < f.cob < 0x780]
    assert sorted(f.cob - 0x700 for f in boot_ups) == NODES and {f.data for f in boot_ups} == {b"\x00"}
    assert b.read(N, 0x1000) == 0x00020192                      # SDO in PRE-OPERATIONAL
    assert _state(b) is PowerState.SWITCH_ON_DISABLED           # transition 1 done


def test_reset_communication_restores_0x1000_to_0x1fff_and_boots_again(bench):
    b = bench()
    b.write(N, 0x1017, None, 50)
    b.write(N, 0x6065, None, 1234)
    b.received()
    frames = b.nmt(0x82, N)
    assert (0x700 + N, b"\x00") in frames                       # boot-up again
    assert b.read(N, 0x1017) == 0                               # communication area: defaults
    assert b.read(N, 0x6065) == 1234                            # the application's: kept


def test_reset_node_restores_the_application_too(bench):
    b = bench()
    b.operational(N)
    b.enable(N)
    b.write(N, 0x6065, None, 1234)
    frames = b.nmt(0x81, N)
    assert (0x700 + N, b"\x00") in frames
    assert b.read(N, 0x6065) == 0xFFFFFFFF and b.read(N, 0x6060) == 0
    assert _state(b) is PowerState.SWITCH_ON_DISABLED
    assert b.drive(N).nmt_state == 127                          # PRE-OPERATIONAL after the boot-up


def test_sdo_is_silent_in_stopped(bench):
    b = bench()
    b.nmt(0x02, N)
    with pytest.raises(canopen.SdoCommunicationError):
        b.read(N, 0x1000)
    assert b.read(1, 0x1000) == 0x00020192                      # the others still answer
    b.nmt(0x80, N)
    assert b.read(N, 0x1000) == 0x00020192


def test_pdos_are_processed_only_in_operational(bench):
    b = bench()
    b.operational(N)
    b.enable(N)
    b.nmt(0x80, N)                                              # PRE-OPERATIONAL
    frames = b.cycle(N, 0x00)                                   # disable voltage by RPDO + SYNC
    assert tpdo1(frames, N) == []                               # no TPDO either
    assert b.drive(N).state is PowerState.OPERATION_ENABLED
    b.nmt(0x01, N)
    frames = b.step(sync=True)                                  # nor was the RPDO kept for later
    assert tpdo1(frames, N) == [(PowerState.OPERATION_ENABLED, b.drive(N).position_counts())]
    assert b.drive(N).state is PowerState.OPERATION_ENABLED


def test_rpdo_data_not_yet_actuated_is_discarded_on_leaving_operational(bench):
    b = bench()
    b.operational(N)
    b.enable(N)
    b.step((0x200 + N, struct.pack("<Hi", 0x06, b.drive(N).position_counts())))   # no SYNC yet
    b.nmt(0x80, N)
    b.nmt(0x01, N)
    b.step(sync=True)
    assert b.drive(N).state is PowerState.OPERATION_ENABLED     # the shutdown never acted


def test_sync_is_not_processed_in_stopped(bench):
    b = bench()
    b.operational(N)
    b.enable(N)
    b.nmt(0x80, N)
    b.write(N, 0x6007, None, 0)                                 # no reaction to the stop here
    b.nmt(0x02, N)
    before = b.drive(N).last_sync_s
    frames = b.step(sync=True)
    assert b.drive(N).last_sync_s == before and tpdo1(frames, N) == []


# --------------------------------------------------------------------------- heartbeat
def _beats(frames, node=N):
    return [f.data[0] for f in frames if f.cob == 0x700 + node]


def test_heartbeat_runs_on_its_own_timer_in_every_state_but_initialisation(bench):
    b = bench()
    b.write(N, 0x1017, None, 50)                                # 5 periods; acts when written
    b.received()                                                # the boot-ups
    states = []
    for command, state in ((None, 127), (0x02, 4), (0x01, 5)):
        if command is not None:
            b.nmt(command, N)
        frames = []
        for _ in range(20):                                     # no SYNC at all
            frames += b.step()
        assert _beats(frames) == [state] * 4, (command, frames)
        states.append(state)
    b.write(N, 0x1017, None, 0)
    assert _beats(b.step() + b.step()) == []


def test_silent_during_initialisation_then_boot_up(bench):
    b = bench(personalities=[PersonalitySpec("boot_delay", N, 400)], boot=False)
    b.sim.boot()
    assert (0x700 + N, b"\x00") not in b.received()           # the others have booted
    read_device_type = b"\x40\x00\x10\x00\x00\x00\x00\x00"
    assert b.upload_raw(N, read_device_type, timeout_s=0.15) is None
    with b.sim.serve_in_background():
        deadline = time.monotonic() + 2.0
        while (0x700 + N, b"\x00") not in b.received():
            assert time.monotonic() < deadline, "no boot-up"
            time.sleep(0.01)
    answer = b.upload_raw(N, read_device_type)
    assert answer is not None and answer[:4] == b"\x43\x00\x10\x00"


def test_heartbeat_consumer_starts_at_the_first_heartbeat_and_reacts_once(bench):
    b = bench()
    b.operational(N)
    b.write(N, 0x6007, None, 3)                                 # quick stop ...
    b.write(N, 0x605A, None, 6)                                 # ... and stay in QUICK STOP ACTIVE
    b.write(N, 0x1016, 1, (0x7E << 16) | 50)                    # 50 ms = 5 periods
    b.enable(N)
    for _ in range(10):
        b.cycle(N, 0x0F)                                        # no master heartbeat yet: no loss
    assert b.drive(N).state is PowerState.OPERATION_ENABLED
    b.step((0x77E, b"\x05"))
    frames = []
    for _ in range(8):
        frames += b.cycle(N, 0x0F)
    assert emcy_codes(frames, N) == [0x8130]
    assert b.drive(N).state is PowerState.QUICK_STOP_ACTIVE


# --------------------------------------------------------------------------- 0x6007
@pytest.mark.parametrize("command,option,expected", [
    (0x02, 3, PowerState.QUICK_STOP_ACTIVE),       # NMT stop, quick stop
    (0x02, 2, PowerState.SWITCH_ON_DISABLED),      # NMT stop, disable voltage
    (0x02, 1, PowerState.FAULT),                   # NMT stop, fault signal
    (0x02, 0, PowerState.OPERATION_ENABLED),       # no action
    (0x82, 3, PowerState.QUICK_STOP_ACTIVE),       # reset communication
])
def test_nmt_stop_and_reset_apply_the_abort_connection_reaction(bench, command, option, expected):
    b = bench()
    b.operational(N)
    b.write(N, 0x6007, None, option)
    b.enable(N)
    b.nmt(command, N)
    state = b.drive(N).state
    assert state is expected or expected is PowerState.FAULT and state is PowerState.FAULT_REACTION_ACTIVE
    assert all(b.drive(n).state is PowerState.SWITCH_ON_DISABLED for n in NODES if n != N)


# --------------------------------------------------------------------------- parameters
def test_parameters_act_when_written(bench):
    b = bench()
    b.operational(N)
    b.enable(N)
    p = b.drive(N).position_counts()
    b.cycle(N, 0x0F, p + 300)                 # 0.3 mm: inside the default window (off)
    assert b.drive(N).state is PowerState.OPERATION_ENABLED
    b.write(N, 0x6065, None, 100)             # in OPERATIONAL, no NMT restart
    frames = []
    for _ in range(3):
        frames += b.cycle(N, 0x0F, p + 5000)
    assert 0x8611 in emcy_codes(frames, N)
    assert b.drive(N).state in (PowerState.FAULT_REACTION_ACTIVE, PowerState.FAULT)


def test_target_and_controlword_by_sdo_act_as_by_pdo(bench):
    b = bench()
    b.operational(N)
    for cw, state in ((0x06, PowerState.READY_TO_SWITCH_ON), (0x07, PowerState.SWITCHED_ON),
                      (0x0F, PowerState.OPERATION_ENABLED)):
        b.write(N, 0x6040, None, cw)
        assert _state(b) is state
    p = b.drive(N).position_counts()
    b.write(N, 0x607A, None, p + 500)
    for _ in range(30):
        b.step(sync=True)                     # no RPDO at all: the SDO target holds
    assert b.drive(N).position_counts() == p + 500
    assert b.read(N, 0x6040) == 0x0F and b.read(N, 0x607A) == p + 500


# --------------------------------------------------------------------------- PDOs
def test_synchronous_tpdo_is_sampled_at_the_sync_and_rpdo_actuated_at_the_next(bench):
    b = bench()
    b.operational(N)
    b.enable(N)
    p = b.drive(N).position_counts()
    b.step((0x200 + N, struct.pack("<Hi", 0x0F, p + 1000)))    # no SYNC: nothing acts
    assert b.drive(N).target == p
    first = tpdo1(b.step(sync=True), N)                         # the target acts at this SYNC ...
    assert b.drive(N).target == p + 1000
    assert first == [(PowerState.OPERATION_ENABLED, p)]         # ... whose TPDO was sampled before
    second = tpdo1(b.step(sync=True), N)
    assert second[0][1] > p                                     # the motion shows one SYNC later


@pytest.mark.parametrize("writes,abort", [
    # A mapping entry or count of a valid PDO: the device state does not allow it.
    ([(0x1A00, 1, 0x60640020)], 0x08000022),
    ([(0x1A00, 0, 1)], 0x08000022),
    # Invalid PDO, but sub 0 not cleared: no entry changes.
    ([(0x1800, 1, 0x80000182), (0x1A00, 1, 0x60640020)], 0x08000022),
    # Invalid, cleared: only mappable objects of their length, in their direction.
    ([(0x1800, 1, 0x80000182), (0x1A00, 0, 0), (0x1A00, 1, 0x60650020)], 0x06040041),
    ([(0x1800, 1, 0x80000182), (0x1A00, 0, 0), (0x1A00, 1, 0x60410020)], 0x06040041),
    ([(0x1400, 1, 0x80000202), (0x1600, 0, 0), (0x1600, 1, 0x60410010)], 0x06040041),
    ([(0x1800, 1, 0x80000182), (0x1A00, 0, 0), (0x1A00, 1, 0x20000020)], 0x06020000),
    # Up to 64 bits.
    ([(0x1800, 1, 0x80000182), (0x1A00, 0, 0), (0x1A00, 1, 0x60640020), (0x1A00, 2, 0x60640020),
      (0x1A00, 3, 0x60410010), (0x1A00, 0, 3)], 0x06040042),
    # The COB-ID of a valid PDO does not change; restricted CAN-IDs are refused.
    ([(0x1800, 1, 0x00000183)], 0x06090030),
    ([(0x1800, 1, 0x80000182), (0x1800, 1, 0x00000602)], 0x06090030),
    ([(0x1800, 2, 245)], 0x06090030),                          # reserved transmission type
])
def test_pdo_mapping_follows_the_cia301_procedure(bench, writes, abort):
    b = bench()
    *before, (index, sub, value) = writes
    for i, s, v in before:
        b.write(N, i, s, v)
    assert b.abort_of(N, index, sub, value) == abort


def test_objects_the_eds_calls_mappable_are_mapped(bench):
    b = bench()
    # TPDO2: error register (u8) and error code (u16); RPDO2: modes of operation (i8).
    for index, sub, value in [(0x1A01, 0, 0), (0x1A01, 1, 0x10010008), (0x1A01, 2, 0x603F0010),
                              (0x1A01, 0, 2), (0x1801, 1, 0x282),
                              (0x1601, 0, 0), (0x1601, 1, 0x60600008), (0x1601, 0, 1), (0x1401, 1, 0x302)]:
        b.write(N, index, sub, value)
    b.nmt(0x01, N)
    frames = b.step((0x302, b"\x08"), sync=True)
    assert b.drive(N).mode == 8
    assert [f.data for f in frames if f.cob == 0x282] == [b"\x00\x00\x00"]


def test_event_driven_tpdo_on_change_within_its_inhibit_time(bench):
    b = bench()
    b.operational(N)
    for index, sub, value in [(0x1802, 3, 300), (0x1802, 2, 255), (0x1802, 1, 0x382)]:
        b.write(N, index, sub, value)                           # statusword + position, 30 ms inhibit
    b.enable(N)
    p = b.drive(N).position_counts()
    sent_in = [k for k in range(30) if any(f.cob == 0x382 for f in b.cycle(N, 0x0F, p + 2000))]
    assert len(sent_in) >= 4                                    # the position changes every cycle
    assert {later - earlier for earlier, later in itertools.pairwise(sent_in[:4])} == {3}   # 30 ms
    at_rest = [k for k in range(20) if any(f.cob == 0x382 for f in b.cycle(N, 0x0F, p + 2000))]
    assert all(k < 10 for k in at_rest)                         # no change, no event (no timer)


def test_remote_frame_answered_where_rtr_is_allowed(bench):
    b = bench()
    b.operational(N)
    b.write(N, 0x1800, 1, 0x80000182)
    b.write(N, 0x1800, 2, 253)                                  # RTR only
    b.write(N, 0x1800, 1, 0x00000182)
    b.step()
    b.send(0x182, remote=True)
    frames = b.step()
    assert [f.cob for f in frames if f.cob == 0x182 and f.data] == [0x182]


# --------------------------------------------------------------------------- CiA 402
def test_fault_reaction_active_comes_before_fault(bench):
    b = bench()
    b.operational(N)
    b.enable(N)
    p = b.drive(N).position_counts()
    for k in range(1, 6):
        b.cycle(N, 0x0F, p + 20 * k)                            # moving
    b.sim.inject(FaultSpec("emcy", b.tick + 1, N, 0x5441))
    states = []
    for _ in range(6):
        states += [s for s, _ in tpdo1(b.cycle(N, 0x0F), N)]
    assert PowerState.FAULT_REACTION_ACTIVE in states
    assert states[-1] is PowerState.FAULT
    assert states.index(PowerState.FAULT_REACTION_ACTIVE) < states.index(PowerState.FAULT)


def test_fault_reset_on_the_rising_edge_of_bit_7_only(bench):
    b = bench()
    b.operational(N)
    b.enable(N)
    b.cycle(N, 0x80)                        # bit 7 outside FAULT: no command at all
    assert b.drive(N).state is PowerState.OPERATION_ENABLED
    b.drive(N).fault(0x5441)
    for _ in range(3):
        b.cycle(N, 0x80)                    # held since before the fault: no rising edge
    assert b.drive(N).state is PowerState.FAULT
    b.cycle(N, 0x00)
    b.cycle(N, 0x80)                        # the rising edge
    assert b.drive(N).state is PowerState.SWITCH_ON_DISABLED
    assert b.read(N, 0x603F) == 0 and b.read(N, 0x1001) == 0


@pytest.mark.parametrize("path,controlword,expected", [
    ((0x06,), 0x0F, PowerState.OPERATION_ENABLED),          # switch on + enable operation: 3 + 4
    ((0x06,), 0x02, PowerState.SWITCH_ON_DISABLED),         # quick stop in READY TO SWITCH ON: 7
    ((0x06, 0x07), 0x02, PowerState.SWITCH_ON_DISABLED),    # quick stop in SWITCHED ON: 10
    ((0x06, 0x07, 0x0F), 0x07, PowerState.SWITCHED_ON),      # disable operation: 5
    ((0x06, 0x07, 0x0F), 0x06, PowerState.READY_TO_SWITCH_ON),  # shutdown: 8
    ((0x06, 0x07, 0x0F, 0x02), 0x06, PowerState.QUICK_STOP_ACTIVE),  # shutdown undefined there
    ((), 0x07, PowerState.SWITCH_ON_DISABLED),              # switch on needs shutdown first
    ((), 0x0F, PowerState.SWITCH_ON_DISABLED),
])
def test_transition_table(bench, path, controlword, expected):
    b = bench()
    b.operational(N)
    b.write(N, 0x605A, None, 6)                             # quick stop: stay in QUICK STOP ACTIVE
    for cw in path:
        b.cycle(N, cw)
    b.cycle(N, controlword)
    assert b.drive(N).state is expected


# --------------------------------------------------------------------------- aborts
@pytest.mark.parametrize("index,sub,value,abort", [
    (0x6041, 1, None, 0x06090011),          # a sub-index of a VAR does not exist
    (0x1018, 9, None, 0x06090011),
    (0x2000, 0, None, 0x06020000),          # no such object
    (0x6041, None, 0x0006, 0x06010002),     # read-only
    (0x1018, 1, 5, 0x06010002),
    (0x1000, None, 0, 0x06010002),
    (0x6060, None, 1, 0x06090030),          # only CSP
    (0x1016, 1, (0x80 << 16) | 100, 0x06090030),   # no node 128
])
def test_sdo_abort_codes(bench, index, sub, value, abort):
    assert bench().abort_of(N, index, sub, value) == abort


def test_a_download_of_the_wrong_length_is_refused(bench):
    b = bench()
    answer = b.upload_raw(N, b"\x2B\x65\x60\x00\x10\x00\x00\x00")   # 2 bytes to a u32
    assert answer[0] == 0x80 and struct.unpack_from("<I", answer, 4)[0] == 0x06070010


# --------------------------------------------------------------------------- EMCY
def test_emcy_goes_on_the_0x1014_cob_id_and_not_in_stopped(bench):
    b = bench()
    b.write(1, 0x1014, None, 0x80000000 | 0x81)                # node 1: EMCY invalid
    b.write(4, 0x1014, None, 0x80000084)                       # node 4: on another COB-ID,
    b.write(4, 0x1014, None, 0x0C4)                            # changed while invalid
    b.nmt(0x02, 3)                                              # node 3: STOPPED
    for n in (1, 3, 4):
        b.drive(n).fault(0x5441)
    frames = b.step()
    assert [f for f in frames if f.cob in (0x081, 0x083, 0x084)] == []
    assert [f.data[:2] for f in frames if f.cob == 0x0C4] == [b"\x41\x54"]


# --------------------------------------------------------------------------- the EDS
def _eds_variables():
    """(index, sub-index or None, access type, PDO mapping) of every variable the EDS lists."""
    eds = configparser.ConfigParser()
    eds.optionxform = str
    eds.read(EDS_PATH)
    out = []
    for section in eds.sections():
        name = section.upper()
        if len(name) < 4 or not all(c in "0123456789ABCDEF" for c in name[:4]):
            continue                                            # [FileInfo], [DeviceInfo], ...
        fields = eds[section]
        if fields.get("ObjectType", "0x7") not in ("0x7", "7"):
            continue
        sub = int(name[7:], 16) if "SUB" in name else None
        out.append((int(name[:4], 16), sub, fields["AccessType"].lower(), fields.get("PDOMapping", "0") == "1",
                    int(fields["DataType"], 16)))
    return out


EDS_VARIABLES = _eds_variables()
_BITS = {0x2: 8, 0x3: 16, 0x4: 32, 0x5: 8, 0x6: 16, 0x7: 32}


def test_the_eds_lists_what_the_simulator_has():
    assert len(EDS_VARIABLES) > 60
    assert {(i, s) for i, s, *_ in EDS_VARIABLES} >= {(0x6041, None), (0x1A03, 4), (0x1803, 5)}


@pytest.fixture(scope="module")
def eds_bench():
    b = SimBench()
    yield b
    b.close()


#: What a write of an object the EDS calls writable may meet: never "read-only" or "no such".
_NOT_WRITABLE = {0x06010002, 0x06020000, 0x06090011}


@pytest.mark.parametrize("index,sub,access,mappable,data_type", EDS_VARIABLES,
                         ids=[f"{i:04X}{'' if s is None else f'sub{s}'}" for i, s, *_ in EDS_VARIABLES])
def test_the_simulator_agrees_with_the_eds(eds_bench, index, sub, access, mappable, data_type):
    b = eds_bench
    read = b.abort_of(N, index, sub)
    assert read == (0x06010001 if access == "wo" else None)
    current = 0 if read is not None else b.read(N, index, sub)
    write = b.abort_of(N, index, sub, current)                  # its own value back
    if access in ("ro", "const"):
        assert write == 0x06010002
    else:
        assert write not in _NOT_WRITABLE
    # Mapping it: TPDO4 and RPDO4 are invalid by default; their count cleared first.
    entry = index << 16 | (sub or 0) << 8 | _BITS.get(data_type, 0)
    into_tpdo = mappable and access in ("ro", "const", "rw", "rwr")
    into_rpdo = mappable and access in ("wo", "rw", "rww")
    b.write(N, 0x1A03, 0, 0)
    assert b.abort_of(N, 0x1A03, 1, entry) == (None if into_tpdo else 0x06040041)
    assert b.abort_of(N, 0x1603, 1, entry) == (None if into_rpdo else 0x06040041)
