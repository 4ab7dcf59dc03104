"""CiA 402 Cyclic Synchronous Position (mode 8) drives over python-can.

The ``canopen`` package does what it does well: the object dictionary from the
EDS, the SDO configuration at start-up, NMT, and the decoding of heartbeat and
EMCY frames.  The cyclic path is raw python-can with precomputed frames: per
tick one RPDO1 per drive (controlword u16 + target i32, LE), optional RPDO2
(velocity offset 0x60B1), then one SYNC; the drives answer every n-th SYNC with
TPDO1 (statusword u16 + position actual i32) and optional TPDO2 (velocity
actual 0x606C).

The drives supervise the master: every m-th cycle (m = round(0x1017 / t_s)) the
master's own heartbeat 0x700 + ``drives.master_node_id`` goes out first, and
each drive is configured to quick-stop on its own (0x1016 consumer, 0x6007 = 3)
when it misses it for ``drives.master_heartbeat_timeout_s``: a killed or hung PC,
a bus-off controller or a cut cable stop the robot without the master's help.
0x607D holds the joint limits, a backstop in the drive itself.

Reading: during :meth:`CiA402Drives.configure` a notifier thread feeds the
canopen network (the SDO client needs it); afterwards the master reads the bus
itself, non-blocking, in :meth:`feedback` and :meth:`poll_events`, so every
frame is handled on the loop's thread and stamped with the loop's tick.

Stepped mode: with a ``peer`` (the in-process simulator), the master calls
``peer.service(tick)`` right after each SYNC, so the drives' answer to that SYNC
is in the receive queue before the next :meth:`feedback`; during configure the
peer serves in the background.  Without a peer (real drives, or the simulator
in another process) the enable sequence paces its SYNCs with ``time.sleep(t_s)``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ContextManager, Protocol, Sequence

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from .base import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_QUICK_STOP,
                   CW_SHUTDOWN, CW_SWITCH_ON, AxisFeedback, AxisScale, DriveError, DriveEvent,
                   DriveEventKind, DriveMonitor, Drives, PowerState, SetpointRefused,
                   axis_scales, describe_statusword, feedback_divisor, power_state)
from .busload import master_heartbeat_every

logger = logging.getLogger(__name__)

EDS_PATH = Path(__file__).resolve().parent / "eds" / "athena_axis.eds"

DEVICE_TYPE_CIA402_SERVO = 0x00020192    # 0x1000: profile 402, additional information 2 (servo)
MODE_CSP = 8
QUICK_STOP_OPTION_HOLD = 6               # 0x605A: ramp down on 0x6085, stay in QUICK STOP ACTIVE
# 0x6007 abort connection option code (CiA 402): 0 no action, 1 fault signal, 2 disable
# voltage command, 3 quick stop command.  3: a drive that loses the master brakes on 0x6085
# and holds (0x605A = 6) instead of coasting (2) or leaving the stop to its fault reaction (1).
ABORT_CONNECTION_QUICK_STOP = 3
COB_SYNC, COB_EMCY, COB_TPDO1, COB_RPDO1 = 0x080, 0x080, 0x180, 0x200
COB_TPDO2, COB_RPDO2, COB_HEARTBEAT = 0x280, 0x300, 0x700
COB_INVALID = 0x80000000                 # bit 31 of a PDO COB-ID: PDO not valid
CAN_ERR_BUSOFF = 0x40                    # SocketCAN error-frame class bit
NMT_OPERATIONAL = 5

_RPDO1 = struct.Struct("<Hi")            # controlword, target position
_TPDO1 = struct.Struct("<Hi")            # statusword, position actual
_I32 = struct.Struct("<i")               # velocity offset / velocity actual


class SteppedPeer(Protocol):
    """What the master needs from an in-process simulator to run stepped."""

    def service(self, tick: int) -> None:
        """Process every frame received so far (the SYNC of ``tick`` included) and answer."""

    def serve_in_background(self) -> ContextManager[None]:
        """Process frames in a thread while the context is open (SDO configuration)."""


def interpolation_period_encoding(period_s: float) -> tuple[int, int]:
    """0x60C2 (value u8, index i8) with period = value * 10**index; ms (index -3) preferred,
    then finer, then coarser units."""
    for index in (-3, -4, -5, -6, -2, -1, 0):
        value = period_s * 10.0 ** -index
        if abs(value - round(value)) <= 1e-6 * value and 1 <= round(value) <= 255:
            return round(value), index
    raise ValueError(f"interpolation period {period_s!r} s cannot be written to 0x60C2 "
                     "as value (1..255) x 10^index (index -6..0)")


@dataclass(frozen=True)
class SdoWrite:
    """One SDO download of the start-up configuration; ``verify`` values are read back."""
    index: int
    subindex: int | None
    value: int
    name: str
    verify: bool = True

    @property
    def where(self) -> str:
        sub = "" if self.subindex is None else f":{self.subindex:02X}"
        return f"0x{self.index:04X}{sub} {self.name}"


def _pdo_writes(comm: int, mapping: int, cob_id: int, entries: Sequence[int], transmission: int,
                enabled: bool, label: str) -> list[SdoWrite]:
    """CiA 301 PDO mapping procedure: invalidate, clear, map, count, type, validate."""
    if not enabled:
        return [SdoWrite(comm, 1, COB_INVALID | cob_id, f"{label} COB-ID (disabled)")]
    out = [SdoWrite(comm, 1, COB_INVALID | cob_id, f"{label} COB-ID (invalidate)", verify=False),
           SdoWrite(mapping, 0, 0, f"{label} mapping count (clear)", verify=False)]
    out += [SdoWrite(mapping, k, e, f"{label} mapped object {k}") for k, e in enumerate(entries, 1)]
    out += [SdoWrite(mapping, 0, len(entries), f"{label} mapping count"),
            SdoWrite(comm, 2, transmission, f"{label} transmission type"),
            SdoWrite(comm, 1, cob_id, f"{label} COB-ID")]
    return out


def sdo_configuration(cfg, axis_index: int) -> list[SdoWrite]:
    """The start-up SDO writes of one drive, in order (heartbeat producer last)."""
    d = cfg.drives
    ax = d.axes[axis_index]
    scale = axis_scales(cfg)[axis_index]
    node = ax.node_id
    n = feedback_divisor(cfg)
    value, index = interpolation_period_encoding(cfg.timing.setpoint_period_s)
    hb_ms = round(d.heartbeat_producer_s * 1000)
    if not 1 <= hb_ms <= 0xFFFF or abs(hb_ms - d.heartbeat_producer_s * 1000) > 1e-6:
        raise DriveError(f"drives.heartbeat_producer_s = {d.heartbeat_producer_s} s cannot be "
                         "written to 0x1017, expected a whole number of ms in 1..65535")
    velocity_feedback = getattr(d, "velocity_feedback", False)
    limits = software_limits_counts(cfg, axis_index)
    consumer_ms = round(d.master_heartbeat_timeout_s * 1000)
    writes = _pdo_writes(0x1400, 0x1600, COB_RPDO1 + node, (0x60400010, 0x607A0020), 1, True, "RPDO1")
    writes += _pdo_writes(0x1401, 0x1601, COB_RPDO2 + node, (0x60B10020,), 1,
                          d.velocity_feedforward, "RPDO2")
    writes += _pdo_writes(0x1800, 0x1A00, COB_TPDO1 + node, (0x60410010, 0x60640020), n, True, "TPDO1")
    writes += _pdo_writes(0x1801, 0x1A01, COB_TPDO2 + node, (0x606C0020,), n,
                          velocity_feedback, "TPDO2")
    decel = round(cfg.limits.joints.max_acceleration[axis_index] * ax.counts_per_unit)
    writes += [
        SdoWrite(0x1005, None, COB_SYNC, "COB-ID SYNC"),
        SdoWrite(0x1014, None, COB_EMCY + node, "COB-ID EMCY"),
        SdoWrite(0x6060, None, MODE_CSP, "modes of operation (CSP)"),
        SdoWrite(0x60C2, 1, value, "interpolation time period value"),
        SdoWrite(0x60C2, 2, index, "interpolation time index"),
        SdoWrite(0x6065, None, scale.length_to_counts(d.following_error_window[axis_index]),
                 "following error window (counts)"),
        SdoWrite(0x605A, None, QUICK_STOP_OPTION_HOLD, "quick stop option code"),
        SdoWrite(0x6085, None, decel, "quick stop deceleration (counts/s^2)"),
        SdoWrite(0x607D, 1, limits[0], "software position limit min (counts)"),
        SdoWrite(0x607D, 2, limits[1], "software position limit max (counts)"),
        SdoWrite(0x6007, None, ABORT_CONNECTION_QUICK_STOP, "abort connection option code"),
        # The reaction is set before the consumer is armed; monitoring starts at the master's
        # first heartbeat (CiA 301), which the enable sequence sends.
        SdoWrite(0x1016, 1, (d.master_node_id << 16) | consumer_ms,
                 "consumer heartbeat time (master node << 16 | ms)"),
        SdoWrite(0x1017, None, hb_ms, "producer heartbeat time (ms)"),
    ]
    return writes


def software_limits_counts(cfg, axis_index: int) -> tuple[int, int]:
    """0x607D (min, max) in counts: the joint limits converted as a setpoint is, so every
    setpoint the master sends is inside them.  A sign -1 axis swaps the ends."""
    scale = axis_scales(cfg)[axis_index]
    try:
        ends = sorted(scale.to_counts(q) for q in scale.limits)
    except SetpointRefused as exc:
        raise DriveError(f"limits.joints.position of {scale.axis}: {exc.reason}; cannot be "
                         "written to 0x607D software position limits") from None
    return ends[0], ends[1]


class CiA402Drives(Drives):
    """Four CiA 402 drives in CSP on one CAN bus (see the module docstring)."""

    def __init__(self, cfg, bus: can.BusABC, *, peer: SteppedPeer | None = None,
                 own_bus: bool = False, eds_path: Path = EDS_PATH):
        self.cfg = cfg
        self.bus = bus
        self.peer = peer
        self._own_bus = own_bus
        self.t_s = cfg.timing.setpoint_period_s
        self.scales = axis_scales(cfg)
        self.n_feedback = feedback_divisor(cfg)
        self.velocity_feedforward = cfg.drives.velocity_feedforward
        self.velocity_feedback = getattr(cfg.drives, "velocity_feedback", False)
        self.monitor = DriveMonitor(self.scales, cfg.drives.following_error_window, self.t_s,
                                    self.n_feedback, cfg.drives.heartbeat_producer_s)
        self.counters = dict.fromkeys(
            ("setpoints_sent", "setpoints_refused", "frames_sent", "frames_received", "sync_sent",
             "tpdo_received", "heartbeats_received", "emcy_received", "unexpected_frames",
             "send_errors", "error_frames", "heartbeats_sent"), 0)
        self.unexpected_by_id: dict[int, int] = {}
        self.network = canopen.Network(bus)
        self.nodes = []
        for i, s in enumerate(self.scales):
            node = canopen.RemoteNode(s.node_id, canopen.import_od(str(eds_path), s.node_id))
            node.sdo.RESPONSE_TIMEOUT = cfg.drives.sdo_timeout_s
            self.network.add_node(node)
            node.nmt.add_heartbeat_callback(lambda state, i=i: self._on_heartbeat_state(i, state))
            node.emcy.add_callback(lambda entry, i=i: self._on_emcy_entry(i, entry))
            self.nodes.append(node)
        self._rpdo1 = [can.Message(arbitration_id=COB_RPDO1 + s.node_id, data=bytearray(6),
                                   is_extended_id=False) for s in self.scales]
        self._rpdo2 = [can.Message(arbitration_id=COB_RPDO2 + s.node_id, data=bytearray(4),
                                   is_extended_id=False) for s in self.scales]
        self._sync = can.Message(arbitration_id=COB_SYNC, data=b"", is_extended_id=False)
        # The master's own heartbeat, which the drives consume (0x1016): every m-th cycle.
        d = cfg.drives
        self.heartbeat_every = master_heartbeat_every(d.heartbeat_producer_s, self.t_s)
        if not self.heartbeat_every * self.t_s < d.master_heartbeat_timeout_s:
            raise DriveError(
                f"drives.master_heartbeat_timeout_s = {d.master_heartbeat_timeout_s} s: the master "
                f"beats every {self.heartbeat_every} x t_s = {self.heartbeat_every * self.t_s:g} s, "
                "so the drives would quick-stop between two beats; expected a longer timeout")
        self._heartbeat = can.Message(arbitration_id=COB_HEARTBEAT + d.master_node_id,
                                      data=bytes([NMT_OPERATIONAL]), is_extended_id=False)
        self._since_beat = self.heartbeat_every - 1  # cycles since the last beat: due at once
        self._dispatch = {}
        for i, s in enumerate(self.scales):
            self._dispatch[COB_TPDO1 + s.node_id] = (self._on_tpdo1, i)
            if self.velocity_feedback:
                self._dispatch[COB_TPDO2 + s.node_id] = (self._on_tpdo2, i)
            self._dispatch[COB_HEARTBEAT + s.node_id] = (self._on_canopen_frame, i)
            self._dispatch[COB_EMCY + s.node_id] = (self._on_canopen_frame, i)
        self._controlword = CW_DISABLE_VOLTAGE
        self._targets_counts = [0] * len(self.scales)
        self._velocity_counts = [0] * len(self.scales)
        self._feedback_counts: list[int | None] = [None] * len(self.scales)
        self._feedback_seen = [0] * len(self.scales)
        self._now = 0               # latest tick the loop gave us
        self.sync_tick = 0          # tick of the latest SYNC sent
        self._configured = False
        self._closed = False

    @classmethod
    def from_config(cls, cfg) -> "CiA402Drives":
        """Open the bus of ``cfg.bus`` (any python-can interface) and own it."""
        try:
            bus = can.Bus(interface=cfg.bus.interface, channel=cfg.bus.channel,
                          bitrate=cfg.bus.bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DriveError(f"cannot open CAN bus interface {cfg.bus.interface!r} channel "
                             f"{cfg.bus.channel!r} at {cfg.bus.bitrate} bit/s: {exc}") from None
        return cls(cfg, bus, own_bus=True)

    # ------------------------------------------------------------------ start-up
    def configure(self) -> None:
        """SDO configuration of every drive, read back and compared, then NMT OPERATIONAL."""
        notifier = can.Notifier(self.bus, self.network.listeners, timeout=0.01)
        self.network.notifier = notifier
        serve = self.peer.serve_in_background() if self.peer else contextlib.nullcontext()
        try:
            with serve:
                for node in self.nodes:
                    node.nmt.state = "PRE-OPERATIONAL"
                for i in range(len(self.nodes)):
                    self._configure_node(i)
                for node in self.nodes:
                    node.nmt.state = "OPERATIONAL"
        finally:
            notifier.stop(timeout=1.0)
            self.network.notifier = None
        self._configured = True

    def _node_label(self, i: int) -> str:
        s = self.scales[i]
        return f"node {s.node_id} ({s.axis})"

    def _sdo_error(self, i: int, action: str, exc: Exception) -> DriveError:
        if isinstance(exc, SdoAbortedError):
            return DriveError(f"{self._node_label(i)}: SDO {action} refused by the drive: "
                              f"abort 0x{exc.code:08X} ({exc})")
        return DriveError(f"{self._node_label(i)}: no SDO answer to {action} within "
                          f"{self.cfg.drives.sdo_timeout_s} s ({exc}); is the drive powered and "
                          f"is its node id {self.scales[i].node_id}?")

    def _sdo_var(self, i: int, index: int, subindex: int | None):
        obj = self.nodes[i].sdo[index]
        return obj if subindex is None else obj[subindex]

    def _configure_node(self, i: int) -> None:
        try:
            device_type = self._sdo_var(i, 0x1000, None).raw
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise self._sdo_error(i, "read of 0x1000 device type", exc) from None
        if device_type & 0xFFFF != DEVICE_TYPE_CIA402_SERVO & 0xFFFF:
            raise DriveError(f"{self._node_label(i)}: device type 0x{device_type:08X}, "
                             f"expected a CiA 402 drive (0x{DEVICE_TYPE_CIA402_SERVO:08X})")
        writes = sdo_configuration(self.cfg, i)
        for w in writes:
            try:
                self._sdo_var(i, w.index, w.subindex).raw = w.value
            except (SdoAbortedError, SdoCommunicationError) as exc:
                raise self._sdo_error(i, f"write {w.where} = {w.value:#x}", exc) from None
        checks = [w for w in writes if w.verify]
        checks.append(SdoWrite(0x6061, None, MODE_CSP, "modes of operation display"))
        for w in checks:
            try:
                got = self._sdo_var(i, w.index, w.subindex).raw
            except (SdoAbortedError, SdoCommunicationError) as exc:
                raise self._sdo_error(i, f"read back of {w.where}", exc) from None
            if got != w.value:
                raise DriveError(f"{self._node_label(i)}: {w.where} reads back {got!r} after "
                                 f"configuration, expected {w.value!r}")

    def enable(self, tick: int, *, fault_reset: bool = False) -> tuple[float, float, float, float]:
        """Shutdown 0x06 -> switch on 0x07 -> enable operation 0x0F per node, holding each
        drive's measured position; returns the measured q1..q4 (axis units)."""
        if not self._configured:
            raise DriveError("enable() before configure(): the drives are not configured")
        self._now = max(self._now, tick)
        self.monitor.set_expect_enabled(False)
        max_syncs = max(1, math.ceil(self.cfg.drives.state_timeout_s / self.t_s)) + self.n_feedback
        # 1. SYNCs alone until every drive has reported its statusword and position.
        seen_before = list(self._feedback_seen)
        for _ in range(max_syncs):
            self._send_sync_only(tick)
            if all(s > b for s, b in zip(self._feedback_seen, seen_before)):
                break
        else:
            missing = [self._node_label(i) for i, (s, b) in
                       enumerate(zip(self._feedback_seen, seen_before)) if s <= b]
            raise DriveError(f"{', '.join(missing)}: no feedback TPDO within "
                             f"{self.cfg.drives.state_timeout_s} s of SYNCs, expected statusword "
                             f"and position every {self.n_feedback} SYNC(s); is NMT OPERATIONAL?")
        self._targets_counts = [c for c in self._feedback_counts]  # hold where they are
        self._velocity_counts = [0] * len(self.scales)
        # 2. Walk each drive's power state machine in lockstep; every RPDO holds its position.
        steps_in_state = [0] * len(self.scales)
        last_state: list[PowerState | None] = [None] * len(self.scales)
        words = [CW_DISABLE_VOLTAGE] * len(self.scales)
        for _ in range(8 * max_syncs):
            states = [power_state(self.monitor.axes[i].statusword) for i in range(len(self.scales))]
            if all(s is PowerState.OPERATION_ENABLED for s in states) and all(
                    w == CW_ENABLE_OPERATION for w in words):
                break
            for i, state in enumerate(states):
                # Time spent waiting for a transition; a drive already enabled is not waiting.
                waiting = state is last_state[i] and state is not PowerState.OPERATION_ENABLED
                steps_in_state[i] = steps_in_state[i] + 1 if waiting else 0
                last_state[i] = state
                if steps_in_state[i] > max_syncs:
                    raise DriveError(
                        f"{self._node_label(i)}: still "
                        f"{describe_statusword(self.monitor.axes[i].statusword)} "
                        f"{steps_in_state[i] * self.t_s:.3g} s after controlword 0x{words[i]:02X}, "
                        f"expected {_EXPECTED_AFTER.get(words[i], 'a state change')}")
                words[i] = self._next_controlword(i, state, words[i], fault_reset)
            self._send_cycle(tick, words, pace=True)
        else:
            raise DriveError("enable: the drives did not reach OPERATION ENABLED "
                             f"within {8 * max_syncs} SYNCs")
        # A beat now and again in the loop's first cycle: the run's start-up between enable()
        # and the first write() may take up to the drives' consumer time, not that minus a period.
        try:
            self._send_heartbeat()
        except can.CanError as exc:
            raise DriveError(f"enable: cannot send the master heartbeat on the bus: {exc}") from None
        self._since_beat = self.heartbeat_every - 1
        self._controlword = CW_ENABLE_OPERATION
        self.monitor.set_expect_enabled(True)
        self.monitor.start_watch(tick)
        return tuple(s.from_counts(c) for s, c in zip(self.scales, self._feedback_counts))

    def _next_controlword(self, i: int, state: PowerState | None, previous: int,
                          fault_reset: bool) -> int:
        if state is PowerState.FAULT:
            if not fault_reset:
                raise DriveError(f"{self._node_label(i)}: in "
                                 f"{describe_statusword(self.monitor.axes[i].statusword)}, expected "
                                 "SWITCH ON DISABLED; enable(fault_reset=True) resets the fault")
            # Fault reset acts on the rising edge of bit 7: 0x00 first, then 0x80.
            return CW_FAULT_RESET if previous == CW_DISABLE_VOLTAGE else CW_DISABLE_VOLTAGE
        return {PowerState.SWITCH_ON_DISABLED: CW_SHUTDOWN,
                PowerState.READY_TO_SWITCH_ON: CW_SWITCH_ON,
                PowerState.SWITCHED_ON: CW_ENABLE_OPERATION,
                PowerState.OPERATION_ENABLED: CW_ENABLE_OPERATION,
                PowerState.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE}.get(state, CW_DISABLE_VOLTAGE)

    # ------------------------------------------------------------------ cyclic path
    def write(self, tick: int, q: Sequence[float], dq: Sequence[float] | None = None) -> None:
        n = len(self.scales)
        if len(q) != n or (dq is not None and len(dq) != n):
            raise ValueError(f"write: expected {n} positions (and velocities), "
                             f"got {len(q)}{'' if dq is None else f' and {len(dq)}'}")
        try:
            # map over the unbound methods: cheaper per cycle than a comprehension over zip.
            targets = list(map(AxisScale.to_counts, self.scales, q))
            if self.velocity_feedforward:
                velocities = ([0] * n if dq is None else
                              list(map(AxisScale.velocity_to_counts, self.scales, dq)))
        except SetpointRefused as exc:
            self.counters["setpoints_refused"] += 1
            self.monitor.event(DriveEventKind.LIMIT_REFUSED,
                               self.monitor.index_of(exc.node_id), tick, str(exc))
            raise
        self._targets_counts = targets
        if self.velocity_feedforward:
            self._velocity_counts = velocities
        self._now = tick
        if self._send_cycle(tick, [self._controlword] * n):
            self.monitor.on_target(tick, q)
            self.counters["setpoints_sent"] += 1

    def _send_cycle(self, tick: int, controlwords: Sequence[int], pace: bool = False) -> bool:
        """The master heartbeat when due, RPDO1 (+RPDO2) per drive, then SYNC; no SYNC if any
        frame fails.  True if all went.  ``pace``: wait for the drives' answer (enable sequence)."""
        beat = self._beat_due()
        try:
            if beat:
                self._send_heartbeat()
            for msg, cw, target in zip(self._rpdo1, controlwords, self._targets_counts):
                _RPDO1.pack_into(msg.data, 0, cw, target)
                self.bus.send(msg)
            if self.velocity_feedforward:
                for msg, v in zip(self._rpdo2, self._velocity_counts):
                    _I32.pack_into(msg.data, 0, v)
                    self.bus.send(msg)
            self.sync_tick = tick
            self.bus.send(self._sync)
        except can.CanError as exc:
            self.counters["send_errors"] += 1
            self.monitor.event(DriveEventKind.SEND_ERROR, None, tick,
                               f"CAN send failed, this cycle's SYNC not sent: {exc}")
            return False
        k = len(self._rpdo1) * (2 if self.velocity_feedforward else 1) + 1
        self.counters["frames_sent"] += k
        self.counters["sync_sent"] += 1
        self._after_sync(tick, pace)
        return True

    def _beat_due(self) -> bool:
        """Count this cycle; True when it carries the master heartbeat (every m-th cycle; a
        beat that failed to send is due again in the next cycle)."""
        self._since_beat += 1
        return self._since_beat >= self.heartbeat_every

    def _send_heartbeat(self) -> None:
        """The master's heartbeat (NMT OPERATIONAL), now; raises can.CanError."""
        self.bus.send(self._heartbeat)
        self._since_beat = 0
        self.counters["heartbeats_sent"] += 1
        self.counters["frames_sent"] += 1

    def _send_sync_only(self, tick: int) -> None:
        beat = self._beat_due()
        try:
            if beat:
                self._send_heartbeat()
            self.sync_tick = tick
            self.bus.send(self._sync)
        except can.CanError as exc:
            raise DriveError(f"enable: cannot send SYNC on the bus: {exc}") from None
        self.counters["frames_sent"] += 1
        self.counters["sync_sent"] += 1
        self._after_sync(tick, pace=True)

    def _after_sync(self, tick: int, pace: bool) -> None:
        # Stepped: the simulator answers this SYNC now.  Real time: the loop paces the
        # cycle; only the enable sequence waits one period for the answer itself.
        if self.peer is not None:
            self.peer.service(tick)
        elif pace:
            time.sleep(self.t_s)
        if pace:
            self._process()

    def feedback(self) -> tuple[AxisFeedback, ...]:
        self._process()
        return self.monitor.feedback(self._now)

    def poll_events(self, tick: int) -> list[DriveEvent]:
        if tick > self._now:        # max(self._now, tick) without the builtin call, every cycle
            self._now = tick
        self._process()
        self.monitor.check(tick)
        return self.monitor.take_events()

    # ------------------------------------------------------------------ receive
    def _process(self) -> None:
        recv = self.bus.recv
        while True:
            msg = recv(0)
            if msg is None:
                return
            self.counters["frames_received"] += 1
            if msg.is_error_frame:
                self._on_error_frame(msg)
                continue
            handler = None if msg.is_extended_id else self._dispatch.get(msg.arbitration_id)
            if handler is None:
                self._unexpected(msg, "no node here uses this CAN id")
            else:
                handler[0](handler[1], msg)

    def _unexpected(self, msg: can.Message, why: str) -> None:
        cob = msg.arbitration_id
        self.counters["unexpected_frames"] += 1
        count = self.unexpected_by_id.get(cob, 0) + 1
        self.unexpected_by_id[cob] = count
        if count == 1:
            detail = (f"unexpected frame 0x{cob:03X} [{msg.dlc}] {bytes(msg.data).hex()}: {why}; "
                      "ignored (later ones are only counted)")
            logger.warning(detail)
            self.monitor.event(DriveEventKind.UNEXPECTED_FRAME, None, self._now, detail)

    def _on_error_frame(self, msg: can.Message) -> None:
        self.counters["error_frames"] += 1
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self.monitor.event(DriveEventKind.BUS_OFF, None, self._now,
                               "the CAN controller reports bus-off: nothing reaches the drives")

    def _on_tpdo1(self, i: int, msg: can.Message) -> None:
        if msg.dlc != _TPDO1.size:
            self._unexpected(msg, f"TPDO1 of {self._node_label(i)} with {msg.dlc} bytes, "
                                  f"expected {_TPDO1.size}")
            return
        statusword, counts = _TPDO1.unpack_from(msg.data)
        self.counters["tpdo_received"] += 1
        self._feedback_counts[i] = counts
        self._feedback_seen[i] += 1
        self.monitor.on_feedback(i, self.sync_tick, statusword, self.scales[i].from_counts(counts))

    def _on_tpdo2(self, i: int, msg: can.Message) -> None:
        if msg.dlc != _I32.size:
            self._unexpected(msg, f"TPDO2 of {self._node_label(i)} with {msg.dlc} bytes, expected 4")
            return
        self.counters["tpdo_received"] += 1
        self.monitor.on_velocity(i, self.scales[i].velocity_from_counts(_I32.unpack_from(msg.data)[0]))

    def _on_canopen_frame(self, i: int, msg: can.Message) -> None:
        # Heartbeat and EMCY are decoded by canopen (NmtMaster, EmcyConsumer) -> callbacks below.
        expected = 1 if msg.arbitration_id == COB_HEARTBEAT + self.scales[i].node_id else 8
        if msg.dlc != expected:
            self._unexpected(msg, f"{self._node_label(i)}: {msg.dlc} bytes, expected {expected}")
            return
        self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def _on_heartbeat_state(self, i: int, state: int) -> None:
        self.counters["heartbeats_received"] += 1
        self.monitor.on_heartbeat(i, self._now, state)

    def _on_emcy_entry(self, i: int, entry) -> None:
        self.counters["emcy_received"] += 1
        self.monitor.on_emcy(i, self._now, entry.code, entry.register, entry.get_desc())

    # ------------------------------------------------------------------ stop
    def quick_stop(self) -> None:
        """Controlword 0x02 to every drive with an immediate SYNC (synchronous RPDOs act on
        SYNC); the drives ramp down on 0x6085 and hold in QUICK STOP ACTIVE (0x605A = 6)."""
        self._stop_with(CW_QUICK_STOP)

    def disable(self) -> None:
        """Power stage off on every drive, with an immediate SYNC: controlword 0x06 (shutdown ->
        READY TO SWITCH ON), or 0x00 (disable voltage -> SWITCH ON DISABLED) after a quick
        stop, since CiA 402 leaves QUICK STOP ACTIVE only by disable voltage."""
        self._stop_with(CW_DISABLE_VOLTAGE if self._controlword == CW_QUICK_STOP else CW_SHUTDOWN)

    def _stop_with(self, controlword: int) -> None:
        self.monitor.set_expect_enabled(False)
        self._controlword = controlword
        self._send_cycle(self.sync_tick, [controlword] * len(self.scales))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._configured and self._controlword in (CW_ENABLE_OPERATION, CW_QUICK_STOP):
                self.disable()
        finally:
            if self._own_bus:
                self.bus.shutdown()


_EXPECTED_AFTER = {CW_SHUTDOWN: "READY TO SWITCH ON", CW_SWITCH_ON: "SWITCHED ON",
                   CW_ENABLE_OPERATION: "OPERATION ENABLED", CW_FAULT_RESET: "SWITCH ON DISABLED",
                   CW_DISABLE_VOLTAGE: "SWITCH ON DISABLED"}
