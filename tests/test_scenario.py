"""Scenario files: the loader accepts the schema and refuses each kind of bad file specifically."""

from __future__ import annotations

import math

import pytest

from athena_hil.inputs.scenario import (
    Scenario,
    ScenarioError,
    ScenarioEvent,
    deflection_at_tick,
    load_scenario,
    parse_scenario,
    resolve_scenario_path,
)


def _doc(**over):
    doc = {"name": "t", "description": "test", "duration_s": 2.0,
           "events": [{"time_s": 0.1, "deflection": [0.5, 0.0, 0.0]},
                      {"time_s": 0.5, "deflection": [0.0, -0.3, 0.2, 0.7]}]}
    doc.update(over)
    return doc


def test_valid_document_parses_with_twist_default_zero():
    s = parse_scenario(_doc(initial_tip_mm=[1, 2, 3]), "mem.yaml")
    assert s.events[0] == ScenarioEvent(0.1, (0.5, 0.0, 0.0, 0.0))
    assert s.events[1].deflection == (0.0, -0.3, 0.2, 0.7)
    assert s.initial_tip_mm == (1.0, 2.0, 3.0)
    assert s.source == "mem.yaml"


def test_initial_tip_is_optional():
    assert parse_scenario(_doc(), "m").initial_tip_mm is None


def test_paper_table1_file_loads_by_name():
    s = load_scenario("paper-table1")
    assert isinstance(s, Scenario)
    assert [e.time_s for e in s.events] == [0.1, 0.4, 0.7, 1.0, 1.4, 1.8, 1.9, 2.3]
    assert s.duration_s >= 3.0
    assert s.initial_tip_mm == (200.0, 150.0, -100.0)


def test_load_by_path(tmp_path):
    p = tmp_path / "x.yaml"
    p.write_text("name: x\ndescription: d\nduration_s: 1\nevents: []\n")
    assert load_scenario(str(p)).events == ()
    assert resolve_scenario_path(str(p)) == p


def test_unknown_name_lists_available():
    with pytest.raises(ScenarioError, match=r"unknown scenario 'no-such'.*available: .*paper-table1"):
        resolve_scenario_path("no-such")


def test_missing_path():
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario("/nonexistent/dir/s.yaml")


