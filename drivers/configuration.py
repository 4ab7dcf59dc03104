"""The start-up configuration of one drive: the plan, and how it is brought onto the drive.

This module owns what the master writes before the drives go OPERATIONAL, and the
rules by which it writes it:

- the plan, computed from the configuration: :func:`node_plan` (a :class:`NodePlan` of
  :class:`PdoSetup` and :class:`SdoWrite` records: PDO mapping, CSP, the interpolation
  period, the following-error window, the quick-stop reaction, the software position
  limits and the supervision of the master, then the axis's own ``sdo:`` writes),
  :func:`pdo_setups` (the axis's ``pdo:`` layout or the default one), :func:`cyclic_layout`
  (where the master puts and finds each cyclic value in those PDOs), :func:`sdo_configuration`
  (every write the plan may make, in order), :func:`interpolation_period_encoding`,
  :func:`software_limits_counts`;
- its execution over any :class:`SdoPort`, :func:`configure_device`: read before write
  (an object that holds the wanted value is not written, so a device that makes it
  read-only, as CiA 301 allows for 0x1014, is no error), the bits a device decides kept
  (bit 30 of a TPDO COB-ID), the CiA 301 PDO mapping procedure restarted from
  invalidation when a step of it fails, every PDO the plan does not use invalidated,
  the identity (0x1018) compared when the configuration names it (per axis, else for all).

The SDO transport itself (canopen, timeouts, retries) is the master's
(:mod:`.master`); here it is the :class:`SdoPort` protocol, so there is no CAN.  It
imports :mod:`.base`, :mod:`.busload`, :mod:`.constants` and :mod:`.units`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from .base import DriveError, SetpointRefused
from .busload import config_feedback_divisor
from .constants import (
    ABORT_CONNECTION_QUICK_STOP,
    ABORT_MEANING,
    ABORT_NO_OBJECT,
    ABORT_NO_SUBINDEX,
    COB_EMCY,
    COB_FRAME_29BIT,
    COB_ID_MASK,
    COB_INVALID,
    COB_NO_RTR,
    COB_RPDO1,
    COB_RPDO2,
    COB_SYNC,
    COB_TPDO1,
    COB_TPDO2,
    DEVICE_TYPE_CIA402_SERVO,
    IDENTITY_PRODUCT_CODE,
    IDENTITY_VENDOR_ID,
    MODE_CSP,
    OD_ABORT_CONNECTION_OPTION,
    OD_COB_ID_EMCY,
    OD_COB_ID_SYNC,
    OD_CONSUMER_HEARTBEAT,
    OD_CONTROLWORD,
    OD_DEVICE_TYPE,
    OD_FOLLOWING_ERROR_WINDOW,
    OD_IDENTITY,
    OD_INTERPOLATION_PERIOD,
    OD_MODES_OF_OPERATION,
    OD_MODES_OF_OPERATION_DISPLAY,
    OD_POSITION_ACTUAL,
    OD_PRODUCER_HEARTBEAT,
    OD_QUICK_STOP_DECELERATION,
    OD_QUICK_STOP_OPTION,
    OD_RPDO_COMM,
    OD_RPDO_COMM_ALL,
    OD_SOFTWARE_POSITION_LIMIT,
    OD_STATUSWORD,
    OD_TARGET_POSITION,
    OD_TPDO_COMM,
    OD_TPDO_COMM_ALL,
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
#: A device whose object dictionary lacks a PDO answers a read of it with one of these.
_NO_SUCH_PDO = (ABORT_NO_OBJECT, ABORT_NO_SUBINDEX)


# --------------------------------------------------------------------------- the SDO port
class SdoRefused(Exception):
    """The device answered an SDO transfer with an abort."""

    def __init__(self, index: int, subindex: int, code: int):
        super().__init__(f"abort 0x{code:08X} ({ABORT_MEANING.get(code, 'unknown abort code')})")
        self.index, self.subindex, self.code = index, subindex, code


class SdoNoAnswer(Exception):
    """An SDO transfer got no answer, also after the retries (the message says how long)."""


class SdoPort(Protocol):
    """Expedited SDO transfers with one device; sub-index 0 for a VAR.  Both raise
    :class:`SdoRefused` or :class:`SdoNoAnswer`."""

    def read(self, index: int, subindex: int) -> int: ...

    def write(self, index: int, subindex: int, value: int) -> None: ...


# --------------------------------------------------------------------------- the plan
@dataclass(frozen=True, slots=True)
class SdoWrite:
    """One object of the start-up configuration.  ``keep_bits``: bits the device decides,
    kept as it has them (bit 31 of 0x1005); ``verify``: read back after writing."""
    index: int
    subindex: int | None
    value: int
    name: str
    verify: bool = True
    keep_bits: int = 0

    @property
    def where(self) -> str:
        sub = "" if self.subindex is None else f":{self.subindex:02X}"
        return f"0x{self.index:04X}{sub} {self.name}"

    @property
    def sub(self) -> int:
        return self.subindex or 0

    def wanted(self, current: int | None) -> int:
        """The value to hold, given what the device holds now (None: unreadable)."""
        if current is None or not self.keep_bits:
            return self.value
        return (current & self.keep_bits) | (self.value & ~self.keep_bits)


@dataclass(frozen=True, slots=True)
class PdoSetup:
    """One PDO as the plan wants it.  ``used`` False: it is invalidated (bit 31 of its COB-ID
    set, the rest of the device's COB-ID kept) and nothing else is touched."""
    label: str                      # e.g. "TPDO1"
    comm: int                       # communication parameter index (0x1400.., 0x1800..)
    cob_id: int                     # the 11-bit identifier
    entries: tuple[int, ...]        # mapping entries (index << 16 | sub << 8 | bits)
    transmission: int               # transmission type (1..240: every n-th SYNC)
    used: bool

    @property
    def mapping(self) -> int:
        return self.comm + PDO_MAPPING_OFFSET

    def cob_wanted(self, current: int) -> int:
        """The COB-ID to write: valid, this identifier, the device's own bit 30 (a TPDO's
        "no RTR", which a device may fix to 1; reserved in an RPDO) kept."""
        return (current & COB_NO_RTR) | self.cob_id


@dataclass(frozen=True, slots=True)
class NodePlan:
    """The start-up configuration of one drive: its PDOs, then its other objects in order."""
    node_id: int
    pdos: tuple[PdoSetup, ...]
    writes: tuple[SdoWrite, ...]
    identity: tuple[int, int] | None   # (vendor id, product code) 0x1018 must hold, or None
    identity_key: str = "drives.identity"   # the config key it comes from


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


def pdo_writes(pdo: PdoSetup) -> list[SdoWrite]:
    """CiA 301 PDO mapping procedure as writes: invalidate, clear, map, count, type,
    validate; or only the invalid COB-ID of a PDO that is not used (the COB-IDs as the
    plan has them; :func:`configure_device` keeps the device's bit 30)."""
    if not pdo.used:
        return [SdoWrite(pdo.comm, PDO_COB_ID, COB_INVALID | pdo.cob_id,
                         f"{pdo.label} COB-ID (not used: invalid)")]
    label = pdo.label
    out = [SdoWrite(pdo.comm, PDO_COB_ID, COB_INVALID | pdo.cob_id, f"{label} COB-ID (invalidate)",
                    verify=False),
           SdoWrite(pdo.mapping, 0, 0, f"{label} mapping count (clear)", verify=False)]
    out += [SdoWrite(pdo.mapping, k, e, f"{label} mapped object {k}")
            for k, e in enumerate(pdo.entries, 1)]
    out += [SdoWrite(pdo.mapping, 0, len(pdo.entries), f"{label} mapping count"),
            SdoWrite(pdo.comm, PDO_TRANSMISSION_TYPE, pdo.transmission, f"{label} transmission type"),
            SdoWrite(pdo.comm, PDO_COB_ID, pdo.cob_id, f"{label} COB-ID")]
    return out


def pdo_setups(cfg, node: int) -> tuple[PdoSetup, ...]:
    """The PDOs of the drive with node id ``node``: its axis's ``pdo:`` layout, or the default
    one; every PDO of the predefined connection set that the layout does not use is
    invalidated (a device's factory PDOs included)."""
    axis = next(a for a in cfg.drives.axes if a.node_id == node)
    if axis.pdo is None:
        return _default_pdo_setups(cfg, node)
    n = config_feedback_divisor(cfg)
    by_comm = {m.comm: m for m in axis.pdo}
    out = []
    for kind, base, comms, transmission in (("RPDO", COB_RPDO1, OD_RPDO_COMM_ALL, RPDO_TRANSMISSION_SYNCHRONOUS),
                                            ("TPDO", COB_TPDO1, OD_TPDO_COMM_ALL, n)):
        for k, comm in enumerate(comms, 1):
            m = by_comm.get(comm)
            entries = () if m is None else tuple(o.entry for o in m.objects)
            out.append(PdoSetup(f"{kind}{k}", comm, base + 0x100 * (k - 1) + node, entries,
                                transmission if m is not None else 0, m is not None))
    return tuple(out)


def _default_pdo_setups(cfg, node: int) -> tuple[PdoSetup, ...]:
    """RPDO1 (controlword, target), RPDO2 (velocity offset), TPDO1 (statusword, position
    actual), TPDO2 (velocity actual), the feedback TPDOs every n-th SYNC; RPDO2/TPDO2 only
    when configured, RPDO3/4 and TPDO3/4 never (a device's factory PDOs are invalidated)."""
    d = cfg.drives
    n = config_feedback_divisor(cfg)
    sync = RPDO_TRANSMISSION_SYNCHRONOUS
    rpdo1, rpdo2 = OD_RPDO_COMM
    tpdo1, tpdo2 = OD_TPDO_COMM
    used = [
        PdoSetup("RPDO1", rpdo1, COB_RPDO1 + node, (mapping_entry(OD_CONTROLWORD, 16),
                                                    mapping_entry(OD_TARGET_POSITION, 32)), sync, True),
        PdoSetup("RPDO2", rpdo2, COB_RPDO2 + node, (mapping_entry(OD_VELOCITY_OFFSET, 32),), sync,
                 d.velocity_feedforward),
        PdoSetup("TPDO1", tpdo1, COB_TPDO1 + node, (mapping_entry(OD_STATUSWORD, 16),
                                                    mapping_entry(OD_POSITION_ACTUAL, 32)), n, True),
        PdoSetup("TPDO2", tpdo2, COB_TPDO2 + node, (mapping_entry(OD_VELOCITY_ACTUAL, 32),), n,
                 d.velocity_feedback),
    ]
    # The predefined connection set: RPDO k at 0x200 + 0x100 (k - 1), TPDO k at 0x180 + 0x100 (k - 1).
    unused = [PdoSetup(f"{kind}{k}", comm, base + 0x100 * (k - 1) + node, (), 0, False)
              for kind, base, comms in (("RPDO", COB_RPDO1, OD_RPDO_COMM_ALL),
                                        ("TPDO", COB_TPDO1, OD_TPDO_COMM_ALL))
              for k, comm in enumerate(comms, 1) if k > 2]
    return tuple(used + unused)


# --------------------------------------------------------------------------- the cyclic frames
@dataclass(frozen=True, slots=True)
class FieldAt:
    """Where one object sits in a PDO frame: the frame's COB-ID and size, the byte offset."""
    cob_id: int
    frame_bytes: int
    offset: int


@dataclass(frozen=True, slots=True)
class CyclicLayout:
    """Where the master finds and puts each cyclic value of one drive, from its PDOs."""
    controlword: FieldAt
    target_position: FieldAt
    statusword: FieldAt
    position_actual: FieldAt
    velocity_offset: FieldAt | None
    velocity_actual: FieldAt | None
    other_tpdos: tuple[FieldAt, ...]      # TPDOs with nothing the master reads (offset 0)


def cyclic_layout(pdos: tuple[PdoSetup, ...]) -> CyclicLayout:
    """The :class:`CyclicLayout` of a drive's used PDOs (:func:`pdo_setups`)."""
    where: dict[int, FieldAt] = {}
    read_cobs: set[int] = set()
    tpdos = []
    for pdo in pdos:
        if not pdo.used:
            continue
        size = sum(e & 0xFF for e in pdo.entries) // 8
        offset = 0
        for e in pdo.entries:
            where[e >> 16] = FieldAt(pdo.cob_id, size, offset)
            offset += (e & 0xFF) // 8
        if pdo.comm in OD_TPDO_COMM_ALL:
            tpdos.append(FieldAt(pdo.cob_id, size, 0))
    for index in (OD_STATUSWORD, OD_VELOCITY_ACTUAL):
        if index in where:
            read_cobs.add(where[index].cob_id)
    return CyclicLayout(where[OD_CONTROLWORD], where[OD_TARGET_POSITION], where[OD_STATUSWORD],
                        where[OD_POSITION_ACTUAL], where.get(OD_VELOCITY_OFFSET),
                        where.get(OD_VELOCITY_ACTUAL),
                        tuple(t for t in tpdos if t.cob_id not in read_cobs))


def _heartbeat_producer_ms(cfg) -> int:
    d = cfg.drives
    hb_ms = round(d.heartbeat_producer_s * 1000)
    if not 1 <= hb_ms <= 0xFFFF or abs(hb_ms - d.heartbeat_producer_s * 1000) > 1e-6:
        raise DriveError(f"drives.heartbeat_producer_s = {d.heartbeat_producer_s} s cannot be "
                         "written to 0x1017, expected a whole number of ms in 1..65535")
    return hb_ms


def _object_writes(cfg, axis_index: int) -> tuple[SdoWrite, ...]:
    """The objects after the PDOs, in order (heartbeat producer last)."""
    d = cfg.drives
    ax = d.axes[axis_index]
    scale = axis_scales(cfg)[axis_index]
    node = ax.node_id
    value, index = interpolation_period_encoding(cfg.timing.setpoint_period_s)
    hb_ms = _heartbeat_producer_ms(cfg)
    limits = software_limits_counts(cfg, axis_index)
    consumer_ms = round(d.master_heartbeat_timeout_s * 1000)
    decel = round(cfg.limits.joints.max_acceleration[axis_index] * ax.acceleration_factor)
    return (
        # Bit 31 of 0x1005 is "do not care" (CiA 301): kept as the device has it.
        SdoWrite(OD_COB_ID_SYNC, None, COB_SYNC, "COB-ID SYNC", keep_bits=COB_INVALID),
        SdoWrite(OD_COB_ID_EMCY, None, COB_EMCY + node, "COB-ID EMCY"),
        SdoWrite(OD_MODES_OF_OPERATION, None, MODE_CSP, "modes of operation (CSP)"),
        SdoWrite(OD_INTERPOLATION_PERIOD, 1, value, "interpolation time period value"),
        SdoWrite(OD_INTERPOLATION_PERIOD, 2, index, "interpolation time index"),
        SdoWrite(OD_FOLLOWING_ERROR_WINDOW, None,
                 scale.length_to_counts(d.following_error_window[axis_index]),
                 "following error window (counts)"),
        SdoWrite(OD_QUICK_STOP_OPTION, None, QUICK_STOP_OPTION_HOLD, "quick stop option code"),
        SdoWrite(OD_QUICK_STOP_DECELERATION, None, decel,
                 "quick stop deceleration (acceleration units, counts/s^2 by default)"),
        SdoWrite(OD_SOFTWARE_POSITION_LIMIT, 1, limits[0], "software position limit min (counts)"),
        SdoWrite(OD_SOFTWARE_POSITION_LIMIT, 2, limits[1], "software position limit max (counts)"),
        SdoWrite(OD_ABORT_CONNECTION_OPTION, None, ABORT_CONNECTION_QUICK_STOP,
                 "abort connection option code"),
        # The reaction is set before the consumer is armed; monitoring starts at the master's
        # first heartbeat (CiA 301), which the enable sequence sends.
        SdoWrite(OD_CONSUMER_HEARTBEAT, 1, (d.master_node_id << 16) | consumer_ms,
                 "consumer heartbeat time (master node << 16 | ms)"),
        SdoWrite(OD_PRODUCER_HEARTBEAT, None, hb_ms, "producer heartbeat time (ms)"),
    )


def extra_writes(cfg, axis_index: int) -> tuple[SdoWrite, ...]:
    """The axis's ``sdo:`` writes, in order, each read back."""
    return tuple(SdoWrite(w.index, w.subindex, w.value, f"sdo[{k}] of {cfg.drives.axes[axis_index].name}")
                 for k, w in enumerate(cfg.drives.axes[axis_index].sdo))


def node_plan(cfg, axis_index: int) -> NodePlan:
    """The start-up configuration of the drive of axis ``axis_index``: its PDOs, the standard
    objects, then its ``sdo:`` writes."""
    axis = cfg.drives.axes[axis_index]
    ident = cfg.drives.identity_of(axis_index)
    key = "drives.identity" if axis.identity is None else f"drives.axes[{axis_index}].identity"
    return NodePlan(axis.node_id, pdo_setups(cfg, axis.node_id),
                    _object_writes(cfg, axis_index) + extra_writes(cfg, axis_index),
                    None if ident is None else (ident.vendor_id, ident.product_code), key)


def sdo_configuration(cfg, axis_index: int) -> list[SdoWrite]:
    """Every write the start-up configuration of one drive may make, in order (a device
    that already holds a value is not written it: :func:`configure_device`)."""
    plan = node_plan(cfg, axis_index)
    return [w for pdo in plan.pdos for w in pdo_writes(pdo)] + list(plan.writes)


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


# --------------------------------------------------------------------------- execution
@dataclass(slots=True)
class ConfigureCount:
    """What :func:`configure_device` did: objects written, objects found already right (not
    written), and restarts of a PDO mapping procedure."""
    written: int = 0
    kept: int = 0
    pdo_restarts: int = 0


def configure_device(port: SdoPort, plan: NodePlan, label: str, pdo_attempts: int) -> ConfigureCount:
    """Bring ``plan`` onto the device behind ``port``: the device type, the identity, the
    PDOs (each at most ``pdo_attempts`` times from invalidation), the other objects (read
    before write), every written value read back, and the mode display.  Raises
    :class:`DriveError` naming ``label`` (node and axis), the object and why."""
    count = ConfigureCount()
    device_type = _read(port, label, OD_DEVICE_TYPE, 0, "0x1000 device type")
    if device_type & 0xFFFF != DEVICE_TYPE_CIA402_SERVO & 0xFFFF:
        raise DriveError(f"{label}: device type 0x{device_type:08X}, "
                         f"expected a CiA 402 drive (0x{DEVICE_TYPE_CIA402_SERVO:08X})")
    if plan.identity is not None:
        _check_identity(port, label, plan.identity, plan.identity_key)
    for pdo in plan.pdos:
        count.pdo_restarts += setup_pdo(port, pdo, label, pdo_attempts)
    written = [w for w in plan.writes if write_if_different(port, w, label, count)]
    for w in [w for w in written if w.verify] + [MODE_CHECK]:
        current = _read(port, label, w.index, w.sub, f"{w.where} (read back)")
        if current != w.wanted(current):
            raise DriveError(f"{label}: {w.where} reads back {current!r} after configuration, "
                             f"expected {w.wanted(current)!r}")
    return count


def _read(port: SdoPort, label: str, index: int, subindex: int, what: str) -> int:
    try:
        return port.read(index, subindex)
    except SdoRefused as exc:
        raise DriveError(f"{label}: SDO read of {what} refused by the drive: {exc}") from None
    except SdoNoAnswer as exc:
        raise DriveError(f"{label}: no SDO answer to a read of {what}: {exc}") from None


def _check_identity(port: SdoPort, label: str, expected: tuple[int, int], key: str) -> None:
    found = tuple(_read(port, label, OD_IDENTITY, sub, f"0x1018:{sub:02X} identity")
                  for sub in (IDENTITY_VENDOR_ID, IDENTITY_PRODUCT_CODE))
    if found != expected:
        raise DriveError(f"{label}: identity 0x1018 reports vendor id 0x{found[0]:08X}, product "
                         f"code 0x{found[1]:08X}; expected vendor id 0x{expected[0]:08X}, product "
                         f"code 0x{expected[1]:08X} ({key}): another drive on this node id?")


def write_if_different(port: SdoPort, w: SdoWrite, label: str, count: ConfigureCount) -> bool:
    """Read ``w``'s object; write it only if it does not hold the wanted value.  True if
    written.  A refused write is an error (the value it holds differs)."""
    try:
        current = port.read(w.index, w.sub)
    except SdoRefused:
        current = None              # not readable (write-only): written without comparing
    except SdoNoAnswer as exc:
        raise DriveError(f"{label}: no SDO answer to a read of {w.where}: {exc}") from None
    wanted = w.wanted(current)
    if current == wanted:
        count.kept += 1
        return False
    try:
        port.write(w.index, w.sub, wanted)
    except SdoRefused as exc:
        held = "not readable" if current is None else f"it holds {current:#x}"
        raise DriveError(f"{label}: SDO write {w.where} = {wanted:#x} refused by the drive: "
                         f"{exc}; {held}") from None
    except SdoNoAnswer as exc:
        raise DriveError(f"{label}: no SDO answer to the write {w.where} = {wanted:#x}: {exc}") from None
    count.written += 1
    return True


class _PdoMismatch(Exception):
    """A PDO reads back otherwise than it was just written."""


def setup_pdo(port: SdoPort, pdo: PdoSetup, label: str, attempts: int) -> int:
    """One PDO by the CiA 301 procedure, read before write; a step that fails (no answer
    after the retries, an abort, a read back that differs) restarts the procedure from
    invalidation, at most ``attempts`` times in all.  A PDO that never completes is left
    invalid, never half mapped.  Returns the number of restarts."""
    problem = ""
    for attempt in range(max(1, attempts)):
        try:
            if _pdo_as_planned(port, pdo):
                return attempt
            if pdo.used:
                _map_pdo(port, pdo)
            else:
                cob = port.read(pdo.comm, PDO_COB_ID)
                port.write(pdo.comm, PDO_COB_ID, cob | COB_INVALID)
            if _pdo_as_planned(port, pdo):
                return attempt
            raise _PdoMismatch("it reads back otherwise than written")
        except SdoRefused as exc:
            if not pdo.used and exc.code in _NO_SUCH_PDO and exc.index == pdo.comm:
                return attempt          # the device has no such PDO: nothing to invalidate
            problem = f"0x{exc.index:04X}:{exc.subindex:02X}: {exc}"
        except (SdoNoAnswer, _PdoMismatch) as exc:
            problem = str(exc)
    _leave_invalid(port, pdo)
    action = "mapping" if pdo.used else "invalidating the unused"
    raise DriveError(f"{label}: {action} {pdo.label} (0x{pdo.comm:04X}) failed {max(1, attempts)} "
                     f"time(s), each from invalidation; last: {problem}; the {pdo.label} is left invalid")


def _pdo_as_planned(port: SdoPort, pdo: PdoSetup) -> bool:
    cob = port.read(pdo.comm, PDO_COB_ID)
    if not pdo.used:
        return bool(cob & COB_INVALID)
    if cob & (COB_INVALID | COB_FRAME_29BIT) or cob & COB_ID_MASK != pdo.cob_id:
        return False
    if port.read(pdo.comm, PDO_TRANSMISSION_TYPE) != pdo.transmission:
        return False
    if port.read(pdo.mapping, 0) != len(pdo.entries):
        return False
    return all(port.read(pdo.mapping, k) == e for k, e in enumerate(pdo.entries, 1))


def _map_pdo(port: SdoPort, pdo: PdoSetup) -> None:
    """Invalidate, clear the count, map (each entry read before write), count, type, validate."""
    cob = port.read(pdo.comm, PDO_COB_ID)
    if not cob & COB_INVALID:
        port.write(pdo.comm, PDO_COB_ID, cob | COB_INVALID)
    if port.read(pdo.mapping, 0) != 0:
        port.write(pdo.mapping, 0, 0)
    for k, entry in enumerate(pdo.entries, 1):
        if port.read(pdo.mapping, k) != entry:
            port.write(pdo.mapping, k, entry)
    port.write(pdo.mapping, 0, len(pdo.entries))
    if port.read(pdo.comm, PDO_TRANSMISSION_TYPE) != pdo.transmission:
        port.write(pdo.comm, PDO_TRANSMISSION_TYPE, pdo.transmission)
    port.write(pdo.comm, PDO_COB_ID, pdo.cob_wanted(cob))


def _leave_invalid(port: SdoPort, pdo: PdoSetup) -> None:
    """Best effort after a failed procedure: the PDO invalid."""
    try:
        cob = port.read(pdo.comm, PDO_COB_ID)
        if not cob & COB_INVALID:
            port.write(pdo.comm, PDO_COB_ID, cob | COB_INVALID)
    except (SdoRefused, SdoNoAnswer):
        pass
