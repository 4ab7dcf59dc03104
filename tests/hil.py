"""The two-process hardware-in-the-loop harness: ``athena-hil sim-drives`` in one process,
``athena-hil run`` on the hardware path (no ``--sim``) in another, on a real python-can
interface between them.

On a PC with SocketCAN the interface is ``socketcan`` on ``vcan0``.  Without kernel CAN
(CI) it is python-can-remote: its server (``python -m can_remote``, bound to 127.0.0.1 on
a port the kernel picks, backed by a python-can ``virtual`` channel) gives every client
its own virtual bus on that channel, and each process reaches it through python-can's
``remote`` interface (``ws://127.0.0.1:PORT/``).

:func:`hil_bench` starts it all and stops it all, even when the test fails; every wait
is bounded.  A :class:`FrameMonitor`, one more client on the same bus, records every frame
either side sends, so a test can check what the drives did after the master exited.

Use::

    with hil_bench(tmp_path, personalities=["boot_delay:2=2000"]) as bench:
        result = bench.run_master("--input", "scenario", "--scenario", "paper-table1")
        assert result.returncode == 0
        assert not bench.monitor.emcy(code=0x8130, after_s=result.ended_s)
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, NamedTuple, Sequence

import can
import yaml

from athena_hil import config as config_mod

REMOTE_HOST = "127.0.0.1"
SERVER_START_TIMEOUT_S = 20.0
SIM_BOOT_TIMEOUT_S = 20.0
RUN_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 5.0
#: A real-time run on a machine busy with other tests: the overrun stop is kept out of reach
#: (a test of the bus must not end in a stop of the loop's timing).
TOLERATED_OVERRUNS = 1_000_000
#: What both benches tolerate of the simulated drives' answers.  The simulated drives run in a
#: thread of the test's process (``sim_on_virtual``) or in another process behind a websocket
#: relay (``hil_bench``); either has left its answers out for 40-80 ms on a shared test host,
#: and the in-process one once on an idle one (eight SYNCs answered at once after 50 ms), with
#: every drive well.  The shipped config reads that as a dead drive: stale feedback after 3
#: feedback periods (30 ms at 100 Hz).  The benches allow 20 (200 ms).
BENCH_FEEDBACK_STALE_PERIODS = 20
#: A late answer is also taken for the wrong SYNC: the master takes a feedback as the answer
#: to the latest SYNC it sent (on a CAN wire it arrives well within the SYNC period), so a TPDO
#: one SYNC late reads as one SYNC period of lag at the tip: 0.1 mm at Table 1's 10 mm/s,
#: which with the drives' own lag has reached the shipped watchdog.tip_deviation_mm (0.15 mm).
#: The benches allow about three late SYNCs; 0.4 mm stays within limit_clearance_mm (0.5 mm),
#: as the config check asks.
BENCH_TIP_DEVIATION_MM = 0.4
#: The relay of the two-process bench has also stalled the heartbeats: the shipped config
#: loses a heartbeat after 1.5 x 0x1017 = 150 ms.  That bench uses a 200 ms heartbeat (lost
#: after 300 ms; the drives' consumer time 0x1016 is three beats, 0.6 s), so FEEDBACK_STALE
#: still comes before HEARTBEAT_LOST.  The in-process bench keeps the shipped 100 ms (the
#: probe's tests read it back).
BENCH_HEARTBEAT_PRODUCER_S = 0.2
BENCH_MASTER_HEARTBEAT_TIMEOUT_S = 3 * BENCH_HEARTBEAT_PRODUCER_S
_SERVER_URL = re.compile(r"Connect using channel 'ws://localhost:(\d+)/'")
#: SCHED_FIFO priority of the bus relay and of sim-drives where the user may set one: below the
#: loop's (loop.realtime.fifo_priority, 80), above everything else, so the two processes that
#: stand in for the CAN wire and the drives answer a SYNC within the feedback period even on a
#: machine busy with other work.  Without the permission they run with normal scheduling.
BENCH_FIFO_PRIORITY = 70
COB_EMCY, COB_HEARTBEAT = 0x080, 0x700


@dataclass(frozen=True, slots=True)
class CanEndpoint:
    """A python-can interface and channel, as ``bus:`` of robot.yaml and the -i/-c options name it."""
    interface: str
    channel: str
    bitrate: int = 1_000_000

    def open_bus(self) -> can.BusABC:
        return can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate)


class Frame(NamedTuple):
    """One frame the monitor received: when (time.monotonic of this process), id and data."""
    t_s: float
    arbitration_id: int
    data: bytes


def vcan0_missing() -> str | None:
    """Why SocketCAN vcan0 cannot be used here, or None when it can."""
    try:
        bus = can.Bus(interface="socketcan", channel="vcan0")
    except (OSError, can.CanError, ImportError, ValueError) as exc:
        return (f"SocketCAN vcan0 cannot be opened here ({exc}); the harness runs on "
                "python-can-remote instead (docs/drives.md has the vcan0 set-up)")
    bus.shutdown()
    return None


def _prefer_realtime(proc: subprocess.Popen) -> None:
    """SCHED_FIFO for ``proc`` (its threads started later inherit it), if permitted."""
    with contextlib.suppress(PermissionError, ProcessLookupError, AttributeError, OSError):
        os.sched_setscheduler(proc.pid, os.SCHED_FIFO, os.sched_param(BENCH_FIFO_PRIORITY))


def _stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> int:
    """Signal ``proc`` and wait for it (bounded); kill it if it does not end.  Its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(STOP_TIMEOUT_S)
    return proc.returncode


