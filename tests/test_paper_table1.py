"""The paper's case study (Table 1): displacements, and the end-tip check.

``tools/paper_figures.py`` writes the trajectory; a deliberately separate, simple
implementation of the same rules in this file (jerk found by bisection on the
trapezoid's area, acceleration integrated numerically at t_s / 100) reproduces it.
"""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from athena_hil.config import load_config
from athena_hil.core.kinematics import Kinematics
from athena_hil.inputs.scenario import load_scenario

SUB = 100          # integration sub-steps per tick in the independent implementation


def _tool():
    tool = Path(__file__).resolve().parents[1] / "tools" / "paper_figures.py"
    spec = importlib.util.spec_from_file_location("paper_figures", tool)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def trajectory(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert _tool().main(["--out", str(out), "--no-plots"]) == 0
    with open(out / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    header = list(rows[0])
    numeric = {k: np.array([float(r[k]) for r in rows]) for k in header if k != "state"}
    return header, numeric


# --------------------------------------------------------------------- independent implementation
def _level(d: float) -> tuple[float, float]:
    """Table 1 staircase, written out: |d| < 0.1 rest, < 0.6 v1, else v2 (signed)."""
    m = abs(d)
    v, a = (0.0, 0.0) if m < 0.1 else ((5.0, 30.0) if m < 0.6 else (10.0, 60.0))
    return (v if d >= 0 else -v), a


def _trapezoid(a0, dv, a_lim, T):
    """(sign, t1, t2, t3, peak) of the rule's trapezoid, found by bisection on the jerk."""
    s = 1.0 if dv >= a0 * T / 2 else -1.0
    a0n, dvn = s * a0, s * dv
    assert dvn < a_lim * T, "Table 1 needs no stretched transition"

    def shape(j):
        peak = (j * T + a0n) / 2
        if peak <= a_lim:
            t1, t3 = (peak - a0n) / j, peak / j
            return t1, 0.0, t3, peak
        t1, t3 = (a_lim - a0n) / j, a_lim / j
        return t1, T - t1 - t3, t3, a_lim

    def area(j):
        t1, t2, t3, p = shape(j)
        return (a0n + p) / 2 * t1 + p * t2 + p / 2 * t3

    lo, hi = abs(a0n) / T + 1e-12, 1e8
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if area(mid) < dvn else (lo, mid)
    t1, t2, t3, p = shape((lo + hi) / 2)
    return s, t1, t2, t3, p, a0n


def _accel(tr, t):
    s, t1, t2, t3, p, a0n = tr
    if t <= t1:
        return s * (a0n + (p - a0n) * t / t1) if t1 > 0 else s * p
    if t <= t1 + t2:
        return s * p
    if t <= t1 + t2 + t3:
        return s * p * (1 - (t - t1 - t2) / t3)
    return 0.0


def independent_tip(cfg, scenario):
    """Tip positions and velocities per tick from the rules, integrated numerically."""
    t_s, u, dt = cfg.timing.setpoint_period_s, cfg.timing.ticks_per_input, cfg.timing.accel_time_s
    n = round(scenario.duration_s / t_s)
    h = t_s / SUB
    times = [e.time_s for e in scenario.events]
    pos = np.zeros((n + 1, 3))
    vel = np.zeros((n + 1, 3))
    for axis in range(3):
        p, v, a = scenario.initial_tip_mm[axis], 0.0, 0.0
        target, target_a = 0.0, 0.0
        tr, t_start = None, 0
        pos[0, axis] = p
        for k in range(n):
            if k % u == 0:
                past = [e for t, e in zip(times, scenario.events, strict=True) if t <= k * t_s + 1e-9]
                v_new, a_new = _level(past[-1].deflection[axis]) if past else (0.0, 0.0)
                if v_new != target:
                    a_lim = max(target_a, a_new, abs(a))
                    tr, t_start = _trapezoid(a, v_new - v, a_lim, dt), k
                    target, target_a = v_new, (a_new if v_new else 0.0)
            for i in range(SUB):
                a_next = _accel(tr, (k - t_start) * t_s + (i + 1) * h) if tr else 0.0
                v_next = v + (a + a_next) / 2 * h
                p += (v + v_next) / 2 * h + (a - a_next) * h * h / 12   # exact for linear a
                v, a = v_next, a_next
            if tr and k + 1 - t_start == cfg.timing.ticks_per_accel:
                v, a, tr = target, 0.0, None        # the rule: the target exactly at dt
            pos[k + 1, axis], vel[k + 1, axis] = p, v
    return pos, vel


# --------------------------------------------------------------------- tests
def test_columns_are_the_design_contract(trajectory):
    header, _ = trajectory
    contract = ("time_s, x_mm, y_mm, z_mm, vx_mm_s, vy_mm_s, vz_mm_s, ax_mm_s2, ay_mm_s2, az_mm_s2, "
                "q1_mm, q2_mm, q3_rad, q4_rad, dq1_mm_s, dq2_mm_s, dq3_rad_s, ddq1_mm_s2, ddq2_mm_s2, "
                "ddq3_rad_s2, det_A, scale, state").split(", ")
    assert header[:len(contract)] == contract


def test_table1_displacements(trajectory):
    _, c = trajectory
    assert c["time_s"][-1] == pytest.approx(3.0)
    assert c["x_mm"][-1] - c["x_mm"][0] == pytest.approx(3.0, abs=1e-6)
    assert c["y_mm"][-1] - c["y_mm"][0] == pytest.approx(2.0, abs=1e-6)
    # z: stage 7 replans mid-transition, so no step-integral shortcut; the independent
    # implementation below checks it.
    assert c["z_mm"][-1] - c["z_mm"][0] == pytest.approx(4.5, abs=0.01)


def test_time_column_is_tick_times_period(trajectory):
    _, c = trajectory
    t_s = load_config().timing.setpoint_period_s
    assert np.array_equal(c["time_s"], c["tick"] * t_s)


def test_independent_implementation_reproduces_the_trajectory(trajectory):
    _, c = trajectory
    cfg = load_config()
    pos, vel = independent_tip(cfg, load_scenario("paper-table1"))
    tip = np.stack([c["x_mm"], c["y_mm"], c["z_mm"]], axis=1)
    v = np.stack([c["vx_mm_s"], c["vy_mm_s"], c["vz_mm_s"]], axis=1)
    assert np.abs(tip[-1] - pos[-1]).max() < 0.01          # the end tip within 0.01 mm
    assert np.abs(tip - pos).max() < 1e-6                  # in fact the whole path
    # The sub-step trapezoid is exact for linear a except in the sub-step holding a kink
    # (error <= jerk * h^2 / 8 per kink, h = t_s / SUB): about 1e-6 mm/s here.
    assert np.abs(v - vel).max() < 1e-5


def test_limits_continuity_and_rest(trajectory):
    _, c = trajectory
    t_s = load_config().timing.setpoint_period_s
    for axis in "xyz":
        a = c[f"a{axis}_mm_s2"]
        v = c[f"v{axis}_mm_s"]
        p = c[f"{axis}_mm"]
        assert np.abs(a).max() <= 60.0 + 1e-9
        assert np.abs(np.diff(v)).max() <= 60.0 * t_s + 1e-9      # no velocity jump
        rest = (v[1:] == 0) & (v[:-1] == 0) & (a[1:] == 0) & (a[:-1] == 0)
        assert rest.sum() > 50
        assert np.array_equal(p[1:][rest], p[:-1][rest])          # no drift at rest, bit for bit
    # The x and y axes only use the 30 mm/s^2 level.
    assert np.abs(c["ax_mm_s2"]).max() <= 30.0 + 1e-9
    assert np.abs(c["ay_mm_s2"]).max() <= 30.0 + 1e-9


def test_joint_columns_are_the_ikm_of_the_tip_columns(trajectory):
    _, c = trajectory
    kin = Kinematics.from_config(load_config())
    tip = np.stack([c["x_mm"], c["y_mm"], c["z_mm"]], axis=1)
    v = np.stack([c["vx_mm_s"], c["vy_mm_s"], c["vz_mm_s"]], axis=1)
    a = np.stack([c["ax_mm_s2"], c["ay_mm_s2"], c["az_mm_s2"]], axis=1)
    q = np.stack([c["q1_mm"], c["q2_mm"], c["q3_rad"]], axis=1)
    dq = np.stack([c["dq1_mm_s"], c["dq2_mm_s"], c["dq3_rad_s"]], axis=1)
    ddq = np.stack([c["ddq1_mm_s2"], c["ddq2_mm_s2"], c["ddq3_rad_s2"]], axis=1)
    A = kin.jacobian(tip)
    A_dot = kin.jacobian_dot(tip, v)
    assert np.allclose(q, kin.ik(tip), rtol=0, atol=1e-9)
    assert np.allclose(dq, -np.einsum("nij,nj->ni", A, v), rtol=1e-9, atol=1e-9)             # Eq. 6
    assert np.allclose(ddq, -(np.einsum("nij,nj->ni", A_dot, v) + np.einsum("nij,nj->ni", A, a)),
                       rtol=1e-7, atol=1e-9)
    assert np.allclose(c["det_A"], kin.det_a(tip), rtol=1e-12)
    assert np.all(c["det_A"] < 0)                 # singularity-free, sign constant (the paper's Section 4)


def test_figures_are_written(tmp_path):
    pytest.importorskip("matplotlib")
    assert _tool().main(["--out", str(tmp_path)]) == 0
    for name in ("trajectory.csv", "fig3_tip.png", "fig4_joints.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_without_matplotlib_the_csv_is_still_written(tmp_path, monkeypatch, capsys):
    # Simulate an installation without the plot extra: the import fails.
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert _tool().main(["--out", str(tmp_path)]) == 0
    assert "pip install -e '.[plot]'" in capsys.readouterr().err
    assert (tmp_path / "trajectory.csv").exists()
    assert not (tmp_path / "fig3_tip.png").exists()


def test_bad_scenario_is_a_clean_error(tmp_path, capsys):
    assert _tool().main(["--out", str(tmp_path), "--scenario", "no-such-scenario"]) == 2
    assert "unknown scenario" in capsys.readouterr().err


def test_figures_of_a_recorded_run_are_titled_by_its_scenario(tmp_path):
    """--run draws a run directory's trajectory (here a stepped simulated run) and titles it."""
    pytest.importorskip("matplotlib")
    from athena_hil.cli.main import main as cli_main
    run = tmp_path / "run"
    assert cli_main(["run", "--sim", "--fast", "--duration", "0.5", "--out", str(run)]) == 0
    tool = _tool()
    rows, name = tool.read_run(run)
    assert len(rows) >= 51 and rows[0]["tick"] == 0.0          # 0.5 s, then the controlled stop
    assert "paper-table1" in name
    assert tool.main(["--run", str(run)]) == 0
    for fig in ("fig3_tip.png", "fig4_joints.png"):
        assert (run / fig).stat().st_size > 1000


def test_a_run_directory_without_a_trajectory_is_a_clean_error(tmp_path, capsys):
    assert _tool().main(["--run", str(tmp_path)]) == 2
    assert "trajectory.csv" in capsys.readouterr().err
