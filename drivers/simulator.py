"""Virtual-CAN drive simulator: the four axis drives as CANopen CiA 301 / CiA 402 slaves.

Each drive follows CiA 301 and CiA 402 as strictly as a test of a master needs:

- NMT: INITIALISATION is silent for the boot time, then the boot-up message and
  PRE-OPERATIONAL; reset communication and reset node send the boot-up again and restore
  0x1000-0x1FFF (and 0x2000-0x9FFF, the application) to their defaults; SDO, EMCY and
  SYNC are served in PRE-OPERATIONAL and OPERATIONAL only, PDOs in OPERATIONAL only, and
  RPDO data not yet actuated is discarded on leaving OPERATIONAL.
- Heartbeat: the producer runs on its own 0x1017 timer in every state but
  INITIALISATION; the consumer 0x1016 starts at the first heartbeat it receives and, on a
  loss, sends EMCY 0x8130 and applies the 0x6007 reaction, which NMT stop and the resets
  apply too.
- Parameters act when written; PDOs follow the CiA 301 mapping procedure (a mapping is
  changed only while the PDO is invalid and sub 0 is 0, only with objects the EDS calls
  mappable in that direction, up to 64 bits), synchronous TPDOs are sampled at the SYNC
  and synchronous RPDOs actuated at the next SYNC; 0x6040 and 0x607A written by SDO act
  as by PDO; aborts carry the CiA 301 codes (0x06090011 for a sub-index that does not exist).
- CiA 402: the transition table only, FAULT REACTION ACTIVE before FAULT, a fault reset on
  the rising edge of controlword bit 7 only.

What a drive does beyond that minimum comes from its personality (:class:`.faults.DriveTraits`:
a boot delay, no RTR, a read-only 0x1014, ...), and injected faults come from
:class:`.faults.FaultSpec`.

Clocks: the drives' cycle runs on the SYNC (the motor advances one interpolation period,
0x60C2, per SYNC; without SYNC for SYNC_LOSS_PERIODS it runs on the drives' own clock,
holding the last target).  The drives' own clock (heartbeats, the consumer, event timers,
the first enable) is, stepped, one period per :meth:`DriveSimulator.service` (i.e. per
SYNC the master sends), and the wall clock in real time.  The boot time and SDO answer
delays always run on the wall clock: the master's SDO client waits on it.

Three ways to run it:

- stepped (tests, batch tools): the master calls :meth:`DriveSimulator.service`
  after each SYNC; :func:`start_simulated_system` wires that up;
- in-process real time: a receive thread (:meth:`DriveSimulator.start`);
- its own process: ``athena-hil sim-drives --interface socketcan --channel vcan0``
  (fault ticks then count SYNCs from the first one seen).

This module owns the simulated drives (:class:`Cia301Slave`, the communication side,
:class:`SimulatedAxisDrive`, the CiA 402 drive on top of it, :class:`DriveSimulator`,
:func:`run_simulator`) and the fault-injecting CAN adapter of the master
(:class:`MasterBusFaults`).  ``canopen.LocalNode`` holds each drive's object dictionary
(from the EDS) and runs its SDO server protocol; homing mode is :mod:`.simhoming`.  It
shares with the master only :mod:`.base`, :mod:`.constants`, :mod:`.states`, :mod:`.units`
and :mod:`.faults`; it never imports the master (:mod:`.simsystem` wires the two).
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import can
import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError, SdoServer

from .constants import (
    ABORT_CANNOT_STORE,
    ABORT_CONNECTION_DISABLE_VOLTAGE,
    ABORT_CONNECTION_FAULT,
    ABORT_CONNECTION_NO_ACTION,
    ABORT_CONNECTION_QUICK_STOP,
    ABORT_DEVICE_STATE,
    ABORT_NO_OBJECT,
    ABORT_NO_SUBINDEX,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    ABORT_VALUE_RANGE,
    CAN_ERR_BUSOFF,
    COB_EMCY,
    COB_FRAME_29BIT,
    COB_HEARTBEAT,
    COB_ID_MASK,
    COB_INVALID,
    COB_NMT,
    COB_NO_RTR,
    COB_SDO_REQUEST,
    COB_SDO_RESPONSE,
    COB_SYNC,
    COB_SYNC_GENERATOR,
    COB_TPDO1,
    EDS_PATH,
    EMCY_COMMUNICATION,
    EMCY_FOLLOWING_ERROR,
    EMCY_HEARTBEAT,
    EMCY_PDO_LENGTH,
    EMCY_PDO_LENGTH_EXCEEDED,
    EMCY_POSITION_LIMIT,
    ERROR_REGISTER_COMMUNICATION,
    ERROR_REGISTER_GENERIC,
    MODE_CSP,
    NMT_ALL_NODES,
    NMT_BOOT_UP,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    NMT_STOPPED,
    OD_ABORT_CONNECTION_OPTION,
    OD_COB_ID_EMCY,
    OD_COB_ID_SYNC,
    OD_CONSUMER_HEARTBEAT,
    OD_CONTROLWORD,
    OD_ERROR_CODE,
    OD_ERROR_REGISTER,
    OD_FOLLOWING_ERROR_WINDOW,
    OD_INTERPOLATION_PERIOD,
    OD_MODES_OF_OPERATION,
    OD_MODES_OF_OPERATION_DISPLAY,
    OD_POSITION_ACTUAL,
    OD_PRODUCER_HEARTBEAT,
    OD_QUICK_STOP_DECELERATION,
    OD_QUICK_STOP_OPTION,
    OD_SOFTWARE_POSITION_LIMIT,
    OD_STATUSWORD,
    OD_TARGET_POSITION,
    OD_VELOCITY_ACTUAL,
    OD_VELOCITY_OFFSET,
    PDO_COB_ID,
    PDO_EVENT_TIMER,
    PDO_INHIBIT_TIME,
    PDO_MAPPING_OFFSET,
    PDO_TRANSMISSION_TYPE,
)
from .faults import (
    DriveTraits,
    FaultSpec,
    FaultSpecError,
    PersonalitySpec,
    PersonalitySpecError,
    drive_traits,
    format_fault,
    format_personality,
)
from .simhoming import SIM_HOMING_METHODS, HomingParameters, SimHoming
from .states import (
    CW_BIT_ENABLE_OPERATION,
    CW_BIT_ENABLE_VOLTAGE,
    CW_BIT_FAULT_RESET,
    CW_BIT_HALT,
    CW_BIT_HOMING_START,
    CW_BIT_QUICK_STOP,
    CW_BIT_SWITCH_ON,
    MODE_HOMING,
    OD_HOME_OFFSET,
    OD_HOMING_ACCELERATION,
    OD_HOMING_METHOD,
    OD_HOMING_SPEEDS,
    REPORTED_STATUSWORD,
    SW_FOLLOWING_ERROR,
    SW_FOLLOWS_COMMAND,
    SW_INTERNAL_LIMIT,
    PowerState,
)
from .units import INT32_MAX, INT32_MIN, AxisScale, axis_scales

POSITION_LIMIT_MARGIN = 0.02        # hardware limits (fault) = joint limits widened by 2 % of the range
SYNC_LOSS_PERIODS = 3               # no SYNC for this many periods: the drive runs its cycle itself
MAX_FREE_CYCLES = 1000              # a clock that jumped (a suspended process) is not caught up further
#: Faults of the master's own CAN adapter (applied through :class:`MasterBusFaults`).
MASTER_BUS_FAULTS = ("send_error", "bus_off")
FOREIGN_EVERY_SYNCS = 50

NMT_INITIALISING = NMT_BOOT_UP      # 0: the state a boot-up message reports
_NMT_SERVING = (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL)   # SDO, EMCY and SYNC are served here
_BOOT_UP = b"\x00"
_COMMUNICATION_AREA = (0x1000, 0x1FFF)
_APPLICATION_AREA = (0x2000, 0x9FFF)    # manufacturer and device profile area: reset node
_RPDO_COMM_AREA = (0x1400, 0x15FF)
_TPDO_COMM_AREA = (0x1800, 0x19FF)
_TPDO_TYPES = frozenset(range(0, 241)) | {252, 253, 254, 255}
_RPDO_TYPES = frozenset(range(0, 241)) | {254, 255}
_RTR_TYPES = frozenset({252, 253})
_SYNCHRONOUS_MAX = 240                  # transmission types 0..240 act on the SYNC
#: CAN-IDs no PDO may use (CiA 301): NMT, SYNC/EMCY, TIME, SDO, LSS and NMT error control ranges.
_RESTRICTED_CAN_IDS = ((0x000, 0x07F), (0x101, 0x180), (0x581, 0x5FF), (0x601, 0x67F),
                       (0x6E0, 0x6FF), (0x701, 0x7FF))
_COB_ID_RESERVED = 0x1FFFF800           # bits 11..28 of a COB-ID entry with an 11-bit identifier
_COB_ID_BITS_0_TO_29 = 0x3FFFFFFF       # what may not change while a PDO exists
PDO_MAX_BITS = 64
SDO_INITIATE_REQUESTS = (0x20, 0x40)    # command specifier bits of an initiate download / upload
#: factory_tpdos: TPDO3 and TPDO4 valid at power-on, event-driven, this event timer.
FACTORY_TPDOS = (0x1802, 0x1803)
FACTORY_EVENT_TIMER_MS = 100
FOLLOWING_WINDOW_OFF = 0xFFFFFFFF       # 0x6065 of this value switches the following check off
#: The drive without a personality: CiA 301/402 and nothing more.
STRICT_DRIVE = DriveTraits()
_EPS_S = 1e-9

_STRUCT_CHAR = {0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I"}
_STATUSWORD = {**REPORTED_STATUSWORD, PowerState.NOT_READY_TO_SWITCH_ON: 0x0200,
               PowerState.FAULT_REACTION_ACTIVE: 0x021F}
#: The error register bit of each error code class (CiA 301): current, voltage, temperature;
#: communication (0x81xx, 0x82xx) is bit 4; every error sets bit 0 (generic).
_ERROR_REGISTER_BITS = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}
_COMMUNICATION_ERROR_CLASSES = (0x81, 0x82)
_POWER_STAGE_ON = (PowerState.SWITCHED_ON, PowerState.OPERATION_ENABLED, PowerState.QUICK_STOP_ACTIVE)
OD_ERROR_HISTORY = 0x1003               # pre-defined error field: :00 count, :01 the newest
_MODES = (MODE_CSP, MODE_HOMING)


def error_register_of(code: int) -> int:
    """0x1001 while the drive holds error ``code`` (0 without one)."""
    if not code:
        return 0
    if code >> 8 in _COMMUNICATION_ERROR_CLASSES:
        return ERROR_REGISTER_COMMUNICATION
    return ERROR_REGISTER_GENERIC | _ERROR_REGISTER_BITS.get(code >> 12, 0)


def _restricted_can_id(can_id: int) -> bool:
    return any(lo <= can_id <= hi for lo, hi in _RESTRICTED_CAN_IDS)


def pdo_directions(var: ODVariable) -> tuple[bool, bool]:
    """(mappable into a TPDO, mappable into an RPDO) of an object, from its EDS entry: it must
    say PDOMapping=1; then ro/const/rwr go into TPDOs, wo/rww into RPDOs, rw into both."""
    if not var.pdo_mappable:
        return False, False
    access = var.access_type
    return access in ("ro", "const", "rw", "rwr"), access in ("wo", "rw", "rww")


class MasterBusFaults(can.BusABC):
    """The master's CAN adapter with injected faults, because no real adapter exists here.

    It wraps the master's virtual bus; the simulator applies a fault at its SYNC
    like any other (:meth:`apply`).  ``send_error``: the next N ``send`` calls raise
    ``can.CanOperationError``, as python-can's SocketCAN interface does when the
    transmit queue is full (ENOBUFS).  ``bus_off``: one error frame whose id has
    CAN_ERR_BUSOFF, as SocketCAN reports bus-off; from then on every send fails and
    nothing is received (the controller is off the bus).  Only runs with such a
    fault use the wrapper; every other run talks to the virtual bus directly.
    """

    def __init__(self, inner: can.BusABC):
        super().__init__(channel=getattr(inner, "channel_info", "virtual"))
        self.inner = inner
        self.channel_info = f"{getattr(inner, 'channel_info', 'virtual')} (fault injection)"
        self.refuse_sends = 0
        self.bus_off = False
        self._error_frame: can.Message | None = None

    def apply(self, spec: FaultSpec) -> None:
        if spec.kind == "send_error":
            self.refuse_sends += spec.value
        elif spec.kind == "bus_off":
            self.bus_off = True
            self._error_frame = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True,
                                            is_extended_id=False, data=bytes(8))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.bus_off:
            raise can.CanOperationError("Failed to transmit: [Errno 100] Network is down (bus-off)")
        if self.refuse_sends:
            self.refuse_sends -= 1
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        if self._error_frame is not None:
            msg, self._error_frame = self._error_frame, None
            return msg, False
        if self.bus_off:
            while self.inner.recv(0) is not None:
                pass        # frames on the wire never reach a controller that is off the bus
            return None, False
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


# =========================================================================== the object dictionary
class _SdoServer(SdoServer):
    """canopen's SDO server protocol; its answers go through the drive (late, lost, silent)."""

    def __init__(self, node: canopen.LocalNode, respond: Callable[[bytes], None]):
        super().__init__(COB_SDO_REQUEST + node.id, COB_SDO_RESPONSE + node.id, node)
        self._respond = respond

    def send_response(self, response) -> None:
        self._respond(bytes(response))


