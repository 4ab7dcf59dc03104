"""Configuration: the shipped file loads, and every class of error is refused by key."""

from __future__ import annotations

import copy
import math
import re

import pytest
import yaml

from athena_hil import config as C
from athena_hil.cli.main import main


@pytest.fixture(scope="module")
def raw() -> dict:
    return yaml.safe_load(C.DEFAULT_CONFIG_PATH.read_text())


def _refused(raw: dict, edit, *needles: str) -> str:
    data = copy.deepcopy(raw)
    edit(data)
    with pytest.raises(C.ConfigError) as info:
        C.parse_config(data, source="robot-test.yaml")
    msg = str(info.value)
    assert msg.startswith("robot-test.yaml: "), msg
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"
    return msg


def test_shipped_config_has_the_seed_values():
    cfg = C.load_config()
    g = cfg.geometry
    assert (g.l0_mm, g.l1_mm, g.l2_mm, g.l3_mm, g.l4_mm, g.L_mm) == (300, 200, 150, 170, 50, 400)
    t = cfg.timing
    assert (t.setpoint_period_s, t.input_period_s, t.accel_time_s) == (0.01, 0.1, 0.25)
    assert t.ticks_per_input == 10 and t.ticks_per_accel == 25
    assert cfg.command.staircase.levels == (5.0, 10.0)
    assert cfg.command.staircase.a_max == (30.0, 60.0)
    assert cfg.initial_tip_mm == (200.0, 150.0, -100.0)
    assert (cfg.kinematics.s1, cfg.kinematics.s3) == (1, 1)
    assert cfg.limits.placeholder is True
    assert math.isclose(sum(c * c for c in cfg.limits.workspace.cone_axis), 1.0)


def test_placeholder_and_infeasible_level_changes_are_warnings_naming_the_pair():
    cfg = C.load_config()
    assert any("placeholder" in w for w in cfg.warnings)
    # A reversal -10 -> +10 mm/s needs 20 mm/s within dt = 0.25 s at 60 mm/s^2: impossible.
    assert any("-10 -> 10 mm/s" in w for w in cfg.warnings)
    # 0 -> 10 is feasible and must not be flagged.
    assert not any(" 0 -> 10 mm/s" in w for w in cfg.warnings)


@pytest.mark.parametrize("section,key", [
    ("geometry", "l2_mm"), ("timing", "accel_time_s"), ("command", "levels_mm_s"),
    ("watchdog", "det_stop"), ("drives", "axes"), ("bus", "bitrate"),
])
def test_missing_key_is_named(raw, section, key):
    _refused(raw, lambda d: d[section].pop(key), f"'{section}.{key}' is missing")


def test_missing_section_is_named(raw):
    _refused(raw, lambda d: d.pop("limits"), "'limits' is missing")


@pytest.mark.parametrize("path,bad,expected", [
    (("geometry", "l1_mm"), "200", "expected a number"),
    (("timing", "setpoint_period_s"), True, "expected a number"),
    (("kinematics", "fk_max_iterations"), 2.5, "expected an integer"),
    (("loop", "realtime", "freeze_gc"), "yes", "expected true or false"),
    (("loop", "realtime", "enabled"), "yes", "expected auto, true or false"),
    (("geometry",), [1, 2], "expected a mapping"),
])
def test_wrong_type_is_named(raw, path, bad, expected):
    def edit(d):
        node = d
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = bad
    _refused(raw, edit, ".".join(path), expected)


@pytest.mark.parametrize("value", [[200, 150], [200, 150, -100, 1]])
def test_list_of_wrong_length(raw, value):
    _refused(raw, lambda d: d.__setitem__("initial_tip_mm", value),
             "'initial_tip_mm'", "exactly 3 numbers")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_nan_and_inf_refused(raw, value):
    _refused(raw, lambda d: d["geometry"].__setitem__("l3_mm", value),
             "geometry.l3_mm", "finite")
    _refused(raw, lambda d: d["limits"]["joints"]["max_velocity"].__setitem__(2, value),
             "limits.joints.max_velocity[2]", "finite")


@pytest.mark.parametrize("path", [("geometry", "L_mm"), ("timing", "input_period_s"),
                                  ("drives", "heartbeat_producer_s")])
@pytest.mark.parametrize("value", [0, -1.0])
def test_non_positive_lengths_and_times(raw, path, value):
    _refused(raw, lambda d: d[path[0]].__setitem__(path[1], value), ".".join(path), "> 0")


