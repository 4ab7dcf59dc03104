"""Virtual-CAN drive simulator: the four axis drives as CANopen CiA 402 slaves.

``canopen.LocalNode`` gives each drive its object dictionary (from the EDS), the
SDO server, NMT and the EMCY producer.  Written here, because LocalNode has none
of it: SYNC, RPDO and TPDO handling (honouring the PDO mapping the master wrote),
the CiA 402 power state machine, the CSP motor model, heartbeat production and
fault injection.

The drives' cycle runs on the SYNC: the motor advances exactly one interpolation
period (0x60C2) per SYNC, heartbeats go out every round(0x1017 / period) SYNCs
and faults start at the SYNC of a tick.  So a run is the same run to run.

The drives supervise the master as configured: heartbeat consumer 0x1016 with
the 0x6007 reaction (EMCY 0x8130, then e.g. a latched quick stop), and targets
limited to 0x607D (statusword bit 11).  That runs on the drives' own clock: one
period per :meth:`DriveSimulator.service` stepped (i.e. per SYNC the master
sends), the wall clock in real time, so a master that died, SYNC and all, is
still noticed; without SYNC for SYNC_LOSS_PERIODS the cycle runs on that clock,
holding the last target.

Three ways to run it:

- stepped (tests, batch tools): the master calls :meth:`DriveSimulator.service`
  after each SYNC; :func:`start_simulated_system` wires that up;
- in-process real time: a receive thread (:meth:`DriveSimulator.start`);
- its own process on SocketCAN: ``athena-hil sim-drives --interface socketcan
  --channel vcan0`` (fault ticks then count SYNCs from the first one seen).

This module owns the simulated drives (:class:`SimulatedAxisDrive`,
:class:`DriveSimulator`, :func:`run_simulator`) and the fault-injecting CAN
adapter of the master (:class:`MasterBusFaults`).  It shares with the master
only :mod:`.base`, :mod:`.constants`, :mod:`.states`, :mod:`.units` and
:mod:`.faults`; it never imports the master (:mod:`.simsystem` wires the two).
"""

from __future__ import annotations

import contextlib
import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import can
import canopen
from canopen.nmt import NmtSlave
from canopen.sdo import SdoAbortedError

from .constants import (
    ABORT_CANNOT_STORE,
    ABORT_CONNECTION_DISABLE_VOLTAGE,
    ABORT_CONNECTION_FAULT,
    ABORT_CONNECTION_NO_ACTION,
    ABORT_CONNECTION_QUICK_STOP,
    ABORT_NOT_MAPPABLE,
    ABORT_VALUE_RANGE,
    CAN_ERR_BUSOFF,
    COB_EMCY,
    COB_HEARTBEAT,
    COB_ID_MASK,
    COB_INVALID,
    COB_NMT,
    COB_SDO_REQUEST,
    COB_SYNC,
    COB_TPDO1,
    EDS_PATH,
    EMCY_FOLLOWING_ERROR,
    EMCY_HEARTBEAT,
    EMCY_PDO_LENGTH,
    EMCY_POSITION_LIMIT,
    ERROR_REGISTER_COMMUNICATION,
    ERROR_REGISTER_GENERIC,
    MODE_CSP,
    NMT_BOOT_UP,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    OD_ABORT_CONNECTION_OPTION,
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
    OD_RPDO_COMM,
    OD_SOFTWARE_POSITION_LIMIT,
    OD_STATUSWORD,
    OD_TARGET_POSITION,
    OD_TPDO_COMM,
    OD_VELOCITY_ACTUAL,
    OD_VELOCITY_OFFSET,
    PDO_COB_ID,
    PDO_MAPPING_OFFSET,
    PDO_TRANSMISSION_TYPE,
)
from .faults import FaultSpec, FaultSpecError, format_fault
from .states import (
    CW_BIT_ENABLE_OPERATION,
    CW_BIT_ENABLE_VOLTAGE,
    CW_BIT_FAULT_RESET,
    CW_BIT_QUICK_STOP,
    CW_BIT_SWITCH_ON,
    REPORTED_STATUSWORD,
    SW_FOLLOWING_ERROR,
    SW_INTERNAL_LIMIT,
    PowerState,
)
from .units import INT32_MAX, INT32_MIN, AxisScale, axis_scales