class _SimNode(canopen.LocalNode):
    """The object dictionary and SDO server of one drive.  Beyond ``canopen.LocalNode``: a
    sub-index of a VAR other than 0 does not exist (abort 0x06090011), a stored write is
    reported (``after_write``), and an object range can be restored to its defaults."""

    def __init__(self, node_id: int, od, respond: Callable[[bytes], None],
                 after_write: Callable[[int, int, int], None]):
        super().__init__(node_id, od)
        # canopen's NmtSlave would start its own heartbeat thread on 0x1017: the drive produces it.
        self._write_callbacks.remove(self.nmt.on_write)
        self.sdo = _SdoServer(self, respond)
        self._after_write = after_write

    def _find_object(self, index, subindex):
        obj = super()._find_object(index, subindex)
        if subindex != 0 and isinstance(self.object_dictionary[index], ODVariable):
            raise SdoAbortedError(ABORT_NO_SUBINDEX)
        return obj

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        super().set_data(index, subindex, data, check_writable)
        self._after_write(index, subindex, self._find_object(index, subindex).decode_raw(data))

    def variable(self, index: int, subindex: int = 0) -> ODVariable:
        obj = self.object_dictionary[index]
        return obj if isinstance(obj, ODVariable) else obj[subindex]

    def restore_defaults(self, area: tuple[int, int]) -> None:
        """Forget every value written to an index in ``area`` (lo, hi): the defaults hold again."""
        for index in [i for i in self.data_store if area[0] <= i <= area[1]]:
            del self.data_store[index]


def _apply_traits(od, traits: DriveTraits) -> None:
    """The factory defaults and access types a personality changes in the EDS's dictionary."""
    if traits.emcy_cob_id_const:
        od[OD_COB_ID_EMCY].access_type = "const"
    if traits.factory_tpdos:
        for comm in FACTORY_TPDOS:
            od[comm][PDO_COB_ID].default &= ~COB_INVALID
            od[comm][PDO_EVENT_TIMER].default = FACTORY_EVENT_TIMER_MS
    if not traits.rtr_allowed:
        for comm in [i for i in od if _TPDO_COMM_AREA[0] <= i <= _TPDO_COMM_AREA[1]]:
            od[comm][PDO_COB_ID].default |= COB_NO_RTR


# =========================================================================== PDOs
@dataclass(frozen=True, slots=True)
class Pdo:
    """One valid PDO as its communication and mapping parameters define it."""
    comm_index: int
    cob_id: int                              # the 11-bit identifier
    transmission: int                        # 0..240 synchronous, 252/253 RTR, 254/255 event
    objects: tuple[tuple[int, int], ...]     # (index, sub-index) of each mapped object
    layout: struct.Struct
    rtr_allowed: bool
    inhibit_s: float = 0.0                   # TPDO: shortest time between two
    event_timer_s: float = 0.0               # TPDO (event-driven): longest time between two


@dataclass(slots=True)
class _RpdoChannel:
    pdo: Pdo
    pending: tuple[int, ...] | None = None   # received, to be actuated at the next SYNC


@dataclass(slots=True)
class _TpdoChannel:
    pdo: Pdo
    syncs: int = 0                           # SYNCs since the last transmission (types 1..240)
    last_frame: bytes | None = None
    last_sent_s: float = -math.inf
    sampled: bytes | None = None             # type 252: the data sampled at the last SYNC


