"""SDO access to the configured nodes, without the cyclic master: for ``probe`` and ``home``.

This module owns :class:`SdoSession`: a canopen network on a bus the caller opened, one
``canopen.RemoteNode`` per configured axis (from that axis's EDS) with its
:class:`.master.NodeSdo` (SDO transfers repeated when they get no answer), a notifier
thread that feeds the network, and what the network hears (heartbeats per node, EMCYs).
Nothing here sends a controlword: :mod:`.homing` does, :mod:`.probe` never does.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Sequence

import can
import canopen

from .constants import COB_HEARTBEAT, EDS_PATH, NMT_BOOT_UP, NMT_ENTER_PRE_OPERATIONAL
from .master import NodeSdo
from .units import AxisScale, axis_scales


def axis_eds(axis) -> Path:
    """The EDS of one configured axis (``drives.axes[i].eds``, else the shipped one)."""
    eds = getattr(axis, "eds", None)
    return Path(eds) if eds else EDS_PATH


class HeartbeatWatch:
    """The heartbeats of one node: the last NMT state, and the mean period between the first
    and the last heartbeat heard since the node's boot-up, in the frames' own timestamps (the
    bus's receive times, so a listener thread kept off a CPU does not stretch the period; a
    bus whose frames carry no timestamp is timed on arrival)."""

    def __init__(self):
        self.state: int | None = None
        self._first_s: float | None = None
        self._last_s = 0.0
        self._beats = 0
        self._lock = threading.Lock()

    def on_frame(self, can_id: int, data: bytes, timestamp_s: float) -> None:
        """A frame on the node's heartbeat COB-ID (a canopen network subscriber)."""
        if len(data) >= 1:
            self.beat(data[0] & 0x7F, timestamp_s or time.monotonic())

    def beat(self, state: int, at_s: float) -> None:
        with self._lock:
            self.state = state
            if state == NMT_BOOT_UP or self._first_s is None:
                self._first_s, self._beats = at_s, 0     # the period counts from here
            self._last_s = at_s
            self._beats += 1

    @property
    def period_s(self) -> float | None:
        with self._lock:
            if self._first_s is None or self._beats < 2:
                return None
            return (self._last_s - self._first_s) / (self._beats - 1)


class SdoSession:
    """The configured nodes of ``cfg`` over SDO on ``bus`` (see the module docstring); a
    context manager.  ``extra_node_ids`` adds nodes beyond the configured ones (``probe
    --scan``), read with the shipped EDS; every node's transfers take ``drives.sdo_timeout_s``
    with its retries."""

    def __init__(self, cfg, bus: can.BusABC, *, extra_node_ids: Sequence[int] = ()):
        self.cfg = cfg
        self.bus = bus
        d = cfg.drives
        self.scales: tuple[AxisScale, ...] = axis_scales(cfg)
        self.counters = {"sdo_no_answer": 0}
        self.network = canopen.Network(bus)
        self.nodes: dict[int, canopen.RemoteNode] = {}
        self.sdo: dict[int, NodeSdo] = {}
        self.heartbeats: dict[int, HeartbeatWatch] = {}
        for axis in d.axes:
            self._add(axis.node_id, axis_eds(axis))
        for node_id in extra_node_ids:
            if node_id not in self.nodes:
                self._add(node_id, EDS_PATH)
        self._notifier: can.Notifier | None = None

    def _add(self, node_id: int, eds: Path) -> None:
        d = self.cfg.drives
        node = canopen.RemoteNode(node_id, canopen.import_od(str(eds), node_id))
        self.network.add_node(node)
        watch = HeartbeatWatch()
        self.network.subscribe(COB_HEARTBEAT + node_id, watch.on_frame)
        self.nodes[node_id] = node
        self.sdo[node_id] = NodeSdo(node, d.sdo_timeout_s, d.sdo_retries, self.counters)
        self.heartbeats[node_id] = watch

    def search(self) -> None:
        """Ask every node id 1..127 at once for 0x1000 (one SDO upload request each, the way
        canopen's NodeScanner searches); the answers, and any other frame a node sends, show
        in :meth:`seen_node_ids`.  The session must be entered (its notifier running)."""
        self.network.scanner.reset()
        self.network.scanner.search()

    def seen_node_ids(self) -> set[int]:
        """The node ids that sent an SDO answer, heartbeat, TPDO or EMCY since :meth:`search`
        (or since the session was entered)."""
        return set(self.network.scanner.nodes)

    def __enter__(self) -> "SdoSession":
        self._notifier = can.Notifier(self.bus, self.network.listeners, timeout=0.01)
        self.network.notifier = self._notifier
        return self

    def __exit__(self, *exc) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None
            self.network.notifier = None

    def pre_operational(self, node_id: int) -> None:
        """NMT enter PRE-OPERATIONAL (a node left STOPPED answers no SDO)."""
        self.nodes[node_id].nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)

    def scale_of(self, node_id: int) -> AxisScale | None:
        return next((s for s in self.scales if s.node_id == node_id), None)
