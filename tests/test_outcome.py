"""How a run ended (athena_hil.shell.outcome): the classification of a loop's result, on
hand-made results; the exit statuses, distinct and documented."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from athena_hil.cli.main import build_parser
from athena_hil.core.watchdog import WatchdogEvent
from athena_hil.shell import outcome as oc
from athena_hil.shell.loop import RunResult

README = Path(__file__).resolve().parents[1] / "README.md"

SCENARIO_END = WatchdogEvent(300, "stop_requested", "scenario complete")
SIGINT = WatchdogEvent(120, "stop_requested", "SIGINT")
STOPPED = WatchdogEvent(330, "stopped", "at rest after the controlled stop")


def _result(*events: WatchdogEvent, stop: WatchdogEvent | None = None) -> RunResult:
    """A loop result whose stop latched on ``stop`` (default: the first event that stops)."""
    if stop is None:
        stop = next((e for e in events if e.kind not in ("slowdown", "slowdown_end", "stopped",
                                                         "input_clamped", "drive_unexpected_frame")),
                    None)
    return RunResult(events=list(events), stop_event=stop)


def test_the_scenario_end_is_completed_and_exit_0():
    o = oc.classify(_result(WatchdogEvent(10, "slowdown", "box.x_max: ..."), SCENARIO_END, STOPPED))
    assert (o.outcome, o.category, o.first_fault, o.exit_code) == ("completed", "scenario", None, 0)
    assert o.as_json() == {"outcome": "completed", "stop_category": "scenario", "first_fault": None,
                           "record_complete": True, "exit_code": 0}


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_a_signal_is_an_operator_stop_and_exit_0(signal_name):
    o = oc.classify(_result(WatchdogEvent(50, "stop_requested", signal_name), STOPPED))
    assert (o.outcome, o.category, o.first_fault, o.exit_code) == ("operator_stop", "operator", None, 0)


@pytest.mark.parametrize("kind,category", [
    ("drive_emcy", "drive"), ("drive_fault", "drive"), ("drive_heartbeat_lost", "drive"),
    ("drive_feedback_stale", "drive"), ("drive_following_error", "drive"),
    ("drive_state_error", "drive"), ("drive_limit_refused", "drive"),
    ("drive_bus_off", "bus"), ("drive_send_error", "bus"),
    ("input_fault", "input"), ("overruns", "overruns"),
    ("non_finite", "watchdog"), ("unreachable", "watchdog"), ("joint_limit", "watchdog"),
    ("singularity", "watchdog"), ("det_sign_change", "watchdog"),
    ("joint_velocity_limit", "watchdog"), ("joint_acceleration_limit", "watchdog"),
    ("setpoint_refused", "watchdog"), ("stop_timeout", "watchdog"),
])
def test_each_fault_kind_is_a_fault_stop_of_its_category(kind, category):
    node = 3 if kind.startswith("drive_") else None
    fault = WatchdogEvent(101, kind, "what happened", node)
    o = oc.classify(_result(WatchdogEvent(5, "slowdown", "det_A: ..."), fault))
    assert (o.outcome, o.category, o.exit_code) == ("fault_stop", category, oc.EXIT_FAULT_STOP)
    assert o.first_fault == oc.FirstFault(kind, node, 101, "what happened")
    assert o.as_json()["first_fault"] == {"kind": kind, "node_id": node, "tick": 101,
                                          "detail": "what happened"}


def test_the_first_fault_is_reported_not_the_last():
    emcy = WatchdogEvent(101, "drive_emcy", "node 2 (q2): EMCY 0x2310", 2)
    fault = WatchdogEvent(101, "drive_fault", "node 2 (q2): FAULT", 2)
    lost = WatchdogEvent(140, "drive_heartbeat_lost", "node 4 (q4)", 4)
    o = oc.classify(_result(emcy, fault, lost))
    assert o.first_fault.kind == "drive_emcy" and o.first_fault.node_id == 2


def test_a_fault_during_the_final_stop_still_makes_a_fault_stop():
    """The scenario had ended and the controlled stop was under way when a drive faulted:
    the run did not end as asked."""
    late = WatchdogEvent(310, "drive_fault", "node 1 (q1): FAULT", 1)
    o = oc.classify(_result(SCENARIO_END, late, stop=SCENARIO_END))
    assert (o.outcome, o.category, o.exit_code) == ("fault_stop", "drive", oc.EXIT_FAULT_STOP)
    assert o.first_fault.tick == 310


def test_events_that_only_report_are_no_faults():
    harmless = [WatchdogEvent(1, k, "-") for k in ("input_non_finite", "input_clamped", "input_stale",
                                                  "input_resumed", "slowdown", "slowdown_end")]
    foreign = WatchdogEvent(2, "drive_unexpected_frame", "CAN id 0x1FF", None)
    o = oc.classify(_result(*harmless, foreign, SCENARIO_END, STOPPED, stop=SCENARIO_END))
    assert (o.outcome, o.exit_code, o.first_fault) == ("completed", 0, None)
    assert oc.fault_category("drive_unexpected_frame") is None
    assert oc.fault_category("drive_something_new") == "drive"     # unknown: quick stop, a fault
    assert oc.fault_category("a_kind_nobody_knows") == "watchdog"


def test_a_recorder_failure_is_a_fault_stop_with_its_own_exit_status():
    failed = WatchdogEvent(77, "stop_requested", "recorder failed: writing trajectory.csv: disk full")
    o = oc.classify(_result(failed, STOPPED), record_complete=False)
    assert (o.outcome, o.category, o.exit_code) == ("fault_stop", "recorder", oc.EXIT_RECORDER_FAILURE)
    assert o.first_fault.kind == "stop_requested" and "disk full" in o.first_fault.detail


def test_an_incomplete_record_changes_exit_0_but_not_a_fault_stop():
    done = oc.classify(_result(SCENARIO_END, STOPPED), record_complete=False)
    assert (done.outcome, done.record_complete, done.exit_code) == ("completed", False,
                                                                    oc.EXIT_RECORDER_FAILURE)
    fault = oc.classify(_result(WatchdogEvent(9, "overruns", "5 in a row")), record_complete=False)
    assert fault.exit_code == oc.EXIT_FAULT_STOP and not fault.record_complete
    ok = oc.classify(_result(SIGINT, STOPPED))
    assert ok.with_record_incomplete().exit_code == oc.EXIT_RECORDER_FAILURE
    assert ok.with_record_incomplete().record_complete is False
    assert oc.classify(_result(WatchdogEvent(9, "unreachable", "-"))).with_record_incomplete() \
        .exit_code == oc.EXIT_FAULT_STOP


def test_a_loop_that_ended_without_a_latched_stop_is_not_a_success():
    o = oc.classify(RunResult())
    assert (o.outcome, o.category, o.exit_code) == ("fault_stop", "loop", oc.EXIT_FAULT_STOP)


def test_a_refused_start():
    o = oc.refused("drive")
    assert (o.outcome, o.category, o.exit_code, o.first_fault) == ("refused", "drive", 5, None)
    assert "refused (drive)" in o.describe() and "exit 5" in o.describe()


def test_an_interrupted_start_is_an_operator_stop_of_the_start_with_exit_130():
    o = oc.interrupted_start()
    assert (o.outcome, o.category, o.exit_code, o.first_fault) == ("operator_stop", "start", 130, None)
    assert o.with_disable_unconfirmed("node 2 (q2): no disabled state").exit_code == oc.EXIT_FAULT_STOP


def test_describe_names_the_first_fault_and_its_node():
    o = oc.classify(_result(WatchdogEvent(101, "drive_emcy", "EMCY 0x2310", 2)))
    assert o.describe() == "fault_stop (drive); first fault drive_emcy node 2 at tick 101: EMCY 0x2310; exit 4"


# --------------------------------------------------------------------------- documented codes
def test_every_exit_status_is_distinct():
    codes = [code for code, _ in oc.RUN_EXIT_CODES] + [oc.EXIT_INTERRUPTED, 3]
    assert len(codes) == len(set(codes))
    assert 1 not in codes     # Python's own status for an uncaught exception


def _help(*argv: str) -> str:
    parser = build_parser()
    if argv:
        sub = next(a for a in parser._actions if a.dest == "command")
        parser = sub.choices[argv[0]]
    return " ".join(parser.format_help().split())


def test_run_help_documents_every_exit_status():
    text = _help("run")
    for code, meaning in oc.RUN_EXIT_CODES:
        assert f"{code} {' '.join(meaning.split())}" in text
    assert f"{oc.EXIT_INTERRUPTED} interrupted" in text
    top = _help()
    for code in (0, 2, 3, 4, 5, 6, 130):
        assert re.search(rf"\b{code} \w", top), code


def test_readme_has_an_exit_codes_section_after_commands_listing_every_status():
    text = README.read_text()
    headings = re.findall(r"^## (.+)$", text, flags=re.M)
    assert headings[headings.index("Commands") + 1] == "Exit codes"
    section = text.split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    for code in [c for c, _ in oc.RUN_EXIT_CODES] + [3, oc.EXIT_INTERRUPTED]:
        assert re.search(rf"^\| `?{code}`? \|", section, flags=re.M), code
    for word in ("completed", "operator_stop", "fault_stop", "refused", "first_fault", "stop_category"):
        assert word in section
