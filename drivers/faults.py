"""Injected faults and drive personalities: what each does, what its parameter means, the spec text.

This module owns the fault vocabulary of the simulated drives and bus:
:data:`FAULT_KINDS` (each :class:`FaultKind` with its documented
:class:`FaultParameter`), :class:`FaultSpec`, the ``KIND@TIME[:NODE][=PARAM]``
text (:func:`parse_fault`, :func:`format_fault`) and :func:`fault_time_warning`.

It also owns the drive personalities, behaviours that real drives show from power-on
and that CiA 301/402 allows (a boot delay, no RTR, a read-only 0x1014, ...):
:data:`PERSONALITIES` (each :class:`Personality` with its :class:`FaultParameter`),
:class:`PersonalitySpec`, the ``NAME[:NODE][=PARAM]`` text (:func:`parse_personality`,
:func:`format_personality`) and :class:`DriveTraits`, what one drive does with the
personalities that apply to it (:func:`drive_traits`).

Every refusal is a :class:`FaultSpecError` (:class:`PersonalitySpecError` for a
personality), a ``ValueError`` whose message is one line naming what was wrong and what
was expected.  Pure; it imports only :mod:`.constants`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

from .constants import EMCY_OVER_CURRENT, STARTUP_OBJECTS

NODE_ID_MIN, NODE_ID_MAX = 1, 127
FOREIGN_NODE_DEFAULT = 0x7F


class FaultSpecError(ValueError):
    """A fault spec that cannot be injected.  The message, ``"<subject>: <problem>"``, is one
    line; ``subject`` names the spec (e.g. ``fault 'emcy@1.0:9'``) and ``problem`` says what
    was found and what was expected, for a caller that names the spec itself."""

    def __init__(self, subject: str, problem: str):
        super().__init__(f"{subject}: {problem}")
        self.subject = subject
        self.problem = problem


@dataclass(frozen=True, slots=True)
class FaultParameter:
    """The parameter of a fault kind: a whole number in ``minimum..maximum`` (and one of
    ``choices`` when given), in ``unit``; ``default`` applies when none is given (None: the
    kind's behaviour without one is described in :attr:`FaultKind.summary`)."""
    meaning: str
    unit: str
    minimum: int
    maximum: int
    default: int | None
    hex: bool = False
    choices: frozenset[int] | None = None

    def show(self, value: int) -> str:
        return f"0x{value:04X}" if self.hex else str(value)

    def describe(self) -> str:
        """E.g. ``the TPDO delay in SYNCs, a whole number in 1..10000 (default 5)``."""
        unit = f" in {self.unit}" if self.unit else ""
        text = (f"{self.meaning}{unit}, a whole number in "
                f"{self.show(self.minimum)}..{self.show(self.maximum)}")
        if self.choices is not None:
            text += " that is one of " + " ".join(self.show(c) for c in sorted(self.choices))
        if self.default is not None:
            text += f" (default {self.show(self.default)})"
        return text

    def problem(self, value: object) -> str | None:
        """Why ``value`` is not a valid parameter, or None."""
        if isinstance(value, bool) or not isinstance(value, int):
            return f"parameter {value!r} is not a whole number; expected {self.describe()}"
        if not self.minimum <= value <= self.maximum or (
                self.choices is not None and value not in self.choices):
            return f"parameter {self.show(value)} is out of range; expected {self.describe()}"
        return None


@dataclass(frozen=True, slots=True)
class FaultKind:
    """One kind of injected fault; ``on_bus`` kinds act on the whole bus and take no node."""
    name: str
    summary: str
    on_bus: bool = False
    parameter: FaultParameter | None = None

    def describe(self) -> str:
        """The kind's summary and, if it takes one, its parameter."""
        return _describe(self.summary, self.parameter)


def _describe(summary: str, parameter: FaultParameter | None) -> str:
    """A fault kind's or a personality's summary, and its parameter if it takes one."""
    param = f"; =PARAM: {parameter.describe()}" if parameter is not None else "; no parameter"
    return f"{summary}{param}"


def _by_name(*kinds):
    """The kinds (fault kinds or personalities) by their names, in the order given."""
    return {k.name: k for k in kinds}


FAULT_KINDS: dict[str, FaultKind] = _by_name(
    FaultKind("emcy", "the drive faults with an EMCY code",
              parameter=FaultParameter("the CiA 301 EMCY error code", "", 0x1000, 0xFFFF,
                                       EMCY_OVER_CURRENT, hex=True)),
    FaultKind("heartbeat_stop", "the drive stops producing heartbeats"),
    FaultKind("tpdo_stop", "the drive stops sending feedback TPDOs"),
    FaultKind("tpdo_delay", "the drive sends its TPDOs late",
              parameter=FaultParameter("the TPDO delay", "SYNCs", 1, 10_000, 5)),
    FaultKind("rpdo_drop", "the drive ignores RPDOs (keeps its last controlword and target)"),
    FaultKind("bus_silence", "every simulated node falls silent (no frame sent, none processed)",
              on_bus=True),
    FaultKind("following_error", "the motor stalls; the following error grows past 0x6065 "
                                 "(EMCY 0x8611)"),
    FaultKind("sdo_refuse", "the drive aborts SDO writes during configure (without PARAM: every "
                            "write; the fault's time is not used)",
              parameter=FaultParameter("the object index of the start-up configuration", "",
                                       0x1000, 0x9FFF, None, hex=True, choices=STARTUP_OBJECTS)),
    FaultKind("position_limit", "the drive reports its position limit reached (EMCY 0x8612) "
                                "and faults"),
    # Faults of the bus and its other participants (no node: the whole bus).
    FaultKind("send_error", "the master's CAN adapter refuses its next frames with "
                            "CanOperationError (transmit queue full)", on_bus=True,
              parameter=FaultParameter("the number of frames refused", "", 1, 10_000, 1)),
    FaultKind("bus_off", "the master's CAN controller goes bus-off: one error frame "
                         "(CAN_ERR_BUSOFF), then every send fails and nothing is received",
              on_bus=True),
    FaultKind("foreign_frames", "a node that is not ours sends a TPDO1, an EMCY and an SDO "
                                "request every 50 SYNCs", on_bus=True,
              parameter=FaultParameter("the foreign node id (neither a drive nor the master)",
                                       "", NODE_ID_MIN, NODE_ID_MAX, FOREIGN_NODE_DEFAULT)),
)
#: Kinds that act on the whole bus and take no node.
BUS_FAULT_KINDS = tuple(name for name, k in FAULT_KINDS.items() if k.on_bus)
#: The parameter each kind uses when none is given.
DEFAULT_PARAMS = {name: k.parameter.default for name, k in FAULT_KINDS.items()
                  if k.parameter is not None and k.parameter.default is not None}


def _spec_problem(kind: str, at_tick: object, node_id: object, param: object) -> str | None:
    """Why these fields make no valid :class:`FaultSpec`, or None."""
    if kind not in FAULT_KINDS:
        return f"unknown kind {kind!r}; known kinds: {', '.join(FAULT_KINDS)}"
    if isinstance(at_tick, bool) or not isinstance(at_tick, int) or at_tick < 0:
        return f"at_tick {at_tick!r}, expected an integer >= 0"
    fault_kind = FAULT_KINDS[kind]
    if node_id is not None:
        if fault_kind.on_bus:
            return f"{kind} acts on the whole bus; it takes no node"
        if (isinstance(node_id, bool) or not isinstance(node_id, int)
                or not NODE_ID_MIN <= node_id <= NODE_ID_MAX):
            return f"node {node_id!r}, expected a node id in {NODE_ID_MIN}..{NODE_ID_MAX}"
    if param is not None:
        if fault_kind.parameter is None:
            return f"{kind} takes no parameter"
        return fault_kind.parameter.problem(param)
    return None


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One injected fault: ``kind`` (see FAULT_KINDS) from tick ``at_tick`` on, at ``node_id``
    (None = every node), with an optional parameter (see :attr:`FaultKind.parameter`)."""
    kind: str
    at_tick: int
    node_id: int | None = None
    param: int | None = None

    def __post_init__(self):
        problem = _spec_problem(self.kind, self.at_tick, self.node_id, self.param)
        if problem is not None:
            raise FaultSpecError(f"fault {self.kind}", problem)

    @property
    def value(self) -> int | None:
        """The parameter, or its default for the kind."""
        return self.param if self.param is not None else DEFAULT_PARAMS.get(self.kind)

    def applies_to(self, node_id: int) -> bool:
        return self.node_id is None or self.node_id == node_id


def parse_fault(text: str, t_s: float, node_ids: Iterable[int] | None = None, *,
                master_node_id: int | None = None) -> FaultSpec:
    """Parse ``KIND@TIME[:NODE][=PARAM]``: TIME in seconds (finite, >= 0, a multiple of t_s),
    NODE one of ``node_ids``, PARAM a whole number (``0x`` hex allowed) in the kind's range
    (:meth:`FaultKind.describe`).  E.g. ``emcy@1.5:3``, ``emcy@1.5:3=0x5441``,
    ``tpdo_delay@2:1=8``, ``bus_silence@1``.

    ``node_ids`` are the configured drives (without them a node is only checked to be in
    1..127); ``master_node_id``, when given, is refused as a foreign node.  Raises
    :class:`FaultSpecError`.
    """
    where = f"fault {text!r}"
    head, eq, param_text = text.partition("=")
    kind, at, rest = head.partition("@")
    kind = kind.strip()
    if not at:
        raise FaultSpecError(where, "expected KIND@TIME[:NODE][=PARAM], e.g. emcy@1.5:3")
    if kind not in FAULT_KINDS:
        raise FaultSpecError(where, f"unknown kind {kind!r}; known kinds: {', '.join(FAULT_KINDS)}")
    time_text, colon, node_text = rest.partition(":")
    tick = _parse_tick(where, time_text.strip(), t_s)
    known = None if node_ids is None else sorted(node_ids)
    node = _parse_node(where, node_text.strip(), known) if colon else None
    param = _parse_param(where, param_text.strip()) if eq else None
    problem = _spec_problem(kind, tick, node, param)
    if problem is None and kind == "foreign_frames":
        problem = _foreign_node_problem(DEFAULT_PARAMS[kind] if param is None else param,
                                        known, master_node_id)
    if problem is not None:
        raise FaultSpecError(where, problem)
    return FaultSpec(kind, tick, node, param)


def parse_fault_for_config(text: str, cfg) -> FaultSpec:
    """:func:`parse_fault` with the period, the drives' node ids and the master's node id
    of a :class:`athena_hil.config.RobotConfig`."""
    return parse_fault(text, cfg.timing.setpoint_period_s, [a.node_id for a in cfg.drives.axes],
                       master_node_id=cfg.drives.master_node_id)


def _parse_tick(where: str, time_text: str, t_s: float) -> int:
    try:
        time_s = float(time_text)
    except ValueError:
        raise FaultSpecError(where, f"time {time_text!r} is not a number of seconds") from None
    if not math.isfinite(time_s) or time_s < 0:
        raise FaultSpecError(where, f"time {time_text!r}, expected a finite time >= 0 s")
    ratio = time_s / t_s
    tick = round(ratio)
    if abs(ratio - tick) > 1e-6 * max(1.0, ratio):
        raise FaultSpecError(where, f"time {time_s:g} s is not a multiple of t_s = {t_s:g} s")
    return tick


def _parse_node(where: str, node_text: str, known: list[int] | None) -> int:
    if not node_text:
        raise FaultSpecError(where, "no node after ':', expected a node id")
    try:
        node = int(node_text, 0)
    except ValueError:
        raise FaultSpecError(where, f"node {node_text!r} is not an integer") from None
    if known is not None and node not in known:
        raise FaultSpecError(where, f"node {node} is not a configured drive (nodes: {known})")
    return node


def _parse_param(where: str, param_text: str) -> int:
    if not param_text:
        raise FaultSpecError(where, "no parameter after '=', expected a whole number")
    try:
        return int(param_text, 0)
    except ValueError:
        raise FaultSpecError(where, f"parameter {param_text!r} is not a whole number "
                             "(decimal, or hex as 0x...)") from None


def _foreign_node_problem(node: int, drives: list[int] | None,
                          master_node_id: int | None) -> str | None:
    if drives is not None and node in drives:
        return f"foreign node {node} is a configured drive (nodes: {drives}); expected another id"
    if master_node_id is not None and node == master_node_id:
        return f"foreign node {node} is the master's node id; expected another id"
    return None


def format_fault(spec: FaultSpec, t_s: float) -> str:
    """The ``KIND@TIME[:NODE][=PARAM]`` text of a spec (inverse of :func:`parse_fault`)."""
    text = f"{spec.kind}@{spec.at_tick * t_s:g}"
    if spec.node_id is not None:
        text += f":{spec.node_id}"
    if spec.param is not None:
        parameter = FAULT_KINDS[spec.kind].parameter
        text += f"=0x{spec.param:X}" if parameter is not None and parameter.hex else f"={spec.param}"
    return text


def fault_time_warning(spec: FaultSpec, duration_ticks: int | None, t_s: float) -> str | None:
    """A one-line warning when ``spec`` comes at or after the end of a run of
    ``duration_ticks`` ticks (it then acts at most on the stop), or None.  ``sdo_refuse``
    acts on the configuration, before the run, whatever its time."""
    if duration_ticks is None or spec.kind == "sdo_refuse" or spec.at_tick < duration_ticks:
        return None
    return (f"fault {format_fault(spec, t_s)} comes at {spec.at_tick * t_s:g} s (tick "
            f"{spec.at_tick}), not before the end of the run at {duration_ticks * t_s:g} s "
            f"(tick {duration_ticks}): it acts at most on the stop, if at all")


# =========================================================================== drive personalities
#: 0x603F of ``power_on_fault`` without a parameter: DC link under-voltage (the motor supply
#: comes up after the logic supply).
POWER_ON_FAULT_DEFAULT = 0x3220
#: The object whose first SDO answer ``lost_sdo_answer`` loses without a parameter: the TPDO1
#: mapping, in the middle of the CiA 301 mapping procedure.
LOST_SDO_ANSWER_DEFAULT = 0x1A00


class PersonalitySpecError(FaultSpecError):
    """A personality spec that cannot be applied (``subject`` names it, e.g.
    ``personality 'boot_delay:9'``)."""


@dataclass(frozen=True, slots=True)
class Personality:
    """One drive personality: what the drive does, and its parameter if it takes one."""
    name: str
    summary: str
    parameter: FaultParameter | None = None

    def describe(self) -> str:
        return _describe(self.summary, self.parameter)


PERSONALITIES: dict[str, Personality] = _by_name(
    Personality("boot_delay", "the drive stays silent in INITIALISATION this long after power-on "
                              "and after an NMT reset node, then sends its boot-up",
                parameter=FaultParameter("the boot time", "ms", 1, 60_000, 2000)),
    Personality("slow_enable", "the first enable operation after power-on (SWITCHED ON -> "
                               "OPERATION ENABLED: commutation, brake release) takes this long",
                parameter=FaultParameter("the time of the first enable", "ms", 1, 60_000, 800)),
    Personality("power_on_fault", "the drive powers up in FAULT with this 0x603F error code; "
                                  "a fault reset clears it",
                parameter=FaultParameter("the CiA 301 error code", "", 0x1000, 0xFFFF,
                                         POWER_ON_FAULT_DEFAULT, hex=True)),
    Personality("no_rtr", "no RTR support: TPDO COB-IDs have bit 30 set, and a write with bit "
                          "30 = 0 is refused with abort 0x06090030"),
    Personality("emcy_cob_id_const", "0x1014 COB-ID EMCY is read-only (const): every write is "
                                     "refused with abort 0x06010002"),
    Personality("factory_tpdos", "TPDO3 (statusword, position actual) and TPDO4 (statusword, "
                                 "velocity actual) are valid from power-on, event-driven "
                                 "(transmission type 255, event timer 100 ms)"),
    Personality("demand_latency", "the target position and velocity offset act this many SYNCs "
                                  "later than the standard's next SYNC",
                parameter=FaultParameter("the extra demand latency", "SYNCs", 1, 100, 1)),
    Personality("sync_watchdog", "in OPERATION ENABLED the drive faults (EMCY 0x8100) when no "
                                 "SYNC has come for this many periods (and a half)",
                parameter=FaultParameter("the periods without SYNC", "periods", 1, 1000, 2)),
    Personality("lost_sdo_answer", "the first SDO request to this object is carried out but "
                                   "never answered (once)",
                parameter=FaultParameter("the object index", "", 0x1000, 0x9FFF,
                                         LOST_SDO_ANSWER_DEFAULT, hex=True)),
    Personality("slow_sdo", "every SDO answer comes this late",
                parameter=FaultParameter("the SDO answer delay", "ms", 1, 10_000, 20)),
)


@dataclass(frozen=True, slots=True)
class PersonalitySpec:
    """One personality ``name`` (see PERSONALITIES) at ``node_id`` (None = every node), with
    an optional parameter (see :attr:`Personality.parameter`)."""
    name: str
    node_id: int | None = None
    param: int | None = None

    def __post_init__(self):
        problem = _personality_problem(self.name, self.node_id, self.param)
        if problem is not None:
            raise PersonalitySpecError(f"personality {self.name}", problem)

    @property
    def value(self) -> int | None:
        """The parameter, or the personality's default."""
        parameter = PERSONALITIES[self.name].parameter
        if self.param is not None or parameter is None:
            return self.param
        return parameter.default

    def applies_to(self, node_id: int) -> bool:
        return self.node_id is None or self.node_id == node_id


def _personality_problem(name: str, node_id: object, param: object) -> str | None:
    if name not in PERSONALITIES:
        return f"unknown personality {name!r}; known personalities: {', '.join(PERSONALITIES)}"
    if node_id is not None and (isinstance(node_id, bool) or not isinstance(node_id, int)
                                or not NODE_ID_MIN <= node_id <= NODE_ID_MAX):
        return f"node {node_id!r}, expected a node id in {NODE_ID_MIN}..{NODE_ID_MAX}"
    if param is not None:
        parameter = PERSONALITIES[name].parameter
        if parameter is None:
            return f"{name} takes no parameter"
        return parameter.problem(param)
    return None


def parse_personality(text: str, node_ids: Iterable[int] | None = None) -> PersonalitySpec:
    """Parse ``NAME[:NODE][=PARAM]``: NODE one of ``node_ids`` (without it: every drive),
    PARAM a whole number (``0x`` hex allowed) in the personality's range
    (:meth:`Personality.describe`).  E.g. ``boot_delay``, ``boot_delay:2=2500``,
    ``power_on_fault:2=0x3220``, ``no_rtr``.  Raises :class:`PersonalitySpecError`."""
    where = f"personality {text!r}"
    head, eq, param_text = text.partition("=")
    name, colon, node_text = head.partition(":")
    name = name.strip()
    if not name:
        raise PersonalitySpecError(where, "expected NAME[:NODE][=PARAM], e.g. boot_delay:2=2500")
    if name not in PERSONALITIES:
        raise PersonalitySpecError(where, f"unknown personality {name!r}; known personalities: "
                                          f"{', '.join(PERSONALITIES)}")
    known = None if node_ids is None else sorted(node_ids)
    try:
        node = _parse_node(where, node_text.strip(), known) if colon else None
        param = _parse_param(where, param_text.strip()) if eq else None
    except FaultSpecError as exc:
        raise PersonalitySpecError(exc.subject, exc.problem) from None
    problem = _personality_problem(name, node, param)
    if problem is not None:
        raise PersonalitySpecError(where, problem)
    return PersonalitySpec(name, node, param)


def parse_personality_for_config(text: str, cfg) -> PersonalitySpec:
    """:func:`parse_personality` with the drives' node ids of a robot configuration."""
    return parse_personality(text, [a.node_id for a in cfg.drives.axes])


def format_personality(spec: PersonalitySpec) -> str:
    """The ``NAME[:NODE][=PARAM]`` text of a spec (inverse of :func:`parse_personality`)."""
    text = spec.name
    if spec.node_id is not None:
        text += f":{spec.node_id}"
    if spec.param is not None:
        parameter = PERSONALITIES[spec.name].parameter
        text += f"=0x{spec.param:X}" if parameter is not None and parameter.hex else f"={spec.param}"
    return text


@dataclass(frozen=True, slots=True)
class DriveTraits:
    """What one simulated drive does beyond the strict minimum of CiA 301/402; the default
    is the strict drive.  Built from the personalities by :func:`drive_traits`."""
    boot_time_s: float = 0.0                   # INITIALISATION at power-on and reset node
    first_enable_s: float = 0.0                # SWITCHED ON -> OPERATION ENABLED, the first time
    power_on_fault: int | None = None          # 0x603F at power-on, in FAULT
    rtr_allowed: bool = True                   # False: TPDO COB-ID bit 30 must be 1
    emcy_cob_id_const: bool = False            # 0x1014 read-only
    factory_tpdos: bool = False                # TPDO3/TPDO4 valid at power-on, event-driven
    demand_latency_syncs: int = 0              # beyond the next SYNC
    sync_watchdog_periods: int | None = None   # fault without SYNC for this long in OPERATION ENABLED
    lost_sdo_index: int | None = None          # the first request to it gets no answer
    sdo_delay_s: float = 0.0                   # every SDO answer this late


_TRAIT_OF = {
    "boot_delay": lambda v: {"boot_time_s": v / 1000},
    "slow_enable": lambda v: {"first_enable_s": v / 1000},
    "power_on_fault": lambda v: {"power_on_fault": v},
    "no_rtr": lambda v: {"rtr_allowed": False},
    "emcy_cob_id_const": lambda v: {"emcy_cob_id_const": True},
    "factory_tpdos": lambda v: {"factory_tpdos": True},
    "demand_latency": lambda v: {"demand_latency_syncs": v},
    "sync_watchdog": lambda v: {"sync_watchdog_periods": v},
    "lost_sdo_answer": lambda v: {"lost_sdo_index": v},
    "slow_sdo": lambda v: {"sdo_delay_s": v / 1000},
}


def drive_traits(node_id: int, specs: Iterable[PersonalitySpec]) -> DriveTraits:
    """The traits of drive ``node_id`` under ``specs``.  A personality given twice for the
    same drive (once for every node and once for it, say) is refused: which one holds would
    be a guess."""
    fields: dict[str, object] = {}
    seen: dict[str, PersonalitySpec] = {}
    for spec in specs:
        if not spec.applies_to(node_id):
            continue
        if spec.name in seen:
            raise PersonalitySpecError(
                f"personality {format_personality(spec)!r}",
                f"{spec.name} is also given as {format_personality(seen[spec.name])!r} for "
                f"node {node_id}; expected each personality once per drive")
        seen[spec.name] = spec
        fields.update(_TRAIT_OF[spec.name](spec.value))
    return DriveTraits(**fields)
