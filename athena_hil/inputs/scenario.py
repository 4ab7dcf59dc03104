"""Scripted space-mouse input: scenario files under ``config/scenarios/``.

A scenario is a list of timed deflection events; each deflection holds until
the next event.  The same schema drives ``tools/paper_figures.py`` and
``athena-hil run``::

    name: paper-table1
    description: ...
    duration_s: 3.0
    initial_tip_mm: [200, 150, -100]   # optional; default from robot.yaml
    events:
      - {time_s: 0.1, deflection: [0.5, 0.0, 0.0]}       # x, y, z in [-1, 1]
      - {time_s: 0.4, deflection: [0.5, 0.0, 0.0, 0.2]}  # optional 4th = twist

A scripted file must be valid as written, so a deflection outside [-1, 1] is
refused here (only live input is clamped, by the command mapper).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from athena_hil.config import CONFIG_DIR, ConfigError, describe_value, load_yaml_file

SCENARIO_DIR = CONFIG_DIR / "scenarios"

_TOP_KEYS = ("name", "description", "duration_s", "initial_tip_mm", "events")
_REQUIRED_TOP = ("name", "description", "duration_s", "events")
_EVENT_KEYS = ("time_s", "deflection")


class ScenarioError(ValueError):
    """A scenario file is unusable.  The message names file, key or event, found and expected."""


@dataclass(frozen=True)
class ScenarioEvent:
    """From ``time_s`` on, the device reads ``deflection`` = (x, y, z, twist), each in [-1, 1]."""
    time_s: float
    deflection: tuple[float, float, float, float]


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; ``events`` are in strictly increasing time order."""
    name: str
    description: str
    duration_s: float
    initial_tip_mm: tuple[float, float, float] | None
    events: tuple[ScenarioEvent, ...]
    source: str


