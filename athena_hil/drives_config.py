"""The drives and the CAN bus of ``robot.yaml`` (the ``drives:`` and ``bus:`` sections).

Per axis: node id, units (counts per mm or rad for position, velocity and acceleration),
homing, the drive's object dictionary (``eds:``, an EDS or DCF file), extra SDO writes
(``sdo:``), the PDO mapping (``pdo:``) and the identity (0x1018) to check.  Every object
an axis names is checked against its EDS: it exists, it is writable (``sdo:``) or
mappable in that direction (``pdo:``), a PDO's objects fit 64 bits and the EDS's mapping
capacity.  The bus section passes every key on to ``can.Bus``.

:mod:`athena_hil.config` re-exports every public name here; it calls :func:`parse_drives`
and :func:`parse_bus`.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from athena_hil.drivers.constants import (
    EDS_PATH,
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
    OD_RPDO_COMM_ALL,
    OD_SOFTWARE_POSITION_LIMIT,
    OD_STATUSWORD,
    OD_TARGET_POSITION,
    OD_TPDO_COMM_ALL,
    OD_VELOCITY_ACTUAL,
    OD_VELOCITY_OFFSET,
    PDO_MAPPING_OFFSET,
)

AXIS_NAMES = ("q1", "q2", "q3", "q4")
#: CiA 402 homing methods (0x6098) a config may name: 1..14 (limit or home switch, then the
#: index pulse), 17..30 (the same without the index pulse), 33/34 (index pulse only), 35 and 37
#: (the current position is home; 35 is the older number of 37).
HOMING_METHODS = (*range(1, 15), *range(17, 31), 33, 34, 35, 37)
#: The methods that take the current position as home: they need no speeds.
HOMING_AT_CURRENT_POSITION = (35, 37)
#: drives.state_timeout_s when the key is missing: a CiA 402 transition of a real drive
#: (commutation finding, brake release) may take a good part of a second.
DEFAULT_STATE_TIMEOUT_S = 2.0
MAX_SDO_RETRIES = 10
MAX_DEMAND_LATENCY_SYNCS = 32
#: drives.feedback_stale_periods: feedback older than this many feedback periods is stale.
DEFAULT_FEEDBACK_STALE_PERIODS = 3
MAX_FEEDBACK_STALE_PERIODS = 50
#: The objects the master writes every cycle (the only ones an RPDO may carry).
MASTER_WRITES = (OD_CONTROLWORD, OD_TARGET_POSITION, OD_VELOCITY_OFFSET)
PDO_MAX_BITS = 64
_OBJECT_TEXT = re.compile(r"^(?:0x)?([0-9a-f]{4})(?::(?:0x)?([0-9a-f]{1,2}))?$", re.IGNORECASE)
_WRITABLE = ("rw", "rww", "rwr")     # and readable: each write is read back
#: The objects the standard start-up configuration reads or writes (index, subindex).
STANDARD_OBJECTS = (
    (OD_DEVICE_TYPE, 0), (OD_COB_ID_SYNC, 0), (OD_COB_ID_EMCY, 0), (OD_MODES_OF_OPERATION, 0),
    (OD_MODES_OF_OPERATION_DISPLAY, 0), (OD_INTERPOLATION_PERIOD, 1), (OD_INTERPOLATION_PERIOD, 2),
    (OD_FOLLOWING_ERROR_WINDOW, 0), (OD_QUICK_STOP_OPTION, 0), (OD_QUICK_STOP_DECELERATION, 0),
    (OD_SOFTWARE_POSITION_LIMIT, 1), (OD_SOFTWARE_POSITION_LIMIT, 2), (OD_ABORT_CONNECTION_OPTION, 0),
    (OD_CONSUMER_HEARTBEAT, 1), (OD_PRODUCER_HEARTBEAT, 0), (OD_STATUSWORD, 0), (OD_CONTROLWORD, 0))
#: The homing objects (0x607C offset, 0x6098 method, 0x6099 speeds, 0x609A acceleration).
HOMING_OBJECTS = ((0x607C, 0), (0x6098, 0), (0x6099, 1), (0x6099, 2), (0x609A, 0))


@dataclass(frozen=True)
class HomingConfig:
    """``drives.axes[i].homing``: how a drive finds its zero (CiA 402 homing mode, 0x6060 = 6).
    Lengths in the axis unit (mm or rad); ``None`` in :class:`AxisDrive` is ``homing: none``
    (an absolute encoder: the drive's position is used as it is)."""
    method: int                  # 0x6098
    offset: float                # 0x607C home offset
    speed_switch: float          # 0x6099:01 search for the switch, per s
    speed_zero: float            # 0x6099:02 search for zero, per s
    acceleration: float          # 0x609A, per s^2
    timeout_s: float             # homing not attained within this is a failure

    @property
    def at_current_position(self) -> bool:
        return self.method in HOMING_AT_CURRENT_POSITION


@dataclass(frozen=True)
class DriveIdentity:
    """What a drive must report in 0x1018 (identity object)."""
    vendor_id: int              # 0x1018:01
    product_code: int           # 0x1018:02


@dataclass(frozen=True)
class SdoSetting:
    """``drives.axes[i].sdo[k]``: one extra write after the standard configuration, read back."""
    index: int
    subindex: int
    value: int

    @property
    def where(self) -> str:
        return f"0x{self.index:04X}:{self.subindex:02X}"


@dataclass(frozen=True)
class PdoObject:
    """One mapped object of a PDO; ``bits`` from the EDS's data type."""
    index: int
    subindex: int
    bits: int

    @property
    def entry(self) -> int:
        """The PDO mapping entry (index << 16 | subindex << 8 | length in bits)."""
        return self.index << 16 | self.subindex << 8 | self.bits


@dataclass(frozen=True)
class PdoMap:
    """``drives.axes[i].pdo.rpdoN`` / ``tpdoN``: the objects of one PDO, in frame order."""
    kind: str                   # "RPDO" or "TPDO"
    number: int                 # 1..4 (the predefined connection set)
    objects: tuple[PdoObject, ...]

    @property
    def label(self) -> str:
        return f"{self.kind}{self.number}"

    @property
    def data_bytes(self) -> int:
        """The frame's data length: its objects' bits, rounded up to whole bytes."""
        return -(-sum(o.bits for o in self.objects) // 8)

    @property
    def comm(self) -> int:
        """The communication parameter index (0x1400.. or 0x1800..)."""
        return (OD_RPDO_COMM_ALL if self.kind == "RPDO" else OD_TPDO_COMM_ALL)[self.number - 1]


@dataclass(frozen=True)
class AxisDrive:
    name: str
    node_id: int
    counts_per_unit: float                      # position: counts per mm or rad
    sign: int
    offset_counts: int
    homing: HomingConfig | None = None          # None: absolute encoder, no homing
    eds: str = str(EDS_PATH)                    # the drive's EDS or DCF (absolute path)
    sdo: tuple[SdoSetting, ...] = ()            # extra writes, in order, after the standard ones
    pdo: tuple[PdoMap, ...] | None = None       # None: the default layout (docs/configuration.md)
    identity: DriveIdentity | None = None       # None: drives.identity (or no check)
    velocity_counts_per_unit: float | None = None      # 0x60B1/0x606C per mm/s or rad/s
    acceleration_counts_per_unit: float | None = None  # 0x6085 per mm/s^2 or rad/s^2

    @property
    def velocity_factor(self) -> float:
        """Drive velocity units per axis unit/s (default: position counts per unit, i.e. counts/s)."""
        return self.counts_per_unit if self.velocity_counts_per_unit is None else self.velocity_counts_per_unit

    @property
    def acceleration_factor(self) -> float:
        """Drive acceleration units per axis unit/s^2 (default: counts/s^2)."""
        return (self.counts_per_unit if self.acceleration_counts_per_unit is None
                else self.acceleration_counts_per_unit)


@dataclass(frozen=True)
class DrivesConfig:
    feedback_period_s: float
    heartbeat_producer_s: float
    following_error_window: tuple[float, ...]   # axis units
    velocity_feedforward: bool
    sdo_timeout_s: float
    state_timeout_s: float
    axes: tuple[AxisDrive, ...]
    velocity_feedback: bool = False             # TPDO2: 0x606C velocity actual
    master_node_id: int = 0x7E                  # the master's heartbeat is 0x700 + this
    master_heartbeat_timeout_s: float = 0.3     # 0x1016 consumer time in each drive
    boot_timeout_s: float = 5.0                 # wait this long for every node's boot-up or SDO answer
    sdo_retries: int = 2                        # an SDO transfer without an answer is repeated this often
    fault_reset_on_start: bool = False          # reset a drive found in FAULT at start (as run --fault-reset)
    demand_latency_syncs: int = 1               # SYNCs from a target to the feedback that follows it
    identity: DriveIdentity | None = None       # 0x1018 vendor and product every drive must report
    feedback_stale_periods: int = DEFAULT_FEEDBACK_STALE_PERIODS   # FEEDBACK_STALE beyond this age

    def identity_of(self, axis_index: int) -> DriveIdentity | None:
        """The identity axis ``axis_index`` must report: its own, else ``drives.identity``."""
        own = self.axes[axis_index].identity
        return self.identity if own is None else own


@dataclass(frozen=True)
class BusConfig:
    """``bus:``: interface, channel and bitrate, and every further key as a ``can.Bus`` option.
    With ``use_python_can_config`` an interface or channel left out comes from python-can's
    own configuration (~/.canrc, CAN_INTERFACE, CAN_CHANNEL)."""
    interface: str | None
    channel: str | None
    bitrate: int
    options: dict[str, Any] = field(default_factory=dict)
    use_python_can_config: bool = False

    def can_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``can.Bus``."""
        kwargs = dict(self.options)
        if self.interface is not None:
            kwargs["interface"] = self.interface
        if self.channel is not None:
            kwargs["channel"] = self.channel
        kwargs["bitrate"] = self.bitrate
        return kwargs

    @property
    def description(self) -> str:
        """e.g. ``socketcan can0 at 1000000 bit/s``."""
        return (f"{self.interface or '(python-can config)'} {self.channel or '(python-can config)'}"
                f" at {self.bitrate} bit/s")


# --------------------------------------------------------------------------- EDS
@functools.lru_cache(maxsize=32)
def _load_od(path: str, mtime_ns: int):
    import canopen

    return canopen.import_od(path, 1)


def load_eds(sec: Section, key: str, path: Path):
    """The object dictionary of ``path`` (EDS or DCF); a missing or unparsable file is a
    one-line ConfigError naming ``key``."""
    try:
        mtime = path.stat().st_mtime_ns
    except OSError as exc:
        raise ConfigError(f"{sec.source}: key '{sec.path(key)}': EDS file {path} "
                          f"{'not found' if isinstance(exc, FileNotFoundError) else 'unreadable'}; "
                          "expected an EDS or DCF file (a path relative to the config file)") from None
    try:
        return _load_od(str(path), mtime)
    except Exception as exc:    # noqa: BLE001 - canopen's parser raises many kinds
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError(f"{sec.source}: key '{sec.path(key)}': {path} is not a usable EDS or "
                          f"DCF file ({text}); expected a CiA 306 electronic data sheet") from None


def _variable(od, index: int, subindex: int):
    try:
        return od.get_variable(index, subindex)
    except (KeyError, TypeError):
        return None


def _parse_object(sec: Section, key: str, value: Any) -> tuple[int, int]:
    """An object as ``0x6041`` (sub 0) or ``"0x6099:01"``."""
    if isinstance(value, int) and not isinstance(value, bool) and 0 < value <= 0xFFFF:
        return value, 0
    match = _OBJECT_TEXT.match(value) if isinstance(value, str) else None
    if match is None:
        raise sec.error(key, value, "an object index like 0x6041 or \"0x6099:01\" (index:subindex)")
    return int(match.group(1), 16), int(match.group(2) or "0", 16)


# --------------------------------------------------------------------------- per-axis parts
def _parse_identity(sec: Section) -> DriveIdentity:
    """``identity: {vendor_id, product_code}`` (0x1018:01 and :02, unsigned 32 bit)."""
    ident = sec.section("identity")
    values = []
    for name in ("vendor_id", "product_code"):
        value = ident.integer(name, minimum=0)
        if value > 0xFFFFFFFF:
            raise ident.error(name, value, "an unsigned 32-bit integer (0..0xFFFFFFFF)")
        values.append(value)
    ident.finish()
    return DriveIdentity(*values)


def _parse_homing(a: Section) -> HomingConfig | None:
    """``homing: none`` or ``homing: {method, offset, speed_switch, speed_zero, acceleration,
    timeout_s}``; the speeds and the acceleration may be left out for methods 35 and 37."""
    raw = a.raw("homing", "none")
    if raw == "none":
        return None
    if not isinstance(raw, dict):
        raise a.error("homing", raw, "'none' (absolute encoder) or a mapping with a CiA 402 "
                      "homing method: {method, offset, speed_switch, speed_zero, acceleration, timeout_s}")
    h = a.section("homing")
    method = h.integer("method")
    if method not in HOMING_METHODS:
        raise h.error("method", method, "a CiA 402 homing method (0x6098): 1..14, 17..30, 33, 34, "
                      "35 or 37")
    current = method in HOMING_AT_CURRENT_POSITION
    speeds = dict(default=0.0) if current else {}
    homing = HomingConfig(method, h.number("offset", default=0.0),
                          h.number("speed_switch", positive=not current, non_negative=current, **speeds),
                          h.number("speed_zero", positive=not current, non_negative=current, **speeds),
                          h.number("acceleration", positive=not current, non_negative=current, **speeds),
                          h.number("timeout_s", positive=True))
    h.finish()
    return homing


def _parse_sdo(a: Section, od, eds: Path) -> tuple[SdoSetting, ...]:
    """``sdo: [{index, subindex, value}, ...]``: objects of the EDS, writable, value in range."""
    raw = a.raw("sdo", [])
    if not isinstance(raw, list):
        raise a.error("sdo", raw, "a list of {index, subindex, value} writes")
    out = []
    for k, item in enumerate(raw):
        w = Section(a.source, f"{a.path('sdo')}[{k}]", item)
        setting = SdoSetting(w.integer("index", minimum=1), w.integer("subindex", minimum=0, default=0),
                             w.integer("value"))
        w.finish()
        var = _variable(od, setting.index, setting.subindex)
        if var is None:
            raise w.error("index", setting.where, f"an object of the axis's EDS ({eds.name})")
        if var.access_type not in _WRITABLE:
            raise w.error("index", setting.where, f"a writable object (the EDS gives it access "
                          f"'{var.access_type}')")
        lo, hi = _value_range(var)
        if lo is not None and not lo <= setting.value <= hi:
            raise w.error("value", setting.value, f"a value of {setting.where}'s data type in {lo}..{hi}")
        out.append(setting)
    return tuple(out)


def _value_range(var) -> tuple[int | None, int | None]:
    """The integer range of an object's data type (None, None: not an integer type)."""
    bits = len(var)
    if var.data_type in (0x1, 0x5, 0x6, 0x7, 0x1B) or var.data_type in range(0x16, 0x1B):
        return 0, 2 ** bits - 1
    if var.data_type in (0x2, 0x3, 0x4, 0x15) or var.data_type in range(0x10, 0x15):
        return -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
    return None, None


def _parse_pdo(a: Section, od) -> tuple[PdoMap, ...] | None:
    """``pdo: {rpdo1: [objects], ..., tpdo4: [objects]}``; left out: the default layout."""
    if not a.has("pdo"):
        return None
    p = a.section("pdo")
    maps = []
    for kind, comms in (("RPDO", OD_RPDO_COMM_ALL), ("TPDO", OD_TPDO_COMM_ALL)):
        for number, comm in enumerate(comms, 1):
            key = f"{kind.lower()}{number}"
            if not p.has(key):
                p.raw(key, None)
                continue
            maps.append(_parse_one_pdo(p, key, kind, number, comm, od))
    p.finish()
    return tuple(maps)


def _parse_one_pdo(p: Section, key: str, kind: str, number: int, comm: int, od) -> PdoMap:
    raw = p.raw(key)
    if not isinstance(raw, list) or not raw:
        raise p.error(key, raw, "a non-empty list of objects, e.g. [0x6041, 0x6064]")
    if _variable(od, comm, 1) is None or comm + PDO_MAPPING_OFFSET not in od:
        raise p.error(key, raw, f"a PDO the EDS has (it lacks 0x{comm:04X} or "
                      f"0x{comm + PDO_MAPPING_OFFSET:04X})")
    capacity = len(od[comm + PDO_MAPPING_OFFSET]) - 1
    objects = []
    for k, item in enumerate(raw):
        index, sub = _parse_object(p, f"{key}[{k}]", item)
        var = _variable(od, index, sub)
        if var is None:
            raise p.error(f"{key}[{k}]", item, "an object of the axis's EDS")
        tpdo_ok, rpdo_ok = _pdo_directions(var)
        if not (tpdo_ok if kind == "TPDO" else rpdo_ok):
            raise p.error(f"{key}[{k}]", item, f"an object the EDS marks mappable into a {kind} "
                          f"(this one: PDOMapping={int(bool(var.pdo_mappable))}, access "
                          f"'{var.access_type}')")
        objects.append(PdoObject(index, sub, len(var)))
    bits = sum(o.bits for o in objects)
    if bits > PDO_MAX_BITS:
        raise p.error(key, raw, f"objects of at most {PDO_MAX_BITS} bits in all (these are {bits})")
    if len(objects) > capacity:
        raise p.error(key, raw, f"at most {capacity} objects (the EDS's 0x{comm + PDO_MAPPING_OFFSET:04X} "
                      "has that many mapping entries)")
    return PdoMap(kind, number, tuple(objects))


def _pdo_directions(var) -> tuple[bool, bool]:
    """(into a TPDO, into an RPDO): PDOMapping=1, then ro/const/rwr TPDO, wo/rww RPDO, rw both."""
    if not var.pdo_mappable:
        return False, False
    access = var.access_type
    return access in ("ro", "const", "rw", "rwr"), access in ("wo", "rw", "rww")


def check_pdo_layout(sec: Section, key: str, maps: tuple[PdoMap, ...], velocity_feedforward: bool,
                     velocity_feedback: bool) -> None:
    """The master's rules for a PDO layout: RPDOs carry only what it writes (0x6040 and 0x607A
    together, 0x60B1 with velocity feed-forward); one TPDO carries 0x6041 and 0x6064
    together, 0x606C is mapped with velocity feedback; each object once."""
    where: dict[tuple[int, int], str] = {}
    for m in maps:
        for o in m.objects:
            if (o.index, o.subindex) in where:
                raise sec.error(key, f"0x{o.index:04X} in {where[(o.index, o.subindex)]} and {m.label}",
                                "each object in one PDO only")
            where[(o.index, o.subindex)] = m.label
            if m.kind == "RPDO" and o.index not in MASTER_WRITES:
                raise sec.error(key, f"0x{o.index:04X} in {m.label}", "RPDOs with only what the master "
                                "writes every cycle: 0x6040, 0x607A, 0x60B1 (other values: sdo:)")
    wanted = {OD_CONTROLWORD: "RPDO", OD_TARGET_POSITION: "RPDO", OD_STATUSWORD: "TPDO",
              OD_POSITION_ACTUAL: "TPDO"}
    if velocity_feedforward:
        wanted[OD_VELOCITY_OFFSET] = "RPDO"
    if velocity_feedback:
        wanted[OD_VELOCITY_ACTUAL] = "TPDO"
    for index, kind in wanted.items():
        if not where.get((index, 0), "").startswith(kind):
            raise sec.error(key, "a layout without it", f"0x{index:04X} mapped into a {kind}")
    for a, b in ((OD_CONTROLWORD, OD_TARGET_POSITION), (OD_STATUSWORD, OD_POSITION_ACTUAL)):
        if where[(a, 0)] != where[(b, 0)]:
            raise sec.error(key, f"0x{a:04X} in {where[(a, 0)]}, 0x{b:04X} in {where[(b, 0)]}",
                            f"0x{a:04X} and 0x{b:04X} in the same PDO (one sample per cycle)")
    for index, flag, name in ((OD_VELOCITY_OFFSET, velocity_feedforward, "velocity_feedforward"),
                              (OD_VELOCITY_ACTUAL, velocity_feedback, "velocity_feedback")):
        if (index, 0) in where and not flag:
            raise sec.error(key, f"0x{index:04X} in {where[(index, 0)]}",
                            f"0x{index:04X} only with drives.{name}: true")


def default_pdo_layout(velocity_feedforward: bool,
                       velocity_feedback: bool) -> tuple[tuple[str, int, tuple[int, ...]], ...]:
    """The layout used without ``pdo:``, as (kind, number, object indices)."""
    layout = [("RPDO", 1, (OD_CONTROLWORD, OD_TARGET_POSITION)),
              ("TPDO", 1, (OD_STATUSWORD, OD_POSITION_ACTUAL))]
    if velocity_feedforward:
        layout.append(("RPDO", 2, (OD_VELOCITY_OFFSET,)))
    if velocity_feedback:
        layout.append(("TPDO", 2, (OD_VELOCITY_ACTUAL,)))
    return tuple(layout)


def _check_eds_has(a: Section, od, eds: Path, axis: AxisDrive, flags: tuple[bool, bool]) -> None:
    """The EDS has every object the standard configuration, the identity check, the homing and
    (without ``pdo:``) the default PDO layout use."""
    needed = list(STANDARD_OBJECTS)
    if axis.identity is not None:
        needed += [(OD_IDENTITY, 1), (OD_IDENTITY, 2)]
    if axis.homing is not None:
        needed += list(HOMING_OBJECTS)
    for index, sub in needed:
        if _variable(od, index, sub) is None:
            raise a.error("eds", str(eds), f"an EDS with 0x{index:04X}:{sub:02X}, which the "
                          "master uses on every drive (docs/configuration.md lists them)")
    if axis.pdo is not None:
        return
    for kind, number, indices in default_pdo_layout(*flags):
        comm = (OD_RPDO_COMM_ALL if kind == "RPDO" else OD_TPDO_COMM_ALL)[number - 1]
        for index in indices:
            var = _variable(od, index, 0)
            ok = var is not None and _pdo_directions(var)[0 if kind == "TPDO" else 1]
            if not ok or comm + PDO_MAPPING_OFFSET not in od:
                raise a.error("eds", str(eds), f"an EDS whose {kind}{number} can carry "
                              f"0x{index:04X} (the default PDO layout); or give this axis a pdo: layout")


def _parse_axis(sec: Section, i: int, item: Any, base_dir: Path,
                flags: tuple[bool, bool]) -> AxisDrive:
    a = Section(sec.source, f"{sec.path('axes')}[{i}]", item)
    name = a.string("name")
    if name != AXIS_NAMES[i]:
        raise a.error("name", name, f"'{AXIS_NAMES[i]}' (axes are listed q1..q4 in order)")
    node_id = a.integer("node_id", minimum=1)
    if not node_id <= 127:
        raise a.error("node_id", node_id, "a CANopen node id in 1..127")
    eds = (base_dir / a.string("eds")).resolve() if a.has("eds") else EDS_PATH
    od = load_eds(a, "eds", eds)
    axis = AxisDrive(
        name, node_id, a.number("counts_per_unit", positive=True),
        a.integer("sign", choices=(-1, 1)), a.integer("offset_counts"), _parse_homing(a),
        eds=str(eds), sdo=_parse_sdo(a, od, eds), pdo=_parse_pdo(a, od),
        identity=_parse_identity(a) if a.has("identity") else None,
        velocity_counts_per_unit=(a.number("velocity_counts_per_unit", positive=True)
                                  if a.has("velocity_counts_per_unit") else None),
        acceleration_counts_per_unit=(a.number("acceleration_counts_per_unit", positive=True)
                                      if a.has("acceleration_counts_per_unit") else None))
    a.finish()
    _check_eds_has(a, od, eds, axis, flags)
    return axis


def parse_drives(root: Section, base_dir: Path) -> DrivesConfig:
    """``drives:``; relative ``eds:`` paths are resolved against ``base_dir`` (the config's folder)."""
    sec = root.section("drives")
    raw_axes = sec.raw("axes")
    if not isinstance(raw_axes, list) or len(raw_axes) != len(AXIS_NAMES):
        raise sec.error("axes", raw_axes, f"a list of exactly {len(AXIS_NAMES)} axes (q1..q4)")
    flags = (sec.boolean("velocity_feedforward"), sec.boolean("velocity_feedback", default=False))
    axes = [_parse_axis(sec, i, item, base_dir, flags) for i, item in enumerate(raw_axes)]
    ids = [ax.node_id for ax in axes]
    if len(set(ids)) != len(ids):
        raise sec.error("axes", ids, "distinct node ids")
    drives = DrivesConfig(
        sec.number("feedback_period_s", positive=True),
        sec.number("heartbeat_producer_s", positive=True),
        sec.numbers("following_error_window", 4, positive=True),
        sec.boolean("velocity_feedforward"),
        sec.number("sdo_timeout_s", positive=True),
        sec.number("state_timeout_s", positive=True, default=DEFAULT_STATE_TIMEOUT_S),
        tuple(axes),
        sec.boolean("velocity_feedback", default=False),
        sec.integer("master_node_id", minimum=1, default=0x7E),
        sec.number("master_heartbeat_timeout_s", positive=True,    # default: 3 beats, in ms
                   default=round(3000 * sec.number("heartbeat_producer_s", positive=True)) / 1000),
        sec.number("boot_timeout_s", positive=True, default=DrivesConfig.boot_timeout_s),
        sec.integer("sdo_retries", minimum=0, default=DrivesConfig.sdo_retries),
        sec.boolean("fault_reset_on_start", default=DrivesConfig.fault_reset_on_start),
        sec.integer("demand_latency_syncs", minimum=0, default=DrivesConfig.demand_latency_syncs),
        _parse_identity(sec) if sec.has("identity") else None,
        sec.integer("feedback_stale_periods", minimum=1, default=DrivesConfig.feedback_stale_periods))
    for i, ax in enumerate(axes):
        if ax.pdo is not None:
            check_pdo_layout(sec, f"axes[{i}].pdo", ax.pdo, drives.velocity_feedforward,
                             drives.velocity_feedback)
    _check_drive_numbers(sec, drives, ids)
    sec.finish()
    return drives


def _check_drive_numbers(sec: Section, drives: DrivesConfig, ids: list[int]) -> None:
    if drives.sdo_retries > MAX_SDO_RETRIES:
        raise sec.error("sdo_retries", drives.sdo_retries, f"an integer in 0..{MAX_SDO_RETRIES}")
    if drives.demand_latency_syncs > MAX_DEMAND_LATENCY_SYNCS:
        raise sec.error("demand_latency_syncs", drives.demand_latency_syncs,
                        f"an integer in 0..{MAX_DEMAND_LATENCY_SYNCS} (SYNCs from a target to "
                        "the feedback position that follows it)")
    if drives.feedback_stale_periods > MAX_FEEDBACK_STALE_PERIODS:
        raise sec.error("feedback_stale_periods", drives.feedback_stale_periods,
                        f"an integer in 1..{MAX_FEEDBACK_STALE_PERIODS} (feedback periods without "
                        "a TPDO before the drive's feedback is stale and the run quick-stops)")
    # The drives supervise the master by its heartbeat (0x1016): its node id must be free,
    # and the consumer time a whole number of ms (0x1016 bits 0..15) above the producer time.
    if drives.master_node_id > 127 or drives.master_node_id in ids:
        raise sec.error("master_node_id", drives.master_node_id,
                        f"a CANopen node id in 1..127 not used by the axes (they use {ids})")
    timeout_ms = drives.master_heartbeat_timeout_s * 1000
    if not drives.master_heartbeat_timeout_s > drives.heartbeat_producer_s:
        raise sec.error("master_heartbeat_timeout_s", drives.master_heartbeat_timeout_s,
                        f"more than drives.heartbeat_producer_s ({drives.heartbeat_producer_s} s), "
                        "the master's heartbeat period")
    if abs(timeout_ms - round(timeout_ms)) > 1e-6 or round(timeout_ms) > 0xFFFF:
        raise sec.error("master_heartbeat_timeout_s", drives.master_heartbeat_timeout_s,
                        "a whole number of ms up to 65.535 s (0x1016 consumer time)")


def axis_as_dict(axis: AxisDrive) -> dict:
    """An axis as check-config prints it: objects in hex, the PDO layout by PDO, the keys
    left at their defaults left out."""
    out = {"name": axis.name, "node_id": axis.node_id, "counts_per_unit": axis.counts_per_unit,
           "sign": axis.sign, "offset_counts": axis.offset_counts,
           "velocity_counts_per_unit": axis.velocity_factor,
           "acceleration_counts_per_unit": axis.acceleration_factor,
           "homing": "none" if axis.homing is None else dataclasses.asdict(axis.homing),
           "eds": axis.eds}
    if axis.identity is not None:
        out["identity"] = {"vendor_id": f"0x{axis.identity.vendor_id:08X}",
                           "product_code": f"0x{axis.identity.product_code:08X}"}
    if axis.sdo:
        out["sdo"] = [f"{w.where} = {w.value}" for w in axis.sdo]
    out["pdo"] = "default" if axis.pdo is None else {
        m.label: " ".join(f"0x{o.index:04X}:{o.subindex:02X}" for o in m.objects) for m in axis.pdo}
    return out


# --------------------------------------------------------------------------- bus
_BUS_KEYS = ("interface", "channel", "bitrate", "use_python_can_config")


def parse_bus(root: Section) -> BusConfig:
    """``bus:``: interface and channel (optional with ``use_python_can_config: true``), the
    bitrate (always: the bus-load check needs it) and any further ``can.Bus`` keyword."""
    b = root.section("bus")
    own = b.boolean("use_python_can_config", default=False)
    interface = b.string("interface") if b.has("interface") or not own else None
    channel = b.raw("channel", None if own else ...)
    if channel is not None and (isinstance(channel, (bool, list, dict)) or str(channel) == ""):
        raise b.error("channel", channel, "a channel name or number (can0, vcan0, PCAN_USBBUS1, 0)")
    options = {}
    for key in b.data:
        if str(key) not in _BUS_KEYS:
            options[str(key)] = b.raw(key)
    bus = BusConfig(interface, None if channel is None else str(channel),
                    b.integer("bitrate", minimum=1), options, own)
    b.finish()
    return bus


def bus_warnings(cfg_source: str, bus: BusConfig) -> list[str]:
    """An interface python-can does not know (a typo, or a plugin that is not installed)."""
    import can

    if bus.interface is not None and bus.interface not in can.interfaces.VALID_INTERFACES:
        return [f"{cfg_source}: bus.interface {bus.interface!r} is not an interface python-can "
                f"knows (known: {', '.join(sorted(can.interfaces.VALID_INTERFACES))}); a plugin "
                "package may be missing"]
    return []


from athena_hil.config import ConfigError, Section  # noqa: E402  (config imports this module)