class PdoParameters:
    """The PDO communication and mapping parameters of one device by the CiA 301 rules: which
    writes are refused with which abort code, and the valid PDOs they define."""

    def __init__(self, node: _SimNode, traits: DriveTraits):
        self.node = node
        self.traits = traits
        od = node.object_dictionary
        self.rpdo_comms = [i for i in od if _RPDO_COMM_AREA[0] <= i <= _RPDO_COMM_AREA[1]]
        self.tpdo_comms = [i for i in od if _TPDO_COMM_AREA[0] <= i <= _TPDO_COMM_AREA[1]]

    def _value(self, index: int, subindex: int) -> int:
        return self.node.variable(index, subindex).decode_raw(self.node.get_data(index, subindex))

    def is_parameter(self, index: int) -> bool:
        comm = index - PDO_MAPPING_OFFSET if index & PDO_MAPPING_OFFSET else index
        return comm in self.rpdo_comms or comm in self.tpdo_comms

    def write_problem(self, index: int, subindex: int, value: int) -> int | None:
        """The abort code of a write (None: allowed).  A mapping is changed only while the PDO
        is invalid and, for an entry, while sub 0 is 0 (else 0x08000022)."""
        comm = index - PDO_MAPPING_OFFSET if index & PDO_MAPPING_OFFSET else index
        tpdo = comm in self.tpdo_comms
        current_cob = self._value(comm, PDO_COB_ID)
        valid = not current_cob & COB_INVALID
        if index == comm:
            if subindex == PDO_COB_ID:
                return self._cob_id_problem(tpdo, current_cob, value)
            if subindex == PDO_TRANSMISSION_TYPE:
                types = _TPDO_TYPES if tpdo and self.traits.rtr_allowed else (
                    _TPDO_TYPES - _RTR_TYPES if tpdo else _RPDO_TYPES)
                return None if value in types else ABORT_VALUE_RANGE
            if subindex == PDO_INHIBIT_TIME and valid:
                return ABORT_VALUE_RANGE         # not changed while the PDO exists
            return None
        if valid:
            return ABORT_DEVICE_STATE
        if subindex == 0:
            return self._mapping_count_problem(index, tpdo, value)
        if self._value(index, 0) != 0:
            return ABORT_DEVICE_STATE
        return None if value == 0 else self._mapping_entry_problem(tpdo, value)

    def _cob_id_problem(self, tpdo: bool, current: int, value: int) -> int | None:
        if value & (COB_FRAME_29BIT | _COB_ID_RESERVED):
            return ABORT_VALUE_RANGE             # 11-bit identifiers only
        if tpdo and not self.traits.rtr_allowed and not value & COB_NO_RTR:
            return ABORT_VALUE_RANGE             # no RTR here: bit 30 must be 1
        if value & COB_INVALID:
            return None
        if not current & COB_INVALID and (value ^ current) & _COB_ID_BITS_0_TO_29:
            return ABORT_VALUE_RANGE             # bits 0..29 do not change while the PDO exists
        if _restricted_can_id(value & COB_ID_MASK):
            return ABORT_VALUE_RANGE
        return None

    def _mapping_count_problem(self, mapping: int, tpdo: bool, count: int) -> int | None:
        if count == 0:
            return None
        if count not in self.node.object_dictionary[mapping]:
            return ABORT_PDO_LENGTH
        bits = 0
        for k in range(1, count + 1):
            entry = self._value(mapping, k)
            problem = ABORT_NO_OBJECT if entry == 0 else self._mapping_entry_problem(tpdo, entry)
            if problem is not None:
                return problem
            bits += entry & 0xFF
        return ABORT_PDO_LENGTH if bits > PDO_MAX_BITS else None

    def _mapping_entry_problem(self, tpdo: bool, entry: int) -> int | None:
        index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        od = self.node.object_dictionary
        if index not in od:
            return ABORT_NO_OBJECT
        obj = od[index]
        exists = subindex == 0 if isinstance(obj, ODVariable) else subindex in obj
        if not exists:
            return ABORT_NO_OBJECT
        var = self.node.variable(index, subindex)
        into_tpdo, into_rpdo = pdo_directions(var)
        if not (into_tpdo if tpdo else into_rpdo) or bits != len(var):
            return ABORT_NOT_MAPPABLE
        return None

    def valid_pdos(self, comms: Sequence[int]) -> list[Pdo]:
        return [p for p in map(self._read, comms) if p is not None]

    def _read(self, comm: int) -> Pdo | None:
        cob = self._value(comm, PDO_COB_ID)
        if cob & COB_INVALID:
            return None
        mapping = comm + PDO_MAPPING_OFFSET
        objects, chars = [], "<"
        for k in range(1, self._value(mapping, 0) + 1):
            entry = self._value(mapping, k)
            index, subindex = entry >> 16, (entry >> 8) & 0xFF
            objects.append((index, subindex))
            chars += _STRUCT_CHAR[self.node.variable(index, subindex).data_type]
        record = self.node.object_dictionary[comm]
        tpdo = comm in self.tpdo_comms
        inhibit_s = self._value(comm, PDO_INHIBIT_TIME) * 100e-6 if tpdo and PDO_INHIBIT_TIME in record else 0.0
        timer_s = self._value(comm, PDO_EVENT_TIMER) / 1000 if tpdo and PDO_EVENT_TIMER in record else 0.0
        return Pdo(comm, cob & COB_ID_MASK, self._value(comm, PDO_TRANSMISSION_TYPE), tuple(objects),
                   struct.Struct(chars), not cob & COB_NO_RTR, inhibit_s, timer_s)