POSITION_LIMIT_MARGIN = 0.02        # hardware limits (fault) = joint limits widened by 2 % of the range
SYNC_LOSS_PERIODS = 3               # no SYNC for this many periods: the drive runs its cycle itself

_STRUCT_CHAR = {0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I"}
# What an RPDO / a TPDO may carry here.
_RPDO_OBJECTS = (OD_CONTROLWORD, OD_TARGET_POSITION, OD_VELOCITY_OFFSET)
_TPDO_OBJECTS = (OD_STATUSWORD, OD_POSITION_ACTUAL, OD_VELOCITY_ACTUAL, OD_ERROR_CODE,
                 OD_MODES_OF_OPERATION_DISPLAY)
_RPDO_MAPPING = tuple(c + PDO_MAPPING_OFFSET for c in OD_RPDO_COMM)
_TPDO_MAPPING = tuple(c + PDO_MAPPING_OFFSET for c in OD_TPDO_COMM)
_TRANSMISSION_SYNCHRONOUS = range(1, 241)   # PDO transmission types 1..240: every n-th SYNC
#: Faults of the master's own CAN adapter (applied through :class:`MasterBusFaults`).
MASTER_BUS_FAULTS = ("send_error", "bus_off")
FOREIGN_EVERY_SYNCS = 50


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


class _SyncClockedNmt(NmtSlave):
    """NMT slave whose heartbeat the simulator produces on SYNCs (not canopen's timer
    thread), and which reports state changes."""

    def __init__(self, node_id: int, local_node, on_change: Callable[[int, int], None]):
        super().__init__(node_id, local_node)
        self._on_change = on_change

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        self._heartbeat_time_ms = heartbeat_time_ms

    def stop_heartbeat(self) -> None:
        self._heartbeat_time_ms = 0

    def update_heartbeat(self) -> None:
        pass

    @property
    def heartbeat_time_ms(self) -> int:
        return self._heartbeat_time_ms

    def on_command(self, can_id, data, timestamp):
        old = self._state
        super().on_command(can_id, data, timestamp)
        if self._state != old:
            self._on_change(old, self._state)


class _SimNetwork(canopen.Network):
    """The simulator's canopen network: sends nothing while the simulator is silent
    (``bus_silence``), whichever part of canopen sends (SDO server, EMCY producer)."""

    def __init__(self, bus: can.BusABC, muted: Callable[[], bool]):
        super().__init__(bus)
        self._muted = muted

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if not self._muted():
            super().send_message(can_id, data, remote)


class _SimNode(canopen.LocalNode):
    def __init__(self, node_id: int, od, on_nmt_change: Callable[[int, int], None]):
        super().__init__(node_id, od)
        # LocalNode registered its own NmtSlave for 0x1017 writes: swap in the SYNC-clocked one.
        self._write_callbacks.remove(self.nmt.on_write)
        self.nmt = _SyncClockedNmt(self.id, self, on_nmt_change)
        self.add_write_callback(self.nmt.on_write)


@dataclass
class _Pdo:
    cob_id: int
    layout: struct.Struct
    objects: tuple[int, ...]
    every_n_sync: int = 1


class SimulatedAxisDrive:
    """One simulated CiA 402 CSP drive (positions in counts, like a real drive)."""

    def __init__(self, sim: "DriveSimulator", scale: AxisScale, *, max_velocity: float,
                 max_acceleration: float, bandwidth_hz: float, initial_q: float,
                 eds_path: Path = EDS_PATH):
        self.sim = sim
        self.scale = scale
        self.node_id = scale.node_id
        self.node = _SimNode(scale.node_id, canopen.import_od(str(eds_path), scale.node_id),
                             self._on_nmt_change)
        self.node.add_read_callback(self._read_live)
        self.node.add_write_callback(self._check_write)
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
        self.software_limit_counts = (float(INT32_MIN), float(INT32_MAX))
        self.target_limited = False
        self.position = float(scale.sign * initial_q * scale.counts_per_unit + scale.offset_counts)
        self.velocity = 0.0
        self.state = PowerState.SWITCH_ON_DISABLED
        self.rx = {OD_CONTROLWORD: 0, OD_TARGET_POSITION: round(self.position),
                   OD_VELOCITY_OFFSET: 0}                  # latest RPDO values
        self.controlword = 0
        self.target = self.previous_target = self.position
        self.velocity_offset = 0.0
        self.following_bit = False
        self.limit_bit = False
        self.error_code = 0
        self.period_s = sim.t_s
        self.window_counts = float("inf")
        self.quick_stop_option = 2
        self.quick_stop_decel = self.a_max
        self.rpdos: dict[int, _Pdo] = {}
        self.tpdos: list[_Pdo] = []
        self.heartbeat_every = 0
        # Supervision of the master (0x1016 consumer, 0x6007 reaction).
        self.consumer_cob: int | None = None     # 0x700 + the producer's node id; None: off
        self.consumer_time_s = 0.0
        self.abort_option = ABORT_CONNECTION_FAULT
        self.master_seen_s: float | None = None  # monitoring starts at the first heartbeat
        self.master_lost = False
        self.connection_stop = False             # quick stop by connection loss: latched
        # Injected faults.
        self.stalled = self.heartbeat_stopped = self.tpdo_stopped = self.rpdo_dropped = False
        self.tpdo_delay = 0
        self._delayed: deque[tuple[int, int, bytes]] = deque()
        self.refuse_sdo: list[FaultSpec] = []

    # ------------------------------------------------------------------ object dictionary
    def _read_live(self, index: int, subindex: int, od) -> int | None:
        live = {OD_STATUSWORD: self.statusword, OD_POSITION_ACTUAL: self.position_counts,
                OD_VELOCITY_ACTUAL: self.velocity_counts, OD_ERROR_CODE: lambda: self.error_code,
                OD_CONTROLWORD: lambda: self.controlword,
                OD_TARGET_POSITION: lambda: round(self.target),
                OD_ERROR_REGISTER: lambda: ERROR_REGISTER_GENERIC if self.error_code else 0}
        if index == OD_MODES_OF_OPERATION_DISPLAY:
            return self.node.sdo[OD_MODES_OF_OPERATION].raw
        getter = live.get(index)
        return getter() if getter else None

    def _check_write(self, index: int, subindex: int, od, data: bytes) -> None:
        for spec in self.refuse_sdo:
            if spec.param is None or spec.param == index:
                raise SdoAbortedError(ABORT_CANNOT_STORE)
        value = od.decode_raw(data)
        if index == OD_MODES_OF_OPERATION and value != MODE_CSP:
            raise SdoAbortedError(ABORT_VALUE_RANGE)    # this drive only does CSP
        if (index in OD_RPDO_COMM + OD_TPDO_COMM and subindex == PDO_TRANSMISSION_TYPE
                and value not in _TRANSMISSION_SYNCHRONOUS):
            raise SdoAbortedError(ABORT_VALUE_RANGE)    # synchronous PDOs only
        if index in _RPDO_MAPPING + _TPDO_MAPPING and subindex >= 1 and value:
            allowed = _RPDO_OBJECTS if index in _RPDO_MAPPING else _TPDO_OBJECTS
            index_mapped, sub_mapped, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
            if (index_mapped not in allowed or sub_mapped != 0
                    or bits != len(self.node.object_dictionary[index_mapped])):
                raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if index == OD_INTERPOLATION_PERIOD and subindex == 1 and value == 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if (index == OD_ABORT_CONNECTION_OPTION
                and not ABORT_CONNECTION_NO_ACTION <= value <= ABORT_CONNECTION_QUICK_STOP):
            raise SdoAbortedError(ABORT_VALUE_RANGE)    # no manufacturer-specific codes here
        if index == OD_CONSUMER_HEARTBEAT and subindex == 1 and value & 0xFFFF and (
                value >> 24 or not 1 <= (value >> 16) & 0xFF <= 127):
            raise SdoAbortedError(ABORT_VALUE_RANGE)    # reserved bits set or no such node

    def _od(self, index: int, subindex: int | None = None) -> int:
        obj = self.node.sdo[index]
        return (obj if subindex is None else obj[subindex]).raw

    def _pdo(self, comm: int) -> _Pdo | None:
        cob = self._od(comm, PDO_COB_ID)
        if cob & COB_INVALID:
            return None
        mapping = comm + PDO_MAPPING_OFFSET
        objects, chars = [], "<"
        for k in range(1, self._od(mapping, 0) + 1):
            entry = self._od(mapping, k)
            var = self.node.object_dictionary[entry >> 16]
            objects.append(entry >> 16)
            chars += _STRUCT_CHAR[var.data_type]
        return _Pdo(cob & COB_ID_MASK, struct.Struct(chars), tuple(objects),
                    self._od(comm, PDO_TRANSMISSION_TYPE))

    def _on_nmt_change(self, old: int, new: int) -> None:
        if new == NMT_BOOT_UP:             # reset: boot-up, then pre-operational on its own
            self.node.nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)
        if new != NMT_OPERATIONAL:
            return
        # Entering OPERATIONAL: take the configuration the master wrote.
        value, index = self._od(OD_INTERPOLATION_PERIOD, 1), self._od(OD_INTERPOLATION_PERIOD, 2)
        self.period_s = value * 10.0 ** index
        self.window_counts = float(self._od(OD_FOLLOWING_ERROR_WINDOW))
        self.quick_stop_option = self._od(OD_QUICK_STOP_OPTION)
        self.quick_stop_decel = float(self._od(OD_QUICK_STOP_DECELERATION)) or self.a_max
        hb_ms = self.node.nmt.heartbeat_time_ms or self._od(OD_PRODUCER_HEARTBEAT)
        self.heartbeat_every = max(1, round(hb_ms / 1000 / self.period_s)) if hb_ms else 0
        self.software_limit_counts = (float(self._od(OD_SOFTWARE_POSITION_LIMIT, 1)),
                                      float(self._od(OD_SOFTWARE_POSITION_LIMIT, 2)))
        self.abort_option = self._od(OD_ABORT_CONNECTION_OPTION)
        consumer = self._od(OD_CONSUMER_HEARTBEAT, 1)
        self.consumer_cob = COB_HEARTBEAT + ((consumer >> 16) & 0x7F) if consumer & 0xFFFF else None
        self.consumer_time_s = (consumer & 0xFFFF) / 1000
        self.master_seen_s, self.master_lost = None, False
        self.rpdos = {p.cob_id: p for p in map(self._pdo, OD_RPDO_COMM) if p}
        self.tpdos = [p for p in map(self._pdo, OD_TPDO_COMM) if p]
        self.sim.routes_changed()

    # ------------------------------------------------------------------ live values
    def statusword(self) -> int:
        sw = REPORTED_STATUSWORD.get(self.state, 0)
        if self.following_bit:
            sw |= SW_FOLLOWING_ERROR
        if self.limit_bit or self.target_limited:
            sw |= SW_INTERNAL_LIMIT
        return sw

    def position_counts(self) -> int:
        return max(INT32_MIN, min(INT32_MAX, round(self.position)))

    def velocity_counts(self) -> int:
        return max(INT32_MIN, min(INT32_MAX, round(self.velocity)))

    # ------------------------------------------------------------------ frames
    def on_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        if self.rpdo_dropped:
            return
        if len(data) != pdo.layout.size:
            self.node.emcy.send(EMCY_PDO_LENGTH, ERROR_REGISTER_COMMUNICATION)
            return
        self.rx.update(zip(pdo.objects, pdo.layout.unpack(data), strict=True))

    def on_sync(self, sync_count: int) -> None:
        operational = self.node.nmt._state == NMT_OPERATIONAL
        if operational:
            # Synchronous RPDOs act on SYNC: latch what arrived since the last one.
            self._step_state(self.rx[OD_CONTROLWORD])
            self.previous_target = self.target
            self.target = self._limited_target(self.rx[OD_TARGET_POSITION])
            self.velocity_offset = float(self.rx[OD_VELOCITY_OFFSET])
            self._step_motor()
            self._check_limits()
            for pdo in self.tpdos:
                if sync_count % pdo.every_n_sync == 0 and not self.tpdo_stopped:
                    values = {OD_STATUSWORD: self.statusword(),
                              OD_POSITION_ACTUAL: self.position_counts(),
                              OD_VELOCITY_ACTUAL: self.velocity_counts(),
                              OD_ERROR_CODE: self.error_code, OD_MODES_OF_OPERATION_DISPLAY: MODE_CSP}
                    frame = pdo.layout.pack(*(values[o] for o in pdo.objects))
                    if self.tpdo_delay:
                        self._delayed.append((sync_count + self.tpdo_delay, pdo.cob_id, frame))
                    else:
                        self.sim.send(pdo.cob_id, frame)
            while self._delayed and self._delayed[0][0] <= sync_count:
                _, cob, frame = self._delayed.popleft()
                self.sim.send(cob, frame)
        if self.heartbeat_every and not self.heartbeat_stopped and sync_count % self.heartbeat_every == 0:
            self.sim.send(COB_HEARTBEAT + self.node_id, bytes([self.node.nmt._state]))

    def _limited_target(self, counts: int) -> float:
        """The target limited to 0x607D, with statusword bit 11 (internal limit active) while
        it is.  A drive already beyond a limit is held where it is, not pulled to the limit."""
        lo, hi = self.software_limit_counts
        self.target_limited = not lo <= counts <= hi
        if not self.target_limited:
            return float(counts)
        return max(min(lo, self.position), min(max(hi, self.position), float(counts)))

    def free_cycle(self) -> None:
        """One interpolation cycle on the drive's own clock, when the SYNC is lost: the last
        target is held (no new RPDO is latched, no TPDO is sent), the motor and the limits run."""
        if self.node.nmt._state != NMT_OPERATIONAL:
            return
        self.previous_target = self.target
        self.velocity_offset = 0.0
        self._step_motor()
        self._check_limits()

    # ------------------------------------------------------------------ supervision of the master
    def on_master_heartbeat(self, now_s: float) -> None:
        self.master_seen_s = now_s
        self.master_lost = False

    def supervise(self, now_s: float) -> None:
        """Heartbeat consumer (0x1016): no master heartbeat for longer than the consumer
        time -> EMCY 0x8130 and the 0x6007 reaction, once per episode."""
        if (self.consumer_cob is None or self.master_seen_s is None or self.master_lost
                or not now_s - self.master_seen_s > self.consumer_time_s + 1e-9):
            return
        self.master_lost = True
        self.connection_lost()

    def connection_lost(self) -> None:
        """The 0x6007 abort connection reaction: 0 none, 1 fault, 2 disable voltage, 3 quick stop."""
        option, S = self.abort_option, PowerState
        if option == ABORT_CONNECTION_FAULT:
            self.fault(EMCY_HEARTBEAT)
            return
        self.node.emcy.send(EMCY_HEARTBEAT, ERROR_REGISTER_COMMUNICATION)
        if self.state is S.FAULT or option == ABORT_CONNECTION_NO_ACTION:
            return
        if (option == ABORT_CONNECTION_DISABLE_VOLTAGE
                or self.state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON)):
            self.state = S.SWITCH_ON_DISABLED        # what the disable voltage / quick stop command does there
        elif self.state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
            self.state = S.QUICK_STOP_ACTIVE
            # Latched: a master whose heartbeat was lost does not re-enable the drive with a
            # stale 0x0F (transition 16); only disable voltage and a new enable sequence do.
            self.connection_stop = True

    # ------------------------------------------------------------------ CiA 402
    def _step_state(self, cw: int) -> None:
        rising_reset = cw & CW_BIT_FAULT_RESET and not self.controlword & CW_BIT_FAULT_RESET
        self.controlword = cw
        s, S = self.state, PowerState
        if s is S.FAULT:
            if rising_reset:
                self.state = S.SWITCH_ON_DISABLED
                self.connection_stop = False
                self.following_bit = self.limit_bit = False
                self.error_code = 0
                self.node.emcy.reset()
            return
        if not cw & CW_BIT_ENABLE_VOLTAGE:                  # disable voltage
            self.connection_stop = False
            if s is not S.SWITCH_ON_DISABLED:
                self.state = S.SWITCH_ON_DISABLED
        elif not cw & CW_BIT_QUICK_STOP:                    # quick stop
            if s is S.OPERATION_ENABLED:
                self.state = S.QUICK_STOP_ACTIVE
            elif s in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
                self.state = S.SWITCH_ON_DISABLED
        elif cw & CW_BIT_FAULT_RESET:
            pass                                            # fault reset outside FAULT: no command
        elif not cw & CW_BIT_SWITCH_ON:                     # shutdown
            if s in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED):
                self.state = S.READY_TO_SWITCH_ON
        elif not cw & CW_BIT_ENABLE_OPERATION:              # switch on / disable operation
            if s in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED):
                self.state = S.SWITCHED_ON
        else:                                               # enable operation
            if s is S.SWITCHED_ON or (s is S.QUICK_STOP_ACTIVE and 5 <= self.quick_stop_option <= 8
                                      and not self.connection_stop):
                self.state = S.OPERATION_ENABLED
            elif s is S.READY_TO_SWITCH_ON:
                self.state = S.SWITCHED_ON

    def _step_motor(self) -> None:
        dt = self.period_s
        if self.state is PowerState.OPERATION_ENABLED:
            if self.stalled:
                self.velocity = 0.0
                return
            # Position loop of the bandwidth, x' = omega (r - x) + v_ff, solved exactly over
            # one period with the target r interpolated linearly from the previous SYNC's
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
            if (self.state is PowerState.QUICK_STOP_ACTIVE and self.velocity == 0.0
                    and self.quick_stop_option in (1, 2)):
                self.state = PowerState.SWITCH_ON_DISABLED
        self.position += self.velocity * dt

    def _check_limits(self) -> None:
        if self.state is not PowerState.OPERATION_ENABLED:
            return
        if abs(self.target - self.position) > self.window_counts:
            self.following_bit = True
            self.fault(EMCY_FOLLOWING_ERROR)
        elif not self.hardware_limit_counts[0] <= self.position <= self.hardware_limit_counts[1]:
            self.fault_position_limit()

    def fault_position_limit(self) -> None:
        self.limit_bit = True
        self.fault(EMCY_POSITION_LIMIT)

    def fault(self, code: int) -> None:
        """Enter FAULT and send the EMCY (error register bit 0: generic error)."""
        if self.state is PowerState.FAULT:
            return
        self.state = PowerState.FAULT
        self.error_code = code
        self.node.emcy.send(code, ERROR_REGISTER_GENERIC)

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


