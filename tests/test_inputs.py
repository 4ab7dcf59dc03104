"""Input sources: the space mouse through pyspacemouse's real parser, scenarios, replay, make_input.

The space mouse tests feed pyspacemouse's own ``SpaceMouseDevice`` from the
in-memory HID transport of ``tests/hid_fixtures.py``: the only mock here,
standing in for the USB device that cannot exist on this machine.
"""

from __future__ import annotations

import csv
import math

import pyspacemouse
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyspacemouse import AxisConvention, apply_axis_convention, get_device_specs

from athena_hil.config import load_config
from athena_hil.inputs.scenario import Scenario, ScenarioEvent, load_scenario
from athena_hil.inputs.sources import (
    DEFAULT_SCENARIO,
    UDEV_RULE,
    ZERO_DEFLECTION,
    InputError,
    InputSample,
    ReplayInput,
    ScenarioInput,
    SpaceMouseInput,
    make_input,
)
from tests.hid_fixtures import (
    COMBINED_LAYOUT_DEVICES,
    FakeHIDDevice,
    buttons_report,
    combined_report,
    open_fake_spacemouse,
    rotation_report,
    translation_report,
)

AXIS_SCALE = 350.0      # devices.toml axis_scale of every listed device
TIMEOUT_S = 0.5


def _mouse_input(device_name: str = "SpaceNavigator", timeout_s: float = TIMEOUT_S):
    hid = FakeHIDDevice(device_name)
    src = SpaceMouseInput(timeout_s, device_factory=lambda: open_fake_spacemouse(hid))
    src.open(0.0)
    return hid, src


def _hid_z_up(x=0, y=0, z=0, rz=0):
    """Expected deflection from raw HID counts, by the HID_Z_UP definition in pyspacemouse's
    docs: X = +HID_x, Y = -HID_y, Z = -HID_z, yaw = -HID_Rz."""
    return (x / AXIS_SCALE, -y / AXIS_SCALE, -z / AXIS_SCALE, -rz / AXIS_SCALE)


# --------------------------------------------------------------------------- the fixture itself
@pytest.mark.parametrize("name", sorted(get_device_specs()))
def test_fixture_report_layout_matches_devices_toml(name):
    hid_spec = apply_axis_convention(get_device_specs()[name], AxisConvention.HID)
    combined = name in COMBINED_LAYOUT_DEVICES
    rot_channel, rot_byte = (1, 7) if combined else (2, 1)
    expected = {"x": (1, 1), "y": (1, 3), "z": (1, 5),
                "roll": (rot_channel, rot_byte), "pitch": (rot_channel, rot_byte + 2),
                "yaw": (rot_channel, rot_byte + 4)}
    for axis, (channel, byte1) in expected.items():
        m = hid_spec.mappings[axis]
        assert (m.channel, m.byte1, m.byte2, m.scale) == (channel, byte1, byte1 + 1, 1), axis
    assert all(b.channel == 3 for b in hid_spec.button_specs)
    assert hid_spec.axis_scale == AXIS_SCALE


def test_pyspacemouse_read_parses_one_report_per_call():
    # The pitfall the drain exists for: a plain read() returns a stale state.
    hid = FakeHIDDevice()
    mouse = open_fake_spacemouse(hid)
    hid.push(translation_report(35, 0, 0), translation_report(70, 0, 0), translation_report(0, 0, 0))
    assert mouse.read().x == pytest.approx(0.1)
    assert len(hid.queue) == 2