class RemoteCanServer:
    """``python -m can_remote`` on 127.0.0.1, port chosen by the kernel, backed by a virtual
    channel; :attr:`endpoint` is what the clients open."""

    def __init__(self, log_path: Path, channel: str = "athena-hil"):
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "can_remote", "--interface", "virtual", "--channel", channel,
             "--host", REMOTE_HOST, "--port", "0"],
            stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        _prefer_realtime(self.proc)             # before any client connects (a thread each)
        try:
            port = self._await_port()
        except BaseException:
            self.stop()
            raise
        self.endpoint = CanEndpoint("remote", f"ws://{REMOTE_HOST}:{port}/")

    def _await_port(self) -> int:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while time.monotonic() < deadline:
            found = _SERVER_URL.search(self.log_path.read_text(errors="replace"))
            if found:
                return int(found.group(1))
            if self.proc.poll() is not None:
                raise AssertionError(f"python -m can_remote ended (exit {self.proc.returncode}) "
                                     f"before listening; its log: {self.log_path}")
            time.sleep(0.05)
        raise AssertionError(f"python -m can_remote not listening within {SERVER_START_TIMEOUT_S:g} s; "
                             f"its log: {self.log_path}")

    def stop(self) -> None:
        _stop_process(self.proc)
        self._log.close()