def test_input_period_not_integer_multiple(raw):
    _refused(raw, lambda d: d["timing"].__setitem__("input_period_s", 0.105),
             "timing.input_period_s", "integer multiple")


def test_float_ratio_that_is_an_integer_is_accepted(raw):
    data = copy.deepcopy(raw)
    data["timing"].update(setpoint_period_s=0.001, input_period_s=0.1, accel_time_s=0.25)
    t = C.parse_config(data).timing
    assert (t.ticks_per_input, t.ticks_per_accel) == (100, 250)


@pytest.mark.parametrize("dt", [0.1, 0.05])
def test_accel_time_must_exceed_input_period(raw, dt):
    _refused(raw, lambda d: d["timing"].__setitem__("accel_time_s", dt),
             "timing.accel_time_s", "dt > T_S", "Note 1")


def test_accel_time_must_be_whole_ticks(raw):
    _refused(raw, lambda d: d["timing"].__setitem__("accel_time_s", 0.255),
             "timing.accel_time_s", "integer multiple of t_s")


@pytest.mark.parametrize("key,value", [("levels_mm_s", [10.0, 5.0]), ("levels_mm_s", [5.0, 5.0]),
                                       ("breakpoints", [0.6, 0.1])])
def test_levels_and_breakpoints_strictly_increasing(raw, key, value):
    _refused(raw, lambda d: d["command"].__setitem__(key, value), f"command.{key}",
             "strictly increasing")


@pytest.mark.parametrize("section,key", [("command", "levels_mm_s"),
                                         ("command.twist", "levels_rad_s")])   # twist is off here
def test_levels_the_smoother_cannot_plan_are_refused_not_hung(raw, section, key):
    """Finite but absurd levels (1e300) used to loop for ever in the stretched-transition
    planner (config check, watchdog set-up); now the level key is named."""
    def edit(d):
        sec = d["command"] if section == "command" else d["command"]["twist"]
        sec[key] = [1e300, 2e300]
    assert raw["command"]["twist"]["enabled"] is False
    _refused(raw, edit, f"{section}.{key}", "cannot be planned", "ticks")


def test_breakpoint_beyond_full_deflection(raw):
    _refused(raw, lambda d: d["command"].__setitem__("breakpoints", [0.1, 1.2]),
             "command.breakpoints", "(0, 1]")


def test_hysteresis_wider_than_a_level_band(raw):
    _refused(raw, lambda d: d["command"].__setitem__("hysteresis", 0.1),
             "command.hysteresis", "smallest breakpoint gap")


def test_unknown_key_is_refused(raw):
    _refused(raw, lambda d: d["geometry"].__setitem__("l5_mm", 3.0),
             "unknown key 'geometry.l5_mm'")


def test_interval_order_and_axes(raw):
    _refused(raw, lambda d: d["limits"]["joints"].__setitem__("q1_mm", [100.0, 0.0]),
             "limits.joints.q1_mm", "min < max")
    _refused(raw, lambda d: d["drives"]["axes"][1].__setitem__("node_id", 1),
             "drives.axes", "distinct node ids")
    _refused(raw, lambda d: d["drives"]["axes"][2].__setitem__("sign", 0),
             "drives.axes[2].sign", "one of [-1, 1]")


def test_with_rate_revalidates(raw):
    cfg = C.parse_config(copy.deepcopy(raw))
    fast = cfg.with_rate(1000.0)
    assert fast.timing.ticks_per_input == 100 and fast.timing.input_period_s == 0.1
    with pytest.raises(C.ConfigError, match="integer multiple"):
        cfg.with_rate(30.0)
    with pytest.raises(C.ConfigError, match="rate-hz"):
        cfg.with_rate(float("nan"))


def test_yaml_syntax_error_has_line_and_column(tmp_path):
    bad = tmp_path / "robot.yaml"
    bad.write_text("geometry:\n  l0_mm: [300\n  l1_mm: 200\n")
    with pytest.raises(C.ConfigError, match=r"robot.yaml: YAML syntax error at line \d+, column \d+"):
        C.load_config(bad)