# --------------------------------------------------------------------------- axis mapping
@pytest.mark.parametrize("device_name", ["SpaceNavigator", "SpaceMouseCompact", "SpaceMouseProWireless"])
def test_axis_mapping_and_signs_hid_z_up(device_name):
    hid, src = _mouse_input(device_name)
    raw = dict(x=350, y=175, z=-70, rz=105)
    if device_name in COMBINED_LAYOUT_DEVICES:
        hid.push(combined_report(raw["x"], raw["y"], raw["z"], 300, -300, raw["rz"]))
    else:
        hid.push(translation_report(raw["x"], raw["y"], raw["z"]), rotation_report(300, -300, raw["rz"]))
    s = src.sample(0, 0.0)
    assert s.fault is None
    assert s.deflection == pytest.approx(_hid_z_up(**raw))
    # Right (+x) stays +x; toward the user (+HID y) is -y; pushing down (+HID z) is -z;
    # clockwise from above (+HID Rz) is negative twist.
    assert s.deflection[0] > 0 and s.deflection[1] < 0 and s.deflection[2] > 0 and s.deflection[3] < 0
    assert all(type(v) is float for v in s.deflection)


def test_deflection_is_not_clamped():
    hid, src = _mouse_input()
    hid.push(translation_report(-700, 0, 0))       # beyond the nominal +-350 counts
    assert src.sample(0, 0.0).deflection[0] == pytest.approx(-2.0)


def test_rotations_other_than_twist_and_buttons_do_not_move():
    hid, src = _mouse_input()
    hid.push(rotation_report(350, -350, 0), buttons_report(0b11))
    s = src.sample(0, 0.0)
    assert s.deflection == ZERO_DEFLECTION
    assert s.reports_drained == 2


# --------------------------------------------------------------------------- drain
def test_backlog_of_1000_reports_is_drained_in_one_sample():
    hid, src = _mouse_input()
    reports = []
    for i in range(998):
        # Repeated identical reports too: a held hand sends the same values over and over.
        reports.append(translation_report(i // 2 - 300, 0, 0))
    reports += [translation_report(123, -45, 67), rotation_report(0, 0, -210)]
    hid.push(*reports)
    s = src.sample(10, 1.0)
    assert s.reports_drained == 1000
    assert hid.reads == 1000 and not hid.queue
    assert s.deflection == pytest.approx(_hid_z_up(123, -45, 67, -210))
    assert s.age_s == 0.0 and s.change_time_s == 1.0
    again = src.sample(20, 1.1)
    assert again.reports_drained == 0
    assert again.deflection == s.deflection and again.fault is None
    assert again.age_s == pytest.approx(0.1)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["t", "r", "b"]),
                          st.tuples(*[st.integers(-32768, 32767)] * 3)), min_size=1, max_size=60))
def test_drain_yields_the_newest_translation_and_twist(reports):
    hid, src = _mouse_input()
    x = y = z = rz = 0
    for kind, (a, b, c) in reports:
        if kind == "t":
            hid.push(translation_report(a, b, c))
            x, y, z = a, b, c
        elif kind == "r":
            hid.push(rotation_report(a, b, c))
            rz = c
        else:
            hid.push(buttons_report(a & 0xFFFF))
    s = src.sample(0, 0.0)
    assert s.reports_drained == len(reports)
    assert s.deflection == pytest.approx(_hid_z_up(x, y, z, rz))


# --------------------------------------------------------------------------- loss and timeout
def test_unplug_mid_run_is_a_latched_fault_with_zero_deflection():
    hid, src = _mouse_input()
    hid.push(translation_report(200, 0, 0))
    assert src.sample(0, 0.0).deflection[0] > 0
    hid.push(translation_report(250, 0, 0))
    hid.unplug()
    s = src.sample(10, 0.1)          # must not raise
    assert s.fault is not None and s.fault.startswith("space mouse lost: read failed")
    assert s.stale is False          # a lost device is latched, not stale
    assert "HIDException" in s.fault
    assert s.deflection == ZERO_DEFLECTION
    later = src.sample(20, 0.2)
    assert later.fault == s.fault and later.deflection == ZERO_DEFLECTION
    src.close()
    src.close()


def test_device_closed_under_the_source_is_a_fault():
    hid = FakeHIDDevice()
    mouse = open_fake_spacemouse(hid)
    src = SpaceMouseInput(TIMEOUT_S, device_factory=lambda: mouse)
    src.open(0.0)
    mouse.close()                    # pyspacemouse would now silently return the last state
    s = src.sample(0, 0.0)
    assert s.fault == "space mouse lost: device closed"
    assert s.deflection == ZERO_DEFLECTION