class FrameMonitor:
    """Another client on the bus: records every frame in a thread until :meth:`stop`."""

    def __init__(self, endpoint: CanEndpoint):
        self.bus = endpoint.open_bus()
        self._frames: list[Frame] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="hil-frame-monitor", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None and not msg.is_error_frame:
                with self._lock:
                    self._frames.append(Frame(time.monotonic(), msg.arbitration_id, bytes(msg.data)))

    def frames(self, after_s: float = float("-inf")) -> list[Frame]:
        with self._lock:
            return [f for f in self._frames if f.t_s > after_s]

    def wait_for(self, predicate: Callable[[list[Frame]], bool], timeout_s: float) -> bool:
        """Poll until ``predicate(frames)`` holds; False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self.frames()):
                return True
            time.sleep(0.02)
        return predicate(self.frames())

    def boot_ups(self) -> set[int]:
        """The node ids whose boot-up message (0x700 + node, one byte 0x00) was seen."""
        return {f.arbitration_id - COB_HEARTBEAT for f in self.frames()
                if COB_HEARTBEAT < f.arbitration_id <= COB_HEARTBEAT + 127 and f.data == b"\x00"}

    def emcy(self, code: int | None = None, after_s: float = float("-inf"),
             nodes: Sequence[int] | None = None) -> list[Frame]:
        """EMCY frames (0x080 + node, 8 bytes) after ``after_s``, of ``code`` if given."""
        return [f for f in self.frames(after_s)
                if COB_EMCY < f.arbitration_id <= COB_EMCY + 127 and len(f.data) == 8
                and (nodes is None or f.arbitration_id - COB_EMCY in nodes)
                and (code is None or int.from_bytes(f.data[:2], "little") == code)]

    def write_log(self, path: Path) -> None:
        """Every frame so far as a candump log (for a failing test to show)."""
        with can.Logger(str(path)) as log:
            for f in self.frames():
                log.on_message_received(can.Message(timestamp=f.t_s, arbitration_id=f.arbitration_id,
                                                    data=f.data, is_extended_id=False))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(STOP_TIMEOUT_S)
        self.bus.shutdown()


class SimDrives:
    """``athena-hil sim-drives`` as its own process on ``endpoint``; stopped by SIGTERM."""

    def __init__(self, endpoint: CanEndpoint, config_path: Path, log_path: Path,
                 args: Sequence[str] = ()):
        self.log_path = log_path
        self._log = open(log_path, "wb")
        cmd = [sys.executable, "-m", "athena_hil.cli.main", "sim-drives", "--config", str(config_path),
               "-i", endpoint.interface, "-c", endpoint.channel, "-b", str(endpoint.bitrate), *args]
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL)
        _prefer_realtime(self.proc)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> int:
        """SIGTERM (sim-drives ends cleanly on it), then the kill after a bounded wait."""
        code = _stop_process(self.proc)
        self._log.close()
        return code


@dataclass(frozen=True, slots=True)
class MasterRun:
    """One ``athena-hil run`` on the hardware path: exit code, output, run directory."""
    returncode: int
    stdout: str
    stderr: str
    out: Path
    started_s: float            # time.monotonic when it was started, and when it had ended
    ended_s: float

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())


def write_hil_config(path: Path, endpoint: CanEndpoint, edit: Callable[[dict], None] | None = None) -> Path:
    """A copy of the shipped robot.yaml whose ``bus:`` names ``endpoint``, with the overrun stop
    out of reach (:data:`TOLERATED_OVERRUNS`) and the benches' limits for late answers
    (:data:`BENCH_FEEDBACK_STALE_PERIODS`, :data:`BENCH_TIP_DEVIATION_MM`), changed further by
    ``edit(data)``."""
    data = yaml.safe_load(config_mod.DEFAULT_CONFIG_PATH.read_text())
    data["bus"] = {"interface": endpoint.interface, "channel": endpoint.channel,
                   "bitrate": endpoint.bitrate}
    data["watchdog"]["max_consecutive_overruns"] = TOLERATED_OVERRUNS
    data["drives"]["feedback_stale_periods"] = BENCH_FEEDBACK_STALE_PERIODS
    data["watchdog"]["tip_deviation_mm"] = BENCH_TIP_DEVIATION_MM
    if edit is not None:
        edit(data)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def tolerate_relay_stalls(data: dict) -> None:
    """The two-process bench's heartbeat for its relay's stalls (see
    :data:`BENCH_HEARTBEAT_PRODUCER_S`), in a robot.yaml's ``data``."""
    drives = data["drives"]
    drives["heartbeat_producer_s"] = BENCH_HEARTBEAT_PRODUCER_S
    drives["master_heartbeat_timeout_s"] = BENCH_MASTER_HEARTBEAT_TIMEOUT_S


def initial_q_of_tip(config_path: Path, tip_mm: Sequence[float]) -> tuple[float, float, float, float]:
    """Where the drives must stand for the tip ``tip_mm`` (IK of the config; q4 = 0)."""
    from athena_hil.core.kinematics import Kinematics

    cfg = config_mod.load_config(config_path)
    q = Kinematics.from_config(cfg).ik(tip_mm)
    return (*(float(v) for v in q), 0.0)


