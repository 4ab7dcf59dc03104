#!/usr/bin/env python3
"""What the bus log (can.log on real drives) costs the loop per cycle.

    python3 tools/bench_buslog.py [--cycles 20000] [--period-us 1000] [--config config/robot.yaml]

What runs: the master's bus wrapper (:class:`athena_hil.drivers.buslog.LoggingBus`)
around a bus whose ``send`` does nothing and whose ``recv`` hands back a ready frame,
so only the logging is timed, not any bus I/O.  One cycle is the shipped configuration's
traffic: the RPDOs and the SYNC sent, the feedback TPDOs received (every n-th SYNC), the
heartbeats of the drives and of the master at their periods.  The same cycle runs once
on the bare bus and once on the wrapped one, one cycle per ``--period-us`` with a sleep
in between as in the loop (``time.perf_counter_ns``, each cycle timed on its own; median
and p99, the p99 including the waits for the GIL while the writer thread holds it); the
difference is what the loop's thread pays.  The
writer thread's CPU time per frame (formatting and writing, on another core when there
is one) is timed by draining the recorded frames into a file.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import can

from athena_hil import config as config_mod
from athena_hil.drivers.busload import config_feedback_divisor, master_heartbeat_every
from athena_hil.drivers.buslog import BusLog, LoggingBus


class NullBus(can.BusABC):
    """send does nothing; recv returns the next of the prepared frames (None when spent)."""

    def __init__(self):
        super().__init__(channel="null")
        self.channel_info = "null"
        self.queue: list[can.Message] = []

    def send(self, msg, timeout=None):
        pass

    def shutdown(self):
        super().shutdown()

    def recv(self, timeout=None):
        return self.queue.pop() if self.queue else None

    def _recv_internal(self, timeout):
        return self.recv(timeout), True


def _cycle_plan(cfg) -> tuple[list[can.Message], list[list[can.Message]]]:
    """The frames sent per cycle and, per cycle of one heartbeat period, those received."""
    axes = cfg.drives.axes
    t_s = cfg.timing.setpoint_period_s
    sent = [can.Message(arbitration_id=0x200 + a.node_id, data=bytearray(6), is_extended_id=False)
            for a in axes] + [can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)]
    n = config_feedback_divisor(cfg)
    beat = max(1, round(cfg.drives.heartbeat_producer_s / t_s))
    received = []
    for k in range(beat):
        frames = [can.Message(arbitration_id=0x180 + a.node_id, data=bytes(6), is_extended_id=False,
                              timestamp=time.time()) for a in axes] if k % n == 0 else []
        if k == 0:
            frames += [can.Message(arbitration_id=0x700 + a.node_id, data=b"\x05", is_extended_id=False,
                                   timestamp=time.time()) for a in axes]
        received.append(frames)
    return sent, received


def _time_cycles(bus, sent, received, cycles: int, master_beat_every: int, heartbeat,
                 period_ns: int) -> list[int]:
    out = []
    next_ns = time.perf_counter_ns()
    for c in range(cycles):
        frames = received[c % len(received)]
        inner = bus.inner if isinstance(bus, LoggingBus) else bus
        inner.queue = list(frames)
        if period_ns:           # sleep to the next period, as the loop does
            next_ns += period_ns
            time.sleep(max(0.0, (next_ns - time.perf_counter_ns()) / 1e9))
        t0 = time.perf_counter_ns()
        if c % master_beat_every == 0:
            bus.send(heartbeat)
        for msg in sent:
            bus.send(msg)
        while bus.recv(0) is not None:
            pass
        out.append(time.perf_counter_ns() - t0)
    return out


def _summary(ns: list[int]) -> tuple[float, float]:
    ordered = sorted(ns)
    return statistics.median(ordered) / 1000, ordered[int(0.99 * (len(ordered) - 1))] / 1000


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=20000)
    p.add_argument("--config", default=str(config_mod.DEFAULT_CONFIG_PATH))
    p.add_argument("--period-us", type=int, default=1000,
                   help="sleep to this period between cycles, as the loop does (0: back to back)")
    args = p.parse_args(argv)
    period_ns = args.period_us * 1000
    cfg = config_mod.load_config(args.config)
    sent, received = _cycle_plan(cfg)
    heartbeat = can.Message(arbitration_id=0x700 + cfg.drives.master_node_id, data=b"\x05",
                            is_extended_id=False)
    every = master_heartbeat_every(cfg.drives.heartbeat_producer_s, cfg.timing.setpoint_period_s)
    with tempfile.TemporaryDirectory() as tmp:
        bare_bus = NullBus()
        bare = _time_cycles(bare_bus, sent, received, args.cycles, every, heartbeat, period_ns)
        bare_bus.shutdown()
        logged_bus = LoggingBus(NullBus(), BusLog(Path(tmp) / "can.log", "can0"))
        logged = _time_cycles(logged_bus, sent, received, args.cycles, every, heartbeat, period_ns)
        logged_bus.shutdown()
        frames = logged_bus.log.frames
        writer = BusLog(Path(tmp) / "drain.log", "can0")
        msg = sent[0]
        for _ in range(frames):
            writer.record(time.time(), msg)
        t0 = time.process_time_ns()     # the CPU the writer thread uses (this one waits in join)
        writer.close()
        drain_ns = time.process_time_ns() - t0
    (bm, bp), (lm, lp) = _summary(bare), _summary(logged)
    per_cycle = frames / args.cycles
    print(f"{args.cycles} cycles of {cfg.source}, one every {args.period_us} us: "
          f"{per_cycle:.2f} frames per cycle logged")
    print(f"  bare bus:    median {bm:.2f} us, p99 {bp:.2f} us per cycle")
    print(f"  with log:    median {lm:.2f} us, p99 {lp:.2f} us per cycle")
    print(f"  log cost:    median {lm - bm:.2f} us per cycle on the loop's thread "
          f"({(lm - bm) / per_cycle:.2f} us per frame)")
    print(f"  writer:      {drain_ns / frames / 1000:.2f} us CPU per frame in the writer thread "
          f"({drain_ns / frames * per_cycle / 1000:.2f} us per cycle)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