def test_no_report_while_deflected_times_out_and_recovers():
    hid, src = _mouse_input(timeout_s=0.5)
    hid.push(translation_report(0, 0, -175))
    assert src.sample(0, 0.0).fault is None
    at_limit = src.sample(50, 0.5)           # exactly the timeout: not yet "longer than"
    assert at_limit.fault is None and at_limit.deflection[2] == pytest.approx(0.5)
    s = src.sample(60, 0.6)
    assert s.fault is not None and "no report for 0.600 s while deflected" in s.fault
    assert s.stale is True           # the one fault that can clear
    assert s.deflection == ZERO_DEFLECTION and s.age_s == pytest.approx(0.6)
    hid.push(translation_report(0, 0, -175))     # the device speaks again
    back = src.sample(70, 0.7)
    assert back.fault is None and back.deflection[2] == pytest.approx(0.5) and back.age_s == 0.0


def test_quiet_device_at_rest_is_not_a_fault():
    hid, src = _mouse_input(timeout_s=0.5)
    assert src.sample(0, 0.0) == InputSample(0, ZERO_DEFLECTION, None, None, 0, None)
    hid.push(translation_report(100, 0, 0), translation_report(0, 0, 0), rotation_report(0, 0, 0))
    src.sample(10, 0.1)
    for k in range(2, 100):
        s = src.sample(10 * k, 0.1 * k)
        assert s.fault is None and s.deflection == ZERO_DEFLECTION
    assert s.age_s == pytest.approx(9.8)


def test_change_time_follows_the_newest_change():
    hid, src = _mouse_input()
    hid.push(translation_report(100, 0, 0))
    assert src.sample(10, 1.0).change_time_s == 1.0
    hid.push(translation_report(100, 0, 0))          # same state again: not a change
    s = src.sample(20, 1.1)
    assert s.change_time_s == 1.0 and s.age_s == 0.0 and s.reports_drained == 1
    hid.push(translation_report(100, 0, 0), rotation_report(0, 0, 50))
    assert src.sample(30, 1.2).change_time_s == 1.2
    hid.unplug()
    assert src.sample(40, 1.3).change_time_s == 1.2  # a fault is not an input change


# --------------------------------------------------------------------------- no device
def test_missing_hid_library_says_what_to_install(monkeypatch):
    def no_hidapi(**_kw):
        raise RuntimeError("HID API is probably not installed. See https://spacemouse.kubaandrysek.cz")
    monkeypatch.setattr(pyspacemouse, "open", no_hidapi)
    src = SpaceMouseInput(TIMEOUT_S)
    with pytest.raises(InputError) as err:
        src.open(0.0)
    msg = str(err.value)
    assert "HID API is probably not installed" in msg
    assert msg.index("apt install libhidapi-hidraw0") < msg.index("plug")
    assert f"sudo cp {UDEV_RULE} /etc/udev/rules.d/" in msg
    assert "udevadm control --reload && sudo udevadm trigger" in msg
    assert UDEV_RULE.is_file()


def test_no_device_found_says_plug_it_first(monkeypatch):
    def nothing(**_kw):
        raise RuntimeError("No connected or supported devices found.")
    monkeypatch.setattr(pyspacemouse, "open", nothing)
    with pytest.raises(InputError, match=r"No connected .*\(1\) plug the space mouse in"):
        SpaceMouseInput(TIMEOUT_S).open(0.0)


def test_default_factory_opens_with_hid_z_up(monkeypatch):
    seen = {}
    hid = FakeHIDDevice()

    def fake_open(**kw):
        seen.update(kw)
        return open_fake_spacemouse(hid, kw["axis_convention"])
    monkeypatch.setattr(pyspacemouse, "open", fake_open)
    src = SpaceMouseInput(TIMEOUT_S)
    src.open(0.0)
    assert seen == {"nonblocking": True, "axis_convention": AxisConvention.HID_Z_UP}
    hid.push(translation_report(0, 350, 0))
    assert src.sample(0, 0.0).deflection[1] == pytest.approx(-1.0)


