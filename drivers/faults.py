"""Injected faults: what each kind does, what its parameter means, and the spec text.

This module owns the fault vocabulary of the simulated drives and bus:
:data:`FAULT_KINDS` (each :class:`FaultKind` with its documented
:class:`FaultParameter`), :class:`FaultSpec`, the ``KIND@TIME[:NODE][=PARAM]``
text (:func:`parse_fault`, :func:`format_fault`) and :func:`fault_time_warning`.
Every refusal is a :class:`FaultSpecError`, a ``ValueError`` whose message is one
line naming what was wrong and what was expected.  Pure; it imports only
:mod:`.constants`.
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
        param = (f"; =PARAM: {self.parameter.describe()}" if self.parameter is not None
                 else "; no parameter")
        return f"{self.summary}{param}"


def _kinds(*kinds: FaultKind) -> dict[str, FaultKind]:
    return {k.name: k for k in kinds}


FAULT_KINDS: dict[str, FaultKind] = _kinds(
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
