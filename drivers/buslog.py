"""The bus log of a run on real drives: every frame the master sends and receives, in can.log.

This module owns :class:`BusLog` (a writer thread that turns recorded frames into a
candump ``-L`` file, the format ``log2asc`` and ``canplayer`` read and python-can's
``can.LogReader`` reads), :class:`LoggingBus` (the master's bus, recording each frame
as it passes) and :func:`log_channel` (the short, stable channel name of the log).

The loop's thread only copies a frame into a tuple and appends it to a deque (what the
master pays per frame is in docs/performance.md); formatting and writing happen in the
writer thread, every :data:`FLUSH_PERIOD_S`, in batches of :data:`DRAIN_BATCH` frames
between which it lets the GIL go.  A failed write (a full disk) loses the
log, never the bus: it is counted in ``frames_lost`` and reported by the run.
It imports only python-can.
"""

from __future__ import annotations

import collections
import threading
import time
from pathlib import Path

import can

#: The writer thread drains the recorded frames this often,
FLUSH_PERIOD_S = 0.05
#: The writer thread's name, by which the run's real-time settings find it.
WRITER_THREAD_NAME = "can.log writer"
#: this many frames at a time.
DRAIN_BATCH = 32
#: The channel name of a simulated run's log.
SIM_CHANNEL = "sim0"
#: Linux network interface names are at most 15 characters (IFNAMSIZ - 1); canplayer needs one.
MAX_CHANNEL_CHARS = 15


def log_channel(channel) -> str:
    """The channel name written into can.log: the configured channel (``can0``, ``vcan0``)
    when it is a short interface-like name, else ``can0`` (a PCAN or serial channel name,
    a device path, or none)."""
    name = "" if channel is None else str(channel)
    if (0 < len(name) <= MAX_CHANNEL_CHARS and name.isascii()
            and all(c.isalnum() or c in "_-." for c in name)):
        return name
    return "can0"


class BusLog:
    """Frames recorded by any thread, written to ``path`` (candump -L) by a writer thread."""

    def __init__(self, path: Path, channel: str):
        self.path = Path(path)
        self.channel = channel
        self.frames = 0
        self.frames_lost = 0
        self.error: str | None = None      # the first write failure (e.g. disk full), or None
        self._pending: collections.deque = collections.deque()
        self._file = open(self.path, "w", encoding="ascii", buffering=1 << 16)  # noqa: SIM115
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=WRITER_THREAD_NAME, daemon=True)
        self._thread.start()

    def record(self, timestamp: float, msg: can.Message) -> None:
        """Keep one frame (its data copied: the master packs its frames in place)."""
        self._pending.append((timestamp, msg.arbitration_id, msg.is_extended_id,
                              msg.is_remote_frame, msg.is_error_frame, msg.dlc, bytes(msg.data)))

    def _run(self) -> None:
        while not self._stop.wait(FLUSH_PERIOD_S):
            self._drain()
        self._drain()

    def _drain(self) -> None:
        pending = self._pending
        while pending:
            lines = [self._line(*pending.popleft()) for _ in range(min(len(pending), DRAIN_BATCH))]
            self._write(lines)
            # Hand the GIL back between batches: the loop's thread, waking for its deadline,
            # waits at most one batch (~60 us), not the interpreter's 5 ms switch interval.
            time.sleep(0)

    def _write(self, lines: list[str]) -> None:
        if self.error is not None:
            self.frames_lost += len(lines)
            return
        try:
            self._file.write("".join(lines))
            self.frames += len(lines)
        except OSError as exc:
            self.error = f"writing {self.path}: {exc.strerror or exc}"
            self.frames_lost += len(lines)

    def _line(self, timestamp: float, can_id: int, extended: bool, remote: bool, error: bool,
              dlc: int, data: bytes) -> str:
        """One candump -L line, as python-can's CanutilsLogWriter writes it."""
        if error:
            ident = f"{can_id | 0x20000000:08X}"
        elif extended:
            ident = f"{can_id:08X}"
        else:
            ident = f"{can_id:03X}"
        body = "R" if remote else data.hex().upper()
        return f"({timestamp:.6f}) {self.channel} {ident}#{body}\n"

    def close(self) -> None:
        """Write what is left and close the file."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        try:
            self._file.close()
        except OSError as exc:
            self.error = self.error or f"closing {self.path}: {exc.strerror or exc}"


class LoggingBus(can.BusABC):
    """A bus that records into a :class:`BusLog` every frame sent on it and received from it;
    sent frames are stamped when ``send`` returns, received ones keep the interface's stamp."""

    def __init__(self, inner: can.BusABC, log: BusLog):
        self.inner = inner
        self.log = log
        self.channel_info = getattr(inner, "channel_info", "logged")
        super().__init__(channel=self.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)
        self.log.record(time.time(), msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # The inner bus applies its filters; one layer only on the loop's receive path.
        msg = self.inner.recv(timeout)
        if msg is not None:
            self.log.record(msg.timestamp, msg)
        return msg

    def _recv_internal(self, timeout: float | None):
        return self.inner.recv(timeout), True

    def set_filters(self, filters=None) -> None:
        self.inner.set_filters(filters)

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self.inner.shutdown()
        finally:
            self.log.close()