# =========================================================================== CiA 301
class Cia301Slave:
    """The CiA 301 side of one simulated device: NMT with boot-up and resets, the heartbeat
    producer and consumer, EMCY on 0x1014, the SDO server (silent where CiA 301 says, answers
    late or lost as the traits say), the PDO configuration by the CiA 301 procedure, and PDO
    reception and transmission.  The application on top (:class:`SimulatedAxisDrive`)
    implements the ``_application_*`` hooks, the live values and the cycle."""

    def __init__(self, sim: "DriveSimulator", node_id: int, eds_path: Path, traits: DriveTraits):
        self.sim = sim
        self.node_id = node_id
        self.traits = traits
        od = canopen.import_od(str(eds_path), node_id)
        _apply_traits(od, traits)
        self.node = _SimNode(node_id, od, self._answer_sdo, self._after_write)
        self.node.add_read_callback(self._read_live)
        self.node.add_write_callback(self._check_write)
        self.pdo_parameters = PdoParameters(self.node, traits)
        self.nmt_state = NMT_INITIALISING
        self._boots = 0                   # power-ons and resets: a boot-up of an older one is void
        self.heartbeat_period_s = 0.0
        self._next_beat_s: float | None = None
        self.consumer_cob: int | None = None      # 0x700 + the producer's node id; None: off
        self.consumer_time_s = 0.0
        self.master_seen_s: float | None = None   # monitoring starts at the first heartbeat
        self.master_lost = False
        self.emcy_cob: int | None = None
        self.sync_cob = COB_SYNC
        self.last_sync_s: float | None = None
        self.rpdos: dict[int, _RpdoChannel] = {}
        self.tpdos: list[_TpdoChannel] = []
        self._lose_answer_to = traits.lost_sdo_index
        self._drop_answer = False
        # Injected faults of the communication.
        self.heartbeat_stopped = self.tpdo_stopped = self.rpdo_dropped = False
        self.tpdo_delay = 0
        self._delayed: deque[tuple[int, int, bytes]] = deque()
        self.refuse_sdo: list[FaultSpec] = []

    def value(self, index: int, subindex: int = 0) -> int:
        """An object's value as the device holds it (live values included)."""
        return self.node.variable(index, subindex).decode_raw(self.node.get_data(index, subindex))

    # ------------------------------------------------------------------ NMT
    def power_on(self) -> None:
        """INITIALISATION for the boot time (silent), then the boot-up and PRE-OPERATIONAL."""
        self._initialise(application=True, boot_time_s=self.traits.boot_time_s)

    def _initialise(self, application: bool, boot_time_s: float) -> None:
        if self.nmt_state == NMT_OPERATIONAL:
            self._discard_rpdo_data()
        self.nmt_state = NMT_INITIALISING
        if application:
            self.node.restore_defaults(_APPLICATION_AREA)
            self._application_reset()
        self.node.restore_defaults(_COMMUNICATION_AREA)
        self._load_communication()
        self._boots += 1
        boot = self._boots
        if boot_time_s > 0:
            self.sim.defer(boot_time_s, lambda: self._boot_up(boot))
        else:
            self._boot_up(boot)

    def _boot_up(self, boot: int) -> None:
        if boot != self._boots or self.nmt_state != NMT_INITIALISING:
            return
        self.nmt_state = NMT_PRE_OPERATIONAL
        self.sim.send(COB_HEARTBEAT + self.node_id, _BOOT_UP)
        self._restart_heartbeat()
        self._application_started()

    def on_nmt(self, command: int) -> None:
        """An NMT command for this node; a node in INITIALISATION is not on the bus yet."""
        if self.nmt_state == NMT_INITIALISING:
            return
        if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self._connection_event()
            node = command == NMT_RESET_NODE
            self._initialise(application=node, boot_time_s=self.traits.boot_time_s if node else 0.0)
            return
        new = {NMT_START: NMT_OPERATIONAL, NMT_STOP: NMT_STOPPED,
               NMT_ENTER_PRE_OPERATIONAL: NMT_PRE_OPERATIONAL}.get(command)
        if new is None or new == self.nmt_state:
            return
        if self.nmt_state == NMT_OPERATIONAL:
            self._discard_rpdo_data()
        self.nmt_state = new
        if new == NMT_OPERATIONAL:
            for ch in self.tpdos:
                ch.syncs, ch.last_frame, ch.last_sent_s, ch.sampled = 0, None, -math.inf, None
        elif new == NMT_STOPPED:
            self._connection_event()

    def _discard_rpdo_data(self) -> None:
        for ch in self.rpdos.values():
            ch.pending = None

    # ------------------------------------------------------------------ the device's clock
    def tick(self, now_s: float) -> None:
        """What runs on the device's own clock: heartbeat producer and consumer, event timers."""
        self._produce_heartbeat(now_s)
        self._consume_heartbeat(now_s)
        if self.nmt_state == NMT_OPERATIONAL:
            self._send_event_tpdos(now_s)

    def _restart_heartbeat(self) -> None:
        ms = self.value(OD_PRODUCER_HEARTBEAT)
        self.heartbeat_period_s = ms / 1000
        self._next_beat_s = self.sim.now_s + self.heartbeat_period_s if ms else None

    def _produce_heartbeat(self, now_s: float) -> None:
        if (self._next_beat_s is None or self.nmt_state == NMT_INITIALISING
                or now_s + _EPS_S < self._next_beat_s):
            return
        if not self.heartbeat_stopped:
            self.sim.send(COB_HEARTBEAT + self.node_id, bytes([self.nmt_state]))
        self._next_beat_s += self.heartbeat_period_s
        if self._next_beat_s < now_s:            # the clock jumped: no burst of late beats
            self._next_beat_s = now_s + self.heartbeat_period_s

    def _load_consumer(self) -> None:
        entry = self.value(OD_CONSUMER_HEARTBEAT, 1)
        time_ms = entry & 0xFFFF
        self.consumer_cob = COB_HEARTBEAT + ((entry >> 16) & 0x7F) if time_ms else None
        self.consumer_time_s = time_ms / 1000
        self.master_seen_s, self.master_lost = None, False

    def on_consumed_heartbeat(self, now_s: float) -> None:
        """A heartbeat (of any NMT state) of the producer 0x1016 watches."""
        if self.nmt_state != NMT_INITIALISING:
            self.master_seen_s, self.master_lost = now_s, False

    def _consume_heartbeat(self, now_s: float) -> None:
        """No heartbeat for longer than the consumer time: EMCY 0x8130 and the 0x6007
        reaction, once per episode."""
        if (self.consumer_cob is None or self.master_seen_s is None or self.master_lost
                or not now_s - self.master_seen_s > self.consumer_time_s + _EPS_S):
            return
        self.master_lost = True
        self._heartbeat_lost()

    # ------------------------------------------------------------------ EMCY, SDO
    def send_emcy(self, code: int, register: int) -> None:
        """An EMCY on the 0x1014 COB-ID, where CiA 301 lets one go (PRE-OPERATIONAL, OPERATIONAL)."""
        if self.emcy_cob is not None and self.nmt_state in _NMT_SERVING:
            self.sim.send(self.emcy_cob, struct.pack("<HB5x", code, register))

    def on_sdo_request(self, data: bytes) -> None:
        """An SDO request; silent in INITIALISATION and STOPPED, and to a frame of other length."""
        if self.nmt_state not in _NMT_SERVING or len(data) != 8:
            return
        if (self._lose_answer_to is not None and data[0] & 0xE0 in SDO_INITIATE_REQUESTS
                and int.from_bytes(data[1:3], "little") == self._lose_answer_to):
            self._lose_answer_to = None          # lost once: the transfer is carried out unanswered
            self._drop_answer = True
        self.node.sdo.on_request(COB_SDO_REQUEST + self.node_id, data, 0.0)

    def _answer_sdo(self, response: bytes) -> None:
        if self._drop_answer:
            self._drop_answer = False
        elif self.traits.sdo_delay_s > 0:
            self.sim.defer(self.traits.sdo_delay_s, lambda: self._send_sdo_answer(response))
        else:
            self._send_sdo_answer(response)

    def _send_sdo_answer(self, response: bytes) -> None:
        if self.nmt_state in _NMT_SERVING:
            self.sim.send(COB_SDO_RESPONSE + self.node_id, response)

    # ------------------------------------------------------------------ writes
    def _check_write(self, index: int, subindex: int, od, data: bytes) -> None:
        """Refuse a write before it is stored, with the CiA 301/402 abort code."""
        for spec in self.refuse_sdo:
            if spec.param is None or spec.param == index:
                raise SdoAbortedError(ABORT_CANNOT_STORE)
        value = od.decode_raw(data)
        if self.pdo_parameters.is_parameter(index):
            problem = self.pdo_parameters.write_problem(index, subindex, value)
        elif index < _APPLICATION_AREA[0]:
            problem = self._communication_write_problem(index, subindex, value)
        else:
            problem = self._application_write_problem(index, subindex, value)
        if problem is not None:
            raise SdoAbortedError(problem)

    def _communication_write_problem(self, index: int, subindex: int, value: int) -> int | None:
        if index == OD_COB_ID_SYNC and value & (COB_SYNC_GENERATOR | COB_FRAME_29BIT | _COB_ID_RESERVED):
            return ABORT_VALUE_RANGE             # no SYNC producer here; 11-bit identifiers only
        if index == OD_COB_ID_EMCY:
            current = self.value(OD_COB_ID_EMCY)
            if value & (COB_NO_RTR | COB_FRAME_29BIT | _COB_ID_RESERVED):
                return ABORT_VALUE_RANGE
            if not current & COB_INVALID and not value & COB_INVALID and (value ^ current) & COB_ID_MASK:
                return ABORT_VALUE_RANGE         # the identifier of a valid EMCY does not change
        if index == OD_ERROR_HISTORY and value != 0:
            return ABORT_VALUE_RANGE             # only 0 (clear the history) may be written
        if index == OD_CONSUMER_HEARTBEAT and subindex == 1 and value & 0xFFFF and (
                value >> 24 or not 1 <= (value >> 16) & 0xFF <= 127):
            return ABORT_VALUE_RANGE             # reserved bits set or no such node
        return None

    def _after_write(self, index: int, subindex: int, value: int) -> None:
        """A stored write acts at once (parameters act when written)."""
        if self.pdo_parameters.is_parameter(index):
            self._load_pdos()
            self.sim.routes_changed()
        elif index == OD_PRODUCER_HEARTBEAT:
            self._restart_heartbeat()
        elif index == OD_CONSUMER_HEARTBEAT:
            self._load_consumer()
            self.sim.routes_changed()
        elif index == OD_COB_ID_EMCY:
            self._load_emcy()
        elif index == OD_COB_ID_SYNC:
            self.sync_cob = self.value(OD_COB_ID_SYNC) & COB_ID_MASK
            self.sim.routes_changed()
        else:
            self._parameter_written(index, subindex, value)

    def _load_communication(self) -> None:
        self._load_pdos()
        self._restart_heartbeat()
        self._load_consumer()
        self._load_emcy()
        self.sync_cob = self.value(OD_COB_ID_SYNC) & COB_ID_MASK
        self.sim.routes_changed()

    def _load_emcy(self) -> None:
        cob = self.value(OD_COB_ID_EMCY)
        self.emcy_cob = None if cob & COB_INVALID else cob & COB_ID_MASK

    def _load_pdos(self) -> None:
        parameters = self.pdo_parameters
        self.rpdos = {p.cob_id: _RpdoChannel(p) for p in parameters.valid_pdos(parameters.rpdo_comms)}
        self.tpdos = [_TpdoChannel(p) for p in parameters.valid_pdos(parameters.tpdo_comms)]

    # ------------------------------------------------------------------ PDO traffic
    def on_rpdo(self, channel: _RpdoChannel, data: bytes) -> None:
        """An RPDO (OPERATIONAL only): synchronous ones wait for the next SYNC, event-driven
        ones act now; a length other than the mapping's is an EMCY and is not processed."""
        if self.nmt_state != NMT_OPERATIONAL or self.rpdo_dropped:
            return
        size = channel.pdo.layout.size
        if len(data) != size:
            self.send_emcy(EMCY_PDO_LENGTH if len(data) < size else EMCY_PDO_LENGTH_EXCEEDED,
                           ERROR_REGISTER_COMMUNICATION)
            return
        values = channel.pdo.layout.unpack(data)
        if channel.pdo.transmission <= _SYNCHRONOUS_MAX:
            channel.pending = values
        else:
            self._actuate(channel.pdo.objects, values)

    def on_sync(self, sync_count: int) -> None:
        """A SYNC (not processed in STOPPED): synchronous TPDOs sampled and sent, the RPDOs of
        the last period actuated, then one cycle of the application."""
        if self.nmt_state not in _NMT_SERVING:
            return
        self.last_sync_s = self.sim.now_s
        operational = self.nmt_state == NMT_OPERATIONAL
        if operational:
            self._send_sync_tpdos(sync_count)
            for ch in self.rpdos.values():
                if ch.pending is not None:
                    values, ch.pending = ch.pending, None
                    self._actuate(ch.pdo.objects, values)
        self._cycle(synced=True)
        if operational:
            self._send_event_tpdos(self.sim.now_s)
        while self._delayed and self._delayed[0][0] <= sync_count:
            _, cob, frame = self._delayed.popleft()
            self.sim.send(cob, frame)

    def _send_sync_tpdos(self, sync_count: int) -> None:
        for ch in self.tpdos:
            kind = ch.pdo.transmission
            if 1 <= kind <= _SYNCHRONOUS_MAX:
                ch.syncs += 1
                if ch.syncs >= kind:
                    ch.syncs = 0
                    self._send_tpdo(ch, self._sample(ch.pdo), sync_count)
            elif kind == 0:                       # acyclic synchronous: at the SYNC, if it changed
                frame = self._sample(ch.pdo)
                if frame != ch.last_frame:
                    self._send_tpdo(ch, frame, sync_count)
            elif kind == 252:
                ch.sampled = self._sample(ch.pdo)

    def _send_event_tpdos(self, now_s: float) -> None:
        """Event-driven TPDOs (254/255): on a change of their data or when the event timer
        runs out, never within the inhibit time."""
        for ch in self.tpdos:
            pdo = ch.pdo
            if pdo.transmission < 254 or now_s - ch.last_sent_s + _EPS_S < pdo.inhibit_s:
                continue
            frame = self._sample(pdo)
            if frame != ch.last_frame or (pdo.event_timer_s
                                          and now_s - ch.last_sent_s + _EPS_S >= pdo.event_timer_s):
                self._send_tpdo(ch, frame, self.sim.sync_count)

    def on_remote_request(self, channel: _TpdoChannel) -> None:
        """A remote frame on a TPDO's COB-ID: answered where RTR is allowed (bit 30 = 0)."""
        if self.nmt_state != NMT_OPERATIONAL or not channel.pdo.rtr_allowed:
            return
        frame = channel.sampled if channel.pdo.transmission == 252 else self._sample(channel.pdo)
        if frame is not None:
            self._send_tpdo(channel, frame, self.sim.sync_count)

    def _send_tpdo(self, channel: _TpdoChannel, frame: bytes, sync_count: int) -> None:
        channel.last_frame, channel.last_sent_s = frame, self.sim.now_s
        if self.tpdo_stopped:
            return
        if self.tpdo_delay:
            self._delayed.append((sync_count + self.tpdo_delay, channel.pdo.cob_id, frame))
        else:
            self.sim.send(channel.pdo.cob_id, frame)

    def _sample(self, pdo: Pdo) -> bytes:
        return pdo.layout.pack(*[self._pdo_value(index, subindex) for index, subindex in pdo.objects])

    # ------------------------------------------------------------------ the application's part
    def _pdo_value(self, index: int, subindex: int) -> int:
        return self.value(index, subindex)

    def _read_live(self, index: int, subindex: int, od) -> int | None:
        return None

    def _application_reset(self) -> None:
        """Reset application: the application's state as at power-on."""

    def _application_started(self) -> None:
        """The device is on the bus (boot-up sent)."""

    def _application_write_problem(self, index: int, subindex: int, value: int) -> int | None:
        return None

    def _parameter_written(self, index: int, subindex: int, value: int) -> None:
        """A written application object acts."""

    def _actuate(self, objects: Sequence[tuple[int, int]], values: Sequence[int]) -> None:
        """RPDO data reaches the application."""

    def _cycle(self, synced: bool) -> None:
        """One cycle of the application (``synced``: at a SYNC, else on the device's clock)."""

    def _heartbeat_lost(self) -> None:
        """The consumer missed the producer's heartbeat."""

    def _connection_event(self) -> None:
        """NMT stop or reset: the other 0x6007 events."""