class HilBench:
    """What :func:`hil_bench` started: the bus, the monitor, the simulated drives and the
    config the master runs with."""

    def __init__(self, tmp_path: Path, endpoint: CanEndpoint, config_path: Path,
                 monitor: FrameMonitor, sim: SimDrives):
        self.tmp_path = tmp_path
        self.endpoint = endpoint
        self.config_path = config_path
        self.monitor = monitor
        self.sim = sim
        self._runs = 0

    def run_master(self, *args: str, timeout_s: float = RUN_TIMEOUT_S) -> MasterRun:
        """``athena-hil run --config <the HIL config> --out <new dir> ARGS...`` in its own
        process (no --sim: the hardware path); killed after ``timeout_s``."""
        self._runs += 1
        out = self.tmp_path / f"run{self._runs}"
        cmd = [sys.executable, "-m", "athena_hil.cli.main", "run", "--config", str(self.config_path),
               "--out", str(out), *args]
        started = time.monotonic()
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                                  stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f"athena-hil run did not end within {timeout_s:g} s; stderr: "
                                 f"{exc.stderr!r}; sim-drives log: {self.sim.log()}") from None
        return MasterRun(done.returncode, done.stdout, done.stderr, out, started, time.monotonic())

    def diagnostics(self) -> str:
        """The sim-drives log and where the bus log is, for an assertion message."""
        log = self.tmp_path / "bus.log"
        self.monitor.write_log(log)
        return f"sim-drives log:\n{self.sim.log()}\nbus frames: {log}"


@contextlib.contextmanager
def hil_bench(tmp_path: Path, *, sim_args: Sequence[str] = (), wait_for_boot: bool = True,
              edit_config: Callable[[dict], None] | None = None,
              initial_tip_mm: Sequence[float] | None = None,
              vcan0: bool = False) -> Iterator[HilBench]:
    """Start the bus (python-can-remote server, or vcan0 with ``vcan0=True``), a frame monitor,
    and ``athena-hil sim-drives SIM_ARGS`` standing at ``initial_tip_mm`` (default the config's
    X0) -- then yield the :class:`HilBench`.  The config is :func:`write_hil_config`'s on that
    bus, with the relay's heartbeat (:func:`tolerate_relay_stalls`), then ``edit_config``.
    ``wait_for_boot``: wait (bounded) for every node's boot-up message before yielding.
    Everything is stopped on the way out."""
    with contextlib.ExitStack() as stack:
        if vcan0:
            endpoint = CanEndpoint("socketcan", "vcan0")
        else:
            server = RemoteCanServer(tmp_path / "can_remote.log")
            stack.callback(server.stop)
            endpoint = server.endpoint

        def edit(data: dict) -> None:
            tolerate_relay_stalls(data)
            if edit_config is not None:
                edit_config(data)
        config_path = write_hil_config(tmp_path / "robot.yaml", endpoint, edit)
        cfg = config_mod.load_config(config_path)
        tip = cfg.initial_tip_mm if initial_tip_mm is None else initial_tip_mm
        q0 = initial_q_of_tip(config_path, tip)
        monitor = FrameMonitor(endpoint)
        stack.callback(monitor.stop)
        sim = SimDrives(endpoint, config_path, tmp_path / "sim-drives.log",
                        ["--initial-q", *(repr(q) for q in q0), *sim_args])
        stack.callback(sim.stop)
        bench = HilBench(tmp_path, endpoint, config_path, monitor, sim)
        if wait_for_boot:
            nodes = {a.node_id for a in cfg.drives.axes}
            if not monitor.wait_for(lambda _: nodes <= monitor.boot_ups() or not sim.alive(),
                                    SIM_BOOT_TIMEOUT_S) or not sim.alive():
                raise AssertionError(f"no boot-up of nodes {sorted(nodes - monitor.boot_ups())} "
                                     f"within {SIM_BOOT_TIMEOUT_S:g} s; {bench.diagnostics()}")
        yield bench