def available_scenarios() -> list[str]:
    """Names of the scenario files in ``config/scenarios/``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def resolve_scenario_path(name_or_path: str) -> Path:
    """A bare name (no separator, no suffix) means ``config/scenarios/<name>.yaml``; else a path."""
    text = str(name_or_path)
    p = Path(text)
    if p.suffix or "/" in text or "\\" in text:
        if not p.is_file():
            raise ScenarioError(f"{p}: scenario file not found")
        return p
    candidate = SCENARIO_DIR / f"{text}.yaml"
    if not candidate.is_file():
        names = ", ".join(available_scenarios()) or "(none)"
        raise ScenarioError(
            f"unknown scenario {text!r}: no file {candidate}; available: {names}")
    return candidate


def load_scenario(name_or_path: str) -> Scenario:
    """Resolve, read and validate a scenario file."""
    path = resolve_scenario_path(name_or_path)
    try:
        data = load_yaml_file(path)
    except ConfigError as exc:      # keep the line/column message, as a scenario error
        raise ScenarioError(str(exc)) from None
    return parse_scenario(data, source=str(path))


def _number(source: str, key: str, value: Any) -> float:
    # bool is an int subclass in Python; "true" is not a deflection.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{source}: key '{key}': found {describe_value(value)}, expected a number")
    x = float(value)
    if not math.isfinite(x):
        raise ScenarioError(
            f"{source}: key '{key}': found {value!r}, expected a finite number (not NaN or inf)")
    return x


def _check_keys(source: str, where: str, data: Mapping, known: tuple[str, ...],
                required: tuple[str, ...]) -> None:
    unknown = sorted(str(k) for k in data if k not in known)
    if unknown:
        raise ScenarioError(f"{source}: unknown key '{where}{unknown[0]}' "
                            f"(known keys here: {', '.join(known)})")
    for k in required:
        if k not in data:
            raise ScenarioError(f"{source}: key '{where}{k}' is missing")


def _parse_event(source: str, i: int, item: Any, duration_s: float) -> ScenarioEvent:
    where = f"events[{i}]"
    if not isinstance(item, Mapping):
        raise ScenarioError(f"{source}: key '{where}': found {describe_value(item)}, "
                            "expected a mapping {time_s: ..., deflection: [x, y, z]}")
    _check_keys(source, f"{where}.", item, _EVENT_KEYS, _EVENT_KEYS)
    t = _number(source, f"{where}.time_s", item["time_s"])
    if t < 0:
        raise ScenarioError(f"{source}: key '{where}.time_s': found {t}, expected a time >= 0 s")
    if t > duration_s:
        raise ScenarioError(f"{source}: key '{where}.time_s': found {t}, "
                            f"expected a time <= duration_s = {duration_s} s")
    raw = item["deflection"]
    if not isinstance(raw, (list, tuple)) or len(raw) not in (3, 4):
        found = (f"a list of {len(raw)} item(s) {list(raw)!r}" if isinstance(raw, (list, tuple))
                 else describe_value(raw))
        raise ScenarioError(f"{source}: key '{where}.deflection': found {found}, "
                            "expected a list of 3 (x, y, z) or 4 (x, y, z, twist) numbers")
    values = [_number(source, f"{where}.deflection[{j}]", v) for j, v in enumerate(raw)]
    for j, v in enumerate(values):
        if not -1.0 <= v <= 1.0:
            raise ScenarioError(f"{source}: key '{where}.deflection[{j}]': found {v}, "
                                "expected a deflection in [-1, 1]")
    if len(values) == 3:
        values.append(0.0)
    return ScenarioEvent(t, tuple(values))


def parse_scenario(data: Any, source: str) -> Scenario:
    """Validate a parsed YAML document and build a :class:`Scenario`."""
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{source}: found {describe_value(data)} at the top level, "
                            f"expected a mapping with keys {', '.join(_TOP_KEYS)}")
    _check_keys(source, "", data, _TOP_KEYS, _REQUIRED_TOP)
    texts = []
    for key in ("name", "description"):
        value = data[key]
        if not isinstance(value, str) or not value.strip():
            raise ScenarioError(f"{source}: key '{key}': found {describe_value(value)}, "
                                "expected a non-empty string")
        texts.append(value)
    duration_s = _number(source, "duration_s", data["duration_s"])
    if duration_s <= 0:
        raise ScenarioError(f"{source}: key 'duration_s': found {duration_s}, expected a time > 0 s")

    tip = None
    if data.get("initial_tip_mm") is not None:
        raw_tip = data["initial_tip_mm"]
        if not isinstance(raw_tip, (list, tuple)) or len(raw_tip) != 3:
            raise ScenarioError(f"{source}: key 'initial_tip_mm': found {describe_value(raw_tip)}, "
                                "expected a list of exactly 3 numbers (x, y, z in mm)")
        tip = tuple(_number(source, f"initial_tip_mm[{j}]", v) for j, v in enumerate(raw_tip))

    raw_events = data["events"]
    if not isinstance(raw_events, list):
        raise ScenarioError(f"{source}: key 'events': found {describe_value(raw_events)}, "
                            "expected a list of {time_s, deflection} events")
    events = tuple(_parse_event(source, i, item, duration_s) for i, item in enumerate(raw_events))
    for i in range(1, len(events)):
        if not events[i].time_s > events[i - 1].time_s:
            raise ScenarioError(
                f"{source}: key 'events[{i}].time_s': found {events[i].time_s}, expected a time "
                f"after events[{i - 1}].time_s = {events[i - 1].time_s} (strictly increasing)")
    return Scenario(texts[0], texts[1], duration_s, tip, events, source)


def event_tick(event: ScenarioEvent, period_s: float) -> int:
    """The first tick at which ``event`` applies: the nearest tick, ``round(time_s / period_s)``."""
    return round(event.time_s / period_s)


def event_ticks(scenario: Scenario, period_s: float) -> list[int]:
    """:func:`event_tick` of every event, in order (non-decreasing: the events are time-ordered)."""
    return [event_tick(e, period_s) for e in scenario.events]


def deflection_at_tick(scenario: Scenario, tick: int, period_s: float,
                       ticks: Sequence[int] | None = None) -> tuple[float, float, float, float]:
    """The deflection the device shows at integer ``tick`` (time ``tick * period_s``).

    Event i applies from tick ``round(time_s / period_s)`` until the next event
    applies; before the first event the deflection is zero.  If two events round
    to the same tick, the later one wins.  ``ticks``: :func:`event_ticks` of the
    scenario at ``period_s``, computed once by a caller that samples it every cycle.
    """
    i = bisect.bisect_right(event_ticks(scenario, period_s) if ticks is None else ticks, tick)
    return scenario.events[i - 1].deflection if i else (0.0, 0.0, 0.0, 0.0)