# =========================================================================== CiA 402
class _HomingMode:
    """The homing-mode part of :class:`SimulatedAxisDrive` (a mixin: its state is the drive's)."""

    def _set_mode(self, mode: int) -> None:
        if mode != self.mode:
            self.homing.interrupt()
        self.mode = mode

    def _command_homing(self, start: bool) -> None:
        """Controlword bit 4 rising in OPERATION ENABLED, homing mode: a homing starts; bit 8
        (halt) interrupts it."""
        if self.mode != MODE_HOMING:
            return
        if self.controlword & CW_BIT_HALT:
            self.homing.interrupt()
        elif start and self.state is PowerState.OPERATION_ENABLED:
            v = self.value
            params = HomingParameters(v(OD_HOMING_METHOD), v(OD_HOME_OFFSET), float(v(OD_HOMING_SPEEDS, 1)),
                                      float(v(OD_HOMING_SPEEDS, 2)), float(v(OD_HOMING_ACCELERATION)))
            home = self.homing.start(params, self.position)
            if home is not None:
                self._shift_frame(home - self.position)
                self.position = home

    def _step_homing(self, dt: float) -> None:
        """One cycle enabled in homing mode: the homing's motion; the CSP target follows the
        position, so CSP resumes where the homing left the axis."""
        self.position, self.velocity, shift = self.homing.step(self.position, self.velocity, dt)
        self._shift_frame(shift)
        self.target = self.previous_target = self.position
        self.demand_counts = self.position_counts()
        self._demands.extend([(self.demand_counts, 0)] * self._demands.maxlen)

    def _shift_frame(self, shift: float) -> None:
        """The position frame moved by ``shift`` counts (the home position was set): the
        hardware limits, fixed to the machine, move with it."""
        lo, hi = self.hardware_limit_counts
        self.hardware_limit_counts = (lo + shift, hi + shift)


