"""Drive layer pieces that need no bus: units <-> counts, bus load, fault specs, ideal drives."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from athena_hil.config import ConfigError, load_config
from athena_hil.drivers.base import (INT32_MAX, INT32_MIN, AxisScale, DriveError, DriveEventKind, FaultSpec,
                          PowerState, SetpointRefused, format_fault, parse_fault, power_state)
from athena_hil.drivers.busload import bus_load, config_bus_load, feedback_divisor, frame_bits_worst_case
from athena_hil.drivers.cia402 import interpolation_period_encoding
from athena_hil.drivers.ideal import IdealDrives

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
    # The conversion tests type(q) is float first; ints, numpy floats and float subclasses
    # must still be accepted (bool is refused above).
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


def test_issue_example_8_byte_pdos_at_1ms_do_not_fit():
    # Four drives, 8-byte RPDO + TPDO every 1 ms: 8 x 135 + 55 = 1135 bits per ms.
    bits = 8 * frame_bits_worst_case(8) + frame_bits_worst_case(0)
    assert bits == 1135 and bits / 1e-3 > 1_000_000
    load = bus_load(setpoint_period_s=0.001, feedback_period_s=0.001, n_drives=4, bitrate=1_000_000,
                    velocity_feedforward=True, velocity_feedback=True, heartbeat_producer_s=0.1)
    assert load.fraction > 1.0


def test_config_refuses_overloaded_bus_on_load():
    from athena_hil.config import load_yaml_file, parse_config, DEFAULT_CONFIG_PATH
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
def test_parse_fault_forms():
    assert parse_fault("emcy@1.5:3", 0.01) == FaultSpec("emcy", 150, 3, None)
    assert parse_fault("emcy@1.5:3=0x5441", 0.01).value == 0x5441
    assert parse_fault("emcy@0.2", 0.01).value == 0x2310            # default code
    assert parse_fault("tpdo_delay@2:1=8", 0.001) == FaultSpec("tpdo_delay", 2000, 1, 8)
    assert parse_fault("bus_silence@1", 0.01) == FaultSpec("bus_silence", 100)
    spec = FaultSpec("emcy", 150, 3, 0x5441)
    assert parse_fault(format_fault(spec, 0.01), 0.01) == spec


@pytest.mark.parametrize("text,match", [
    ("bogus@1", "unknown kind 'bogus'"),
    ("emcy", "expected KIND@TIME"),
    ("emcy@soon", "not a number of seconds"),
    ("emcy@-1", ">= 0"),
    ("emcy@0.015", "not a multiple of t_s"),
    ("emcy@1:9", "node 9 is not a configured drive"),
    ("emcy@1:x", "not an integer"),
    ("bus_silence@1:2", "takes no node"),
    ("emcy@1:2=loud", "not a number"),
])
def test_parse_fault_errors(text, match):
    with pytest.raises(ValueError, match=match):
        parse_fault(text, 0.01, node_ids=[1, 2, 3, 4])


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
