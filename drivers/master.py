"""The CiA 402 master: Cyclic Synchronous Position (mode 8) drives over python-can.

This module owns :class:`CiA402Drives`, the cyclic master, and nothing else it
can take from elsewhere: the start-up plan is :mod:`.configuration`, the
detection rules are :mod:`.monitor`, the power-state words :mod:`.states`, the
units :mod:`.units`, the protocol numbers :mod:`.constants` and the schedule
:mod:`.busload`.  It imports those and :mod:`.base`; nothing imports it but the
code that starts a run (and :mod:`.simsystem`).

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
from pathlib import Path
from typing import Callable, ContextManager, Protocol, Sequence

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from .base import AxisFeedback, DriveError, DriveEvent, DriveEventKind, Drives, SetpointRefused
from .busload import config_feedback_divisor, master_heartbeat_every
from .configuration import MODE_CHECK, SdoWrite, sdo_configuration
from .constants import (
    CAN_ERR_BUSOFF,
    COB_EMCY,
    COB_HEARTBEAT,
    COB_RPDO1,
    COB_RPDO2,
    COB_SYNC,
    COB_TPDO1,
    COB_TPDO2,
    DEVICE_TYPE_CIA402_SERVO,
    EDS_PATH,
    NMT_OPERATIONAL,
    OD_DEVICE_TYPE,
)
from .monitor import DriveMonitor
from .states import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    EXPECTED_AFTER,
    PowerState,
    describe_statusword,
    enable_step,
    power_state,
)
from .units import axis_scales

logger = logging.getLogger(__name__)

_RPDO1 = struct.Struct("<Hi")            # controlword, target position
_TPDO1 = struct.Struct("<Hi")            # statusword, position actual
_I32 = struct.Struct("<i")               # velocity offset / velocity actual
_EMCY_BYTES = 8
_HEARTBEAT_BYTES = 1
_COUNTERS = ("setpoints_sent", "setpoints_refused", "frames_sent", "frames_received", "sync_sent",
             "tpdo_received", "heartbeats_received", "emcy_received", "unexpected_frames",
             "send_errors", "error_frames", "heartbeats_sent")


class SteppedPeer(Protocol):
    """What the master needs from an in-process simulator to run stepped."""

    def service(self, tick: int) -> None:
        """Process every frame received so far (the SYNC of ``tick`` included) and answer."""

    def serve_in_background(self) -> ContextManager[None]:
        """Process frames in a thread while the context is open (SDO configuration)."""


def configure_node(node: canopen.RemoteNode, label: str, writes: Sequence[SdoWrite],
                   timeout_s: float) -> None:
    """The device type check, then ``writes`` (:func:`.configuration.sdo_configuration`), every
    ``verify`` value read back and compared, and the mode display.  Raises DriveError naming
    ``label`` (the node and axis), the object and the abort code."""
    try:
        device_type = _sdo_var(node, OD_DEVICE_TYPE, None).raw
    except (SdoAbortedError, SdoCommunicationError) as exc:
        raise _sdo_error(node, label, timeout_s, "read of 0x1000 device type", exc) from None
    if device_type & 0xFFFF != DEVICE_TYPE_CIA402_SERVO & 0xFFFF:
        raise DriveError(f"{label}: device type 0x{device_type:08X}, "
                         f"expected a CiA 402 drive (0x{DEVICE_TYPE_CIA402_SERVO:08X})")
    for w in writes:
        try:
            _sdo_var(node, w.index, w.subindex).raw = w.value
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise _sdo_error(node, label, timeout_s, f"write {w.where} = {w.value:#x}", exc) from None
    for w in [w for w in writes if w.verify] + [MODE_CHECK]:
        try:
            got = _sdo_var(node, w.index, w.subindex).raw
        except (SdoAbortedError, SdoCommunicationError) as exc:
            raise _sdo_error(node, label, timeout_s, f"read back of {w.where}", exc) from None
        if got != w.value:
            raise DriveError(f"{label}: {w.where} reads back {got!r} after configuration, "
                             f"expected {w.value!r}")


def _sdo_var(node: canopen.RemoteNode, index: int, subindex: int | None):
    obj = node.sdo[index]
    return obj if subindex is None else obj[subindex]


def _sdo_error(node: canopen.RemoteNode, label: str, timeout_s: float, action: str,
               exc: Exception) -> DriveError:
    if isinstance(exc, SdoAbortedError):
        return DriveError(f"{label}: SDO {action} refused by the drive: "
                          f"abort 0x{exc.code:08X} ({exc})")
    return DriveError(f"{label}: no SDO answer to {action} within {timeout_s} s ({exc}); "
                      f"is the drive powered and is its node id {node.id}?")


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
        self.n_feedback = config_feedback_divisor(cfg)
        self.velocity_feedforward = cfg.drives.velocity_feedforward
        self.velocity_feedback = cfg.drives.velocity_feedback
        self.monitor = DriveMonitor(self.scales, cfg.drives.following_error_window, self.t_s,
                                    self.n_feedback, cfg.drives.heartbeat_producer_s)
        self.counters = dict.fromkeys(_COUNTERS, 0)
        self.unexpected_by_id: dict[int, int] = {}
        self.network = canopen.Network(bus)
        self.nodes = [self._add_node(i, eds_path) for i in range(len(self.scales))]
        self._build_frames()
        self._dispatch = self._dispatch_table()
        self._controlword = CW_DISABLE_VOLTAGE
        self._targets_counts = [0] * len(self.scales)
        self._velocity_counts = [0] * len(self.scales)
        self._feedback_counts: list[int | None] = [None] * len(self.scales)
        self._feedback_seen = [0] * len(self.scales)
        self._now = 0               # latest tick the loop gave us
        self.sync_tick = 0          # tick of the latest SYNC sent
        self._configured = False
        self._closed = False

    def _add_node(self, i: int, eds_path: Path) -> canopen.RemoteNode:
        """The canopen node of axis ``i``: SDO client, heartbeat and EMCY decoding."""
        node_id = self.scales[i].node_id
        node = canopen.RemoteNode(node_id, canopen.import_od(str(eds_path), node_id))
        node.sdo.RESPONSE_TIMEOUT = self.cfg.drives.sdo_timeout_s
        self.network.add_node(node)
        node.nmt.add_heartbeat_callback(lambda state: self._on_heartbeat_state(i, state))
        node.emcy.add_callback(lambda entry: self._on_emcy_entry(i, entry))
        return node

    def _build_frames(self) -> None:
        """The cyclic frames, built once and packed in place every cycle; the master's own
        heartbeat (which the drives consume, 0x1016) every m-th cycle."""
        def frame(cob_id: int, size: int) -> can.Message:
            return can.Message(arbitration_id=cob_id, data=bytearray(size), is_extended_id=False)

        self._rpdo1 = [frame(COB_RPDO1 + s.node_id, _RPDO1.size) for s in self.scales]
        self._rpdo2 = [frame(COB_RPDO2 + s.node_id, _I32.size) for s in self.scales]
        self._sync = can.Message(arbitration_id=COB_SYNC, data=b"", is_extended_id=False)
        d = self.cfg.drives
        self.heartbeat_every = master_heartbeat_every(d.heartbeat_producer_s, self.t_s)
        if not self.heartbeat_every * self.t_s < d.master_heartbeat_timeout_s:
            raise DriveError(
                f"drives.master_heartbeat_timeout_s = {d.master_heartbeat_timeout_s} s: the master "
                f"beats every {self.heartbeat_every} x t_s = {self.heartbeat_every * self.t_s:g} s, "
                "so the drives would quick-stop between two beats; expected a longer timeout")
        self._heartbeat = can.Message(arbitration_id=COB_HEARTBEAT + d.master_node_id,
                                      data=bytes([NMT_OPERATIONAL]), is_extended_id=False)
        self._since_beat = self.heartbeat_every - 1  # cycles since the last beat: due at once

    def _dispatch_table(self) -> dict[int, tuple[Callable[[int, can.Message], None], int]]:
        """CAN id -> (handler, axis index) of every frame the drives may send."""
        table = {}
        for i, s in enumerate(self.scales):
            table[COB_TPDO1 + s.node_id] = (self._on_tpdo1, i)
            if self.velocity_feedback:
                table[COB_TPDO2 + s.node_id] = (self._on_tpdo2, i)
            table[COB_HEARTBEAT + s.node_id] = (self._on_canopen_frame, i)
            table[COB_EMCY + s.node_id] = (self._on_canopen_frame, i)
        return table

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

    def _configure_node(self, i: int) -> None:
        configure_node(self.nodes[i], self._node_label(i), sdo_configuration(self.cfg, i),
                       self.cfg.drives.sdo_timeout_s)

    def enable(self, tick: int, *, fault_reset: bool = False) -> tuple[float, float, float, float]:
        """Shutdown 0x06 -> switch on 0x07 -> enable operation 0x0F per node, holding each
        drive's measured position; returns the measured q1..q4 (axis units)."""
        if not self._configured:
            raise DriveError("enable() before configure(): the drives are not configured")
        self._now = max(self._now, tick)
        self.monitor.set_expect_enabled(False)
        max_syncs = max(1, math.ceil(self.cfg.drives.state_timeout_s / self.t_s)) + self.n_feedback
        self._await_feedback(tick, max_syncs)
        self._targets_counts = list(self._feedback_counts)    # hold where they are
        self._velocity_counts = [0] * len(self.scales)
        self._walk_to_enabled(tick, max_syncs, fault_reset)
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
        return tuple(s.from_counts(c)
                     for s, c in zip(self.scales, self._feedback_counts, strict=True))

    def _await_feedback(self, tick: int, max_syncs: int) -> None:
        """SYNCs alone until every drive has reported its statusword and position."""
        seen_before = list(self._feedback_seen)
        for _ in range(max_syncs):
            self._send_sync_only(tick)
            if all(s > b for s, b in zip(self._feedback_seen, seen_before, strict=True)):
                return
        missing = [self._node_label(i) for i, (s, b) in
                   enumerate(zip(self._feedback_seen, seen_before, strict=True)) if s <= b]
        raise DriveError(f"{', '.join(missing)}: no feedback TPDO within "
                         f"{self.cfg.drives.state_timeout_s} s of SYNCs, expected statusword "
                         f"and position every {self.n_feedback} SYNC(s); is NMT OPERATIONAL?")

    def _walk_to_enabled(self, tick: int, max_syncs: int, fault_reset: bool) -> None:
        """Walk each drive's power state machine in lockstep; every RPDO holds its position."""
        n = len(self.scales)
        steps_in_state = [0] * n
        last_state: list[PowerState | None] = [None] * n
        words = [CW_DISABLE_VOLTAGE] * n
        for _ in range(8 * max_syncs):
            states = [power_state(a.statusword) for a in self.monitor.axes]
            if all(s is PowerState.OPERATION_ENABLED for s in states) and all(
                    w == CW_ENABLE_OPERATION for w in words):
                return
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
                        f"expected {EXPECTED_AFTER.get(words[i], 'a state change')}")
                if state is PowerState.FAULT and not fault_reset:
                    raise DriveError(
                        f"{self._node_label(i)}: in "
                        f"{describe_statusword(self.monitor.axes[i].statusword)}, expected "
                        "SWITCH ON DISABLED; enable(fault_reset=True) resets the fault")
                words[i] = enable_step(state, words[i])
            self._send_cycle(tick, words, pace=True)
        raise DriveError("enable: the drives did not reach OPERATION ENABLED "
                         f"within {8 * max_syncs} SYNCs")

    # ------------------------------------------------------------------ cyclic path
    def write(self, tick: int, q: Sequence[float], dq: Sequence[float] | None = None) -> None:
        n = len(self.scales)
        if len(q) != n or (dq is not None and len(dq) != n):
            raise ValueError(f"write: expected {n} positions (and velocities), "
                             f"got {len(q)}{'' if dq is None else f' and {len(dq)}'}")
        try:
            targets = [s.to_counts(v) for s, v in zip(self.scales, q, strict=True)]
            if self.velocity_feedforward:
                velocities = ([0] * n if dq is None else
                              [s.velocity_to_counts(v) for s, v in zip(self.scales, dq, strict=True)])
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
            for msg, cw, target in zip(self._rpdo1, controlwords, self._targets_counts, strict=True):
                _RPDO1.pack_into(msg.data, 0, cw, target)
                self.bus.send(msg)
            if self.velocity_feedforward:
                for msg, v in zip(self._rpdo2, self._velocity_counts, strict=True):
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
        self._now = max(self._now, tick)
        self._process()
        self.monitor.check(tick)
        return self.monitor.take_events()

    # ------------------------------------------------------------------ receive
    def _process(self) -> None:
        while (msg := self.bus.recv(0)) is not None:
            self.counters["frames_received"] += 1
            if msg.is_error_frame:
                self._on_error_frame(msg)
                continue
            handler = None if msg.is_extended_id else self._dispatch.get(msg.arbitration_id)
            if handler is None:
                self._unexpected(msg, "no node here uses this CAN id")
            else:
                on_frame, i = handler
                on_frame(i, msg)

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
            self._unexpected(msg, f"TPDO2 of {self._node_label(i)} with {msg.dlc} bytes, "
                                  f"expected {_I32.size}")
            return
        self.counters["tpdo_received"] += 1
        self.monitor.on_velocity(i, self.scales[i].velocity_from_counts(_I32.unpack_from(msg.data)[0]))

    def _on_canopen_frame(self, i: int, msg: can.Message) -> None:
        # Heartbeat and EMCY are decoded by canopen (NmtMaster, EmcyConsumer) -> callbacks below.
        is_heartbeat = msg.arbitration_id == COB_HEARTBEAT + self.scales[i].node_id
        expected = _HEARTBEAT_BYTES if is_heartbeat else _EMCY_BYTES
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
