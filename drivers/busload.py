"""CAN bus load and the cyclic schedule of the traffic, from the configuration alone.

This module owns the schedule (feedback TPDOs every n-th SYNC, the master's
heartbeat every m-th cycle) and the worst-case bus load of that traffic.  Pure
arithmetic with no CAN import and no import from this package, so config
validation can use it.  The load is the worst case: every frame counted with
the maximum number of stuff bits.

Worst-case length of a CAN 2.0A (11-bit identifier) data frame with ``n`` data
bytes (Davis, Burns, Bril, Lukkien 2007, "Controller Area Network schedulability
analysis refuted, revisited and revised", Eq. 1 with g = 34)::

    bits(n) = 8n + 47 + floor((34 + 8n - 1) / 4)

34 bits (SOF, identifier, RTR, IDE, r0, DLC, CRC) plus the 8n data bits are
subject to stuffing, at worst one stuff bit per 4 bits after the first; 13 bits
(CRC delimiter, ACK slot and delimiter, EOF, interframe space) are not.
bits(0) = 55 (SYNC), bits(1) = 65 (heartbeat), bits(4) = 95, bits(6) = 115,
bits(8) = 135.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

WARN_FRACTION = 0.5      # config validation warns above this load
REFUSE_FRACTION = 0.8    # and refuses above this one

# Data bytes of the frames this bridge puts on the bus (drivers/master.py).
RPDO1_BYTES = 6          # controlword u16 + target position i32
RPDO2_BYTES = 4          # velocity offset i32
TPDO1_BYTES = 6          # statusword u16 + position actual i32
TPDO2_BYTES = 4          # velocity actual i32
SYNC_BYTES = 0
HEARTBEAT_BYTES = 1


def frame_bits_worst_case(data_bytes: int) -> int:
    """Worst-case bits on the wire of a standard-identifier data frame, stuff bits included."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"CAN data length: found {data_bytes} bytes, expected 0..8")
    stuffed = 34 + 8 * data_bytes
    return stuffed + 13 + (stuffed - 1) // 4


def feedback_divisor(feedback_period_s: float, setpoint_period_s: float) -> int:
    """n such that the drives send feedback TPDOs every n-th SYNC (TPDO transmission type n).

    n = ceil(feedback_period_s / t_s), at least 1: feedback is never slower than asked.
    """
    return max(1, math.ceil(feedback_period_s / setpoint_period_s - 1e-9))


def config_feedback_divisor(cfg) -> int:
    """:func:`feedback_divisor` of a :class:`athena_hil.config.RobotConfig`."""
    return feedback_divisor(cfg.drives.feedback_period_s, cfg.timing.setpoint_period_s)


def master_heartbeat_every(heartbeat_producer_s: float, setpoint_period_s: float) -> int:
    """The master sends its heartbeat every m-th cycle: m = round(producer time / t_s), at
    least 1 (counted in cycles, not wall time, so stepped runs are deterministic)."""
    return max(1, round(heartbeat_producer_s / setpoint_period_s))


@dataclass(frozen=True, slots=True)
class BusLoad:
    """Worst-case bus load, with the bits per second of each traffic class."""
    bitrate: int
    bits_per_s: dict[str, float]      # traffic class -> worst-case bits per second
    feedback_divisor: int             # TPDOs every n-th SYNC

    @property
    def total_bits_per_s(self) -> float:
        return sum(self.bits_per_s.values())

    @property
    def fraction(self) -> float:
        """Load as a fraction of the bitrate (1.0 = bus saturated)."""
        return self.total_bits_per_s / self.bitrate

    def describe(self) -> str:
        parts = ", ".join(f"{name} {bps / self.bitrate:.1%}" for name, bps in self.bits_per_s.items())
        return f"{self.fraction:.1%} of {self.bitrate} bit/s worst case ({parts})"


def default_pdo_bytes(velocity_feedforward: bool, velocity_feedback: bool) -> tuple[tuple[str, int], ...]:
    """The (PDO, data bytes) of one drive in the default layout."""
    frames = [("RPDO1", RPDO1_BYTES), ("TPDO1", TPDO1_BYTES)]
    if velocity_feedforward:
        frames.append(("RPDO2", RPDO2_BYTES))
    if velocity_feedback:
        frames.append(("TPDO2", TPDO2_BYTES))
    return tuple(frames)


def bus_load(*, setpoint_period_s: float, feedback_period_s: float, n_drives: int, bitrate: int,
             velocity_feedforward: bool, velocity_feedback: bool,
             heartbeat_producer_s: float,
             pdo_bytes: Sequence[Sequence[tuple[str, int]]] | None = None) -> BusLoad:
    """Worst-case load of the cyclic traffic: per SYNC each drive's RPDOs (RPDO1, + RPDO2
    with velocity feed-forward) and the SYNC; per n-th SYNC each drive's TPDOs (TPDO1, +
    TPDO2 with velocity feedback); each drive's heartbeat every producer time, and the
    master's (which the drives supervise, 0x1016) every :func:`master_heartbeat_every`
    cycles.  ``pdo_bytes``: per drive, the (PDO, data bytes) of every PDO it uses, where a
    layout differs from the default (RPDOs go every SYNC, TPDOs every n-th).  SDO and EMCY
    are not cyclic and are left out."""
    t_s = setpoint_period_s
    n = feedback_divisor(feedback_period_s, t_s)
    bits = frame_bits_worst_case
    if pdo_bytes is None:
        pdo_bytes = [default_pdo_bytes(velocity_feedforward, velocity_feedback)] * n_drives
    rpdo: dict[str, float] = {}
    tpdo: dict[str, float] = {}
    for frames in pdo_bytes:
        for label, data_bytes in frames:
            kind, period_s = (rpdo, t_s) if label.startswith("RPDO") else (tpdo, n * t_s)
            kind[label] = kind.get(label, 0.0) + bits(data_bytes) / period_s
    # In a description: the RPDOs by number, SYNC, the TPDOs by number, the heartbeats.
    per_s = {**dict(sorted(rpdo.items())), "SYNC": bits(SYNC_BYTES) / t_s, **dict(sorted(tpdo.items())),
             "heartbeat": n_drives * bits(HEARTBEAT_BYTES) / heartbeat_producer_s,
             "master heartbeat": bits(HEARTBEAT_BYTES) / (master_heartbeat_every(heartbeat_producer_s, t_s) * t_s)}
    return BusLoad(bitrate, per_s, n)


def config_bus_load(cfg) -> BusLoad:
    """:func:`bus_load` of a :class:`athena_hil.config.RobotConfig`: each axis's own PDO
    layout (``drives.axes[i].pdo``), or the default one."""
    d = cfg.drives
    default = default_pdo_bytes(d.velocity_feedforward, d.velocity_feedback)
    layouts = [default if a.pdo is None else
               tuple((m.label, m.data_bytes) for m in a.pdo)
               for a in d.axes]
    return bus_load(setpoint_period_s=cfg.timing.setpoint_period_s,
                    feedback_period_s=d.feedback_period_s, n_drives=len(d.axes),
                    bitrate=cfg.bus.bitrate, velocity_feedforward=d.velocity_feedforward,
                    velocity_feedback=d.velocity_feedback,
                    heartbeat_producer_s=d.heartbeat_producer_s, pdo_bytes=layouts)
