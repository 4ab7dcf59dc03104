"""Shipped configuration profiles: they validate, and the low-latency one (mouse read every
cycle) keeps the smoothing guarantees and beats the paper's input delay on a stepped run."""

from __future__ import annotations

import math

import pytest

from athena_hil import config as C
from athena_hil.analysis.stats import analyse_run
from tests.e2e_helpers import column, rows, run_sim, summary, write_scenario

PROFILE_DIR = C.CONFIG_DIR / "profiles"
PROFILES = sorted(PROFILE_DIR.glob("*.yaml"))
LOW_LATENCY = PROFILE_DIR / "low-latency.yaml"


def test_there_are_profiles():
    assert LOW_LATENCY in PROFILES


@pytest.mark.parametrize("path", PROFILES, ids=lambda p: p.name)
def test_profile_validates(path):
    cfg = C.load_config(path)
    assert cfg.timing.accel_time_s > cfg.timing.input_period_s     # the paper's Note 1


def test_low_latency_reads_the_mouse_every_cycle_and_keeps_the_rest_of_the_default():
    default = C.load_config(C.DEFAULT_CONFIG_PATH)
    low = C.load_config(LOW_LATENCY)
    assert low.timing.ticks_per_input == 1
    assert low.timing.input_period_s == low.timing.setpoint_period_s == default.timing.setpoint_period_s
    assert low.timing.accel_time_s == default.timing.accel_time_s
    for section in ("geometry", "command", "limits", "watchdog", "drives"):
        assert getattr(low, section) == getattr(default, section), section


# Input changes 70 ms apart, on the tick grid at every phase of the paper's 100 ms input
# period: the level changes mid-transition (replans), x and z out and back.
_D = 0.3, 0.8
_EVENTS = [(0.07 * (i + 1), d) for i, d in enumerate(
    [[_D[0], 0, 0], [_D[1], 0, 0], [0, 0, 0], [-_D[1], 0, 0], [-_D[0], 0, _D[0]], [0, 0, 0],
     [0, 0, -_D[1]], [0, 0, 0], [_D[0], 0, 0], [0, 0, 0], [-_D[0], 0, 0], [0, 0, 0]])]
_LAST_CHANGE_S = _EVENTS[-1][0]
_DURATION_S = 2.0


def _run(tmp_path, config: str):
    sc = write_scenario(tmp_path / "steps.yaml", _EVENTS, _DURATION_S)
    out = tmp_path / "run"
    assert run_sim(out, "--config", config, "--scenario", str(sc)) == 0
    return out


@pytest.fixture(scope="module")
def low_latency_run(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("low"), str(LOW_LATENCY))


def test_low_latency_keeps_acceleration_within_a_max(low_latency_run):
    traj = rows(low_latency_run / "trajectory.csv")
    a_max = max(C.load_config(LOW_LATENCY).command.staircase.a_max)
    for axis in "xyz":
        worst = max(abs(a) for a in column(traj, f"a{axis}_mm_s2"))
        assert worst <= a_max * (1 + 1e-9), axis
    assert summary(low_latency_run)["max_abs_accel_mm_s2"] <= a_max * (1 + 1e-9)


def test_low_latency_reaches_each_target_exactly_and_does_not_drift(low_latency_run):
    cfg = C.load_config(LOW_LATENCY)
    t_s, n_acc = cfg.timing.setpoint_period_s, cfg.timing.ticks_per_accel
    traj = rows(low_latency_run / "trajectory.csv")
    by_tick = {int(r["tick"]): r for r in traj}
    # The last change sends x to rest from mid-transition: sampled at its own tick (T_S = t_s),
    # rest reached after exactly dt / t_s steps (the row of tick k holds the state after
    # tick k's step), not earlier: a small |dv|, not a stretched transition.
    k_change = round(_LAST_CHANGE_S / t_s)
    assert float(by_tick[k_change - 1]["vx_mm_s"]) != 0.0
    assert float(by_tick[k_change + n_acc - 2]["vx_mm_s"]) != 0.0
    for k in range(k_change + n_acc - 1, k_change + n_acc + 20):
        r = by_tick[k]
        assert float(r["vx_mm_s"]) == 0.0 and float(r["ax_mm_s2"]) == 0.0
    # At rest nothing moves, bit for bit: no drift of the position or the joints.
    rest = [by_tick[k] for k in range(k_change + n_acc - 1, round(_DURATION_S / t_s))]
    for col in ("x_mm", "y_mm", "z_mm", "q1_mm", "q2_mm", "q3_rad"):
        assert len({r[col] for r in rest}) == 1, col


def test_low_latency_input_delay_meets_its_goal_where_the_default_does_not(low_latency_run, tmp_path):
    low = analyse_run(low_latency_run).as_dict()
    t_s = C.load_config(LOW_LATENCY).timing.setpoint_period_s
    goal_ms = (2 * t_s + 0.001) * 1e3
    assert low["input_changes"] == len(_EVENTS)
    assert low["input_delay_ms"]["p99"] <= goal_ms
    # The same changes with the paper's T_S = 100 ms wait for its next sample; a sample sees
    # the newest change since the previous one, and its setpoint goes out one t_s later when
    # setpoints are sent on the deadline.  Expected delays from the script alone:
    default_cfg = C.load_config(C.DEFAULT_CONFIG_PATH)
    u, t_s = default_cfg.timing.ticks_per_input, default_cfg.timing.setpoint_period_s
    late = 1 if default_cfg.loop.send_policy is C.SendPolicy.DEADLINE else 0
    change_ticks = [round(t / t_s) for t, _ in _EVENTS]
    expected = []
    for sample in range(0, round(_DURATION_S / t_s) + 1, u):
        seen = [c for c in change_ticks if sample - u < c <= sample]
        if seen:
            expected.append((sample + late - max(seen)) * t_s * 1e3)
    report = analyse_run(_run(tmp_path, str(C.DEFAULT_CONFIG_PATH)))
    measured = sorted(report.records["input_delay_ms"].values)
    assert len(measured) == len(expected)
    assert all(math.isclose(m, e, abs_tol=1e-6) for m, e in zip(measured, sorted(expected), strict=True))
    assert max(expected) > goal_ms