class SimulatedAxisDrive(_HomingMode, Cia301Slave):
    """One simulated CiA 402 CSP drive (positions in counts, like a real drive): the power
    state machine (the transition table only), the CSP motor model, the targets limited to
    0x607D, the following-error and position-limit faults, the 0x6007 reaction, homing mode
    (:class:`.simhoming.SimHoming`, its switch at ``home_switch`` axis units; ``homed``: the
    drive powers on homed) and the error history 0x1003."""

    def __init__(self, sim: "DriveSimulator", scale: AxisScale, *, max_velocity: float,
                 max_acceleration: float, bandwidth_hz: float, initial_q: float,
                 eds_path: Path = EDS_PATH, traits: DriveTraits = STRICT_DRIVE,
                 home_switch: float = 0.0, homed: bool = False):
        self.scale = scale
        self.v_max = max_velocity * scale.counts_per_unit            # counts/s
        self.a_max = max_acceleration * scale.counts_per_unit        # counts/s^2
        self.omega = 2 * math.pi * bandwidth_hz
        lo, hi = scale.limits
        margin = POSITION_LIMIT_MARGIN * (hi - lo)
        ends = sorted(scale.sign * q * scale.counts_per_unit + scale.offset_counts
                      for q in (lo - margin, hi + margin))
        # Position actual outside these faults the drive (EMCY 0x8612), a limit switch of sorts;
        # targets are limited to 0x607D (software limits, from the master) well before.
        self.hardware_limit_counts = (ends[0], ends[1])
        self.position = float(scale.sign * initial_q * scale.counts_per_unit + scale.offset_counts)
        self.velocity = 0.0
        self.stalled = False                     # injected: the motor does not move
        self._power_on_fault = traits.power_on_fault
        self._first_enable_pending = traits.first_enable_s > 0
        self._homed_at_power_on = homed
        self.homing = SimHoming(scale.sign * home_switch * scale.counts_per_unit + scale.offset_counts,
                                homed)
        self.error_history: deque[int] = deque(maxlen=4)
        super().__init__(sim, scale.node_id, eds_path, traits)
        self._live: dict[int, Callable[[], int]] = {
            OD_STATUSWORD: self.statusword, OD_POSITION_ACTUAL: self.position_counts,
            OD_VELOCITY_ACTUAL: self.velocity_counts, OD_ERROR_CODE: lambda: self.error_code,
            OD_ERROR_REGISTER: lambda: error_register_of(self.error_code),
            OD_CONTROLWORD: lambda: self.controlword, OD_TARGET_POSITION: lambda: self.demand_counts,
            OD_VELOCITY_OFFSET: lambda: self.demand_velocity_offset,
            OD_MODES_OF_OPERATION: lambda: self.mode, OD_MODES_OF_OPERATION_DISPLAY: lambda: self.mode}
        self._application_reset()

    # ------------------------------------------------------------------ object dictionary
    def _read_live(self, index: int, subindex: int, od) -> int | None:
        if index == OD_ERROR_HISTORY:
            history = self.error_history
            return len(history) if subindex == 0 else (history[subindex - 1] if subindex <= len(history) else 0)
        getter = self._live.get(index)
        return getter() if getter is not None else None

    def _pdo_value(self, index: int, subindex: int) -> int:
        getter = self._live.get(index)
        return getter() if getter is not None else self.value(index, subindex)

    def _application_write_problem(self, index: int, subindex: int, value: int) -> int | None:
        if index == OD_MODES_OF_OPERATION and value not in _MODES:
            return ABORT_VALUE_RANGE             # this drive does CSP and homing
        if index == OD_HOMING_METHOD and value not in SIM_HOMING_METHODS:
            return ABORT_VALUE_RANGE
        if index == OD_INTERPOLATION_PERIOD and subindex == 1 and value == 0:
            return ABORT_VALUE_RANGE
        if (index == OD_ABORT_CONNECTION_OPTION
                and not ABORT_CONNECTION_NO_ACTION <= value <= ABORT_CONNECTION_QUICK_STOP):
            return ABORT_VALUE_RANGE             # no manufacturer-specific codes here
        if index == OD_QUICK_STOP_OPTION and not 0 <= value <= 8:
            return ABORT_VALUE_RANGE
        return None

    def _parameter_written(self, index: int, subindex: int, value: int) -> None:
        if index == OD_CONTROLWORD:
            self.command(value)                  # by SDO as by PDO
        elif index == OD_TARGET_POSITION:
            self.demand_counts = value           # the target from the next cycle on, as by PDO
        elif index == OD_VELOCITY_OFFSET:
            self.demand_velocity_offset = value
        elif index == OD_MODES_OF_OPERATION:
            self._set_mode(value)
        elif index == OD_ERROR_HISTORY:
            self.error_history.clear()
        elif index == OD_INTERPOLATION_PERIOD:
            self.period_s = self.value(index, 1) * 10.0 ** self.value(index, 2)
        elif index == OD_FOLLOWING_ERROR_WINDOW:
            self.window_counts = math.inf if value == FOLLOWING_WINDOW_OFF else float(value)
        elif index == OD_QUICK_STOP_OPTION:
            self.quick_stop_option = value
        elif index == OD_QUICK_STOP_DECELERATION:
            self.quick_stop_decel = float(value) or self.a_max
        elif index == OD_SOFTWARE_POSITION_LIMIT:
            self.software_limit_counts = (float(self.value(index, 1)), float(self.value(index, 2)))
        elif index == OD_ABORT_CONNECTION_OPTION:
            self.abort_option = value

    def _application_reset(self) -> None:
        """Power-on state of the application; the motor stays where it is."""
        self.state = PowerState.NOT_READY_TO_SWITCH_ON
        self.controlword = 0
        self.demand_counts = max(INT32_MIN, min(INT32_MAX, round(self.position)))
        self.demand_velocity_offset = 0
        self.target = self.previous_target = self.position
        self.velocity_offset = 0.0
        self.following_bit = self.limit_bit = self.target_limited = False
        self.error_code = 0
        self.connection_stop = False             # quick stop by connection loss: latched
        self._enable_since_s: float | None = None
        self.mode = self.node.variable(OD_MODES_OF_OPERATION).default
        self.homing.power_on(self._homed_at_power_on)
        self.error_history.clear()
        for index, subindex in ((OD_INTERPOLATION_PERIOD, 1), (OD_FOLLOWING_ERROR_WINDOW, 0),
                                (OD_QUICK_STOP_OPTION, 0), (OD_QUICK_STOP_DECELERATION, 0),
                                (OD_SOFTWARE_POSITION_LIMIT, 1), (OD_ABORT_CONNECTION_OPTION, 0)):
            self._parameter_written(index, subindex, self.value(index, subindex))
        # The demand of the last SYNCs: the target acts demand_latency_syncs after the next SYNC.
        self._demands = deque([(self.demand_counts, 0)] * (self.traits.demand_latency_syncs + 1),
                              maxlen=self.traits.demand_latency_syncs + 1)

    def _application_started(self) -> None:
        """Transition 1 (NOT READY TO SWITCH ON -> SWITCH ON DISABLED), or FAULT at power-on."""
        self._homed_at_power_on = False          # a reset node from now on: not homed
        if self.state is not PowerState.NOT_READY_TO_SWITCH_ON:
            return
        if self._power_on_fault is None:
            self.state = PowerState.SWITCH_ON_DISABLED
            return
        code, self._power_on_fault = self._power_on_fault, None
        self.state = PowerState.FAULT            # its reaction ended during INITIALISATION: at rest
        self.error_code = code
        self.error_history.appendleft(code)
        self.send_emcy(code, error_register_of(code))

    def _actuate(self, objects: Sequence[tuple[int, int]], values: Sequence[int]) -> None:
        for (index, _), value in zip(objects, values, strict=True):
            if index == OD_CONTROLWORD:
                self.command(value)
            elif index == OD_TARGET_POSITION:
                self.demand_counts = value
            elif index == OD_VELOCITY_OFFSET:
                self.demand_velocity_offset = value
            elif index == OD_MODES_OF_OPERATION and value in _MODES:
                self._set_mode(value)

    # ------------------------------------------------------------------ live values
    def statusword(self) -> int:
        sw = _STATUSWORD[self.state]
        if self.mode == MODE_HOMING:             # bits 10, 12, 13 are the homing's
            sw = sw & ~SW_FOLLOWS_COMMAND | self.homing.statusword_bits(self.velocity)
        if self.following_bit:
            sw |= SW_FOLLOWING_ERROR
        if self.limit_bit or self.target_limited:
            sw |= SW_INTERNAL_LIMIT
        return sw

    def position_counts(self) -> int:
        return max(INT32_MIN, min(INT32_MAX, round(self.position)))

    def velocity_counts(self) -> int:
        return max(INT32_MIN, min(INT32_MAX, round(self.velocity)))

    # ------------------------------------------------------------------ CiA 402 state machine
    def command(self, controlword: int) -> None:
        """A controlword reaches the drive (RPDO at the SYNC, or SDO): the fault reset acts on
        the rising edge of bit 7 only; every other command by the transition table."""
        rising = controlword & CW_BIT_FAULT_RESET and not self.controlword & CW_BIT_FAULT_RESET
        start = controlword & CW_BIT_HOMING_START and not self.controlword & CW_BIT_HOMING_START
        self.controlword = controlword
        if rising and self.state is PowerState.FAULT:
            self._enter(PowerState.SWITCH_ON_DISABLED)             # transition 15
            self.following_bit = self.limit_bit = False
            self.error_code = 0
            self.send_emcy(0x0000, 0)                              # error reset
        self._evaluate()
        self._command_homing(bool(start))

    def _evaluate(self) -> None:
        # Twice: switch on + enable operation from READY TO SWITCH ON is transitions 3 and 4.
        for _ in range(2):
            new = self._next_state()
            if new is self.state:
                return
            self._enter(new)

    def _next_state(self) -> PowerState:
        """The state the controlword commands from the present one (CiA 402 transition table)."""
        cw, s, S = self.controlword, self.state, PowerState
        if not (s is S.SWITCHED_ON and cw & 0x8F == 0x0F):
            self._enable_since_s = None
        if s in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE, S.FAULT) or cw & CW_BIT_FAULT_RESET:
            return s                             # automatic transitions only; bit 7: fault reset
        if not cw & CW_BIT_ENABLE_VOLTAGE:
            return S.SWITCH_ON_DISABLED          # disable voltage: 7, 9, 10, 12
        if not cw & CW_BIT_QUICK_STOP:           # quick stop: 11; 7, 10
            if s is S.OPERATION_ENABLED:
                return S.QUICK_STOP_ACTIVE
            return S.SWITCH_ON_DISABLED if s in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON) else s
        if s is S.QUICK_STOP_ACTIVE:             # 16, if 0x605A lets it and not latched
            enable = cw & CW_BIT_SWITCH_ON and cw & CW_BIT_ENABLE_OPERATION
            return (S.OPERATION_ENABLED if enable and 5 <= self.quick_stop_option <= 8
                    and not self.connection_stop else s)
        if not cw & CW_BIT_SWITCH_ON:            # shutdown: 2, 6, 8
            return S.READY_TO_SWITCH_ON if s in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON,
                                                 S.OPERATION_ENABLED) else s
        if not cw & CW_BIT_ENABLE_OPERATION:     # switch on: 3; disable operation: 5
            return S.SWITCHED_ON if s in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED) else s
        if s is S.READY_TO_SWITCH_ON:            # switch on + enable operation: 3 (+ 4)
            return S.SWITCHED_ON
        if s is S.SWITCHED_ON:                   # enable operation: 4
            return S.OPERATION_ENABLED if self._enable_ready() else s
        return s

    def _enable_ready(self) -> bool:
        """Transition 4 may happen now (slow_enable: the first one takes first_enable_s)."""
        if not self._first_enable_pending:
            return True
        now = self.sim.now_s
        if self._enable_since_s is None:
            self._enable_since_s = now
        if now - self._enable_since_s + _EPS_S < self.traits.first_enable_s:
            return False
        self._first_enable_pending = False
        return True

    def _enter(self, state: PowerState) -> None:
        self.state = state
        if state is not PowerState.OPERATION_ENABLED:
            self.homing.interrupt()
        if state is PowerState.SWITCH_ON_DISABLED:
            self.connection_stop = False

    def fault(self, code: int) -> None:
        """FAULT REACTION ACTIVE (braking on 0x6085), then FAULT at rest; the EMCY goes now."""
        if self.state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
            return
        self.state = PowerState.FAULT_REACTION_ACTIVE
        self.homing.abort(f"fault 0x{code:04X}")
        self.error_code = code
        self.error_history.appendleft(code)
        self.send_emcy(code, error_register_of(code))

    def fault_position_limit(self) -> None:
        self.limit_bit = True
        self.fault(EMCY_POSITION_LIMIT)

    # ------------------------------------------------------------------ the cycle
    def _cycle(self, synced: bool) -> None:
        """One interpolation cycle: time-based transitions, the target (at a SYNC the demand of
        demand_latency_syncs ago; without SYNC the last one held), the motor, the limits."""
        self._evaluate()
        self.previous_target = self.target
        if synced:
            self._demands.append((self.demand_counts, self.demand_velocity_offset))
            counts, offset = self._demands[0]
            self.target = self._limited_target(counts)
            self.velocity_offset = float(offset)
        else:
            self.velocity_offset = 0.0
        self._step_motor()
        self._check_limits()

    def free_cycle(self) -> None:
        """One cycle on the drive's own clock, when the SYNC is lost: the last target is held."""
        self._cycle(synced=False)

    def _limited_target(self, counts: int) -> float:
        """The target limited to 0x607D, with statusword bit 11 (internal limit active) while
        it is.  A drive already beyond a limit is held where it is, not pulled to the limit."""
        lo, hi = self.software_limit_counts
        self.target_limited = not lo <= counts <= hi
        if not self.target_limited:
            return float(counts)
        return max(min(lo, self.position), min(max(hi, self.position), float(counts)))

    def _step_motor(self) -> None:
        dt, S = self.period_s, PowerState
        if self.state is S.OPERATION_ENABLED and self.mode == MODE_HOMING:
            self._step_homing(dt)
            return
        if self.state is S.OPERATION_ENABLED and self.mode == MODE_CSP:
            if self.stalled:
                self.velocity = 0.0
                return
            # Position loop of the bandwidth, x' = omega (r - x) + v_ff, solved exactly over
            # one period with the target r interpolated linearly from the previous cycle's
            # (as a CSP drive does with 0x60C2); then the acceleration and velocity limits.
            slope = (self.target - self.previous_target) / dt
            offset = (self.velocity_offset - slope) / self.omega
            goal = (self.target + offset + (self.position - self.previous_target - offset)
                    * math.exp(-self.omega * dt))
            wanted = (goal - self.position) / dt
            dv = max(-self.a_max * dt, min(self.a_max * dt, wanted - self.velocity))
            self.velocity = max(-self.v_max, min(self.v_max, self.velocity + dv))
        else:
            # Every other state brakes on the quick-stop deceleration (0x6085).
            dv = min(abs(self.velocity), self.quick_stop_decel * dt)
            self.velocity -= math.copysign(dv, self.velocity)
            if self.velocity == 0.0:
                if self.state is S.QUICK_STOP_ACTIVE and self.quick_stop_option <= 4:
                    self._enter(S.SWITCH_ON_DISABLED)          # transition 12 at rest (0x605A 0..4)
                elif self.state is S.FAULT_REACTION_ACTIVE:
                    self.state = S.FAULT                        # transition 14: the reaction ended
        self.position += self.velocity * dt

    def _check_limits(self) -> None:
        if self.state is not PowerState.OPERATION_ENABLED:
            return
        if self.mode == MODE_CSP and abs(self.target - self.position) > self.window_counts:
            self.following_bit = True
            self.fault(EMCY_FOLLOWING_ERROR)
        elif not self.hardware_limit_counts[0] <= self.position <= self.hardware_limit_counts[1]:
            self.fault_position_limit()

    # ------------------------------------------------------------------ supervision
    def tick(self, now_s: float) -> None:
        super().tick(now_s)
        periods = self.traits.sync_watchdog_periods
        if (periods is not None and self.state is PowerState.OPERATION_ENABLED
                and self.mode == MODE_CSP and self.last_sync_s is not None
                and now_s - self.last_sync_s > (periods + 0.5) * self.period_s):
            self.fault(EMCY_COMMUNICATION)       # the SYNC watchdog

    def _heartbeat_lost(self) -> None:
        if self.abort_option == ABORT_CONNECTION_FAULT and self.state in _POWER_STAGE_ON:
            self.fault(EMCY_HEARTBEAT)           # the fault's EMCY is the heartbeat one
            return
        self.send_emcy(EMCY_HEARTBEAT, ERROR_REGISTER_COMMUNICATION)
        self._abort_connection(EMCY_HEARTBEAT)

    def _connection_event(self) -> None:
        self._abort_connection(EMCY_COMMUNICATION)

    def _abort_connection(self, code: int) -> None:
        """The 0x6007 reaction (0 none, 1 fault, 2 disable voltage, 3 quick stop), where the
        power stage is on (SWITCHED ON, OPERATION ENABLED, QUICK STOP ACTIVE)."""
        option, S = self.abort_option, PowerState
        if self.state not in _POWER_STAGE_ON or option == ABORT_CONNECTION_NO_ACTION:
            return
        if option == ABORT_CONNECTION_FAULT:
            self.fault(code)
        elif option == ABORT_CONNECTION_DISABLE_VOLTAGE or self.state is S.SWITCHED_ON:
            self._enter(S.SWITCH_ON_DISABLED)   # what the disable voltage / quick stop command does there
        else:
            self._enter(S.QUICK_STOP_ACTIVE)
            # Latched: a master whose heartbeat was lost does not re-enable the drive with a
            # stale 0x0F (transition 16); only disable voltage and a new enable sequence do.
            self.connection_stop = True

    def apply_fault(self, spec: FaultSpec) -> None:
        kind = spec.kind
        if kind == "emcy":
            self.fault(spec.value)
        elif kind == "heartbeat_stop":
            self.heartbeat_stopped = True
        elif kind == "tpdo_stop":
            self.tpdo_stopped = True
        elif kind == "tpdo_delay":
            self.tpdo_delay = spec.value
        elif kind == "rpdo_drop":
            self.rpdo_dropped = True
        elif kind == "following_error":
            self.stalled = True
        elif kind == "position_limit":
            self.fault_position_limit()