@pytest.mark.parametrize("bad", [0, -1.0, math.nan, math.inf, "0.5", True])
def test_timeout_must_be_positive_seconds(bad):
    with pytest.raises(InputError, match="input_timeout_s"):
        SpaceMouseInput(bad)


# --------------------------------------------------------------------------- scenario
def _scenario(*events):
    return Scenario("t", "test", 2.0, None, tuple(ScenarioEvent(t, d) for t, d in events), "mem")


def test_scenario_sampling_sees_events_between_samples():
    a, b = (0.5, 0.0, 0.0, 0.0), (0.0, -0.2, 0.0, 0.1)
    src = ScenarioInput(_scenario((0.15, a), (0.37, b), (0.5, b), (0.63, a)), 0.01)
    src.open(100.0)
    got = {k: src.sample(k, 100.0 + k * 0.01) for k in range(0, 80, 10)}
    assert got[0].deflection == ZERO_DEFLECTION and got[0].change_time_s is None
    assert got[10].deflection == ZERO_DEFLECTION and got[10].change_time_s is None
    assert got[20].deflection == a and got[20].change_time_s == 100.15   # event at 0.15, sampled at 0.2
    assert got[30].deflection == a and got[30].change_time_s == 100.15
    assert got[40].deflection == b and got[40].change_time_s == 100.37
    assert got[50].change_time_s == 100.37       # the 0.5 event repeats b: not a change
    assert got[70].deflection == a and got[70].change_time_s == 100.63
    assert all(s.age_s is None and s.reports_drained == 0 and s.fault is None for s in got.values())


def test_scenario_event_exactly_on_a_sample_tick_applies_there():
    src = ScenarioInput(_scenario((0.3, (0.3, 0.0, 0.0, 0.0))), 0.01)
    src.open(0.0)
    assert src.sample(29, 0.29).deflection == ZERO_DEFLECTION
    s = src.sample(30, 0.3)
    assert s.deflection == (0.3, 0.0, 0.0, 0.0) and s.change_time_s == 0.3


def test_scenario_pulse_that_returns_to_the_held_value_within_one_tick_is_no_change():
    # Two events rounding to tick 10: the later wins (scenario.deflection_at_tick), so the
    # device never showed the first one.
    src = ScenarioInput(_scenario((0.1, (0.9, 0, 0, 0)), (0.102, (0.0, 0, 0, 0))), 0.01)
    src.open(0.0)
    s = src.sample(20, 0.2)
    assert s.deflection == (0.0, 0, 0, 0) and s.change_time_s is None


def test_paper_scenario_repeated_stage_is_not_a_change():
    src = make_input("scenario", scenario=None, cfg=load_config())
    assert src.name == f"scenario:{DEFAULT_SCENARIO}" and src.duration_s == 3.0
    src.open(0.0)
    assert src.sample(50, 0.5).change_time_s == pytest.approx(0.1)   # stage 2 repeats stage 1
    assert src.sample(80, 0.8).change_time_s == pytest.approx(0.7)


def test_sample_before_open_is_a_programming_error():
    with pytest.raises(RuntimeError, match="before open"):
        ScenarioInput(_scenario(), 0.01).sample(0, 0.0)


# --------------------------------------------------------------------------- replay
HEADER = ["time_s", "x_mm", "tick", "input_sampled", "in_x", "in_y", "in_z", "in_twist", "state"]


def _write_run(tmp_path, rows, header=HEADER):
    path = tmp_path / "trajectory.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return tmp_path


def _record(src, n_ticks, u, period_s):
    """What a recorder writes for ``src`` sampled every ``u`` ticks (repr floats)."""
    rows, held = [], ZERO_DEFLECTION
    for k in range(n_ticks):
        sampled = k % u == 0
        if sampled:
            held = src.sample(k, k * period_s).deflection
        rows.append([repr(k * period_s), "0.0", k, int(sampled), *map(repr, held), "ok"])
    return rows


