"""The start-up configuration plan of one drive: the SDO writes, in order.

This module owns what the master writes before the drives go OPERATIONAL:
:class:`SdoWrite`, :func:`sdo_configuration` (PDO mapping by the CiA 301
procedure, CSP, the interpolation period, the following-error window, the
quick-stop reaction, the software position limits and the supervision of the
master), :func:`interpolation_period_encoding` and :func:`software_limits_counts`.
It is a plan only, computed from the configuration: the master executes it
(:meth:`athena_hil.drivers.master.CiA402Drives.configure`).  It imports
:mod:`.base`, :mod:`.busload`, :mod:`.constants` and :mod:`.units`; no CAN.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from .base import DriveError, SetpointRefused
from .busload import config_feedback_divisor
from .constants import (
    ABORT_CONNECTION_QUICK_STOP,
    COB_EMCY,
    COB_INVALID,
    COB_RPDO1,
    COB_RPDO2,
    COB_SYNC,
    COB_TPDO1,
    COB_TPDO2,
    MODE_CSP,
    OD_ABORT_CONNECTION_OPTION,
    OD_COB_ID_EMCY,
    OD_COB_ID_SYNC,
    OD_CONSUMER_HEARTBEAT,
    OD_CONTROLWORD,
    OD_FOLLOWING_ERROR_WINDOW,
    OD_INTERPOLATION_PERIOD,
    OD_MODES_OF_OPERATION,
    OD_MODES_OF_OPERATION_DISPLAY,
    OD_POSITION_ACTUAL,
    OD_PRODUCER_HEARTBEAT,
    OD_QUICK_STOP_DECELERATION,
    OD_QUICK_STOP_OPTION,
    OD_RPDO_COMM,
    OD_SOFTWARE_POSITION_LIMIT,
    OD_STATUSWORD,
    OD_TARGET_POSITION,
    OD_TPDO_COMM,
    OD_VELOCITY_ACTUAL,
    OD_VELOCITY_OFFSET,
    PDO_COB_ID,
    PDO_MAPPING_OFFSET,
    PDO_TRANSMISSION_TYPE,
    QUICK_STOP_OPTION_HOLD,
)
from .units import axis_scales

#: RPDOs act on the next SYNC (transmission type 1).
RPDO_TRANSMISSION_SYNCHRONOUS = 1


@dataclass(frozen=True, slots=True)
class SdoWrite:
    """One SDO download of the start-up configuration; ``verify`` values are read back."""
    index: int
    subindex: int | None
    value: int
    name: str
    verify: bool = True

    @property
    def where(self) -> str:
        sub = "" if self.subindex is None else f":{self.subindex:02X}"
        return f"0x{self.index:04X}{sub} {self.name}"


#: Read back after the configuration: the drive is in CSP.
MODE_CHECK = SdoWrite(OD_MODES_OF_OPERATION_DISPLAY, None, MODE_CSP, "modes of operation display")


def mapping_entry(index: int, bits: int) -> int:
    """A PDO mapping entry (index << 16 | subindex 0 << 8 | length in bits)."""
    return index << 16 | bits


def interpolation_period_encoding(period_s: float) -> tuple[int, int]:
    """0x60C2 (value u8, index i8) with period = value * 10**index; ms (index -3) preferred,
    then finer, then coarser units."""
    for index in (-3, -4, -5, -6, -2, -1, 0):
        value = period_s * 10.0 ** -index
        if abs(value - round(value)) <= 1e-6 * value and 1 <= round(value) <= 255:
            return round(value), index
    raise ValueError(f"interpolation period {period_s!r} s cannot be written to 0x60C2 "
                     "as value (1..255) x 10^index (index -6..0)")


def pdo_writes(comm: int, cob_id: int, entries: Sequence[int], transmission: int,
               enabled: bool, label: str) -> list[SdoWrite]:
    """CiA 301 PDO mapping procedure: invalidate, clear, map, count, type, validate; or
    only the invalid COB-ID of a PDO that is not used."""
    if not enabled:
        return [SdoWrite(comm, PDO_COB_ID, COB_INVALID | cob_id, f"{label} COB-ID (disabled)")]
    mapping = comm + PDO_MAPPING_OFFSET
    out = [SdoWrite(comm, PDO_COB_ID, COB_INVALID | cob_id, f"{label} COB-ID (invalidate)",
                    verify=False),
           SdoWrite(mapping, 0, 0, f"{label} mapping count (clear)", verify=False)]
    out += [SdoWrite(mapping, k, e, f"{label} mapped object {k}") for k, e in enumerate(entries, 1)]
    out += [SdoWrite(mapping, 0, len(entries), f"{label} mapping count"),
            SdoWrite(comm, PDO_TRANSMISSION_TYPE, transmission, f"{label} transmission type"),
            SdoWrite(comm, PDO_COB_ID, cob_id, f"{label} COB-ID")]
    return out


def _pdo_plan(cfg, node: int) -> list[SdoWrite]:
    """RPDO1 (controlword, target), RPDO2 (velocity offset), TPDO1 (statusword, position
    actual), TPDO2 (velocity actual); the feedback TPDOs every n-th SYNC."""
    d = cfg.drives
    n = config_feedback_divisor(cfg)
    sync = RPDO_TRANSMISSION_SYNCHRONOUS
    rpdo1, rpdo2 = OD_RPDO_COMM
    tpdo1, tpdo2 = OD_TPDO_COMM
    writes = pdo_writes(rpdo1, COB_RPDO1 + node, (mapping_entry(OD_CONTROLWORD, 16),
                                                  mapping_entry(OD_TARGET_POSITION, 32)),
                        sync, True, "RPDO1")
    writes += pdo_writes(rpdo2, COB_RPDO2 + node, (mapping_entry(OD_VELOCITY_OFFSET, 32),),
                         sync, d.velocity_feedforward, "RPDO2")
    writes += pdo_writes(tpdo1, COB_TPDO1 + node, (mapping_entry(OD_STATUSWORD, 16),
                                                   mapping_entry(OD_POSITION_ACTUAL, 32)),
                         n, True, "TPDO1")
    writes += pdo_writes(tpdo2, COB_TPDO2 + node, (mapping_entry(OD_VELOCITY_ACTUAL, 32),),
                         n, d.velocity_feedback, "TPDO2")
    return writes


def _heartbeat_producer_ms(cfg) -> int:
    d = cfg.drives
    hb_ms = round(d.heartbeat_producer_s * 1000)
    if not 1 <= hb_ms <= 0xFFFF or abs(hb_ms - d.heartbeat_producer_s * 1000) > 1e-6:
        raise DriveError(f"drives.heartbeat_producer_s = {d.heartbeat_producer_s} s cannot be "
                         "written to 0x1017, expected a whole number of ms in 1..65535")
    return hb_ms


def sdo_configuration(cfg, axis_index: int) -> list[SdoWrite]:
    """The start-up SDO writes of one drive, in order (heartbeat producer last)."""
    d = cfg.drives
    ax = d.axes[axis_index]
    scale = axis_scales(cfg)[axis_index]
    node = ax.node_id
    value, index = interpolation_period_encoding(cfg.timing.setpoint_period_s)
    hb_ms = _heartbeat_producer_ms(cfg)
    limits = software_limits_counts(cfg, axis_index)
    consumer_ms = round(d.master_heartbeat_timeout_s * 1000)
    decel = round(cfg.limits.joints.max_acceleration[axis_index] * ax.counts_per_unit)
    return _pdo_plan(cfg, node) + [
        SdoWrite(OD_COB_ID_SYNC, None, COB_SYNC, "COB-ID SYNC"),
        SdoWrite(OD_COB_ID_EMCY, None, COB_EMCY + node, "COB-ID EMCY"),
        SdoWrite(OD_MODES_OF_OPERATION, None, MODE_CSP, "modes of operation (CSP)"),
        SdoWrite(OD_INTERPOLATION_PERIOD, 1, value, "interpolation time period value"),
        SdoWrite(OD_INTERPOLATION_PERIOD, 2, index, "interpolation time index"),
        SdoWrite(OD_FOLLOWING_ERROR_WINDOW, None,
                 scale.length_to_counts(d.following_error_window[axis_index]),
                 "following error window (counts)"),
        SdoWrite(OD_QUICK_STOP_OPTION, None, QUICK_STOP_OPTION_HOLD, "quick stop option code"),
        SdoWrite(OD_QUICK_STOP_DECELERATION, None, decel, "quick stop deceleration (counts/s^2)"),
        SdoWrite(OD_SOFTWARE_POSITION_LIMIT, 1, limits[0], "software position limit min (counts)"),
        SdoWrite(OD_SOFTWARE_POSITION_LIMIT, 2, limits[1], "software position limit max (counts)"),
        SdoWrite(OD_ABORT_CONNECTION_OPTION, None, ABORT_CONNECTION_QUICK_STOP,
                 "abort connection option code"),
        # The reaction is set before the consumer is armed; monitoring starts at the master's
        # first heartbeat (CiA 301), which the enable sequence sends.
        SdoWrite(OD_CONSUMER_HEARTBEAT, 1, (d.master_node_id << 16) | consumer_ms,
                 "consumer heartbeat time (master node << 16 | ms)"),
        SdoWrite(OD_PRODUCER_HEARTBEAT, None, hb_ms, "producer heartbeat time (ms)"),
    ]


def software_limits_counts(cfg, axis_index: int) -> tuple[int, int]:
    """0x607D (min, max) in counts: the joint limits converted as a setpoint is, so every
    setpoint the master sends is inside them.  A sign -1 axis swaps the ends."""
    scale = axis_scales(cfg)[axis_index]
    try:
        ends = sorted(scale.to_counts(q) for q in scale.limits)
    except SetpointRefused as exc:
        raise DriveError(f"limits.joints.position of {scale.axis}: {exc.reason}; cannot be "
                         "written to 0x607D software position limits") from None
    return ends[0], ends[1]