def test_check_config_cli_exit_codes(tmp_path, capsys):
    assert main(["check-config", str(C.DEFAULT_CONFIG_PATH)]) == 0
    out, err = capsys.readouterr()
    assert "u_ticks_per_input: 10" in out and "OK" in err
    assert re.search(r"bus_load: \d+\.\d% of 1000000 bit/s worst case", out)

    data = yaml.safe_load(C.DEFAULT_CONFIG_PATH.read_text())
    data["geometry"]["l1_mm"] = "two hundred"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    assert main(["check-config", str(bad)]) == 2
    out, err = capsys.readouterr()
    assert "geometry.l1_mm" in err and "expected a number" in err
    assert "Traceback" not in err

    assert main(["check-config", str(tmp_path / "missing.yaml")]) == 2
    assert "file not found" in capsys.readouterr().err


# --------------------------------------------------------------------------- loop
def _parsed(raw: dict, edit) -> C.RobotConfig:
    data = copy.deepcopy(raw)
    edit(data)
    return C.parse_config(data, source="robot-test.yaml")


def test_shipped_loop_is_real_time_where_permitted_with_sync_on_the_deadline():
    loop = C.load_config().loop
    assert loop.realtime.mode is C.RealtimeMode.AUTO and loop.realtime.enabled
    assert loop.send_policy is C.SendPolicy.DEADLINE
    rt = loop.realtime
    # the recorder's writer below the loop and the simulator; the receive threads above the loop
    assert (rt.fifo_priority, rt.simulator_priority, rt.bus_receive_priority,
            rt.recorder_priority) == (80, 79, 81, 40)


@pytest.mark.parametrize("value,mode,enabled", [
    ("auto", C.RealtimeMode.AUTO, True), ("AUTO", C.RealtimeMode.AUTO, True),
    (True, C.RealtimeMode.ON, True), ("true", C.RealtimeMode.ON, True),
    (False, C.RealtimeMode.OFF, False), ("false", C.RealtimeMode.OFF, False),
])
def test_realtime_modes(raw, value, mode, enabled):
    rt = _parsed(raw, lambda d: d["loop"]["realtime"].__setitem__("enabled", value)).loop.realtime
    assert rt.mode is mode and rt.enabled is enabled
    assert str(rt.mode) == mode.value              # check-config prints the YAML word


@pytest.mark.parametrize("value", [1, "on", None, [True]])
def test_realtime_mode_refused(raw, value):
    _refused(raw, lambda d: d["loop"]["realtime"].__setitem__("enabled", value),
             "'loop.realtime.enabled'", "expected auto, true or false")


def test_thread_priorities_default_relative_to_the_loop(raw):
    rt = _parsed(raw, lambda d: d["loop"]["realtime"].__setitem__("fifo_priority", 50)).loop.realtime
    assert (rt.simulator_priority, rt.bus_receive_priority, rt.recorder_priority) == (49, 51, 25)
    edges = _parsed(raw, lambda d: d["loop"]["realtime"].__setitem__("fifo_priority", 99))
    assert edges.loop.realtime.bus_receive_priority == 99
    low = _parsed(raw, lambda d: d["loop"]["realtime"].__setitem__("fifo_priority", 1)).loop.realtime
    assert (low.simulator_priority, low.recorder_priority) == (1, 1)


def test_thread_priorities_configurable(raw):
    def edit(d):
        d["loop"]["realtime"].update(simulator_priority=85, bus_receive_priority=90,
                                     recorder_priority=10)
    rt = _parsed(raw, edit).loop.realtime
    assert (rt.fifo_priority, rt.simulator_priority, rt.bus_receive_priority,
            rt.recorder_priority) == (80, 85, 90, 10)


@pytest.mark.parametrize("key,value,says", [
    ("fifo_priority", 0, "a SCHED_FIFO priority in 1..99"),
    ("fifo_priority", 100, "a SCHED_FIFO priority in 1..99"),
    ("simulator_priority", 0, "a SCHED_FIFO priority in 1..99"),
    ("bus_receive_priority", 120, "a SCHED_FIFO priority in 1..99"),
    ("recorder_priority", 2.5, "an integer"),
    ("recorder_priority", 81, "at most loop.realtime.fifo_priority (80)"),
    ("simulator_priority", 30, "'loop.realtime.recorder_priority': found int 40, expected at most "
                               "loop.realtime.simulator_priority (30)"),
])
def test_thread_priorities_refused(raw, key, value, says):
    _refused(raw, lambda d: d["loop"]["realtime"].__setitem__(key, value), says)


