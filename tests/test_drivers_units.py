"""Drive layer pieces that need no bus: units <-> counts, bus load, fault specs, ideal drives."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from athena_hil.config import ConfigError, load_config
from athena_hil.drivers.base import DriveError, DriveEventKind, SetpointRefused
from athena_hil.drivers.busload import bus_load, config_bus_load, feedback_divisor, frame_bits_worst_case
from athena_hil.drivers.configuration import (
    PdoSetup,
    SdoWrite,
    interpolation_period_encoding,
    node_plan,
    sdo_configuration,
)
from athena_hil.drivers.constants import STARTUP_OBJECTS
from athena_hil.drivers.faults import (
    BUS_FAULT_KINDS,
    FAULT_KINDS,
    FaultSpec,
    FaultSpecError,
    fault_time_warning,
    format_fault,
    parse_fault,
    parse_fault_for_config,
)
from athena_hil.drivers.ideal import IdealDrives
from athena_hil.drivers.master import NodeStop, StopReport, SyncGrid
from athena_hil.drivers.states import PowerState, power_state
from athena_hil.drivers.units import INT32_MAX, INT32_MIN, AxisScale

CFG = load_config()
WIDE = (-math.inf, math.inf)


# --------------------------------------------------------------------------- units
@pytest.mark.parametrize("cpu,sign,offset", [(1000.0, 1, 0), (1000.0, -1, 5), (100000.0, 1, -7),
                                             (3.7, -1, 123)])
def test_int32_edges_round_trip_and_refusal_beyond(cpu, sign, offset):
    s = AxisScale("q1", 1, cpu, sign, offset, WIDE)
    for edge in (INT32_MIN, INT32_MAX):
        q = s.from_counts(edge)
        assert s.to_counts(q) == edge
    # One count beyond either edge (whichever direction the sign maps it to) is refused.
    for edge, step in ((INT32_MAX, 1), (INT32_MIN, -1)):
        beyond = s.from_counts(edge) + step * sign / cpu
        with pytest.raises(SetpointRefused, match="outside int32"):
            s.to_counts(beyond)


@given(st.integers(INT32_MIN, INT32_MAX))
def test_counts_units_counts_is_identity(counts):
    s = AxisScale("q3", 3, 100000.0, -1, 17, WIDE)
    assert s.to_counts(s.from_counts(counts)) == counts


def test_conversion_formula_by_hand():
    s = AxisScale("q2", 2, 1000.0, -1, 250, (-260.0, -140.0))
    assert s.to_counts(-200.0) == 200250          # round(-1 * -200 * 1000) + 250
    assert s.to_counts(-140.0004) == 140250       # 140000.4 rounds to 140000
    assert s.from_counts(200250) == -200.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, True, "1.0", None])
def test_non_finite_or_non_number_refused(bad):
    s = AxisScale("q1", 1, 1000.0, 1, 0, (0.0, 100.0))
    with pytest.raises(SetpointRefused, match="axis q1 \\(node 1\\)"):
        s.to_counts(bad)


class _Float(float):
    """A float subclass: not the plain-float type the loop sends."""


@pytest.mark.parametrize("value", [np.float64(12.5), _Float(12.5), 12.5, 12])
def test_numbers_other_than_plain_floats_convert_like_floats(value):
    # Ints, numpy floats and float subclasses are numbers like plain floats (bool is refused above).
    s = AxisScale("q1", 1, 1000.0, -1, 5, (0.0, 100.0))
    expected = -12495 if value == 12.5 else -11995      # round(-1 * q * 1000) + 5
    assert s.to_counts(value) == expected
    assert s.velocity_to_counts(value) == expected - 5


@pytest.mark.parametrize("bad", [np.float64(math.nan), np.float64(-math.inf), _Float(math.inf),
                                 np.bool_(True), False])
def test_non_finite_subclasses_and_bools_refused_as_not_finite(bad):
    s = AxisScale("q1", 1, 1000.0, 1, 0, WIDE)    # no limit to catch them instead
    with pytest.raises(SetpointRefused, match="setpoint .* refused: not a finite number"):
        s.to_counts(bad)
    with pytest.raises(SetpointRefused, match="refused: velocity not a finite number"):
        s.velocity_to_counts(bad)


def test_joint_limits_refused_not_clamped():
    s = AxisScale("q1", 1, 1000.0, 1, 0, (0.0, 100.0))
    assert s.to_counts(100.0) == 100000
    with pytest.raises(SetpointRefused, match=r"outside the joint limits \[0, 100\]"):
        s.to_counts(100.0001)


# --------------------------------------------------------------------------- bus load
def test_frame_bits_hand_computed():
    # 8n + 47 + floor((34 + 8n - 1) / 4): SYNC 55, heartbeat 65, 6-byte PDO 115, 8-byte 135.
    assert [frame_bits_worst_case(n) for n in (0, 1, 4, 6, 8)] == [55, 65, 95, 115, 135]
    with pytest.raises(ValueError):
        frame_bits_worst_case(9)


@pytest.mark.parametrize("fb,t_s,n", [(0.002, 0.01, 1), (0.01, 0.01, 1), (0.002, 0.001, 2),
                                      (0.0025, 0.001, 3), (0.003, 0.001, 3), (0.0, 0.001, 1)])
def test_feedback_divisor(fb, t_s, n):
    assert feedback_divisor(fb, t_s) == n


def test_seed_config_bus_load():
    load = config_bus_load(CFG)
    # Per 10 ms: 4 RPDO1 (115) + SYNC (55) + 4 TPDO1 (115) = 975 bits; heartbeats of the
    # 4 drives and the master: 5 x 65 bits / 0.1 s.
    assert load.feedback_divisor == 1
    assert load.total_bits_per_s == pytest.approx(975 / 0.01 + 5 * 65 / 0.1)
    assert load.fraction == pytest.approx(0.10075)


def test_the_bus_load_counts_each_axis_s_own_pdo_layout():
    """The worked example of a second drive maps a third TPDO (0x603F + 0x6061, 3 bytes) on
    some axes: each is counted at the feedback rate beside the default frames."""
    from pathlib import Path

    example = load_config(Path(__file__).parents[1] / "config" / "examples" / "meridian_mdx20.yaml")
    with_tpdo3 = [a for a in example.drives.axes if a.pdo and any(m.label == "TPDO3" for m in a.pdo)]
    assert with_tpdo3
    n = feedback_divisor(example.drives.feedback_period_s, example.timing.setpoint_period_s)
    load = config_bus_load(example)
    extra = len(with_tpdo3) * frame_bits_worst_case(3) / (n * example.timing.setpoint_period_s)
    assert load.bits_per_s["TPDO3"] == pytest.approx(extra)
    plain = dataclasses.replace(example, drives=dataclasses.replace(
        example.drives, axes=tuple(dataclasses.replace(a, pdo=None) for a in example.drives.axes)))
    assert load.total_bits_per_s == pytest.approx(config_bus_load(plain).total_bits_per_s + extra)
    assert "TPDO3" in load.describe()


def test_1khz_fits_only_with_feedback_every_second_sync():
    cfg = CFG.with_rate(1000.0)        # feedback_period_s 0.002 -> n = 2
    load = config_bus_load(cfg)
    # Per 1 ms: 4 x 115 + 55 + (4 x 115) / 2 = 745 bits; + 5 x 650 bit/s of heartbeats.
    assert load.feedback_divisor == 2
    assert load.fraction == pytest.approx((745_000 + 3250) / 1e6)
    assert any("bus:" in w and "74.8%" in w for w in cfg.warnings)
    every_sync = dataclasses.replace(CFG, drives=dataclasses.replace(CFG.drives, feedback_period_s=0.001))
    with pytest.raises(ConfigError, match=r"key 'bus.bitrate.*97.8%.*at most 80%"):
        every_sync.with_rate(1000.0)


def test_8_byte_pdos_at_1ms_do_not_fit():
    # Four drives, 8-byte RPDO + TPDO every 1 ms: 8 x 135 + 55 = 1135 bits per ms.
    bits = 8 * frame_bits_worst_case(8) + frame_bits_worst_case(0)
    assert bits == 1135 and bits / 1e-3 > 1_000_000
    load = bus_load(setpoint_period_s=0.001, feedback_period_s=0.001, n_drives=4, bitrate=1_000_000,
                    velocity_feedforward=True, velocity_feedback=True, heartbeat_producer_s=0.1)
    assert load.fraction > 1.0


def test_config_refuses_overloaded_bus_on_load():
    from athena_hil.config import DEFAULT_CONFIG_PATH, load_yaml_file, parse_config
    data = load_yaml_file(DEFAULT_CONFIG_PATH)
    data["bus"]["bitrate"] = 100_000       # 10 % at 1 Mbit/s -> 100 % at 100 kbit/s
    with pytest.raises(ConfigError, match="key 'bus.bitrate'"):
        parse_config(data, "test.yaml")


# --------------------------------------------------------------------------- 0x60C2
@pytest.mark.parametrize("period,enc", [(0.01, (10, -3)), (0.001, (1, -3)), (0.0005, (5, -4)),
                                        (0.0001, (1, -4)), (0.002, (2, -3)), (1.0, (100, -2))])
def test_interpolation_period_encoding(period, enc):
    assert interpolation_period_encoding(period) == enc
    value, index = enc
    assert value * 10.0 ** index == pytest.approx(period)


def test_interpolation_period_unencodable():
    with pytest.raises(ValueError, match="0x60C2"):
        interpolation_period_encoding(1e-7)


# --------------------------------------------------------------------------- faults
NODES = [1, 2, 3, 4]
MASTER = 0x7E


def test_parse_fault_forms():
    assert parse_fault("emcy@1.5:3", 0.01) == FaultSpec("emcy", 150, 3, None)
    assert parse_fault("emcy@1.5:3=0x5441", 0.01).value == 0x5441
    assert parse_fault("emcy@0.2", 0.01).value == 0x2310            # default code
    assert parse_fault("tpdo_delay@2:1=8", 0.001) == FaultSpec("tpdo_delay", 2000, 1, 8)
    assert parse_fault("bus_silence@1", 0.01) == FaultSpec("bus_silence", 100)
    assert parse_fault(" sdo_refuse @ 0 : 3 = 0x6065 ", 0.01, NODES) == FaultSpec("sdo_refuse", 0, 3, 0x6065)
    assert parse_fault("send_error@0.5=3", 0.01).value == 3
    assert parse_fault("foreign_frames@0.5", 0.01, NODES, master_node_id=MASTER).value == 0x7F


@pytest.mark.parametrize("spec", [
    FaultSpec("emcy", 150, 3, 0x5441), FaultSpec("emcy", 0, None, 0x8A12),
    FaultSpec("tpdo_delay", 7, 1, 8), FaultSpec("sdo_refuse", 0, 3, 0x6065),
    FaultSpec("send_error", 12, None, 4), FaultSpec("foreign_frames", 3, None, 0x70),
    FaultSpec("bus_off", 9), FaultSpec("heartbeat_stop", 1, 2),
])
def test_format_fault_round_trips(spec):
    assert parse_fault(format_fault(spec, 0.01), 0.01, NODES, master_node_id=MASTER) == spec


@pytest.mark.parametrize("text,match", [
    ("bogus@1", "unknown kind 'bogus'"),
    ("emcy", "expected KIND@TIME"),
    ("emcy@soon", "time 'soon' is not a number of seconds"),
    ("emcy@-1", "expected a finite time >= 0 s"),
    ("emcy@-0.5:1", "expected a finite time >= 0 s"),
    ("emcy@nan:1", "expected a finite time >= 0 s"),
    ("emcy@inf:1", "expected a finite time >= 0 s"),
    ("emcy@0.015", "not a multiple of t_s = 0.01 s"),
    # The node must be a configured drive, and the message names the configured ones.
    ("emcy@1.0:9", r"node 9 is not a configured drive \(nodes: \[1, 2, 3, 4\]\)"),
    ("emcy@1:x", "node 'x' is not an integer"),
    ("emcy@1:", "no node after ':'"),
    ("bus_silence@1:2", "bus_silence acts on the whole bus; it takes no node"),
    # Every parameter has a type and a range; the message says which.
    ("emcy@1:2=loud", "parameter 'loud' is not a whole number"),
    ("emcy@1:2=", "no parameter after '='"),
    ("tpdo_delay@1.0:1=0.05", "parameter '0.05' is not a whole number"),
    ("tpdo_delay@1.0:1=2.5", "parameter '2.5' is not a whole number"),
    ("tpdo_delay@1.0:1=-3", r"parameter -3 is out of range; expected the TPDO delay in SYNCs, "
                            r"a whole number in 1\.\.10000 \(default 5\)"),
    ("tpdo_delay@1.0:1=0", "parameter 0 is out of range"),
    ("emcy@1:2=0x0010", r"parameter 0x0010 is out of range; expected the CiA 301 EMCY error code, "
                        r"a whole number in 0x1000\.\.0xFFFF \(default 0x2310\)"),
    ("emcy@1:2=0x10000", "parameter 0x10000 is out of range"),
    ("sdo_refuse@0:3=0x2000", "parameter 0x2000 is out of range; expected the object index of the "
                              "start-up configuration"),
    ("sdo_refuse@0:3=0x1000", "parameter 0x1000 is out of range"),       # read, never written
    ("send_error@1=0", "parameter 0 is out of range; expected the number of frames refused"),
    ("foreign_frames@1=200", "parameter 200 is out of range; expected the foreign node id"),
    ("foreign_frames@1=3", r"foreign node 3 is a configured drive \(nodes: \[1, 2, 3, 4\]\)"),
    ("foreign_frames@1=0x7E", "foreign node 126 is the master's node id"),
    # A kind that takes no parameter refuses one.
    ("heartbeat_stop@1:2=5", "heartbeat_stop takes no parameter"),
    ("bus_off@1=1", "bus_off takes no parameter"),
    ("position_limit@1:1=0x8612", "position_limit takes no parameter"),
])
def test_parse_fault_errors_are_specific_and_one_line(text, match):
    with pytest.raises(FaultSpecError, match=match) as err:
        parse_fault(text, 0.01, node_ids=NODES, master_node_id=MASTER)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"fault {text!r}: ")


def test_fault_spec_error_is_a_value_error_with_its_subject_and_problem():
    assert issubclass(FaultSpecError, ValueError)
    with pytest.raises(FaultSpecError) as err:
        parse_fault("emcy@1.0:9", 0.01, NODES)
    assert err.value.subject == "fault 'emcy@1.0:9'"
    assert err.value.problem == "node 9 is not a configured drive (nodes: [1, 2, 3, 4])"
    assert str(err.value) == f"{err.value.subject}: {err.value.problem}"


@pytest.mark.parametrize("kind,node,param,match", [
    ("tpdo_delay", 1, 2.5, "parameter 2.5 is not a whole number"),
    ("tpdo_delay", 1, True, "parameter True is not a whole number"),
    ("tpdo_delay", 1, 0, "parameter 0 is out of range"),
    ("emcy", 1, "0x5441", "parameter '0x5441' is not a whole number"),
    ("rpdo_drop", 1, 3, "rpdo_drop takes no parameter"),
    ("emcy", 0, None, "node 0, expected a node id in 1..127"),
    ("send_error", 1, None, "send_error acts on the whole bus"),
])
def test_fault_spec_validates_fields_made_in_code(kind, node, param, match):
    with pytest.raises(FaultSpecError, match=f"fault {kind}: {match}"):
        FaultSpec(kind, 5, node, param)


def test_every_kind_documents_its_parameter_and_its_default_is_valid():
    for name, kind in FAULT_KINDS.items():
        assert kind.name == name
        text = kind.describe()
        if kind.parameter is None:
            assert text.endswith("; no parameter")
            continue
        p = kind.parameter
        assert f"{p.show(p.minimum)}..{p.show(p.maximum)}" in text and p.meaning in text
        assert p.unit in text
        if p.default is not None:
            assert p.problem(p.default) is None
            assert FaultSpec(name, 0).value == p.default
    assert set(BUS_FAULT_KINDS) == {"bus_silence", "send_error", "bus_off", "foreign_frames"}


def test_sdo_refuse_objects_are_those_the_configuration_writes():
    everything_on = dataclasses.replace(CFG, drives=dataclasses.replace(
        CFG.drives, velocity_feedforward=True, velocity_feedback=True))
    written = {w.index for i in range(4) for w in sdo_configuration(everything_on, i)}
    assert written == STARTUP_OBJECTS
    assert {w.index for w in sdo_configuration(CFG, 0)} <= STARTUP_OBJECTS


def test_parse_fault_for_config_knows_the_nodes_the_master_and_the_period():
    assert parse_fault_for_config("emcy@0.5:4", CFG) == FaultSpec("emcy", 50, 4)
    with pytest.raises(FaultSpecError, match=r"node 9 is not a configured drive \(nodes: \[1, 2, 3, 4\]\)"):
        parse_fault_for_config("emcy@1.0:9", CFG)
    with pytest.raises(FaultSpecError, match="foreign node 126 is the master's node id"):
        parse_fault_for_config(f"foreign_frames@1={CFG.drives.master_node_id}", CFG)
    with pytest.raises(FaultSpecError, match="not a multiple of t_s = 0.001 s"):
        parse_fault_for_config("emcy@0.0005:1", CFG.with_rate(1000.0))


def test_fault_time_warning_after_the_end_of_the_run():
    t_s = 0.01
    before, at_end, after = (parse_fault(t, t_s) for t in ("emcy@2.99:1", "emcy@3:1", "emcy@5:1"))
    assert fault_time_warning(before, 300, t_s) is None
    assert fault_time_warning(after, None, t_s) is None             # no end: nothing to warn about
    for spec in (at_end, after):
        warning = fault_time_warning(spec, 300, t_s)
        assert warning is not None and "\n" not in warning
        assert f"at {spec.at_tick * t_s:g} s (tick {spec.at_tick})" in warning
        assert "end of the run at 3 s (tick 300)" in warning
    # sdo_refuse acts on the configuration, before the run, whatever its time.
    assert fault_time_warning(parse_fault("sdo_refuse@9:3", t_s), 300, t_s) is None


def test_ideal_drives_refuse_a_fault_they_do_not_model():
    with pytest.raises(FaultSpecError, match="fault tpdo_delay@0.05:1=3: tpdo_delay is not modelled by IdealDrives"):
        IdealDrives(CFG, faults=[FaultSpec("tpdo_delay", 5, 1, 3)])


# --------------------------------------------------------------------------- the master's plan and records
def test_the_plan_invalidates_every_pdo_it_does_not_use():
    plan = node_plan(CFG, 1)                       # node 2, no velocity PDOs
    by_label = {p.label: p for p in plan.pdos}
    assert sorted(by_label) == ["RPDO1", "RPDO2", "RPDO3", "RPDO4", "TPDO1", "TPDO2", "TPDO3", "TPDO4"]
    assert [label for label, p in sorted(by_label.items()) if p.used] == ["RPDO1", "TPDO1"]
    # The predefined connection set's identifiers, also for those it only invalidates.
    assert [by_label[f"TPDO{k}"].cob_id for k in (1, 2, 3, 4)] == [0x182, 0x282, 0x382, 0x482]
    assert [by_label[f"RPDO{k}"].cob_id for k in (1, 2, 3, 4)] == [0x202, 0x302, 0x402, 0x502]
    assert plan.writes[-1].index == 0x1017 and plan.identity is None


def test_the_bits_a_device_decides_are_kept():
    tpdo = PdoSetup("TPDO1", 0x1800, 0x181, (0x60410010,), 1, True)
    assert tpdo.cob_wanted(0xC0000181) == 0x40000181      # no RTR (bit 30) kept, valid
    assert tpdo.cob_wanted(0x80000181) == 0x181
    sync = SdoWrite(0x1005, None, 0x80, "COB-ID SYNC", keep_bits=0x80000000)
    assert sync.wanted(0x80000080) == 0x80000080 and sync.wanted(0x40000080) == 0x80
    assert sync.wanted(None) == 0x80
    assert SdoWrite(0x60C2, 2, -3, "interpolation time index").wanted(5) == -3


def test_sync_grid_slots_are_a_fixed_grid():
    grid = SyncGrid(0.01)
    assert grid.slot_at_or_after(123) == 123                 # no SYNC yet: as asked
    grid.sent_at(1_000_000_000)
    assert grid.next_ns == 1_010_000_000
    assert grid.slot_at_or_after(1_000_000_001) == 1_010_000_000
    assert grid.slot_at_or_after(1_010_000_000) == 1_010_000_000
    assert grid.slot_at_or_after(1_010_000_001) == 1_020_000_000
    assert grid.slot_at_or_after(1_055_000_000) == 1_060_000_000
    # wait() goes at once in a slot passed less than a period ago, else skips to the latest.
    assert grid.next_slot(1_005_000_000) == 1_010_000_000
    assert grid.next_slot(1_015_000_000) == 1_010_000_000
    assert grid.next_slot(1_035_000_000) == 1_030_000_000


def test_stop_report_says_which_drives_are_not_confirmed_disabled():
    ok = NodeStop(1, "q1", True, "READY TO SWITCH ON (statusword 0x0231)", 2, None, None)
    bad = NodeStop(2, "q2", False, "OPERATION ENABLED (statusword 0x1237)", 200,
                   "no disabled state within drives.state_timeout_s = 2 s; NMT stop sent", 5)
    assert StopReport((ok,), None).describe() == \
        "every drive disabled, confirmed by statusword (nodes 1)"
    report = StopReport((ok, bad), 4)
    assert not report.all_confirmed and report.unconfirmed == (bad,)
    assert report.describe() == ("node 2 (q2) NOT confirmed disabled: last OPERATION ENABLED "
                                 "(statusword 0x1237); no disabled state within "
                                 "drives.state_timeout_s = 2 s; NMT stop sent")
    assert report.as_json()["nodes"][1] == {
        "node_id": 2, "axis": "q2", "confirmed": False, "state": bad.state, "syncs": 200,
        "escalation": bad.escalation, "quick_stop_tick": 5}


# --------------------------------------------------------------------------- module boundaries
def _package_imports(module: str) -> set[str]:
    """The modules of athena_hil.drivers that ``module`` imports (relative imports)."""
    import ast
    import importlib.resources
    source = (importlib.resources.files("athena_hil.drivers") / f"{module}.py").read_text()
    return {node.module for node in ast.walk(ast.parse(source))
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module}


@pytest.mark.parametrize("module,allowed", [
    ("base", set()), ("constants", set()), ("states", set()), ("busload", set()),
    ("units", {"base"}), ("faults", {"constants"}),
    ("monitor", {"base", "constants", "states", "units"}),
    ("configuration", {"base", "busload", "constants", "units"}),
    # The simulator shares only these with the master, never the master itself.
    ("simulator", {"base", "constants", "states", "units", "faults", "simhoming"}),
    ("simhoming", {"states"}),
    ("homing", {"configuration", "constants", "states", "units"}),
    ("probe", {"configuration", "constants", "states"}),
    ("sdosession", {"constants", "master", "units"}),
    ("ideal", {"base", "busload", "constants", "faults", "monitor", "states", "units"}),
    ("master", {"base", "busload", "busopen", "buslog", "configuration", "constants", "monitor",
                "states", "units"}),
])
def test_each_module_imports_only_what_its_docstring_allows(module, allowed):
    assert _package_imports(module) <= allowed


# --------------------------------------------------------------------------- ideal drives
Q0 = (50.0, -200.0, 0.9, 0.0)


def _ideal(faults=()):
    d = IdealDrives(CFG, initial_q=Q0, faults=faults)
    d.configure()
    assert d.enable(0) == Q0
    return d


def test_ideal_drives_follow_and_report():
    d = _ideal()
    q = (51.0, -199.0, 0.91, 0.01)
    d.write(1, q)
    fb = d.feedback()
    assert [f.position for f in fb] == list(q)
    assert all(f.operation_enabled and not f.fault and f.age_ticks == 0 for f in fb)
    assert d.poll_events(1) == []


def test_ideal_refusal_sends_nothing_and_is_an_event():
    d = _ideal()
    with pytest.raises(SetpointRefused, match="node 3"):
        d.write(1, (50.0, -200.0, 5.0, 0.0))
    assert [f.position for f in d.feedback()] == list(Q0)
    ev = d.poll_events(1)
    assert [(e.kind, e.node_id) for e in ev] == [(DriveEventKind.LIMIT_REFUSED, 3)]


def test_ideal_faults_come_out_typed():
    d = _ideal([FaultSpec("emcy", 5, 2), FaultSpec("tpdo_stop", 5, 4),
                FaultSpec("following_error", 5, 1)])
    events = []
    for k in range(1, 12):
        d.write(k, (50.0 + 0.3 * k, -200.0, 0.9, 0.0))
        events += d.poll_events(k)
    kinds = {(e.kind, e.node_id): e.tick for e in events}
    assert kinds[(DriveEventKind.EMCY, 2)] == 5
    assert kinds[(DriveEventKind.FAULT, 2)] == 5
    # The faults act from the write of tick 5: the last feedback of node 4 is tick 4's,
    # stale once its age exceeds 3 feedback periods (n = 1): tick 8.
    assert kinds[(DriveEventKind.FEEDBACK_STALE, 4)] == 8
    # q1 stalls at tick 4's 51.2 mm while the target moves 0.3 mm/tick: 1.2 mm > 1.0 at tick 8.
    assert kinds[(DriveEventKind.FOLLOWING_ERROR, 1)] == 8
    with pytest.raises(DriveError, match="node 2 \\(q2\\): in FAULT"):
        d.enable(12)


@pytest.mark.parametrize("periods", [1, 3, 12])
def test_feedback_is_stale_after_the_configured_feedback_periods(periods):
    cfg = dataclasses.replace(CFG, drives=dataclasses.replace(CFG.drives, feedback_stale_periods=periods))
    d = IdealDrives(cfg, initial_q=Q0, faults=[FaultSpec("tpdo_stop", 5, 4)])
    d.configure()
    d.enable(0)
    stale = []
    for k in range(1, 30):
        d.write(k, Q0)
        stale += [e for e in d.poll_events(k) if e.kind is DriveEventKind.FEEDBACK_STALE]
    # The last feedback of node 4 is tick 4's; stale once its age exceeds the limit (n = 1).
    assert [(e.node_id, e.tick) for e in stale] == [(4, 4 + periods + 1)]
    assert f"(limit {periods} = {periods} feedback periods)" in stale[0].detail


def test_ideal_heartbeat_lost_after_one_and_a_half_producer_times():
    d = _ideal([FaultSpec("heartbeat_stop", 1, 3)])
    lost = []
    for k in range(1, 40):
        d.write(k, Q0)
        lost += [e for e in d.poll_events(k) if e.kind is DriveEventKind.HEARTBEAT_LOST]
    # Last heartbeat at tick 0 (every 10 ticks); lost once its age exceeds 15 ticks.
    assert [(e.node_id, e.tick) for e in lost] == [(3, 16)]


def test_statusword_decoding_table():
    assert power_state(0x0250) is PowerState.SWITCH_ON_DISABLED
    assert power_state(0x0231) is PowerState.READY_TO_SWITCH_ON
    assert power_state(0x0233) is PowerState.SWITCHED_ON
    assert power_state(0x1237) is PowerState.OPERATION_ENABLED
    assert power_state(0x0217) is PowerState.QUICK_STOP_ACTIVE
    assert power_state(0x0218) is PowerState.FAULT
    assert power_state(0x021F) is PowerState.FAULT_REACTION_ACTIVE