class DriveSimulator:
    """The four simulated drives on one python-can bus (see the module docstring)."""

    def __init__(self, cfg, bus: can.BusABC, *, faults: Iterable[FaultSpec] = (),
                 initial_q: Sequence[float] | None = None, eds_path: Path = EDS_PATH,
                 tick_source: Callable[[], int] | None = None,
                 master_bus: MasterBusFaults | None = None):
        self.cfg = cfg
        self.bus = bus
        self.master_bus = master_bus      # the master's adapter, for send_error / bus_off
        self.foreign_node: int | None = None
        self._foreign_from = 0
        self.t_s = cfg.timing.setpoint_period_s
        self.tick_source = tick_source
        scales = axis_scales(cfg)
        if initial_q is None:
            initial_q = [(lo + hi) / 2 for lo, hi in cfg.limits.joints.position]
        if len(initial_q) != len(scales):
            raise ValueError(f"initial_q: expected {len(scales)} positions, got {len(initial_q)}")
        self.silent = False
        self.network = _SimNetwork(bus, lambda: self.silent)
        sim = cfg.simulator
        self.drives = [SimulatedAxisDrive(self, s, max_velocity=sim.max_velocity[i],
                                          max_acceleration=sim.max_acceleration[i],
                                          bandwidth_hz=sim.bandwidth_hz, initial_q=initial_q[i],
                                          eds_path=eds_path)
                       for i, s in enumerate(scales)]
        for d in self.drives:
            self.network[d.node_id] = d.node
        self._by_node = {d.node_id: d for d in self.drives}
        self._canopen_ids = {COB_NMT} | {COB_SDO_REQUEST + d.node_id for d in self.drives}
        self._rpdo_routes: dict[int, tuple[SimulatedAxisDrive, _Pdo]] = {}
        self.pending_faults: list[FaultSpec] = []
        self.applied_faults: list[tuple[int, FaultSpec]] = []    # (tick, spec)
        self.sync_count = 0
        self.frames_sent = 0
        # The drives' own clock (s): stepped, one period per service() (= per SYNC the master
        # sends); real time, the wall clock.  Heartbeat consumers and SYNC loss run on it.
        self.now_s = 0.0
        self._periods = 0
        self._last_sync_s: float | None = None
        self._last_cycle_s = 0.0
        self._consumers: dict[int, list[SimulatedAxisDrive]] = {}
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
        """Power on: every node sends its boot-up message and enters PRE-OPERATIONAL."""
        with self._lock:
            for d in self.drives:
                d.node.nmt.send_command(NMT_RESET_COMMUNICATION)    # -> boot-up message
                d.node.nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)

    def routes_changed(self) -> None:
        self._rpdo_routes = {cob: (d, p) for d in self.drives for cob, p in d.rpdos.items()}
        self._consumers = {}
        for d in self.drives:
            if d.consumer_cob is not None:
                self._consumers.setdefault(d.consumer_cob, []).append(d)

    def send(self, cob_id: int, data: bytes) -> None:
        self.network.send_message(cob_id, data)
        self.frames_sent += 1

    # ------------------------------------------------------------------ processing
    def handle(self, msg: can.Message, tick: int | None = None) -> None:
        """Process one received frame; ``tick`` is the loop tick of a SYNC (stepped mode)."""
        if self.silent or msg.is_error_frame or msg.is_extended_id:
            return
        cob = msg.arbitration_id
        if cob == COB_SYNC:
            self._on_sync(tick)
        elif cob in self._canopen_ids:
            self.network.notify(cob, msg.data, msg.timestamp)
        elif cob in self._consumers:
            if msg.dlc == 1:            # a heartbeat of any NMT state keeps the consumer alive
                for d in self._consumers[cob]:
                    d.on_master_heartbeat(self.now_s)
        else:
            route = self._rpdo_routes.get(cob)
            if route is not None:
                route[0].on_rpdo(route[1], bytes(msg.data))

    def _on_sync(self, tick: int | None) -> None:
        if tick is None:
            tick = self.tick_source() if self.tick_source is not None else self.sync_count
        self.sync_count += 1
        self._last_sync_s = self._last_cycle_s = self.now_s
        if self.pending_faults:
            due = [f for f in self.pending_faults if tick >= f.at_tick]
            for spec in due:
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
            if self.silent:
                return
        for d in self.drives:
            d.on_sync(self.sync_count)
        if self.foreign_node is not None and (self.sync_count - self._foreign_from) % FOREIGN_EVERY_SYNCS == 0:
            n = self.foreign_node     # its TPDO1, an EMCY and an SDO request to it
            self.send(COB_TPDO1 + n, b"\x37\x02\x00\x00\x00\x00")
            self.send(COB_EMCY + n, b"\x10" * 8)
            self.send(COB_SDO_REQUEST + n, b"\x40\x41\x60\x00\x00\x00\x00\x00")

    def service(self, tick: int) -> None:
        """Stepped mode: one period passes; process every frame received so far, SYNCs
        stamped with ``tick``, then the drives' own clock work (see :meth:`advance`)."""
        with self._lock:
            self._periods += 1
            self.now_s = self._periods * self.t_s
            recv = self.bus.recv
            while (msg := recv(0)) is not None:
                self.handle(msg, tick)
            self.advance()

    def advance(self) -> None:
        """What the drives do on their own clock at ``now_s`` (frames already processed):
        the heartbeat consumers, and, once the SYNC is lost for SYNC_LOSS_PERIODS, one
        interpolation cycle per period holding the last target (a quick stop then ramps down)."""
        for d in self.drives:
            d.supervise(self.now_s)
        if (self._last_sync_s is None
                or not self.now_s - self._last_sync_s > (SYNC_LOSS_PERIODS - 0.5) * self.t_s):
            return
        cycles = int((self.now_s - self._last_cycle_s) / self.t_s + 1e-6)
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
        self._serve(stop)


def run_simulator(cfg, *, interface: str, channel: str, bitrate: int | None = None,
                  faults: Iterable[FaultSpec] = (), initial_q: Sequence[float] | None = None,
                  duration_s: float | None = None, stop: threading.Event | None = None) -> DriveSimulator:
    """The simulated drives as a stand-alone node set on any python-can bus (``athena-hil
    sim-drives``): boot, then serve until ``stop`` is set or ``duration_s`` has passed.
    Fault ticks count SYNCs from the first SYNC seen.  Raises OSError/can.CanError if the
    bus cannot be opened."""
    kwargs = {"interface": interface, "channel": channel}
    if bitrate is not None and interface != "virtual":
        kwargs["bitrate"] = bitrate
    bus = can.Bus(**kwargs)
    try:
        sim = DriveSimulator(cfg, bus, faults=faults, initial_q=initial_q)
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
