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

from .constants import EDS_PATH, NMT_ENTER_PRE_OPERATIONAL
from .master import NodeSdo
from .units import AxisScale, axis_scales


def axis_eds(axis) -> Path:
    """The EDS of one configured axis (``drives.axes[i].eds``, else the shipped one)."""
    eds = getattr(axis, "eds", None)
    return Path(eds) if eds else EDS_PATH


class HeartbeatWatch:
    """The heartbeats of one node: the last NMT state and the period between the last two."""

    def __init__(self):
        self.state: int | None = None
        self.times_s: list[float] = []
        self._lock = threading.Lock()

    def beat(self, state: int) -> None:
        with self._lock:
            self.state = state
            self.times_s = [*self.times_s[-1:], time.monotonic()]

    @property
    def period_s(self) -> float | None:
        with self._lock:
            t = self.times_s
            return t[1] - t[0] if len(t) == 2 else None


class SdoSession:
    """The configured nodes of ``cfg`` over SDO on ``bus`` (see the module docstring); a
    context manager.  ``extra_node_ids`` adds nodes beyond the configured ones (``probe
    --scan``), read with the shipped EDS, one SDO attempt of ``extra_timeout_s`` each (default
    ``drives.sdo_timeout_s`` with its retries)."""

    def __init__(self, cfg, bus: can.BusABC, *, extra_node_ids: Sequence[int] = (),
                 extra_timeout_s: float | None = None):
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
                self._add(node_id, EDS_PATH, extra_timeout_s)
        self._notifier: can.Notifier | None = None

    def _add(self, node_id: int, eds: Path, timeout_s: float | None = None) -> None:
        d = self.cfg.drives
        node = canopen.RemoteNode(node_id, canopen.import_od(str(eds), node_id))
        self.network.add_node(node)
        watch = HeartbeatWatch()
        node.nmt.add_heartbeat_callback(watch.beat)
        self.nodes[node_id] = node
        self.sdo[node_id] = (NodeSdo(node, d.sdo_timeout_s, d.sdo_retries, self.counters)
                             if timeout_s is None else NodeSdo(node, timeout_s, 0, self.counters))
        self.heartbeats[node_id] = watch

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
