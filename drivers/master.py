"""The CiA 402 master: Cyclic Synchronous Position (mode 8) drives over python-can.

This module owns :class:`CiA402Drives`, the cyclic master, with what it needs to bring
real drives up and down safely: :class:`NodeSdo` (SDO transfers that are repeated when
they get no answer), :class:`SyncGrid` and :class:`SyncKeeper` (SYNC at its period
from the first enable command to the final disable) and the records of a stop
(:class:`NodeStop`, :class:`StopReport`).  The start-up plan and its rules are
:mod:`.configuration`, the detection rules :mod:`.monitor`, the power-state words
:mod:`.states`, the units :mod:`.units`, the protocol numbers :mod:`.constants`, the
schedule :mod:`.busload`, the opening of the bus :mod:`.busopen` and its log
:mod:`.buslog`.  It imports those and :mod:`.base`; nothing imports it but the code that
starts a run (and :mod:`.simsystem`).

The ``canopen`` package does what it does well: the object dictionary from the EDS,
the SDO client, NMT, and the decoding of heartbeat and EMCY frames.  The cyclic path
is raw python-can with precomputed frames: per tick one RPDO1 per drive (controlword
u16 + target i32, LE), optional RPDO2 (velocity offset 0x60B1), then one SYNC; the
drives answer every n-th SYNC with TPDO1 (statusword u16 + position actual i32) and
optional TPDO2 (velocity actual 0x606C).  That is the default layout; an axis's
``pdo:`` may put these objects in other PDOs and in another order, and add TPDO objects
the master does not read (:class:`.configuration.CyclicLayout` says where each one is).

Bring-up (:meth:`CiA402Drives.configure`, :meth:`CiA402Drives.enable`):

- every node is up when its boot-up message or an answer to an SDO read of 0x1000
  came, within ``drives.boot_timeout_s``;
- the configuration is read before it is written (:func:`.configuration.configure_device`);
  an SDO transfer without an answer is repeated ``drives.sdo_retries`` times;
- a drive found in FAULT is refused with its 0x603F and 0x1001, unless a fault reset is
  asked for; each CiA 402 transition has ``drives.state_timeout_s``; a failed enable
  ends with every drive disabled, confirmed by statusword, before it raises.

The drives supervise the master: every m-th cycle (m = round(0x1017 / t_s)) the
master's own heartbeat 0x700 + ``drives.master_node_id`` goes out first, and each drive
quick-stops on its own (0x1016 consumer, 0x6007 = 3) when it misses it for
``drives.master_heartbeat_timeout_s``.  From the first enable command on, SYNC runs at
its period until the final disable, and the heartbeat until :meth:`CiA402Drives.close`:
in real time a :class:`SyncKeeper` thread keeps them going whenever the caller's thread
does not (enable handing over to the loop, an SDO exchange, after the disable).

Every stop is confirmed by statusword: :meth:`CiA402Drives.disable` repeats the disable
every SYNC until each drive reports a disabled state, at most ``drives.state_timeout_s``,
and escalates to NMT stop for a drive that does not (its 0x6007 reaction then acts);
:attr:`CiA402Drives.stop_report` says how each drive ended.  :meth:`CiA402Drives.close`
sends NMT stop to every drive (docs/drives.md says why) and closes the bus.

Reading: while SDO is in use a notifier thread feeds the canopen network (the SDO
client needs it); otherwise the master reads the bus itself, non-blocking, in
:meth:`feedback` and :meth:`poll_events`, so every frame is handled on the loop's
thread and stamped with the loop's tick.

Stepped mode: with a ``peer`` (the in-process simulator), the master calls
``peer.service(tick)`` right after each SYNC, so the drives' answer to that SYNC is in
the receive queue before the next :meth:`feedback`; during SDO exchanges the peer
serves in the background.  Without a peer (real drives, or the simulator in another
process) the master's own SYNCs are paced on a :class:`SyncGrid`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, ContextManager, Iterator, Protocol, Sequence

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from .base import AxisFeedback, DriveError, DriveEvent, DriveEventKind, Drives, SetpointRefused
from .busload import config_feedback_divisor, master_heartbeat_every
from .busopen import BusOpenError, open_bus
from .configuration import (
    ConfigureCount,
    CyclicLayout,
    NodePlan,
    SdoNoAnswer,
    SdoRefused,
    configure_device,
    cyclic_layout,
    node_plan,
    pdo_setups,
)
from .constants import (
    CAN_ERR_BUSOFF,
    COB_EMCY,
    COB_HEARTBEAT,
    COB_NMT,
    COB_SYNC,
    NMT_BOOT_UP,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_OPERATIONAL,
    NMT_STOP,
    OD_CONTROLWORD,
    OD_DEVICE_TYPE,
    OD_ERROR_CODE,
    OD_ERROR_REGISTER,
    OD_STATUSWORD,
)
from .monitor import DriveMonitor
from .states import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    EXPECTED_AFTER,
    SW_FOLLOWS_COMMAND,
    SW_REMOTE,
    PowerState,
    describe_statusword,
    enable_step,
    power_state,
)
from .units import axis_scales

logger = logging.getLogger(__name__)

_U16 = struct.Struct("<H")               # controlword / statusword
_I32 = struct.Struct("<i")               # target position / position actual / velocity
_EMCY_BYTES = 8
_HEARTBEAT_BYTES = 1
_COUNTERS = ("setpoints_sent", "setpoints_refused", "frames_sent", "frames_received", "sync_sent",
             "tpdo_received", "heartbeats_received", "emcy_received", "unexpected_frames",
             "send_errors", "error_frames", "heartbeats_sent", "sdo_no_answer")

#: Power states in which a drive's power stage is off: a disable is confirmed by one of these.
DISABLED_STATES = frozenset({PowerState.NOT_READY_TO_SWITCH_ON, PowerState.SWITCH_ON_DISABLED,
                             PowerState.READY_TO_SWITCH_ON, PowerState.FAULT})
#: What a quick stop is confirmed by: QUICK STOP ACTIVE, or a drive that is off already.
QUICK_STOPPED_STATES = DISABLED_STATES | {PowerState.QUICK_STOP_ACTIVE,
                                          PowerState.FAULT_REACTION_ACTIVE}
#: SYNC slots in which an escalating NMT stop is tried when its frame is refused.
NMT_STOP_ATTEMPTS = 5


class SteppedPeer(Protocol):
    """What the master needs from an in-process simulator to run stepped."""

    def service(self, tick: int) -> None:
        """Process every frame received so far (the SYNC of ``tick`` included) and answer."""

    def serve_in_background(self) -> ContextManager[None]:
        """Process frames in a thread while the context is open (SDO exchanges)."""


# --------------------------------------------------------------------------- how a stop ended
@dataclass(frozen=True, slots=True)
class NodeStop:
    """How one drive ended the final disable."""
    node_id: int
    axis: str
    confirmed: bool                 # a statusword after the disable command showed it disabled
    state: str                      # the last statusword seen, described
    syncs: int                      # SYNCs sent until confirmed (or until given up)
    escalation: str | None          # what the master did when it stayed unconfirmed
    quick_stop_tick: int | None     # tick of the SYNC whose feedback confirmed a quick stop

    def describe(self) -> str:
        text = f"node {self.node_id} ({self.axis}) "
        if self.confirmed:
            return text + f"disabled: {self.state} after {self.syncs} SYNC(s)"
        return text + f"NOT confirmed disabled: last {self.state}; {self.escalation}"

    def as_json(self) -> dict:
        return {"node_id": self.node_id, "axis": self.axis, "confirmed": self.confirmed,
                "state": self.state, "syncs": self.syncs, "escalation": self.escalation,
                "quick_stop_tick": self.quick_stop_tick}


@dataclass(frozen=True, slots=True)
class StopReport:
    """How the final disable ended on every drive; ``quick_stop_tick`` is the tick of the
    quick stop before it, or None."""
    nodes: tuple[NodeStop, ...]
    quick_stop_tick: int | None

    @property
    def all_confirmed(self) -> bool:
        return all(n.confirmed for n in self.nodes)

    @property
    def unconfirmed(self) -> tuple[NodeStop, ...]:
        return tuple(n for n in self.nodes if not n.confirmed)

    def describe(self) -> str:
        """One line: every drive disabled (confirmed by statusword), or which ones were not."""
        if self.all_confirmed:
            nodes = ", ".join(str(n.node_id) for n in self.nodes)
            return f"every drive disabled, confirmed by statusword (nodes {nodes})"
        return "; ".join(n.describe() for n in self.unconfirmed)

    def as_json(self) -> dict:
        return {"all_confirmed": self.all_confirmed, "quick_stop_tick": self.quick_stop_tick,
                "nodes": [n.as_json() for n in self.nodes]}


# --------------------------------------------------------------------------- SDO
class NodeSdo:
    """The :class:`.configuration.SdoPort` of one node over canopen's SDO client.

    Each transfer that gets no answer within ``timeout_s`` (or a wrong one) is repeated
    up to ``retries`` times; before a write is repeated, the object is read: a write whose
    answer was lost has taken effect, and is not made again."""

    def __init__(self, node: canopen.RemoteNode, timeout_s: float, retries: int,
                 counters: dict[str, int]):
        self.node = node
        self.timeout_s = timeout_s
        self.retries = retries
        self._counters = counters
        node.sdo.RESPONSE_TIMEOUT = timeout_s
        node.sdo.MAX_RETRIES = 1            # one request each: the repeats are made here

    def read(self, index: int, subindex: int, attempts: int | None = None) -> int:
        attempts = self.retries + 1 if attempts is None else attempts
        last: Exception | None = None
        for _ in range(attempts):
            try:
                return self._decode(index, subindex, self.node.sdo.upload(index, subindex))
            except SdoAbortedError as exc:
                raise SdoRefused(index, subindex, exc.code) from None
            except (SdoCommunicationError, can.CanError) as exc:
                last = exc
                self._counters["sdo_no_answer"] += 1
        raise SdoNoAnswer(self._no_answer(attempts, last))

    def write(self, index: int, subindex: int, value: int) -> None:
        data = self._encode(index, subindex, value)
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                self.node.sdo.download(index, subindex, data)
                return
            except SdoAbortedError as exc:
                raise SdoRefused(index, subindex, exc.code) from None
            except (SdoCommunicationError, can.CanError) as exc:
                last = exc
                self._counters["sdo_no_answer"] += 1
                if attempt < self.retries and self._holds(index, subindex, value):
                    return
        raise SdoNoAnswer(self._no_answer(self.retries + 1, last))

    def answers(self) -> bool:
        """One read of 0x1000: True if the node answered at all (data or an abort)."""
        try:
            self.read(OD_DEVICE_TYPE, 0, attempts=1)
        except SdoRefused:
            return True
        except SdoNoAnswer:
            return False
        return True

    def _holds(self, index: int, subindex: int, value: int) -> bool:
        try:
            return self.read(index, subindex, attempts=1) == value
        except (SdoRefused, SdoNoAnswer):
            return False

    def _no_answer(self, attempts: int, last: Exception | None) -> str:
        return (f"no SDO answer within {self.timeout_s:g} s, {attempts} attempt(s) ({last}); "
                f"is the drive powered and is its node id {self.node.id}?")

    def _decode(self, index: int, subindex: int, data: bytes) -> int:
        var = self.node.object_dictionary.get_variable(index, subindex)
        if var is not None:
            try:
                return int(var.decode_raw(data))
            except (struct.error, TypeError, ValueError):
                pass        # a device that answers with another length than its EDS says
        return int.from_bytes(data, "little")

    def _encode(self, index: int, subindex: int, value: int) -> bytes:
        var = self.node.object_dictionary.get_variable(index, subindex)
        if var is not None:
            return var.encode_raw(value)
        return value.to_bytes(4, "little")      # objects the EDS lacks here: PDO COB-IDs, u32


def configure_node(sdo: NodeSdo, label: str, plan: NodePlan) -> ConfigureCount:
    """:func:`.configuration.configure_device` over ``sdo``; each PDO mapping procedure is
    tried 1 + retries times from invalidation."""
    return configure_device(sdo, plan, label, pdo_attempts=sdo.retries + 1)


# --------------------------------------------------------------------------- SYNC in real time
class SyncGrid:
    """The SYNC slots in real time: a fixed grid of the period on CLOCK_MONOTONIC.  A caller
    that comes late goes at once, and the slots it missed are skipped, never caught up."""

    def __init__(self, period_s: float):
        self.period_ns = round(period_s * 1e9)
        self.next_ns: int | None = None          # the next slot; None: the first SYNC sets it

    def next_slot(self, now_ns: int) -> int:
        """The slot :meth:`wait` takes at ``now_ns``: the next one (also when it passed less
        than a period ago: the caller goes at once), else the latest one passed."""
        if self.next_ns is None:
            return now_ns
        if now_ns - self.next_ns >= self.period_ns:
            return self.next_ns + (now_ns - self.next_ns) // self.period_ns * self.period_ns
        return self.next_ns

    def wait(self) -> int:
        """Sleep until the next slot and take it; returns the slot (ns)."""
        now = time.monotonic_ns()
        slot = self.next_slot(now)
        if now < slot:
            time.sleep((slot - now) / 1e9)
        self.next_ns = slot + self.period_ns
        return slot

    def sent_at(self, now_ns: int) -> None:
        """A SYNC went out at ``now_ns`` on somebody else's schedule (the loop's)."""
        self.next_ns = now_ns + self.period_ns

    def slot_at_or_after(self, t_ns: int) -> int:
        if self.next_ns is None:
            return t_ns
        return self.next_ns + max(0, -(-(t_ns - self.next_ns) // self.period_ns)) * self.period_ns


class SyncKeeper:
    """A thread that keeps the master's traffic going on the :class:`SyncGrid` while the
    caller's thread does not send it: the cycle (heartbeat when due, the RPDOs holding the
    targets, SYNC) or the heartbeat alone (``beats_only``).  Only one of the two threads
    sends at a time: the caller stops or hands over before it sends itself."""

    def __init__(self, drives: "CiA402Drives"):
        self._drives = drives
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()
        self._until_ns: int | None = None
        self.beats_only = False

    @property
    def running(self) -> bool:
        return self._thread is not None

    def start(self, beats_only: bool) -> None:
        self.stop()
        self.beats_only = beats_only
        self._until_ns = None
        self._halt.clear()
        name = "athena-hil-heartbeat" if beats_only else "athena-hil-sync"
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        grid = self._drives.grid
        while not self._halt.is_set():
            slot = grid.next_slot(time.monotonic_ns())
            if self._until_ns is not None and slot >= self._until_ns:
                return
            delay_s = (slot - time.monotonic_ns()) / 1e9
            if delay_s > 0 and self._halt.wait(delay_s):
                return
            if self._until_ns is not None and slot >= self._until_ns:
                return          # handed over while it waited for this slot
            grid.wait()
            self._drives.keep_traffic(self.beats_only)

    def hand_over(self, not_before_ns: int) -> int:
        """The slot at or after ``not_before_ns``: the keeper sends every slot before it and
        ends; the caller's thread sends from that slot on."""
        slot = self._drives.grid.slot_at_or_after(not_before_ns)
        self._until_ns = slot
        return slot

    def stop(self) -> None:
        """End now (after the slot in progress, if any); a keeper handed over ends by itself."""
        if self._thread is None:
            return
        if self._until_ns is None:
            self._halt.set()
        self._thread.join()
        self._thread = None


