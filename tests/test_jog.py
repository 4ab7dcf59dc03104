"""``athena-hil jog``: a joint at a bounded speed for a duration, the others held; the tip a
few millimetres; the stops (duration, joint limit, drive fault, Ctrl-C); the refusals; a run
directory; and the joint jog against ``sim-drives`` in another process."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from athena_hil import config as config_mod
from athena_hil.drivers.faults import parse_fault
from athena_hil.drivers.states import PowerState
from tests import hil
from tests.bringup_helpers import cli, sim_on_virtual

DEFAULT_CFG = config_mod.load_config(config_mod.DEFAULT_CONFIG_PATH)
Q0 = hil.initial_q_of_tip(config_mod.DEFAULT_CONFIG_PATH, DEFAULT_CFG.initial_tip_mm)


def _summary(out):
    return json.loads((out / "summary.json").read_text())


def _disabled(sim) -> bool:
    return all(d.state in (PowerState.SWITCH_ON_DISABLED, PowerState.READY_TO_SWITCH_ON)
               for d in sim.drives)


def test_a_joint_jog_moves_that_joint_by_v_times_duration_and_holds_the_others(tmp_path, capsys):
    with sim_on_virtual(tmp_path, initial_q=Q0) as (path, sim):
        out = tmp_path / "jog"
        assert cli("jog", "q2", "-2", "--duration", "1.5", "--config", str(path), "--out", str(out)) == 0
        s = _summary(out)
        assert s["outcome"] == "completed" and s["stopped"] == "duration"
        assert s["moved"][1] == pytest.approx(-3.0, abs=0.05)
        assert all(abs(m) < 1e-3 for i, m in enumerate(s["moved"]) if i != 1)
        assert _disabled(sim)
        rows = list(csv.DictReader(open(out / "jog.csv")))
        # the other joints' setpoints never changed; the jogged one never faster than 2 mm/s
        assert {float(r["q1_set"]) for r in rows} == {s["start_q"][0]}
        steps = [abs(float(b["q2_set"]) - float(a["q2_set"])) for a, b in zip(rows, rows[1:], strict=False)]
        assert max(steps) <= 2.0 * DEFAULT_CFG.timing.setpoint_period_s + 1e-9
        assert (out / "can.log").stat().st_size > 0
        assert "jog: stopped (duration); moved q1 +0, q2 -2.9" in capsys.readouterr().out


def test_a_joint_jog_stops_before_the_joint_limit(tmp_path):
    lo, hi = DEFAULT_CFG.limits.joints.position[0]
    with sim_on_virtual(tmp_path, initial_q=(hi - 1.5, *Q0[1:])) as (path, sim):
        out = tmp_path / "jog"
        assert cli("jog", "q1", "5", "--duration", "10", "--config", str(path), "--out", str(out)) == 0
        s = _summary(out)
        assert s["stopped"] == "joint limit"
        clearance = 0.01 * (hi - lo)
        assert hi - clearance - 0.05 <= s["final_q"][0] <= hi - clearance + 1e-6
        assert _disabled(sim)


def test_a_joint_jog_stops_before_the_tip_leaves_the_workspace(tmp_path):
    from athena_hil.core.kinematics import Kinematics
    from athena_hil.core.watchdog import Watchdog

    with sim_on_virtual(tmp_path, initial_q=Q0) as (path, sim):
        out = tmp_path / "jog"
        assert cli("jog", "q3", "0.1", "--duration", "10", "--config", str(path), "--out", str(out)) == 0
        s = _summary(out)
        assert s["stopped"] == "workspace limit" and s["moved"][2] > 0.005
        kin = Kinematics.from_config(DEFAULT_CFG)
        assert Watchdog(DEFAULT_CFG, kin).check_pose(s["final_tip_mm"], s["final_q"][3]) == ()


def test_a_joint_next_to_its_limit_is_refused_toward_it(tmp_path, capsys):
    lo, hi = DEFAULT_CFG.limits.joints.position[0]
    with sim_on_virtual(tmp_path, initial_q=(hi - 0.5, *Q0[1:])) as (path, _):
        assert cli("jog", "q1", "1", "--config", str(path), "--out", str(tmp_path / "j")) == 5
        assert "jog the other way" in capsys.readouterr().err


def test_a_tip_jog_moves_the_tip_by_the_given_vector(tmp_path):
    with sim_on_virtual(tmp_path, initial_q=Q0) as (path, sim):
        out = tmp_path / "jog"
        assert cli("jog", "--tip", "1", "-1", "-2", "--config", str(path), "--out", str(out)) == 0
        s = _summary(out)
        moved = [e - b for e, b in zip(s["final_tip_mm"], s["start_tip_mm"], strict=True)]
        assert moved == pytest.approx([1.0, -1.0, -2.0], abs=0.05)
        assert s["moved"][3] == pytest.approx(0.0, abs=1e-6)


def test_a_tip_jog_outside_the_workspace_is_refused_before_anything_moves(tmp_path, capsys):
    near_top = hil.initial_q_of_tip(config_mod.DEFAULT_CONFIG_PATH, (200.0, 150.0, -84.0))
    with sim_on_virtual(tmp_path, initial_q=near_top) as (path, sim):
        before = [d.position for d in sim.drives]
        assert cli("jog", "--tip", "0", "0", "9", "--config", str(path), "--out", str(tmp_path / "j")) == 5
        assert "box.z_max" in capsys.readouterr().err
        assert [d.position for d in sim.drives] == before


@pytest.mark.parametrize("args, says", [
    (["q1", "6"], "expected 0 < |v| <= 5 mm/s"),
    (["q3", "0.2"], "expected 0 < |v| <= 0.1 rad/s"),
    (["q5", "1"], "axis 'q5': expected one of q1, q2, q3, q4"),
    (["--tip", "20", "0", "0"], "at most 10 mm"),
    (["q1", "1", "--tip", "1", "0", "0"], "not both"),
    ([], "expected AXIS VELOCITY"),
    (["q1", "1", "--duration", "0"], "expected a time > 0 s"),
])
def test_a_jog_outside_its_bounds_is_refused_with_one_line(tmp_path, capsys, args, says):
    with sim_on_virtual(tmp_path, initial_q=Q0) as (path, sim):
        assert cli("jog", *args, "--config", str(path), "--out", str(tmp_path / "j")) == 5
        err = capsys.readouterr().err
        assert says in err and len(err.strip().splitlines()) == 1, err
        assert all(d.state is not PowerState.OPERATION_ENABLED for d in sim.drives)


def test_a_drive_fault_quick_stops_the_jog(tmp_path, capsys):
    fault = parse_fault("emcy@0.5:2", DEFAULT_CFG.timing.setpoint_period_s, [1, 2, 3, 4])
    with sim_on_virtual(tmp_path, initial_q=Q0, faults=[fault]) as (path, sim):
        out = tmp_path / "jog"
        assert cli("jog", "q1", "1", "--duration", "5", "--config", str(path), "--out", str(out)) == 4
        s = _summary(out)
        assert s["outcome"] == "fault_stop" and "node 2" in s["stopped"]
        assert s["moved"][0] < 2.0
        assert all(d.state is not PowerState.OPERATION_ENABLED for d in sim.drives)


def test_an_unhomed_axis_refuses_the_jog_unless_allowed(tmp_path, capsys):
    with sim_on_virtual(tmp_path, initial_q=Q0, homed=False) as (path, sim):
        assert cli("jog", "q1", "1", "--duration", "0.5", "--config", str(path),
                   "--out", str(tmp_path / "j1")) == 5
        assert "needs homing" in capsys.readouterr().err
        assert cli("jog", "q1", "1", "--duration", "0.5", "--allow-unhomed", "--config", str(path),
                   "--out", str(tmp_path / "j2")) == 0


@pytest.mark.slow
def test_ctrl_c_is_a_controlled_stop(tmp_path):
    """SIGINT to the jog's process: it brakes to rest, disables, writes its summary."""
    with hil.hil_bench(tmp_path) as bench:
        out = tmp_path / "jog"
        proc = subprocess.Popen([sys.executable, "-m", "athena_hil.cli.main", "jog", "q1", "1",
                                 "--duration", "20", "--config", str(bench.config_path), "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        line = proc.stdout.readline()
        assert line.startswith("jog: q1 +1 mm/s"), proc.stderr.read()
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
        assert proc.returncode == 0, stderr
        s = _summary(out)
        assert s["stopped"] == "Ctrl-C" and 0.5 < s["moved"][0] < 2.0
        assert "braking to rest" in stderr


@pytest.mark.slow
def test_jog_q1_against_sim_drives_in_another_process(tmp_path):
    """`jog q1 1.0 --duration 2` moves q1 by about 2 mm (measured, in the
    drive's own TPDO1) and stops; q2..q4 do not move."""
    with hil.hil_bench(tmp_path) as bench:
        out = tmp_path / "jog"
        started = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "athena_hil.cli.main", "jog", "q1", "1.0",
                               "--duration", "2", "--config", str(bench.config_path), "--out", str(out)],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr + bench.diagnostics()
        s = _summary(out)
        assert s["moved"][0] == pytest.approx(2.0, abs=0.05)
        # what the drives reported on the bus (TPDO1: statusword u16, position i32, counts)
        cfg = config_mod.load_config(bench.config_path)
        for i, axis in enumerate(cfg.drives.axes):
            positions = [int.from_bytes(f.data[2:6], "little", signed=True) / axis.counts_per_unit
                         for f in bench.monitor.frames(after_s=started)
                         if f.arbitration_id == 0x180 + axis.node_id and len(f.data) >= 6]
            assert positions, f"no TPDO1 of node {axis.node_id}"
            spread = max(positions) - min(positions)
            if i == 0:
                assert spread == pytest.approx(2.0, abs=0.05)
                assert positions[-1] == pytest.approx(positions[-5])   # at rest at the end
            else:
                assert spread < 1e-3 * (1 if i < 2 else 0.1) + 1e-9
