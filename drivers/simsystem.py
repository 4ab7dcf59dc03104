"""The simulated system: the CiA 402 master and the simulated drives on one virtual channel.

This module owns the wiring of a simulated run: :func:`start_simulated_system`
(a fresh virtual CAN channel, the simulator stepped by the master or in its own
receive thread, the master's fault-injecting adapter when a fault needs it),
:class:`SimulatorHandle` (which tears it all down) and the CAN log of the
channel (:class:`CanLogger`, :class:`LoggedBus`).  It is the one module that
imports both :mod:`.master` and :mod:`.simulator`.
"""

from __future__ import annotations

import contextlib
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import can
import canopen

from .buslog import SIM_CHANNEL
from .faults import FaultSpec, PersonalitySpec
from .master import CiA402Drives
from .simulator import MASTER_BUS_FAULTS, DriveSimulator, MasterBusFaults


class CanLogger:
    """Every frame on a virtual channel to a python-can log file (writer chosen by suffix:
    .log candump, .asc, .blf), written by the simulator's bus (:class:`LoggedBus`): the
    simulator receives every frame on the channel but its own and logs those it sends, so
    the log needs no receiver of its own.  (python-can's virtual bus deep-copies each frame
    for each receiver, ~9 us a copy, paid by the sender: a logging receiver made every
    master send twice as dear.)  ``channel`` is the name every frame carries in the log
    (``sim0``: short and the same every run, whatever the virtual channel is called)."""

    def __init__(self, channel: str, path: Path):
        self.path = Path(path)
        self.channel = channel
        self.writer = can.Logger(str(self.path))
        self.frames = 0
        self.frames_lost = 0
        self.error: str | None = None      # the first write failure (e.g. disk full), or None
        self._lock = threading.Lock()

    def write(self, msg: can.Message) -> None:
        """Log one frame (thread-safe)."""
        with self._lock:
            # A failed write (a full disk) loses the log, never the bus: counted and reported.
            if self.error is None:
                try:
                    msg.channel = self.channel
                    self.writer.on_message_received(msg)
                    self.frames += 1
                    return
                except OSError as exc:
                    self.error = f"writing {self.path}: {exc.strerror or exc}"
            self.frames_lost += 1

    def close(self) -> None:
        """Close the file (the simulator's bus has written everything by now)."""
        with self._lock:
            try:
                self.writer.stop()
            except OSError as exc:
                self.error = self.error or f"closing {self.path}: {exc.strerror or exc}"


class LoggedBus(can.BusABC):
    """The simulator's virtual bus, writing every frame it receives or sends to a :class:`CanLogger`."""

    def __init__(self, inner: can.BusABC, log: CanLogger):
        super().__init__(channel=getattr(inner, "channel_info", "virtual"))
        self.inner = inner
        self.log = log
        self.channel_info = getattr(inner, "channel_info", "virtual")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        # The virtual bus stamps only the receivers' copies (at the start of send): alike here.
        stamp = time.time()
        self.inner.send(msg, timeout)
        msg.timestamp = stamp
        msg.channel = self.log.channel
        self.log.write(msg)

    def _recv_internal(self, timeout: float | None):
        msg = self.inner.recv(timeout)
        if msg is not None:
            self.log.write(msg)
        return msg, False

    def drain(self) -> None:
        """Log the frames still queued (sent after the simulator stopped serving)."""
        while (msg := self.inner.recv(0)) is not None:
            self.log.write(msg)

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