def test_replay_round_trip_is_bit_exact(tmp_path):
    period_s, u = 0.01, 10
    odd = (0.1 + 0.2, -1 / 3, 2 ** -40, math.pi / 4)
    scenario = ScenarioInput(_scenario((0.2, odd), (0.55, (0.0, 0.7, 0.0, 0.0)), (1.2, ZERO_DEFLECTION)),
                             period_s)
    scenario.open(0.0)
    run = _write_run(tmp_path, _record(scenario, 150, u, period_s))
    replay = ReplayInput(run, period_s)
    replay.open(0.0)
    for k in range(0, 150, u):
        a, b = scenario.sample(k, k * period_s), replay.sample(k, k * period_s)
        assert b.deflection == a.deflection, k       # == on floats: bit-exact
        assert all(type(v) is float for v in b.deflection)
    assert replay.sample(20, 0.2).deflection[0] == 0.1 + 0.2
    assert replay.duration_s == pytest.approx(1.49)


def test_replay_holds_between_samples_and_is_zero_outside_the_recording(tmp_path):
    rows = [[0.0, 0, 0, 1, "0.0", "0.0", "0.0", "0.0", "ok"],
            [0.01, 0, 1, 0, "", "", "", "", "ok"],          # not sampled: may be empty
            [0.02, 0, 2, 1, "0.5", "0.0", "0.0", "0.0", "ok"],
            [0.03, 0, 3, 0, "0.5", "0.0", "0.0", "0.0", "ok"],
            [0.05, 0, 5, 1, "0.5", "0.0", "-0.25", "0.0", "ok"]]   # tick 4 skipped (overrun)
    replay = ReplayInput(_write_run(tmp_path, rows), 0.01)
    replay.open(10.0)
    assert replay.sample(1, 10.01).deflection == ZERO_DEFLECTION
    s3 = replay.sample(3, 10.03)
    assert s3.deflection == (0.5, 0.0, 0.0, 0.0) and s3.change_time_s == pytest.approx(10.02)
    s5 = replay.sample(5, 10.05)
    assert s5.deflection == (0.5, 0.0, -0.25, 0.0) and s5.change_time_s == pytest.approx(10.05)
    end = replay.sample(6, 10.06)
    assert end.deflection == ZERO_DEFLECTION and end.change_time_s == pytest.approx(10.06)
    assert end.fault is None and end.age_s is None


def test_replay_accepts_the_csv_path_itself(tmp_path):
    run = _write_run(tmp_path, [[0.0, 0, 0, 1, "0.25", "0", "0", "0", "ok"]])
    replay = ReplayInput(run / "trajectory.csv", 0.01)
    replay.open(0.0)
    assert replay.sample(0, 0.0).deflection == (0.25, 0.0, 0.0, 0.0)


GOOD = [0.0, 0, 0, 1, "0.1", "0", "0", "0", "ok"]


@pytest.mark.parametrize("header,rows,pattern", [
    (HEADER[:4] + ["in_y", "in_z"], [], r"line 1: missing column\(s\) in_x, in_twist"),
    (HEADER + ["tick"], [], r"line 1: column\(s\) tick appear more than once"),
    (HEADER, [], r"no data rows after the header"),
    (HEADER, [GOOD, [0.01, 0, 1, 1, "0.1", "0"]], r"line 3: 6 values, expected 9"),
    (HEADER, [GOOD, [0.01, 0, "1.5", 1, "0.1", "0", "0", "0", "ok"]],
     r"line 3: column 'tick': found '1.5', expected an integer"),
    (HEADER, [GOOD, [0.01, 0, 1, 1, "0.1", "zero", "0", "0", "ok"]],
     r"line 3: column 'in_y': found 'zero', expected a number"),
    (HEADER, [GOOD, [0.01, 0, 1, 1, "", "0", "0", "0", "ok"]],
     r"line 3: column 'in_x': found '', expected a number"),
    (HEADER, [GOOD, [0.02, 0, 2, 0, "0", "0", "0", "0", "ok"], [0.01, 0, 1, 0, "0", "0", "0", "0", "ok"]],
     r"line 4: column 'tick': found 1 after tick 2 on line 3"),
    (HEADER, [GOOD, [0.0, 0, 0, 0, "0", "0", "0", "0", "ok"]], r"line 3: column 'tick': found 0 after tick 0"),
    (HEADER, [GOOD, [0.01, 0, 1, 2, "0", "0", "0", "0", "ok"]],
     r"line 3: column 'input_sampled': found '2', expected 0 or 1"),
    (HEADER, [[0.0, 0, 0, 0, "0", "0", "0", "0", "ok"]], r"no row with input_sampled = 1"),
    (HEADER, [GOOD, [0.1, 0, 1, 0, "0", "0", "0", "0", "ok"]],
     r"line 3: time_s = 0.1 s at tick 1 does not match the setpoint period t_s = 0.01 s"),
])
def test_corrupt_replay_files_are_refused_with_file_and_line(tmp_path, header, rows, pattern):
    run = _write_run(tmp_path, rows, header)
    with pytest.raises(InputError, match=pattern) as err:
        ReplayInput(run, 0.01)
    assert str(run / "trajectory.csv") in str(err.value)