# =========================================================================== the bus
class DriveSimulator:
    """The four simulated drives on one python-can bus (see the module docstring)."""

    def __init__(self, cfg, bus: can.BusABC, *, faults: Iterable[FaultSpec] = (),
                 personalities: Iterable[PersonalitySpec] = (),
                 initial_q: Sequence[float] | None = None, eds_path: Path | None = None,
                 tick_source: Callable[[], int] | None = None,
                 master_bus: MasterBusFaults | None = None, homed: bool | None = None):
        self.cfg = cfg
        self.bus = bus
        self.master_bus = master_bus      # the master's adapter, for send_error / bus_off
        self.foreign_node: int | None = None
        self._foreign_from = 0
        self.t_s = cfg.timing.setpoint_period_s
        self.tick_source = tick_source
        scales = axis_scales(cfg)
        # Drives told where they stand are homed (those positions are the config's frame);
        # standing at the middle of their limits, they power on not homed.
        homed = initial_q is not None if homed is None else homed
        if initial_q is None:
            initial_q = [(lo + hi) / 2 for lo, hi in cfg.limits.joints.position]
        if len(initial_q) != len(scales):
            raise ValueError(f"initial_q: expected {len(scales)} positions, got {len(initial_q)}")
        self.personalities = tuple(personalities)
        nodes = sorted(s.node_id for s in scales)
        for spec in self.personalities:
            if spec.node_id is not None and spec.node_id not in nodes:
                raise PersonalitySpecError(f"personality {format_personality(spec)!r}",
                                           f"node {spec.node_id} is not a simulated drive (nodes: {nodes})")
        self.silent = False
        self.sync_count = 0
        self.frames_sent = 0
        # The drives' own clock (s): stepped, one period per service() (= per SYNC the master
        # sends); real time, the wall clock.  Heartbeats, consumers and SYNC loss run on it.
        self.now_s = 0.0
        self._periods = 0
        self._last_sync_s: float | None = None
        self._last_cycle_s: float | None = None
        self._deferred: list[tuple[float, int, Callable[[], None]]] = []   # on the wall clock
        self._deferred_order = itertools.count()
        self._routes = _Routes()
        sim = cfg.simulator
        self.drives: list[SimulatedAxisDrive] = []
        self.drives = [SimulatedAxisDrive(self, s, max_velocity=sim.max_velocity[i],
                                          max_acceleration=sim.max_acceleration[i],
                                          bandwidth_hz=sim.bandwidth_hz, initial_q=initial_q[i],
                                          eds_path=eds_path or Path(cfg.drives.axes[i].eds),
                                          traits=drive_traits(s.node_id, self.personalities),
                                          home_switch=(sim.home_switch or (0.0,) * len(scales))[i],
                                          homed=homed)
                       for i, s in enumerate(scales)]
        self._by_node = {d.node_id: d for d in self.drives}
        self._sdo_servers = {COB_SDO_REQUEST + d.node_id: d for d in self.drives}
        self.pending_faults: list[FaultSpec] = []
        self.applied_faults: list[tuple[int, FaultSpec]] = []    # (tick, spec)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        for spec in faults:
            self.inject(spec)

    def inject(self, spec: FaultSpec) -> None:
        """Schedule a fault (applied at the first SYNC whose tick is >= spec.at_tick;
        ``sdo_refuse`` applies at once, to configuration writes)."""
        subject = f"fault {format_fault(spec, self.t_s)}"
        if spec.node_id is not None and spec.node_id not in self._by_node:
            raise FaultSpecError(subject, f"node {spec.node_id} is not a simulated drive "
                                          f"(nodes: {sorted(self._by_node)})")
        if spec.kind in MASTER_BUS_FAULTS and self.master_bus is None:
            raise FaultSpecError(subject, f"{spec.kind} acts on the master's CAN adapter: only "
                                          "with the in-process simulator of athena-hil run --sim")
        master = self.cfg.drives.master_node_id
        if spec.kind == "foreign_frames" and spec.value in (*self._by_node, master):
            raise FaultSpecError(subject, f"foreign node {spec.value}, expected a node id in "
                                          f"1..127 that is neither a drive (drives: "
                                          f"{sorted(self._by_node)}) nor the master ({master})")
        if spec.kind == "sdo_refuse":
            for d in self.drives:
                if spec.applies_to(d.node_id):
                    d.refuse_sdo.append(spec)
        else:
            self.pending_faults.append(spec)

    def boot(self) -> None:
        """Power on: every drive in INITIALISATION; after its boot time (0 by default: now) it
        sends its boot-up message and enters PRE-OPERATIONAL."""
        with self._lock:
            for d in self.drives:
                d.power_on()

    def defer(self, delay_s: float, action: Callable[[], None]) -> None:
        """Run ``action`` (under the lock) once ``delay_s`` of wall-clock time has passed."""
        heapq.heappush(self._deferred, (time.monotonic() + delay_s, next(self._deferred_order), action))

    def _run_deferred(self) -> None:
        now = time.monotonic()
        while self._deferred and self._deferred[0][0] <= now:
            heapq.heappop(self._deferred)[2]()

    def routes_changed(self) -> None:
        """The drives' COB-IDs changed (PDOs, SYNC, heartbeat consumer): rebuild the dispatch."""
        self._routes = _Routes.of(self.drives)

    def send(self, cob_id: int, data: bytes) -> None:
        if self.silent:
            return
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        self.frames_sent += 1

    # ------------------------------------------------------------------ processing
    def handle(self, msg: can.Message, tick: int | None = None) -> None:
        """Process one received frame; ``tick`` is the loop tick of a SYNC (stepped mode)."""
        if self.silent or msg.is_error_frame or msg.is_extended_id:
            return
        cob, routes = msg.arbitration_id, self._routes
        if msg.is_remote_frame:
            route = routes.rtr.get(cob)
            if route is not None:
                route[0].on_remote_request(route[1])
            return
        data = bytes(msg.data)
        if cob == COB_NMT:
            if len(data) == 2:
                for d in self.drives:
                    if data[1] in (NMT_ALL_NODES, d.node_id):
                        d.on_nmt(data[0])
            return
        syncing = routes.sync.get(cob)
        if syncing is not None:
            self._on_sync(tick, syncing)
            return
        server = self._sdo_servers.get(cob)
        if server is not None:
            server.on_sdo_request(data)
            return
        consumers = routes.consumers.get(cob)
        if consumers is not None:
            if len(data) == 1:      # a heartbeat of any NMT state keeps the consumer alive
                for d in consumers:
                    d.on_consumed_heartbeat(self.now_s)
            return
        route = routes.rpdo.get(cob)
        if route is not None:
            route[0].on_rpdo(route[1], data)

    def _on_sync(self, tick: int | None, drives: Sequence[SimulatedAxisDrive]) -> None:
        if tick is None:
            tick = self.tick_source() if self.tick_source is not None else self.sync_count
        self.sync_count += 1
        self._last_sync_s = self._last_cycle_s = self.now_s
        if self.pending_faults:
            self._apply_due_faults(tick)
            if self.silent:
                return
        for d in drives:
            d.on_sync(self.sync_count)
        if self.foreign_node is not None and (self.sync_count - self._foreign_from) % FOREIGN_EVERY_SYNCS == 0:
            n = self.foreign_node     # its TPDO1, an EMCY and an SDO request to it
            self.send(COB_TPDO1 + n, b"\x37\x02\x00\x00\x00\x00")
            self.send(COB_EMCY + n, b"\x10" * 8)
            self.send(COB_SDO_REQUEST + n, b"\x40\x41\x60\x00\x00\x00\x00\x00")

    def _apply_due_faults(self, tick: int) -> None:
        for spec in [f for f in self.pending_faults if tick >= f.at_tick]:
            self.pending_faults.remove(spec)
            self.applied_faults.append((tick, spec))
            if spec.kind == "bus_silence":
                self.silent = True
            elif spec.kind in MASTER_BUS_FAULTS:
                self.master_bus.apply(spec)
            elif spec.kind == "foreign_frames":
                self.foreign_node, self._foreign_from = spec.value, self.sync_count
            else:
                for d in self.drives:
                    if spec.applies_to(d.node_id):
                        d.apply_fault(spec)

    def service(self, tick: int) -> None:
        """Stepped mode: one period passes; process every frame received so far, SYNCs
        stamped with ``tick``, then the drives' own clock work (see :meth:`advance`)."""
        with self._lock:
            self._periods += 1
            self.now_s = self._periods * self.t_s
            recv = self.bus.recv
            while (msg := recv(0)) is not None:
                self.handle(msg, tick)
            self._run_deferred()
            self.advance()

    def advance(self) -> None:
        """What the drives do on their own clock at ``now_s`` (frames already processed):
        heartbeats, consumers, event timers, the SYNC watchdog, and, once the SYNC is lost for
        SYNC_LOSS_PERIODS, one cycle per period holding the last target."""
        if self.silent:
            return
        for d in self.drives:
            d.tick(self.now_s)
        if self._last_cycle_s is None:
            self._last_cycle_s = self.now_s
            return
        if (self._last_sync_s is not None
                and not self.now_s - self._last_sync_s > (SYNC_LOSS_PERIODS - 0.5) * self.t_s):
            return
        cycles = int((self.now_s - self._last_cycle_s) / self.t_s + 1e-6)
        if cycles > MAX_FREE_CYCLES:
            self._last_cycle_s = self.now_s - MAX_FREE_CYCLES * self.t_s
            cycles = MAX_FREE_CYCLES
        for _ in range(cycles):
            for d in self.drives:
                d.free_cycle()
        self._last_cycle_s += cycles * self.t_s

    def _serve(self, stop: threading.Event, wall_clock: bool = True) -> None:
        # Every queued frame first (a late consumer check must not miss a queued heartbeat),
        # then the drives' own clock.  ``wall_clock`` False: the SDO phase of a stepped run,
        # whose clock is service() alone.
        recv = self.bus.recv
        while not stop.is_set():
            msg = recv(0.005)
            with self._lock:
                if wall_clock:
                    self.now_s = time.monotonic()
                while msg is not None:
                    self.handle(msg)
                    msg = recv(0)
                self._run_deferred()
                if wall_clock:
                    self.advance()

    @contextlib.contextmanager
    def serve_in_background(self) -> Iterator[None]:
        """Process frames in a thread while the context is open (the master's SDO phase)."""
        stop = threading.Event()
        thread = threading.Thread(target=self._serve, args=(stop, False),
                                  name="drive-simulator-sdo", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()

    def start(self) -> None:
        """Real-time mode: process frames in a receive thread until :meth:`stop`."""
        if self._thread is not None:
            return
        with self._lock:
            self.now_s = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, args=(self._stop,),
                                        name="drive-simulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None

    def serve_forever(self, stop: threading.Event) -> None:
        """Process frames on this thread until ``stop`` is set (``athena-hil sim-drives``)."""
        with self._lock:
            self.now_s = time.monotonic()
        self._serve(stop)


@dataclass(slots=True)
class _Routes:
    """Which drive takes which CAN id (rebuilt whenever a drive's COB-IDs change)."""
    rpdo: dict[int, tuple[SimulatedAxisDrive, _RpdoChannel]] = field(default_factory=dict)
    rtr: dict[int, tuple[SimulatedAxisDrive, _TpdoChannel]] = field(default_factory=dict)
    consumers: dict[int, list[SimulatedAxisDrive]] = field(default_factory=dict)
    sync: dict[int, list[SimulatedAxisDrive]] = field(default_factory=dict)

    @classmethod
    def of(cls, drives: Sequence[SimulatedAxisDrive]) -> "_Routes":
        routes = cls()
        for d in drives:
            routes.rpdo.update((cob, (d, ch)) for cob, ch in d.rpdos.items())
            routes.rtr.update((ch.pdo.cob_id, (d, ch)) for ch in d.tpdos)
            if d.consumer_cob is not None:
                routes.consumers.setdefault(d.consumer_cob, []).append(d)
            routes.sync.setdefault(d.sync_cob, []).append(d)
        return routes


def run_simulator(cfg, *, interface: str, channel: str, bitrate: int | None = None,
                  faults: Iterable[FaultSpec] = (), personalities: Iterable[PersonalitySpec] = (),
                  initial_q: Sequence[float] | None = None, duration_s: float | None = None,
                  stop: threading.Event | None = None, bus: can.BusABC | None = None) -> DriveSimulator:
    """The simulated drives as a stand-alone node set on any python-can bus (``athena-hil
    sim-drives``): boot, then serve until ``stop`` is set or ``duration_s`` has passed.
    Fault ticks count SYNCs from the first SYNC seen.  Raises OSError/can.CanError if the
    bus cannot be opened, FaultSpecError for a fault or personality it cannot apply."""
    kwargs = {"interface": interface, "channel": channel}
    if bitrate is not None and interface != "virtual":
        kwargs["bitrate"] = bitrate
    bus = bus or can.Bus(**kwargs)     # an opened ``bus`` is used (and shut down) as it is
    try:
        sim = DriveSimulator(cfg, bus, faults=faults, personalities=personalities, initial_q=initial_q)
        sim.boot()
        stop = stop or threading.Event()
        timer = threading.Timer(duration_s, stop.set) if duration_s is not None else None
        if timer:
            timer.start()
        try:
            sim.serve_forever(stop)
        finally:
            if timer:
                timer.cancel()
        return sim
    finally:
        bus.shutdown()
