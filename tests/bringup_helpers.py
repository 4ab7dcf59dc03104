"""Shared by the probe, home and jog tests: simulated drives in this process on a python-can
virtual channel (real time, their own thread), a config whose ``bus:`` names that channel,
and ``athena-hil`` run in this process against them."""

from __future__ import annotations

import contextlib
import itertools
import os
from pathlib import Path
from typing import Callable, Iterator, Sequence

import can

from athena_hil import config as config_mod
from athena_hil.cli.main import main
from athena_hil.drivers.simulator import DriveSimulator
from tests.hil import CanEndpoint, write_hil_config

_channels = itertools.count()


def channel_name() -> str:
    return f"bringup-{os.getpid()}-{next(_channels)}"


@contextlib.contextmanager
def sim_on_virtual(tmp_path: Path, *, initial_q: Sequence[float] | None = None, homed: bool | None = None,
                   edit: Callable[[dict], None] | None = None, faults=(),
                   personalities=()) -> Iterator[tuple[Path, DriveSimulator]]:
    """(config path, the running simulator) on a fresh virtual channel; stopped on the way out."""
    channel = channel_name()
    config_path = write_hil_config(tmp_path / "robot.yaml", CanEndpoint("virtual", channel), edit)
    cfg = config_mod.load_config(config_path)
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    sim = DriveSimulator(cfg, bus, initial_q=initial_q, homed=homed, faults=faults,
                         personalities=personalities)
    sim.boot()
    sim.start()
    try:
        yield config_path, sim
    finally:
        sim.stop()
        bus.shutdown()


class Listener:
    """Every frame on a virtual channel, for checks of what a command sent."""

    def __init__(self, config_path: Path):
        cfg = config_mod.load_config(config_path)
        self.bus = can.Bus(interface="virtual", channel=cfg.bus.channel)
        self.frames: list[can.Message] = []
        self.notifier = can.Notifier(self.bus, [self.frames.append], timeout=0.01)

    def stop(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


def cli(*args: str) -> int:
    return main(list(args))