@dataclass
class SimulatorHandle:
    """What :func:`start_simulated_system` started; :meth:`close` tears it all down."""
    simulator: DriveSimulator
    drives: CiA402Drives
    channel: str
    log: CanLogger | None
    stepped: bool
    _buses: list = field(default_factory=list)
    _closed: bool = False

    @property
    def log_path(self) -> Path | None:
        return self.log.path if self.log else None

    def open_bus(self) -> can.BusABC:
        """Another virtual bus on the same channel (e.g. to inject foreign frames)."""
        bus = can.Bus(interface="virtual", channel=self.channel)
        self._buses.append(bus)
        return bus

    @contextlib.contextmanager
    def sdo_client(self) -> Iterator[Callable[[int], canopen.RemoteNode]]:
        """A CANopen client of its own on the channel while the simulator serves SDO in the
        background (to read objects back independently of the master); yields
        ``node(node_id) -> canopen.RemoteNode`` with that drive's EDS (its axis's ``eds:``)."""
        net = canopen.Network(self.open_bus())
        notifier = can.Notifier(net.bus, net.listeners, timeout=0.01)
        try:
            with self.simulator.serve_in_background():
                yield lambda node_id: net.add_node(node_id, self._eds_of(node_id))
        finally:
            notifier.stop(1.0)

    def _eds_of(self, node_id: int) -> str:
        axes = self.simulator.cfg.drives.axes
        return next((a.eds for a in axes if a.node_id == node_id), axes[0].eds)

    def inject(self, spec: FaultSpec) -> None:
        self.simulator.inject(spec)

    def close(self) -> None:
        """Close the master (drives disabled), stop the simulator, flush the log."""
        if self._closed:
            return
        self._closed = True
        try:
            self.drives.close()
        finally:
            self.simulator.stop()
            if isinstance(self.simulator.bus, LoggedBus):
                self.simulator.bus.drain()
            for bus in self._buses + [self.drives.bus, self.simulator.bus]:
                bus.shutdown()
            if self.log is not None:
                self.log.close()

    def __enter__(self) -> "SimulatorHandle":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_simulated_system(cfg, initial_q: Sequence[float] | None = None,
                           faults: Iterable[FaultSpec] = (), log_path: Path | None = None,
                           stepped: bool = True, channel: str | None = None,
                           personalities: Iterable[PersonalitySpec] = ()
                           ) -> tuple[CiA402Drives, SimulatorHandle]:
    """The simulated drives and the CiA 402 master on one fresh virtual CAN channel.

    Returns ``(drives, handle)``: ``drives`` is the :class:`CiA402Drives` the loop uses
    (not yet configured); ``handle.close()`` tears everything down.  ``stepped=True``:
    the simulator answers each SYNC inside ``drives.write`` (deterministic, as fast as
    the CPU allows); ``stepped=False``: it runs in a receive thread (real time).
    ``log_path`` (.log/.asc/.blf) records every frame on the bus, SDO/NMT/heartbeat included.
    ``initial_q`` (axis units) is where the drives stand; default the middle of the joint limits.
    ``personalities`` (:func:`.faults.parse_personality`) make drives behave as some real ones
    do (a boot delay, no RTR, ...); without any the drives are the strict CiA 301/402 ones.
    Raises :class:`.faults.FaultSpecError` for a fault or personality the simulator cannot apply.
    """
    channel = channel or f"athena-sim-{uuid.uuid4().hex[:12]}"
    log = CanLogger(SIM_CHANNEL, log_path) if log_path is not None else None
    sim_bus = can.Bus(interface="virtual", channel=channel)
    if log is not None:
        sim_bus = LoggedBus(sim_bus, log)       # sees every frame but its own, logs those too
    master_bus = can.Bus(interface="virtual", channel=channel)
    faults = list(faults)
    adapter = None
    if any(f.kind in MASTER_BUS_FAULTS for f in faults):
        master_bus = adapter = MasterBusFaults(master_bus)
    try:
        sim = DriveSimulator(cfg, sim_bus, faults=faults, personalities=personalities,
                             initial_q=initial_q, master_bus=adapter)
        drives = CiA402Drives(cfg, master_bus, peer=sim if stepped else None)
    except BaseException:
        for bus in (master_bus, sim_bus):
            bus.shutdown()
        if log is not None:
            log.close()
        raise
    if not stepped:
        sim.tick_source = lambda: drives.sync_tick
    sim.boot()
    if not stepped:
        sim.start()
    return drives, SimulatorHandle(sim, drives, channel, log, stepped)