@pytest.mark.parametrize("value,policy", [("deadline", C.SendPolicy.DEADLINE),
                                          ("after_compute", C.SendPolicy.AFTER_COMPUTE)])
def test_send_policy(raw, value, policy):
    assert _parsed(raw, lambda d: d["loop"].__setitem__("send_policy", value)).loop.send_policy is policy


def test_send_policy_defaults_to_deadline_when_absent(raw):
    assert _parsed(raw, lambda d: d["loop"].pop("send_policy")).loop.send_policy is C.SendPolicy.DEADLINE


@pytest.mark.parametrize("value", ["later", "", 1, None, ["deadline"]])
def test_send_policy_refused(raw, value):
    _refused(raw, lambda d: d["loop"].__setitem__("send_policy", value),
             "'loop.send_policy'", "expected deadline or after_compute")


def test_simulator_on_loop_cpu(raw):
    assert C.load_config().loop.realtime.simulator_on_loop_cpu is True      # absent: true
    off = _parsed(raw, lambda d: d["loop"]["realtime"].__setitem__("simulator_on_loop_cpu", False))
    assert off.loop.realtime.simulator_on_loop_cpu is False
    _refused(raw, lambda d: d["loop"]["realtime"].__setitem__("simulator_on_loop_cpu", "yes"),
             "'loop.realtime.simulator_on_loop_cpu'", "expected true or false")


# --------------------------------------------------------------------------- drives: bring-up keys
def test_shipped_drives_bring_up_keys():
    d = C.load_config().drives
    assert (d.boot_timeout_s, d.sdo_retries, d.state_timeout_s) == (5.0, 2, 2.0)
    assert (d.fault_reset_on_start, d.demand_latency_syncs, d.identity) == (False, 1, None)
    assert d.feedback_stale_periods == 3


def test_drives_bring_up_keys_default_when_absent(raw):
    def drop(d):
        for key in ("boot_timeout_s", "sdo_retries", "state_timeout_s", "fault_reset_on_start",
                    "demand_latency_syncs", "feedback_stale_periods"):
            d["drives"].pop(key, None)

    d = _parsed(raw, drop).drives
    assert d.boot_timeout_s >= 5.0 and d.state_timeout_s >= 2.0
    assert (d.sdo_retries, d.fault_reset_on_start, d.demand_latency_syncs, d.identity) == (2, False, 1, None)
    assert d.feedback_stale_periods == 3


def test_drives_identity_is_read_as_unsigned_32_bit_numbers(raw):
    d = _parsed(raw, lambda d: d["drives"].update(identity={"vendor_id": 0x9A, "product_code": 0x30924}))
    assert d.drives.identity == C.DriveIdentity(0x9A, 0x30924)


@pytest.mark.parametrize("key,value,says", [
    ("boot_timeout_s", 0, "a number > 0"),
    ("boot_timeout_s", "5 s", "expected a number"),
    ("sdo_retries", -1, "an integer >= 0"),
    ("sdo_retries", 11, "an integer in 0..10"),
    ("sdo_retries", 1.5, "an integer"),
    ("state_timeout_s", -2.0, "a number > 0"),
    ("fault_reset_on_start", "yes", "true or false"),
    ("demand_latency_syncs", 33, "an integer in 0..32"),
    ("demand_latency_syncs", -1, "an integer >= 0"),
    ("feedback_stale_periods", 0, "an integer >= 1"),
    ("feedback_stale_periods", 51, "an integer in 1..50"),
    ("feedback_stale_periods", 2.5, "an integer"),
    ("identity", [1, 2], "a mapping (section)"),
    ("identity", {"vendor_id": 1}, "'drives.identity.product_code' is missing"),
    ("identity", {"vendor_id": 1, "product_code": 2, "revision": 3}, "unknown key 'drives.identity.revision'"),
    ("identity", {"vendor_id": -1, "product_code": 2}, "an integer >= 0"),
    ("identity", {"vendor_id": 0x100000000, "product_code": 2}, "an unsigned 32-bit integer"),
])
def test_drives_bring_up_keys_refused_naming_the_key(raw, key, value, says):
    _refused(raw, lambda d: d["drives"].__setitem__(key, value), says)
    if key != "identity":
        _refused(raw, lambda d: d["drives"].__setitem__(key, value), f"drives.{key}")
