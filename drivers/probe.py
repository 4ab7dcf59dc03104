"""What ``athena-hil probe`` reads from each node: records, and the reads that fill them.

This module owns :class:`NodeProbe` (one node: NMT state and heartbeat, 0x1000, the identity
0x1018, the CiA 402 state, 0x603F, 0x1001, the error history 0x1003, the supported modes
0x6502 and :class:`ObjectCheck` per configured object) and :func:`probe_node`, which fills
one from SDO uploads alone: it writes nothing, sends no NMT command, no PDO, no SYNC and so
never enables a drive.  The heartbeat is what the caller heard on the bus.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from .configuration import NodePlan, SdoNoAnswer, SdoPort, SdoRefused
from .constants import (
    ABORT_MEANING,
    COB_INVALID,
    NMT_STATE_NAMES,
    OD_DEVICE_TYPE,
    OD_ERROR_CODE,
    OD_ERROR_REGISTER,
    OD_IDENTITY,
    OD_PRODUCER_HEARTBEAT,
    OD_STATUSWORD,
    PDO_COB_ID,
    PDO_TRANSMISSION_TYPE,
)
from .states import OD_SUPPORTED_DRIVE_MODES, describe_statusword

OD_ERROR_HISTORY = 0x1003
#: 0x6502 bit -> the CiA 402 mode it says the drive supports.
MODE_BITS = {0: "pp", 1: "vl", 2: "pv", 3: "tq", 5: "hm", 6: "ip", 7: "csp", 8: "csv", 9: "cst"}


@dataclass(frozen=True, slots=True)
class ObjectCheck:
    """One configured object read back: what the configuration wants, what the drive holds."""
    where: str                  # e.g. "0x6060 modes of operation"
    expected: int
    found: int | None           # None: not readable (``note`` says why)
    note: str = ""

    @property
    def as_configured(self) -> bool:
        return self.found == self.expected


@dataclass(frozen=True, slots=True)
class NodeProbe:
    """What one node answered; None where it did not (``errors`` says why)."""
    node_id: int
    axis: str | None                    # the configured axis, or None for a scanned node
    answers_sdo: bool
    nmt_state: str | None               # from its heartbeat
    heartbeat_period_s: float | None    # the mean period of the heartbeats heard
    heartbeat_producer_ms: int | None   # 0x1017
    device_type: int | None             # 0x1000
    vendor_id: int | None               # 0x1018:01
    product_code: int | None            # 0x1018:02
    revision: int | None                # 0x1018:03
    serial: int | None                  # 0x1018:04
    statusword: int | None              # 0x6041
    error_code: int | None              # 0x603F
    error_register: int | None          # 0x1001
    error_history: tuple[int, ...] | None   # 0x1003:01.. (newest first)
    supported_modes: int | None         # 0x6502
    objects: tuple[ObjectCheck, ...] = ()
    errors: tuple[str, ...] = ()

    @property
    def cia402_state(self) -> str | None:
        return None if self.statusword is None else describe_statusword(self.statusword)

    @property
    def modes(self) -> list[str]:
        if self.supported_modes is None:
            return []
        return [name for bit, name in MODE_BITS.items() if self.supported_modes >> bit & 1]

    def as_json(self) -> dict:
        out = asdict(self)
        out["cia402_state"] = self.cia402_state
        out["modes"] = self.modes
        out["objects"] = [{**asdict(o), "as_configured": o.as_configured} for o in self.objects]
        out["error_history"] = None if self.error_history is None else list(self.error_history)
        out["errors"] = list(self.errors)
        return out


class _Reader:
    """SDO uploads that collect why a read failed instead of raising."""

    def __init__(self, port: SdoPort):
        self.port = port
        self.errors: list[str] = []

    def read(self, index: int, subindex: int = 0, what: str = "") -> int | None:
        try:
            return self.port.read(index, subindex)
        except SdoRefused as exc:
            meaning = ABORT_MEANING.get(exc.code, "abort")
            self.errors.append(f"0x{index:04X}:{subindex:02X} {what}: refused, 0x{exc.code:08X} "
                               f"({meaning})")
        except SdoNoAnswer:
            self.errors.append(f"0x{index:04X}:{subindex:02X} {what}: no answer")
        return None


def probe_node(port: SdoPort, node_id: int, *, axis: str | None = None, plan: NodePlan | None = None,
               nmt_state: int | None = None, heartbeat_period_s: float | None = None) -> NodeProbe:
    """Read one node (uploads only; see the module docstring).  ``plan``: the node's
    configuration, whose objects are read back into :attr:`NodeProbe.objects`."""
    r = _Reader(port)
    device_type = r.read(OD_DEVICE_TYPE, 0, "device type")
    answers = device_type is not None or not r.errors[-1].endswith("no answer")
    if not answers:
        unread = dict.fromkeys(("heartbeat_producer_ms", "device_type", "vendor_id", "product_code",
                                "revision", "serial", "statusword", "error_code", "error_register",
                                "error_history", "supported_modes"))
        return NodeProbe(node_id, axis, False, _nmt_name(nmt_state), heartbeat_period_s, **unread,
                         errors=("no SDO answer to a read of 0x1000",))
    identity = [r.read(OD_IDENTITY, k, name) for k, name in
                ((1, "vendor id"), (2, "product code"), (3, "revision"), (4, "serial number"))]
    count = r.read(OD_ERROR_HISTORY, 0, "number of errors")
    history = None if count is None else tuple(
        v for k in range(1, min(count, 254) + 1)
        if (v := r.read(OD_ERROR_HISTORY, k, "error field")) is not None)
    objects = _read_back(port, plan) if plan is not None else ()
    return NodeProbe(node_id, axis, True, _nmt_name(nmt_state), heartbeat_period_s,
                     r.read(OD_PRODUCER_HEARTBEAT, 0, "producer heartbeat time"), device_type,
                     *identity, r.read(OD_STATUSWORD, 0, "statusword"),
                     r.read(OD_ERROR_CODE, 0, "error code"), r.read(OD_ERROR_REGISTER, 0, "error register"),
                     history, r.read(OD_SUPPORTED_DRIVE_MODES, 0, "supported drive modes"),
                     objects, tuple(r.errors))


def _nmt_name(state: int | None) -> str | None:
    return None if state is None else NMT_STATE_NAMES.get(state, f"0x{state:02X}")


def _read_back(port: SdoPort, plan: NodePlan) -> tuple[ObjectCheck, ...]:
    """Each object the configuration writes, read back: the PDOs (COB-ID valid with its
    identifier, transmission type, mapping) and the other objects."""
    checks: list[ObjectCheck] = []

    def check(index: int, subindex: int, name: str, expected: int, mask: int = 0xFFFFFFFF) -> None:
        where = f"0x{index:04X}:{subindex:02X} {name}"
        try:
            found = port.read(index, subindex)
        except SdoRefused as exc:
            checks.append(ObjectCheck(where, expected, None, f"refused 0x{exc.code:08X}"))
            return
        except SdoNoAnswer:
            checks.append(ObjectCheck(where, expected, None, "no answer"))
            return
        checks.append(ObjectCheck(where, expected & mask, found & mask))

    for pdo in plan.pdos:
        if not pdo.used:
            check(pdo.comm, PDO_COB_ID, f"{pdo.label} COB-ID (invalid)", COB_INVALID, COB_INVALID)
            continue
        check(pdo.comm, PDO_COB_ID, f"{pdo.label} COB-ID", pdo.cob_id, COB_INVALID | 0x7FF)
        check(pdo.comm, PDO_TRANSMISSION_TYPE, f"{pdo.label} transmission type", pdo.transmission)
        check(pdo.mapping, 0, f"{pdo.label} mapped objects", len(pdo.entries))
        for k, entry in enumerate(pdo.entries, start=1):
            check(pdo.mapping, k, f"{pdo.label} mapping {k}", entry)
    for w in plan.writes:
        if w.verify:
            check(w.index, w.sub, w.name, w.wanted(None), ~w.keep_bits & 0xFFFFFFFF)
    return tuple(checks)