def test_empty_missing_and_binary_replay_files(tmp_path):
    with pytest.raises(InputError, match="trajectory.csv: no such file"):
        ReplayInput(tmp_path, 0.01)
    (tmp_path / "trajectory.csv").write_bytes(b"")
    with pytest.raises(InputError, match="empty file, expected a header"):
        ReplayInput(tmp_path, 0.01)
    (tmp_path / "trajectory.csv").write_bytes(b"\xff\xfe\x00\x81tick\n")
    with pytest.raises(InputError, match="not a text file"):
        ReplayInput(tmp_path, 0.01)


def test_truncated_last_line_of_a_killed_run_is_dropped(tmp_path):
    """A SIGKILLed run is readable up to its last whole row (the recorder
    writes whole lines, so only a line without its newline can be cut short)."""
    run = _write_run(tmp_path, [GOOD])
    with (run / "trajectory.csv").open("a") as f:
        f.write("0.01,0,1,0,0.9,0")            # no newline: the writer died mid-row
    rec = ReplayInput(run, 0.01).record
    assert rec.ticks == (0,) and rec.last_tick == 0 and rec.deflections == ((0.1, 0.0, 0.0, 0.0),)


# --------------------------------------------------------------------------- make_input
def test_make_input_builds_each_kind(tmp_path):
    cfg = load_config()
    hid = FakeHIDDevice()
    mouse = make_input("spacemouse", scenario=None, cfg=cfg, device_factory=lambda: open_fake_spacemouse(hid))
    assert isinstance(mouse, SpaceMouseInput) and mouse.timeout_s == cfg.watchdog.input_timeout_s
    sc = make_input("scenario", scenario="paper-table1", cfg=cfg)
    assert isinstance(sc, ScenarioInput) and sc.scenario == load_scenario("paper-table1")
    assert sc.period_s == cfg.timing.setpoint_period_s
    run = _write_run(tmp_path, [GOOD])
    rp = make_input("replay", scenario=None, cfg=cfg, replay=run)
    assert isinstance(rp, ReplayInput)


@pytest.mark.parametrize("kwargs,pattern", [
    (dict(kind="joystick"), r"unknown input 'joystick': expected one of spacemouse, scenario, replay"),
    (dict(kind="spacemouse", scenario="paper-table1"), r"scenario .* given with input 'spacemouse'"),
    (dict(kind="scenario", replay="runs/x"), r"replay run .* given with input 'scenario'"),
    (dict(kind="replay"), r"input 'replay' needs the directory of a recorded run"),
    (dict(kind="scenario", scenario="no-such"), r"unknown scenario 'no-such'.*available: .*paper-table1"),
])
def test_make_input_errors(kwargs, pattern):
    kwargs.setdefault("scenario", None)
    with pytest.raises(InputError, match=pattern):
        make_input(cfg=load_config(), **kwargs)