def test_yaml_syntax_error_has_line_and_column(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: x\nevents: [\n  {time_s: 1\n")
    with pytest.raises(ScenarioError, match=r"bad\.yaml: YAML syntax error at line \d+, column \d+"):
        load_scenario(str(p))


@pytest.mark.parametrize("doc, pattern", [
    (_doc(speed=3), r"unknown key 'speed'"),
    ({k: v for k, v in _doc().items() if k != "duration_s"}, r"key 'duration_s' is missing"),
    ({k: v for k, v in _doc().items() if k != "events"}, r"key 'events' is missing"),
    (_doc(name=""), r"key 'name'.*non-empty string"),
    (_doc(duration_s=0), r"key 'duration_s'.*> 0"),
    (_doc(duration_s="3 s"), r"key 'duration_s': found string '3 s', expected a number"),
    (_doc(duration_s=math.inf), r"key 'duration_s'.*finite"),
    (_doc(initial_tip_mm=[1, 2]), r"key 'initial_tip_mm'.*exactly 3"),
    (_doc(initial_tip_mm=[1, 2, True]), r"key 'initial_tip_mm\[2\]': found boolean True"),
    (_doc(events={"time_s": 1}), r"key 'events'.*expected a list"),
    (_doc(events=[3]), r"key 'events\[0\]'.*expected a mapping"),
    (_doc(events=[{"time_s": 0.1, "deflection": [0, 0, 0], "hold": 1}]), r"unknown key 'events\[0\]\.hold'"),
    (_doc(events=[{"deflection": [0, 0, 0]}]), r"key 'events\[0\]\.time_s' is missing"),
    (_doc(events=[{"time_s": 0.1}]), r"key 'events\[0\]\.deflection' is missing"),
    (_doc(events=[{"time_s": -0.1, "deflection": [0, 0, 0]}]), r"events\[0\]\.time_s.*>= 0"),
    (_doc(events=[{"time_s": 2.5, "deflection": [0, 0, 0]}]), r"events\[0\]\.time_s.*<= duration_s"),
    (_doc(events=[{"time_s": 0.5, "deflection": [0, 0, 0]}, {"time_s": 0.5, "deflection": [0, 0, 0]}]),
     r"events\[1\]\.time_s': found 0\.5.*strictly increasing"),
    (_doc(events=[{"time_s": 0.5, "deflection": [0, 0, 0]}, {"time_s": 0.2, "deflection": [0, 0, 0]}]),
     r"events\[1\]\.time_s'.*strictly increasing"),
    (_doc(events=[{"time_s": 0.1, "deflection": [0, 0]}]), r"events\[0\]\.deflection': found a list of 2"),
    (_doc(events=[{"time_s": 0.1, "deflection": [0, 0, 0, 0, 0]}]), r"found a list of 5"),
    (_doc(events=[{"time_s": 0.1, "deflection": 0.5}]), r"events\[0\]\.deflection'.*list of 3"),
    (_doc(events=[{"time_s": 0.1, "deflection": [0, "a", 0]}]),
     r"deflection\[1\]': found string 'a', expected a number"),
    (_doc(events=[{"time_s": 0.1, "deflection": [0, 0, False]}]), r"deflection\[2\]': found boolean False"),
    (_doc(events=[{"time_s": 0.1, "deflection": [0, math.nan, 0]}]), r"deflection\[1\]'.*finite"),
    (_doc(events=[{"time_s": 0.1, "deflection": [1.5, 0, 0]}]), r"deflection\[0\]': found 1\.5.*\[-1, 1\]"),
    (_doc(events=[{"time_s": True, "deflection": [0, 0, 0]}]), r"events\[0\]\.time_s': found boolean"),
    ([1, 2], r"top level"),
])
def test_bad_documents_are_refused_specifically(doc, pattern):
    with pytest.raises(ScenarioError, match=pattern) as info:
        parse_scenario(doc, "file.yaml")
    assert str(info.value).startswith("file.yaml")


def test_deflection_holds_until_next_event_and_is_zero_before_first():
    s = parse_scenario(_doc(), "m")
    period = 0.01
    assert deflection_at_tick(s, 0, period) == (0.0, 0.0, 0.0, 0.0)
    assert deflection_at_tick(s, 9, period) == (0.0, 0.0, 0.0, 0.0)
    assert deflection_at_tick(s, 10, period) == (0.5, 0.0, 0.0, 0.0)     # 0.1 / 0.01 applies at tick 10
    assert deflection_at_tick(s, 49, period) == (0.5, 0.0, 0.0, 0.0)
    assert deflection_at_tick(s, 50, period) == (0.0, -0.3, 0.2, 0.7)
    assert deflection_at_tick(s, 10**6, period) == (0.0, -0.3, 0.2, 0.7)


def test_event_tick_rounds_to_nearest_at_1khz():
    s = parse_scenario(_doc(events=[{"time_s": 0.0104, "deflection": [0.2, 0, 0]}]), "m")
    assert deflection_at_tick(s, 9, 0.001) == (0.0, 0.0, 0.0, 0.0)
    assert deflection_at_tick(s, 10, 0.001) == (0.2, 0.0, 0.0, 0.0)


def test_deflection_with_precomputed_event_ticks_is_the_same(tmp_path):
    """The sampling inputs pass event_ticks() once; the answer is deflection_at_tick's own,
    including events off the tick grid and two events on one tick (the later wins)."""
    from athena_hil.inputs.scenario import event_ticks
    s = parse_scenario({"name": "grid", "description": "off-grid and same-tick events",
                        "duration_s": 1.0,
                        "events": [{"time_s": 0.0104, "deflection": [0.1, 0, 0]},
                                   {"time_s": 0.0149, "deflection": [0.2, 0, 0]},
                                   {"time_s": 0.0151, "deflection": [0.3, 0, 0]},
                                   {"time_s": 0.5, "deflection": [0, 0, 0]}]}, "test")
    for period in (0.01, 0.001):
        ticks = event_ticks(s, period)
        assert ticks == sorted(ticks)
        for tick in range(0, round(1.0 / period) + 2):
            assert deflection_at_tick(s, tick, period, ticks) == deflection_at_tick(s, tick, period)
