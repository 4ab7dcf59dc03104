"""A bench for the drive simulator alone: the simulated drives on a python-can virtual channel,
stepped by hand, with a raw bus for the frames a master would send and a canopen SDO client.

Nothing of the master is used: a test says frame by frame what a master does, and reads what
the drives answer.  :meth:`SimBench.step` is one period of the drives' clock
(:meth:`DriveSimulator.service`); SDO transfers run while the simulator serves in the
background, as in the master's configuration phase.
"""

from __future__ import annotations

import struct
import time
import uuid
from typing import NamedTuple

import can
import canopen

from athena_hil.config import load_config
from athena_hil.drivers.constants import EDS_PATH
from athena_hil.drivers.simulator import DriveSimulator
from athena_hil.drivers.states import PowerState, power_state

CFG = load_config()                        # 100 Hz, nodes 1..4
Q0 = (50.0, -200.0, 0.9, 0.0)
NODES = [a.node_id for a in CFG.drives.axes]
# How long an SDO client waits for an answer.  The simulator answers from a thread of this
# process, which two CPU hogs can keep off a core for more than 0.3 s; a test that expects
# silence waits this out.
SDO_TIMEOUT_S = 2.0


class Frame(NamedTuple):
    cob: int
    data: bytes


class SimBench:
    """The simulator on its own virtual channel (see the module docstring)."""

    def __init__(self, *, personalities=(), faults=(), cfg=CFG, boot: bool = True):
        self.channel = f"sim-bench-{uuid.uuid4().hex[:12]}"
        self.sim_bus = can.Bus(interface="virtual", channel=self.channel)
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.client_bus = can.Bus(interface="virtual", channel=self.channel)
        self.net = canopen.Network(self.client_bus)
        self.notifier = can.Notifier(self.client_bus, self.net.listeners, timeout=0.01)
        self.sim = DriveSimulator(cfg, self.sim_bus, personalities=personalities, faults=faults,
                                  initial_q=Q0)
        self.tick = 0
        self._nodes: dict[int, canopen.RemoteNode] = {}
        if boot:
            self.sim.boot()

    def close(self) -> None:
        self.notifier.stop(1.0)
        for bus in (self.client_bus, self.bus, self.sim_bus):
            bus.shutdown()

    def drive(self, node_id: int):
        return self.sim.drives[NODES.index(node_id)]

    # ------------------------------------------------------------------ frames
    def send(self, cob: int, data: bytes = b"", remote: bool = False) -> None:
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False,
                                  is_remote_frame=remote))

    def received(self) -> list[Frame]:
        """Every frame the others sent since the last call (the SDO client's requests left out;
        a bus does not receive its own frames)."""
        out = []
        while (msg := self.bus.recv(0)) is not None:
            if not 0x600 <= msg.arbitration_id <= 0x67F:
                out.append(Frame(msg.arbitration_id, bytes(msg.data)))
        return out

    def step(self, *frames: tuple[int, bytes], sync: bool = False) -> list[Frame]:
        """Send ``frames`` (and a SYNC last when ``sync``), then one period of the drives'
        clock; returns what the others sent meanwhile (the drives' frames)."""
        for cob, data in frames:
            self.send(cob, data)
        if sync:
            self.send(0x080)
        self.tick += 1
        self.sim.service(self.tick)
        return self.received()

    def cycle(self, node_id: int, controlword: int, target: int | None = None) -> list[Frame]:
        """One cycle of a master: RPDO1 (controlword, target) to ``node_id``, then SYNC."""
        if target is None:
            target = self.drive(node_id).position_counts()
        return self.step((0x200 + node_id, struct.pack("<Hi", controlword, target)), sync=True)

    def nmt(self, command: int, node_id: int = 0) -> list[Frame]:
        return self.step((0x000, bytes([command, node_id])))

    # ------------------------------------------------------------------ SDO
    def node(self, node_id: int) -> canopen.RemoteNode:
        if node_id not in self._nodes:
            node = self.net.add_node(node_id, str(EDS_PATH))
            node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
            node.sdo.MAX_RETRIES = 1          # canopen counts the first attempt: no retry
            self._nodes[node_id] = node
        return self._nodes[node_id]

    def _var(self, node_id: int, index: int, subindex: int | None):
        obj = self.node(node_id).sdo[index]
        return obj if subindex is None else obj[subindex]

    def read(self, node_id: int, index: int, subindex: int | None = None) -> int:
        with self.sim.serve_in_background():
            return self._var(node_id, index, subindex).raw

    def write(self, node_id: int, index: int, subindex: int | None, value: int) -> None:
        with self.sim.serve_in_background():
            self._var(node_id, index, subindex).raw = value

    def abort_of(self, node_id: int, index: int, subindex: int | None = None,
                 value: int | None = None) -> int | None:
        """The abort code of a read (or a write of ``value``); None if it succeeded.  A read
        is a plain upload of (index, sub-index), whether or not the EDS has them."""
        try:
            with self.sim.serve_in_background():
                if value is None:
                    self.node(node_id).sdo.upload(index, subindex or 0)
                else:
                    self._var(node_id, index, subindex).raw = value
        except canopen.SdoAbortedError as exc:
            return exc.code
        return None

    def upload_raw(self, node_id: int, request: bytes, timeout_s: float = SDO_TIMEOUT_S) -> bytes | None:
        """One raw SDO request frame and its answer (None: no answer within ``timeout_s``)."""
        with self.sim.serve_in_background():
            self.received()
            self.send(0x600 + node_id, request)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                msg = self.bus.recv(0.01)
                if msg is not None and msg.arbitration_id == 0x580 + node_id:
                    return bytes(msg.data)
        return None

    # ------------------------------------------------------------------ bring-up
    def operational(self, node_id: int) -> None:
        """CSP and NMT start: the drive's default PDOs (RPDO1, TPDO1 every SYNC) run."""
        self.write(node_id, 0x6060, None, 8)
        self.nmt(0x01, node_id)

    def enable(self, node_id: int, max_cycles: int = 20) -> list[Frame]:
        """Shutdown, switch on, enable operation by RPDO1 until OPERATION ENABLED."""
        frames: list[Frame] = []
        for cw in (0x06, 0x07, 0x0F):
            frames += self.cycle(node_id, cw)
        for _ in range(max_cycles):
            if self.drive(node_id).state is PowerState.OPERATION_ENABLED:
                return frames
            frames += self.cycle(node_id, 0x0F)
        raise AssertionError(f"node {node_id} still {self.drive(node_id).state}")


def tpdo1(frames, node_id: int) -> list[tuple[PowerState | None, int]]:
    """(state, position actual) of each TPDO1 (statusword, position) of ``node_id``."""
    out = []
    for f in frames:
        if f.cob == 0x180 + node_id:
            sw, pos = struct.unpack("<Hi", f.data)
            out.append((power_state(sw), pos))
    return out


def emcy_codes(frames, node_id: int) -> list[int]:
    return [struct.unpack_from("<H", f.data)[0] for f in frames if f.cob == 0x080 + node_id]