# --------------------------------------------------------------------------- bring-up
class _BringUp:
    """The start-up of :class:`CiA402Drives`: every node up, configured, enabled (a mixin:
    its state and its cyclic path are the master's)."""

    #: Called with the nodes' SDO ports once every node is up, before the configuration
    #: (the run's homing check, :func:`athena_hil.shell.homing.homing_gate`); None: nothing.
    before_configure: Callable[[Sequence[NodeSdo]], None] | None = None

    def configure(self) -> None:
        """Every node up (boot-up or SDO answer), its configuration read before it is
        written and read back, then NMT OPERATIONAL."""
        with self._sdo_exchange():
            self._await_boot()
            if self.before_configure is not None:
                self.before_configure(self.sdo)
            self.configure_counts = [configure_node(sdo, self._node_label(i), node_plan(self.cfg, i))
                                     for i, sdo in enumerate(self.sdo)]
            for node in self.nodes:
                node.nmt.state = "OPERATIONAL"
        self._configured = True

    @contextlib.contextmanager
    def _sdo_exchange(self) -> Iterator[None]:
        """A notifier thread feeds the canopen network (the SDO client waits on it) and the
        stepped peer serves in the background; in real time the heartbeat, once started,
        goes on from the keeper.  The caller's thread sends no cyclic frames meanwhile."""
        if self.realtime and self._beating:
            self.keeper.start(beats_only=True)
        notifier = can.Notifier(self.bus, self.network.listeners, timeout=0.01)
        self.network.notifier = notifier
        serve = self.peer.serve_in_background() if self.peer else contextlib.nullcontext()
        try:
            with serve:
                yield
        finally:
            notifier.stop(timeout=1.0)
            self.network.notifier = None
            self.keeper.stop()

    def _await_boot(self) -> None:
        """Every configured node up: its boot-up message (heartbeat 0x00) or an answer to an
        SDO read of 0x1000, within drives.boot_timeout_s.  NMT enter PRE-OPERATIONAL first
        (a node left STOPPED answers no SDO)."""
        d = self.cfg.drives
        deadline = time.monotonic() + d.boot_timeout_s
        pending = list(range(len(self.nodes)))
        while True:
            for i in pending:
                self.nodes[i].nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)
            pending = [i for i in pending if not (self._booted[i].is_set() or self.sdo[i].answers())]
            if not pending:
                return
            if time.monotonic() >= deadline:
                raise DriveError(
                    f"{', '.join(self._node_label(i) for i in pending)}: no boot-up message and "
                    f"no SDO answer to a read of 0x1000 within drives.boot_timeout_s = "
                    f"{d.boot_timeout_s:g} s; are the drives powered, on this bus "
                    f"({self.cfg.bus.interface} {self.cfg.bus.channel}), with these node ids?")

    def measure(self, tick: int) -> tuple[float, float, float, float]:
        """Where the drives stand, enabling nothing: SYNCs alone (no heartbeat yet, so the
        drives' consumers do not start) until every drive has reported; the measured q1..q4
        (axis units).  For a start that does its slow steps between this and :meth:`enable`."""
        if not self._configured:
            raise DriveError("measure() before configure(): the drives are not configured")
        self._now = max(self._now, tick)
        self._await_feedback(tick, beat=False)
        return tuple(s.from_counts(c)
                     for s, c in zip(self.scales, self._feedback_counts, strict=True))

    def enable(self, tick: int, *, fault_reset: bool = False) -> tuple[float, float, float, float]:
        """Shutdown 0x06 -> switch on 0x07 -> enable operation 0x0F per node, holding each
        drive's measured position; returns the measured q1..q4 (axis units).  If anything
        fails, every drive is disabled (confirmed by statusword) before it raises."""
        if not self._configured:
            raise DriveError("enable() before configure(): the drives are not configured")
        self.keeper.stop()
        self._now = max(self._now, tick)
        self.monitor.set_expect_enabled(False)
        self._quick_stop_tick = None
        try:
            self._await_feedback(tick)
            self._targets_counts = list(self._feedback_counts)    # hold where they are
            self._velocity_counts = [0] * len(self.scales)
            self._refuse_unless_ready(fault_reset)
            self._walk_to_enabled(tick, fault_reset)
        except BaseException as exc:
            report = self._disable_confirmed(self.sync_tick)
            self.stop_report = report
            if isinstance(exc, DriveError):
                raise DriveError(f"{exc}; {report.describe()}") from None
            raise
        self._controlword = CW_ENABLE_OPERATION
        # What the drives reported before they were enabled (an EMCY at power-on, the FAULT
        # a reset cleared) is over: the enable verified every drive's state.  Logged, not
        # passed on to the loop.
        for event in self.monitor.take_events():
            logger.info("before the enable: %s", event.detail)
        self.monitor.set_expect_enabled(True)
        self.monitor.start_watch(tick)
        if self.realtime:
            self.keeper.start(beats_only=False)   # SYNC goes on until the caller takes over
        return tuple(s.from_counts(c)
                     for s, c in zip(self.scales, self._feedback_counts, strict=True))

    def hand_over(self, not_before_ns: int) -> int:
        """Real time: the CLOCK_MONOTONIC time (ns) of the SYNC slot at or after
        ``not_before_ns`` at which the caller's first :meth:`write` is due; the master keeps
        the cycle going on its own until then, so SYNC has no gap.  Stepped: ``not_before_ns``."""
        if not (self.realtime and self.keeper.running):
            return not_before_ns
        return self.keeper.hand_over(not_before_ns)

    def _await_feedback(self, tick: int, beat: bool = True) -> None:
        """SYNCs alone (with the master heartbeat when due, if ``beat``) until every drive
        has reported its statusword and position."""
        seen_before = list(self._feedback_seen)
        for _ in range(self.state_timeout_syncs + self.n_feedback):
            slot = self._sync_slot()
            if all(s > b for s, b in zip(self._feedback_seen, seen_before, strict=True)):
                self._give_back(slot)
                return
            self._send_sync_only(tick, beat)
        self._process()
        missing = [self._node_label(i) for i, (s, b) in
                   enumerate(zip(self._feedback_seen, seen_before, strict=True)) if s <= b]
        if missing:
            raise DriveError(f"{', '.join(missing)}: no feedback TPDO within "
                             f"{self.cfg.drives.state_timeout_s:g} s of SYNCs, expected statusword "
                             f"and position every {self.n_feedback} SYNC(s); is NMT OPERATIONAL?")

    def _refuse_unless_ready(self, fault_reset: bool) -> None:
        """Before the first enable command: a drive in FAULT (unless ``fault_reset``) or under
        local control (statusword bit 9 = 0) is refused, naming the node and why."""
        faulted = [i for i, a in enumerate(self.monitor.axes)
                   if power_state(a.statusword) in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE)]
        if faulted and not fault_reset:
            raise DriveError("; ".join(self._fault_text(i, code)
                                       for i, code in zip(faulted, self._fault_codes(faulted), strict=True))
                             + "; athena-hil run --fault-reset (or drives.fault_reset_on_start: "
                               "true) resets it")
        # A drive still initialising (NOT READY TO SWITCH ON) may not report bit 9 yet: the
        # walk's transition timeout names it if it never does.
        local = [i for i, a in enumerate(self.monitor.axes)
                 if i not in faulted and not a.statusword & SW_REMOTE
                 and power_state(a.statusword) not in (None, PowerState.NOT_READY_TO_SWITCH_ON)]
        if local:
            raise DriveError("; ".join(
                f"{self._node_label(i)}: statusword 0x{self.monitor.axes[i].statusword:04X} has "
                "bit 9 (remote) = 0: the drive is under local control and takes no controlword "
                "from the bus; expected remote" for i in local))

    def _fault_text(self, i: int, codes: str) -> str:
        return (f"{self._node_label(i)}: in {describe_statusword(self.monitor.axes[i].statusword)}, "
                f"expected SWITCH ON DISABLED; {codes}")

    def _fault_codes(self, indices: Sequence[int]) -> list[str]:
        """0x603F (error code) and 0x1001 (error register) of the given drives, by SDO."""
        out = []
        with self._sdo_exchange():
            for i in indices:
                try:
                    code = self.sdo[i].read(OD_ERROR_CODE, 0)
                    register = self.sdo[i].read(OD_ERROR_REGISTER, 0)
                    out.append(f"error code 0x603F = 0x{code:04X}, error register 0x1001 = "
                               f"0x{register:02X}")
                except (SdoRefused, SdoNoAnswer) as exc:
                    out.append(f"0x603F and 0x1001 could not be read ({exc})")
        return out

    def _walk_to_enabled(self, tick: int, fault_reset: bool) -> None:
        """Walk each drive's power state machine in lockstep; every RPDO holds its position.
        Each transition may take state_timeout_s; OPERATION ENABLED counts with statusword
        bit 12 (CSP: the drive follows the command value)."""
        n = len(self.scales)
        limit = self.state_timeout_syncs
        steps_in_state = [0] * n
        last_seen: list[tuple | None] = [None] * n
        words = [CW_DISABLE_VOLTAGE] * n
        for _ in range(8 * limit):
            slot = self._sync_slot()
            statuswords = [a.statusword for a in self.monitor.axes]
            if all(_enabled(sw) for sw in statuswords) and all(w == CW_ENABLE_OPERATION for w in words):
                self._give_back(slot)       # the keeper or the loop sends in this slot
                return
            for i, sw in enumerate(statuswords):
                state = power_state(sw)
                seen = (state, bool(sw & SW_FOLLOWS_COMMAND))
                waiting = seen == last_seen[i] and not _enabled(sw)
                steps_in_state[i] = steps_in_state[i] + 1 if waiting else 0
                last_seen[i] = seen
                if steps_in_state[i] > limit:
                    raise DriveError(self._stuck_text(i, sw, words[i], steps_in_state[i]))
                if state is PowerState.FAULT and not fault_reset:
                    raise DriveError(self._fault_text(i, self._fault_codes([i])[0])
                                     + "; it went to FAULT during the enable sequence")
                words[i] = enable_step(state, words[i])
            self._send_cycle(tick, words)
        raise DriveError("enable: the drives did not reach OPERATION ENABLED "
                         f"within {8 * limit} SYNCs")

    def _stuck_text(self, i: int, statusword: int, word: int, steps: int) -> str:
        expected = EXPECTED_AFTER.get(word, "a state change")
        if power_state(statusword) is PowerState.OPERATION_ENABLED:
            expected = "statusword bit 12 (drive follows the command value) = 1 in CSP"
        local = "" if statusword & SW_REMOTE else "; its bit 9 (remote) is 0: under local control"
        return (f"{self._node_label(i)}: still {describe_statusword(statusword)} "
                f"{steps * self.t_s:.3g} s after controlword 0x{word:02X}, expected {expected} "
                f"(drives.state_timeout_s = {self.cfg.drives.state_timeout_s:g} s){local}")


