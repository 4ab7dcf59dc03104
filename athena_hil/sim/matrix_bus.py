"""What a run's can.log says the drives were told and what they answered.

The fault matrix judges a run from the bus, not from what the master believes it sent:
:func:`read_bus` reads ``can.log`` once into a :class:`BusLog` (per node: every RPDO1
with its controlword and target, every TPDO1 with its statusword and position, each
indexed by the SYNC it belongs to; the controlwords written by SDO and the statuswords
read by SDO; NMT commands), and the functions below answer the matrix's questions:

- :func:`disable_reports`: did a disable controlword reach every node, and did a
  statusword the drive sent after it confirm a disabled power stage, with no enable after?
- :func:`targets_after_quick_stop`: does every RPDO1 from a node's quick stop on carry the
  target that node got last before it?
- :func:`measured_tips`: the tip of the drives' measured positions, SYNC by SYNC.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import can

from athena_hil.drivers.states import (
    CW_BIT_ENABLE_VOLTAGE,
    CW_BIT_QUICK_STOP,
    CW_BIT_SWITCH_ON,
    CW_QUICK_STOP,
    PowerState,
    power_state,
)

COB_NMT = 0x000
COB_SYNC = 0x080
COB_TPDO1 = 0x180
COB_RPDO1 = 0x200
COB_SDO_RX = 0x600          # master -> drive
COB_SDO_TX = 0x580          # drive -> master
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
NMT_STOP = 0x02
#: A drive in one of these states has its power stage off.
DISABLED_STATES = frozenset({PowerState.SWITCH_ON_DISABLED, PowerState.READY_TO_SWITCH_ON,
                             PowerState.NOT_READY_TO_SWITCH_ON, PowerState.FAULT})


def is_disable_controlword(cw: int) -> bool:
    """CiA 402 disable voltage (bit 1 = 0) or shutdown (bits 0..2 = 110): the power stage off."""
    if not cw & CW_BIT_ENABLE_VOLTAGE:
        return True
    return (cw & (CW_BIT_SWITCH_ON | CW_BIT_ENABLE_VOLTAGE | CW_BIT_QUICK_STOP)) == 0x06


def is_enable_controlword(cw: int) -> bool:
    """Switch on or enable operation (bits 0..2 = 111): a command that powers the stage."""
    return (cw & (CW_BIT_SWITCH_ON | CW_BIT_ENABLE_VOLTAGE | CW_BIT_QUICK_STOP)) == 0x07


@dataclass(frozen=True, slots=True)
class Command:
    """A controlword to one node: by RPDO1 (with its target) or by SDO (target None)."""
    index: int                  # position of the frame in can.log
    sync: int                   # SYNCs before it in can.log = the index of the SYNC it acts at
    controlword: int
    target_counts: int | None


@dataclass(frozen=True, slots=True)
class Answer:
    """A statusword from one node: a TPDO1 (with its position) or an SDO read of 0x6041."""
    index: int
    sync: int                   # the SYNC it answers (SYNCs before it in can.log, minus one)
    statusword: int
    position_counts: int | None


@dataclass
class NodeBus:
    node_id: int
    commands: list[Command] = field(default_factory=list)
    answers: list[Answer] = field(default_factory=list)
    nmt_stop_index: int | None = None

    def rpdo1(self) -> list[Command]:
        return [c for c in self.commands if c.target_counts is not None]

    def positions(self) -> dict[int, int]:
        """SYNC -> position (counts) of the TPDO1 that answered it."""
        return {a.sync: a.position_counts for a in self.answers if a.position_counts is not None}


@dataclass
class BusLog:
    nodes: dict[int, NodeBus]
    sync_count: int
    error_frames: int


def read_bus(log_path: Path, node_ids) -> BusLog:
    """Read ``log_path`` (python-can's can.log) for the axis nodes ``node_ids``."""
    nodes = {n: NodeBus(n) for n in node_ids}
    syncs = errors = 0
    for i, m in enumerate(can.LogReader(str(log_path))):
        if m.is_error_frame:
            errors += 1
            continue
        cob, data = m.arbitration_id, bytes(m.data)
        if cob == COB_SYNC:
            syncs += 1
            continue
        if cob == COB_NMT and len(data) == 2:
            for n, node in nodes.items():
                if data[0] == NMT_STOP and data[1] in (0, n) and node.nmt_stop_index is None:
                    node.nmt_stop_index = i
            continue
        base, n = cob & 0x780, cob & 0x7F
        node = nodes.get(n)
        if node is None:
            continue
        if base == COB_RPDO1 and len(data) == 6:
            cw, target = struct.unpack_from("<Hi", data)
            node.commands.append(Command(i, syncs, cw, target))
        elif base == COB_TPDO1 and len(data) == 6:
            sw, pos = struct.unpack_from("<Hi", data)
            node.answers.append(Answer(i, syncs - 1, sw, pos))
        elif base == COB_SDO_RX and len(data) == 8 and data[0] & 0xE0 == 0x20 and _od(data) == OD_CONTROLWORD:
            node.commands.append(Command(i, syncs, struct.unpack_from("<H", data, 4)[0], None))
        elif base == COB_SDO_TX and len(data) == 8 and data[0] & 0xE0 == 0x40 and _od(data) == OD_STATUSWORD:
            node.answers.append(Answer(i, syncs - 1, struct.unpack_from("<H", data, 4)[0], None))
    return BusLog(nodes, syncs, errors)


def _od(data: bytes) -> int:
    return struct.unpack_from("<H", data, 1)[0] if data[3] == 0 else -1


# --------------------------------------------------------------------------- the disable
@dataclass(frozen=True, slots=True)
class NodeDisable:
    """How one node's run ended on the bus."""
    node_id: int
    ever_enabled: bool           # an enable controlword reached the bus
    disable_sent: bool           # a disable controlword after the last enable one
    confirmed: bool              # a statusword after that disable shows the power stage off
    last_state: str              # the state of the node's last statusword on the bus, or "-"
    nmt_stopped: bool            # an NMT stop to the node came after its disable

    @property
    def ok(self) -> bool:
        return not self.ever_enabled or (self.disable_sent and self.confirmed)

    def describe(self) -> str:
        if not self.ever_enabled:
            return f"node {self.node_id}: never enabled"
        if not self.disable_sent:
            return f"node {self.node_id}: no disable controlword after its last enable (last state {self.last_state})"
        if not self.confirmed:
            return f"node {self.node_id}: disable sent, no statusword confirms it (last state {self.last_state})"
        return f"node {self.node_id}: disabled, confirmed ({self.last_state})"


def disable_reports(bus: BusLog) -> list[NodeDisable]:
    """Per node: the last enable command, a disable after it, a statusword after that
    disable showing a disabled state, and no enable command after the confirmation."""
    out = []
    for n, node in bus.nodes.items():
        enables = [c for c in node.commands if is_enable_controlword(c.controlword)]
        last_state = "-"
        if node.answers:
            st = power_state(node.answers[-1].statusword)
            last_state = f"{st.value if st else 'unknown'} (statusword 0x{node.answers[-1].statusword:04X})"
        if not enables:
            out.append(NodeDisable(n, False, False, False, last_state, node.nmt_stop_index is not None))
            continue
        last_enable = enables[-1].index
        disable = next((c for c in node.commands if c.index > last_enable
                        and is_disable_controlword(c.controlword)), None)
        confirmed = disable is not None and any(
            a.index > disable.index and power_state(a.statusword) in DISABLED_STATES for a in node.answers)
        nmt = node.nmt_stop_index is not None and disable is not None and node.nmt_stop_index > disable.index
        out.append(NodeDisable(n, True, disable is not None, confirmed, last_state, nmt))
    return out


# --------------------------------------------------------------------------- held targets
@dataclass(frozen=True, slots=True)
class TargetOnBus:
    """An RPDO1 target of one node, at the SYNC it acts at."""
    node_id: int
    sync: int
    target_counts: int


@dataclass(frozen=True, slots=True)
class HeldTargets:
    """The RPDO1 targets of one node from its quick stop on."""
    node_id: int
    quick_stop_sync: int | None      # index of the SYNC after the node's first quick-stop RPDO1; None: none
    before_counts: int | None        # the target of the node's last RPDO1 before its quick stop
    changed: tuple[TargetOnBus, ...]  # every RPDO1 from the quick stop on whose target differs


def targets_after_quick_stop(bus: BusLog, from_index: int = 0) -> list[HeldTargets]:
    """Per node: its first RPDO1 with controlword 0x02 at or after frame ``from_index``,
    the target of its RPDO1 before it, and every RPDO1 from the quick stop on whose target
    differs from that one (the quick-stop frame itself included)."""
    out = []
    for n, node in bus.nodes.items():
        rpdo = node.rpdo1()
        k = next((i for i, c in enumerate(rpdo) if c.controlword == CW_QUICK_STOP and c.index >= from_index),
                 None)
        if k is None:
            out.append(HeldTargets(n, None, None, ()))
            continue
        before = rpdo[k - 1].target_counts if k > 0 else rpdo[k].target_counts
        changed = tuple(TargetOnBus(n, c.sync, c.target_counts) for c in rpdo[k:] if c.target_counts != before)
        out.append(HeldTargets(n, rpdo[k].sync, before, changed))
    return out


def last_target_change(bus: BusLog) -> TargetOnBus | None:
    """The last RPDO1 on the bus whose target differs from that node's previous one: after it
    the setpoints on the bus stand still."""
    last: Command | None = None
    last_node = 0
    for n, node in bus.nodes.items():
        rpdo = node.rpdo1()
        for a, b in zip(rpdo, rpdo[1:], strict=False):   # pairwise
            if a.target_counts != b.target_counts and (last is None or b.index > last.index):
                last, last_node = b, n
    return None if last is None else TargetOnBus(last_node, last.sync, last.target_counts)