# --------------------------------------------------------------------------- stops
class _Stops:
    """The stops of :class:`CiA402Drives`: quick stop, the disable confirmed by statusword and
    its escalation, the clean exit (a mixin: its state and its cyclic path are the master's)."""

    def quick_stop(self) -> None:
        """Controlword 0x02 to every drive with an immediate SYNC (synchronous RPDOs act on
        SYNC); the drives ramp down on 0x6085 and hold in QUICK STOP ACTIVE (0x605A = 6).
        Every later write repeats it; the feedback confirms it (:attr:`stop_report`)."""
        if self.keeper.running:
            self._take_over_from_keeper(self.sync_tick)
        self.monitor.set_expect_enabled(False)
        self._controlword = CW_QUICK_STOP
        if self._quick_stop_tick is None:
            self._quick_stop_tick = self.sync_tick
            self._quick_stop_seen = [None] * len(self.scales)
        self._send_cycle(self.sync_tick, [CW_QUICK_STOP] * len(self.scales))
        if self.realtime:
            self.grid.sent_at(time.monotonic_ns())

    def disable(self) -> None:
        """Power stage off on every drive, on the SYNC grid and confirmed by statusword: 0x06
        (shutdown -> READY TO SWITCH ON) from OPERATION ENABLED or SWITCHED ON, 0x00 (disable
        voltage -> SWITCH ON DISABLED) from QUICK STOP ACTIVE (the only way out of it in CiA
        402) and elsewhere.  The command is repeated every SYNC (a refused or lost frame is
        retried) until each drive reports a disabled state, at most drives.state_timeout_s;
        a drive that does not gets NMT stop.  :attr:`stop_report` says how each ended."""
        self.keeper.stop()
        self.stop_report = self._disable_confirmed(self.sync_tick + 1)
        if self.realtime and self._beating and not self._closed:
            self.keeper.start(beats_only=True)    # the drives consume the heartbeat until close()

    def _disable_confirmed(self, tick: int) -> StopReport:
        """The disable command every SYNC until each drive confirms it; NMT stop for those
        that do not within state_timeout_s."""
        self.monitor.set_expect_enabled(False)
        self._controlword = CW_DISABLE_VOLTAGE
        n = len(self.scales)
        seen_at: list[int] | None = None     # feedback counts when the first command went out
        words = [CW_DISABLE_VOLTAGE] * n
        confirmed_after: list[int | None] = [None] * n
        syncs = 0
        for step in range(self.state_timeout_syncs + 2):
            self._sync_slot()
            for i, a in enumerate(self.monitor.axes):
                if confirmed_after[i] is not None:
                    continue
                state = power_state(a.statusword)
                # Confirmed by a statusword the drive sent after it was given the command.
                if seen_at is not None and self._feedback_seen[i] > seen_at[i] and state in DISABLED_STATES:
                    confirmed_after[i] = syncs
                else:
                    words[i] = _disable_word(state)
            if all(c is not None for c in confirmed_after) or step > self.state_timeout_syncs:
                break
            if self._send_cycle(tick + syncs, words):
                syncs += 1
                if seen_at is None:
                    seen_at = list(self._feedback_seen)
        unconfirmed = [i for i in range(n) if confirmed_after[i] is None]
        by_sdo = self._disable_by_sdo(unconfirmed) if unconfirmed and self._last_cycle_sent else {}
        escalations = self._escalate([i for i in unconfirmed if i not in by_sdo], tick + syncs)
        limit_s = self.cfg.drives.state_timeout_s
        for i in by_sdo:
            escalations[i] = (f"no disabled state by PDO within drives.state_timeout_s = "
                              f"{limit_s:g} s: disabled by an SDO write of 0x6040, confirmed by "
                              "an SDO read of 0x6041")
        return StopReport(tuple(
            NodeStop(s.node_id, s.axis, confirmed_after[i] is not None or i in by_sdo,
                     describe_statusword(by_sdo.get(i, self.monitor.axes[i].statusword)),
                     syncs if confirmed_after[i] is None else confirmed_after[i],
                     escalations.get(i), self._quick_stop_seen[i])
            for i, s in enumerate(self.scales)), self._quick_stop_tick)

    def _disable_by_sdo(self, indices: Sequence[int]) -> dict[int, int]:
        """The disable by SDO (0x6040 acts as by PDO, CiA 402) for drives whose RPDOs did not
        take it, each confirmed by an SDO read of 0x6041; a drive that does not answer at
        once is left to NMT stop.  Returns the confirmed ones with their statusword."""
        done = {}
        with self._sdo_exchange():
            for i in indices:
                sdo = self.sdo[i]
                try:
                    statusword = sdo.read(OD_STATUSWORD, 0, attempts=1)
                    for _ in range(3):      # QUICK STOP ACTIVE -> 0x00; OPERATION ENABLED -> 0x06
                        if power_state(statusword) in DISABLED_STATES:
                            done[i] = statusword
                            break
                        sdo.write(OD_CONTROLWORD, 0, _disable_word(power_state(statusword)))
                        statusword = sdo.read(OD_STATUSWORD, 0)
                except (SdoRefused, SdoNoAnswer) as exc:
                    logger.error("%s: disable by SDO failed: %s", self._node_label(i), exc)
        return done

    def _escalate(self, unconfirmed: Sequence[int], tick: int) -> dict[int, str]:
        """NMT stop to each drive whose disable stayed unconfirmed: CiA 402 applies its 0x6007
        abort connection reaction (here quick stop), which needs no PDO; a refused frame is
        tried again in the next slots."""
        out = {}
        limit_s = self.cfg.drives.state_timeout_s
        for i in unconfirmed:
            problem = None
            for _ in range(NMT_STOP_ATTEMPTS):
                try:
                    self._send_nmt(NMT_STOP, self.scales[i].node_id)
                    problem = None
                    break
                except can.CanError as exc:
                    problem = str(exc)
                    self._sync_slot()
            if self.peer is not None:
                self.peer.service(tick)          # stepped: the drive acts on it now
            out[i] = (f"no disabled state within drives.state_timeout_s = {limit_s:g} s, none "
                      "by SDO either; "
                      + ("NMT stop sent (the drive's 0x6007 reaction applies)" if problem is None
                         else f"NMT stop could not be sent either: {problem}"))
            logger.error("%s: %s", self._node_label(i), out[i])
        return out

    def _send_nmt(self, command: int, node_id: int) -> None:
        self.bus.send(can.Message(arbitration_id=COB_NMT, data=bytes([command, node_id]),
                                  is_extended_id=False))
        self.counters["frames_sent"] += 1

    def close(self) -> None:
        """Disable (confirmed) if still enabled, NMT stop to every drive, then release the bus.
        Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self.keeper.stop()
            if self._configured and self._controlword in (CW_ENABLE_OPERATION, CW_QUICK_STOP):
                self.stop_report = self._disable_confirmed(self.sync_tick + 1)
            if self._configured:
                self._stop_nodes()
        finally:
            if self._own_bus:
                self.bus.shutdown()

    def _stop_nodes(self) -> None:
        """NMT stop to every drive: no more PDO, and no EMCY, once the master's heartbeat ends
        (CiA 301: EMCY is not sent in STOPPED); a disabled drive stays disabled under its
        0x6007 reaction.  The next start sends NMT enter PRE-OPERATIONAL first."""
        for s in self.scales:
            try:
                self._send_nmt(NMT_STOP, s.node_id)
            except can.CanError as exc:
                logger.error("node %d: NMT stop could not be sent at close: %s", s.node_id, exc)
        if self.peer is not None:
            self.peer.service(self.sync_tick)    # stepped: the drives act on it now


# --------------------------------------------------------------------------- the master
class CiA402Drives(_BringUp, _Stops, Drives):
    """Four CiA 402 drives in CSP on one CAN bus (see the module docstring)."""

    def __init__(self, cfg, bus: can.BusABC, *, peer: SteppedPeer | None = None,
                 own_bus: bool = False, eds_path: Path | None = None):
        self.cfg = cfg
        self.bus = bus
        self.peer = peer
        self._own_bus = own_bus
        d = cfg.drives
        self.t_s = cfg.timing.setpoint_period_s
        self.scales = axis_scales(cfg)
        self.n_feedback = config_feedback_divisor(cfg)
        self.velocity_feedforward = d.velocity_feedforward
        self.velocity_feedback = d.velocity_feedback
        self.state_timeout_syncs = max(1, math.ceil(d.state_timeout_s / self.t_s - 1e-9))
        self.monitor = DriveMonitor(self.scales, d.following_error_window, self.t_s,
                                    self.n_feedback, d.heartbeat_producer_s,
                                    demand_latency_syncs=d.demand_latency_syncs,
                                    stale_periods=d.feedback_stale_periods)
        self.counters = dict.fromkeys(_COUNTERS, 0)
        self.unexpected_by_id: dict[int, int] = {}
        self.network = canopen.Network(bus)
        self._booted = [threading.Event() for _ in self.scales]
        # Each axis's own EDS (``drives.axes[i].eds``) unless one is given for all.
        self.nodes = [self._add_node(i, eds_path or Path(ax.eds)) for i, ax in enumerate(d.axes)]
        self.sdo = [NodeSdo(node, d.sdo_timeout_s, d.sdo_retries, self.counters)
                    for node in self.nodes]
        self._build_frames()
        self._dispatch = self._dispatch_table()
        self.realtime = peer is None   # no stepped peer: the master paces its own SYNCs
        self.grid = SyncGrid(self.t_s)
        self.keeper = SyncKeeper(self)
        self._keeper_errors: list[str] = []
        self._controlword = CW_DISABLE_VOLTAGE
        self._targets_counts = [0] * len(self.scales)
        self._velocity_counts = [0] * len(self.scales)
        self._feedback_counts: list[int | None] = [None] * len(self.scales)
        self._feedback_seen = [0] * len(self.scales)
        self._quick_stop_tick: int | None = None
        self._quick_stop_seen: list[int | None] = [None] * len(self.scales)
        self.stop_report: StopReport | None = None   # how the last disable ended
        self.configure_counts: list[ConfigureCount] = []   # per drive, of the last configure()
        self._now = 0               # latest tick the loop gave us
        self.sync_tick = 0          # tick of the latest SYNC sent
        self._beating = False       # the master's heartbeat has started (the drives consume it)
        self._last_cycle_sent = True  # False while the bus refuses frames (no SDO is tried then)
        self._configured = False
        self._closed = False

    def _add_node(self, i: int, eds_path: Path) -> canopen.RemoteNode:
        """The canopen node of axis ``i``: SDO client, heartbeat and EMCY decoding."""
        node_id = self.scales[i].node_id
        node = canopen.RemoteNode(node_id, canopen.import_od(str(eds_path), node_id))
        self.network.add_node(node)
        node.nmt.add_heartbeat_callback(lambda state: self._on_heartbeat_state(i, state))
        node.emcy.add_callback(lambda entry: self._on_emcy_entry(i, entry))
        return node

    def _build_frames(self) -> None:
        """The cyclic frames, built once and packed in place every cycle; the master's own
        heartbeat (which the drives consume, 0x1016) every m-th cycle."""
        def frame(at) -> can.Message:
            return can.Message(arbitration_id=at.cob_id, data=bytearray(at.frame_bytes),
                               is_extended_id=False)

        self.layouts: list[CyclicLayout] = [cyclic_layout(pdo_setups(self.cfg, s.node_id))
                                            for s in self.scales]
        self._rpdo1 = [frame(lay.controlword) for lay in self.layouts]
        self._rpdo1_offsets = [(lay.controlword.offset, lay.target_position.offset)
                               for lay in self.layouts]
        self._rpdo2 = ([frame(lay.velocity_offset) for lay in self.layouts]
                       if self.velocity_feedforward else [])
        self._rpdo2_offsets = [lay.velocity_offset.offset for lay in self.layouts
                               if lay.velocity_offset is not None]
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
        for i, (s, lay) in enumerate(zip(self.scales, self.layouts, strict=True)):
            table[lay.statusword.cob_id] = (self._on_tpdo1, i)
            if self.velocity_feedback and lay.velocity_actual is not None:
                table[lay.velocity_actual.cob_id] = (self._on_tpdo2, i)
            for other in lay.other_tpdos:       # mapped for the bus log; the master reads none
                table[other.cob_id] = (self._on_other_tpdo, i)
            table[COB_HEARTBEAT + s.node_id] = (self._on_canopen_frame, i)
            table[COB_EMCY + s.node_id] = (self._on_canopen_frame, i)
        return table

    @classmethod
    def from_config(cls, cfg, *, bus_log: Path | None = None) -> "CiA402Drives":
        """Open the bus of ``cfg.bus`` (any python-can interface, every key of the section
        passed on) and own it; each axis's node from its own EDS.  With ``bus_log`` every
        frame sent and received is written there (candump -L format) by a writer thread
        (:class:`.buslog.BusLog`), off the loop's thread.  A bus that cannot be opened
        raises :class:`DriveError` with one line naming the interface and what to check."""
        try:
            bus = open_bus(cfg.bus)
        except BusOpenError as exc:
            raise DriveError(str(exc)) from None
        if bus_log is not None:
            from .buslog import BusLog, LoggingBus, log_channel

            bus = LoggingBus(bus, BusLog(bus_log, log_channel(cfg.bus.channel)))
        try:
            return cls(cfg, bus, own_bus=True)
        except BaseException:
            bus.shutdown()
            raise

    def _node_label(self, i: int) -> str:
        s = self.scales[i]
        return f"node {s.node_id} ({s.axis})"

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
        if self.keeper.running:
            self._take_over_from_keeper(tick)
        self._targets_counts = targets
        if self.velocity_feedforward:
            self._velocity_counts = velocities
        self._now = tick
        if self._send_cycle(tick, [self._controlword] * n):
            self.monitor.on_target(tick, q)
            self.counters["setpoints_sent"] += 1
        if self.realtime:
            self.grid.sent_at(time.monotonic_ns())

    def _take_over_from_keeper(self, tick: int) -> None:
        self.keeper.stop()
        if self._keeper_errors:
            self.monitor.event(DriveEventKind.SEND_ERROR, None, tick,
                               f"{len(self._keeper_errors)} cycle(s) kept by the master while "
                               f"nobody wrote could not be sent: {self._keeper_errors[-1]}")
            self._keeper_errors.clear()

    def _sync_slot(self) -> int | None:
        """Before the master sends a cycle of its own: in real time, wait for the next slot
        of the SYNC grid (returned; None stepped); then take in what the drives answered."""
        slot = self.grid.wait() if self.realtime else None
        self._process()
        return slot

    def _give_back(self, slot: int | None) -> None:
        """A slot taken by :meth:`_sync_slot` in which the master sent nothing after all: the
        next sender (the keeper, the loop, the next sequence) goes in it, late, so the grid
        has no hole."""
        if slot is not None:
            self.grid.next_ns = slot

    def _send_cycle(self, tick: int, controlwords: Sequence[int]) -> bool:
        """The master heartbeat when due, RPDO1 (+RPDO2) per drive, then SYNC; no SYNC if any
        frame fails.  True if all went.  Stepped: the peer answers the SYNC at once."""
        try:
            self._send_frames(controlwords, tick)
        except can.CanError as exc:
            self.counters["send_errors"] += 1
            self._last_cycle_sent = False
            self.monitor.event(DriveEventKind.SEND_ERROR, None, tick,
                               f"CAN send failed, this cycle's SYNC not sent: {exc}")
            return False
        self._last_cycle_sent = True
        if self.peer is not None:
            self.peer.service(tick)
        return True

    def _send_frames(self, controlwords: Sequence[int], tick: int) -> None:
        """One cycle's frames; raises can.CanError at the first that fails."""
        if self._beat_due():
            self._send_heartbeat()
        for msg, (cw_at, target_at), cw, target in zip(self._rpdo1, self._rpdo1_offsets, controlwords,
                                                        self._targets_counts, strict=True):
            _U16.pack_into(msg.data, cw_at, cw)
            _I32.pack_into(msg.data, target_at, target)
            self.bus.send(msg)
        if self.velocity_feedforward:
            for msg, v_at, v in zip(self._rpdo2, self._rpdo2_offsets, self._velocity_counts, strict=True):
                _I32.pack_into(msg.data, v_at, v)
                self.bus.send(msg)
        self.sync_tick = tick
        self.bus.send(self._sync)
        self.counters["frames_sent"] += len(self._rpdo1) * (2 if self.velocity_feedforward else 1) + 1
        self.counters["sync_sent"] += 1

    def keep_traffic(self, beats_only: bool) -> None:
        """One slot of the :class:`SyncKeeper` (its thread): the cycle holding the targets with
        the current controlword, or the heartbeat alone when due.  A refused frame is counted
        and reported when the caller takes over."""
        try:
            if not beats_only:
                self._send_frames([self._controlword] * len(self.scales), self.sync_tick)
            elif self._beat_due():
                self._send_heartbeat()
        except can.CanError as exc:
            self.counters["send_errors"] += 1
            self._keeper_errors.append(str(exc))

    def _beat_due(self) -> bool:
        """Count this cycle; True when it carries the master heartbeat (every m-th cycle; a
        beat that failed to send is due again in the next cycle)."""
        self._since_beat += 1
        return self._since_beat >= self.heartbeat_every

    def _send_heartbeat(self) -> None:
        """The master's heartbeat (NMT OPERATIONAL), now; raises can.CanError."""
        self.bus.send(self._heartbeat)
        self._beating = True
        self._since_beat = 0
        self.counters["heartbeats_sent"] += 1
        self.counters["frames_sent"] += 1

    def _send_sync_only(self, tick: int, beat: bool = True) -> None:
        try:
            if beat and self._beat_due():
                self._send_heartbeat()
            self.sync_tick = tick
            self.bus.send(self._sync)
        except can.CanError as exc:
            raise DriveError(f"enable: cannot send SYNC on the bus: {exc}") from None
        self.counters["frames_sent"] += 1
        self.counters["sync_sent"] += 1
        if self.peer is not None:
            self.peer.service(tick)

    def feedback(self, extra_age_ticks: int = 0) -> tuple[AxisFeedback, ...]:
        self._process()
        return self.monitor.feedback(self._now, extra_age_ticks)

    def receive(self) -> None:
        self._process()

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
        """The feedback TPDO (statusword and position actual; TPDO1 in the default layout)."""
        lay = self.layouts[i]
        if msg.dlc != lay.statusword.frame_bytes:
            self._unexpected(msg, f"feedback TPDO of {self._node_label(i)} with {msg.dlc} bytes, "
                                  f"expected {lay.statusword.frame_bytes}")
            return
        statusword = _U16.unpack_from(msg.data, lay.statusword.offset)[0]
        counts = _I32.unpack_from(msg.data, lay.position_actual.offset)[0]
        self.counters["tpdo_received"] += 1
        self._feedback_counts[i] = counts
        self._feedback_seen[i] += 1
        if self._quick_stop_tick is not None and self._quick_stop_seen[i] is None and (
                power_state(statusword) in QUICK_STOPPED_STATES):
            self._quick_stop_seen[i] = self.sync_tick
        self.monitor.on_feedback(i, self.sync_tick, statusword, self.scales[i].from_counts(counts))

    def _on_tpdo2(self, i: int, msg: can.Message) -> None:
        """The TPDO with velocity actual (TPDO2 in the default layout)."""
        at = self.layouts[i].velocity_actual
        if msg.dlc != at.frame_bytes:
            self._unexpected(msg, f"velocity TPDO of {self._node_label(i)} with {msg.dlc} bytes, "
                                  f"expected {at.frame_bytes}")
            return
        self.counters["tpdo_received"] += 1
        self.monitor.on_velocity(i, self.scales[i].velocity_from_counts(
            _I32.unpack_from(msg.data, at.offset)[0]))

    def _on_other_tpdo(self, i: int, msg: can.Message) -> None:
        """A TPDO whose objects the master does not read (mapped for the bus log): expected,
        so not an unexpected frame; nothing in it is used."""

    def _on_canopen_frame(self, i: int, msg: can.Message) -> None:
        # Heartbeat and EMCY are decoded by canopen (NmtMaster, EmcyConsumer) -> callbacks below.
        is_heartbeat = msg.arbitration_id == COB_HEARTBEAT + self.scales[i].node_id
        expected = _HEARTBEAT_BYTES if is_heartbeat else _EMCY_BYTES
        if msg.dlc != expected:
            self._unexpected(msg, f"{self._node_label(i)}: {msg.dlc} bytes, expected {expected}")
            return
        self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def _on_heartbeat_state(self, i: int, state: int) -> None:
        if state == NMT_BOOT_UP:
            self._booted[i].set()
        self.counters["heartbeats_received"] += 1
        self.monitor.on_heartbeat(i, self._now, state)

    def _on_emcy_entry(self, i: int, entry) -> None:
        self.counters["emcy_received"] += 1
        self.monitor.on_emcy(i, self._now, entry.code, entry.register, entry.get_desc())


def _enabled(statusword: int) -> bool:
    """OPERATION ENABLED and following the command value (statusword bit 12, CSP)."""
    return (power_state(statusword) is PowerState.OPERATION_ENABLED
            and bool(statusword & SW_FOLLOWS_COMMAND))


def _disable_word(state: PowerState | None) -> int:
    """The controlword that takes a drive in ``state`` to a disabled state."""
    if state in (PowerState.OPERATION_ENABLED, PowerState.SWITCHED_ON):
        return CW_SHUTDOWN
    return CW_DISABLE_VOLTAGE
