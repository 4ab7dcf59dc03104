"""Homing: the simulated drive's homing mode, the master's procedure over SDO, the run's
refusal of an axis not homed since power-on, and ``athena-hil home`` against ``sim-drives``
in another process."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time

import can
import pytest
import yaml

from athena_hil import config as config_mod
from athena_hil.cli.main import main
from athena_hil.config import HomingConfig
from athena_hil.drivers.constants import NMT_RESET_NODE
from athena_hil.drivers.faults import parse_personality
from athena_hil.drivers.homing import home_axis, is_homed, unhomed_axes
from athena_hil.drivers.sdosession import SdoSession
from athena_hil.drivers.states import (
    SW_HOMING_ATTAINED,
    SW_HOMING_ERROR,
    SW_TARGET_REACHED,
    PowerState,
)
from athena_hil.drivers.units import axis_scales
from tests import hil
from tests.bringup_helpers import cli, sim_on_virtual

SCENARIO = ("--input", "scenario", "--scenario", "paper-table1", "--duration", "0.3")
FAST = dict(speed_switch=50.0, speed_zero=5.0, acceleration=1000.0, timeout_s=10.0)


def _session(config_path):
    cfg = config_mod.load_config(config_path)
    bus = can.Bus(interface="virtual", channel=cfg.bus.channel)
    return cfg, bus, SdoSession(cfg, bus)


def _home(config_path, i, homing, **kw):
    cfg, bus, session = _session(config_path)
    try:
        with session:
            port = session.sdo[cfg.drives.axes[i].node_id]
            return home_axis(port, axis_scales(cfg)[i], homing,
                             state_timeout_s=cfg.drives.state_timeout_s, **kw), port
    finally:
        bus.shutdown()


@pytest.mark.parametrize("method, start_mm", [(21, 50.0), (21, 1.0), (22, 50.0), (22, 1.0),
                                              (19, 50.0), (19, 1.0), (20, 50.0), (20, 1.0)])
def test_a_switch_method_homes_at_the_edge_from_either_side(tmp_path, method, start_mm):
    """q1's switch edge at 3 mm (simulator.home_switch); home offset 7: after the homing the
    position reads 7 at the edge (plus the braking after it), the drive is disabled in CSP."""
    def edit(data):
        data["simulator"]["home_switch"] = [3.0, -145.0, 0.0, 0.0]
    with sim_on_virtual(tmp_path, initial_q=(start_mm, -200.0, 0.9, 0.0), homed=False, edit=edit) as (path, sim):
        drive = sim.drives[0]
        result, _ = _home(path, 0, HomingConfig(method, 7.0, **FAST))
        assert result.homed, result.detail
        # the last approach at 5 mm/s crosses the edge and brakes at 1000 mm/s^2
        assert 7.0 - 0.1 < result.position < 7.0 + 0.1
        assert drive.state is PowerState.SWITCH_ON_DISABLED and drive.mode == 8
        assert drive.homing.homed
        # the frame moved by offset - edge: the switch edge now reads 7 mm
        assert drive.homing.switch_counts == pytest.approx(7000.0)


def test_current_position_method_sets_the_offset_without_motion(tmp_path):
    with sim_on_virtual(tmp_path, initial_q=(50.0, -200.0, 1.1, 0.3), homed=False) as (path, sim):
        drive = sim.drives[2]
        before = drive.position
        result, _ = _home(path, 2, HomingConfig(37, 0.9, 0.0, 0.0, 0.0, 2.0))
        assert result.homed and result.position == pytest.approx(0.9)
        assert drive.position == pytest.approx(90000.0) and drive.position != before
        assert drive.velocity == 0.0


def test_a_drive_powers_on_not_homed_and_a_reset_node_forgets_the_homing(tmp_path):
    with sim_on_virtual(tmp_path, homed=False) as (path, sim):
        cfg, bus, session = _session(path)
        try:
            with session:
                ports = [session.sdo[a.node_id] for a in cfg.drives.axes]
                assert unhomed_axes(cfg, ports) == [f"q{i} (node {i})" for i in range(1, 5)]
                result = home_axis(ports[3], axis_scales(cfg)[3], cfg.drives.axes[3].homing,
                                   state_timeout_s=cfg.drives.state_timeout_s)
                assert result.homed
                assert is_homed(ports[3]) and not is_homed(ports[2])
                session.nodes[4].nmt.send_command(NMT_RESET_NODE)
                time.sleep(0.2)
                assert not is_homed(ports[3])
        finally:
            bus.shutdown()


def test_the_statusword_in_homing_mode_follows_the_standard_table(tmp_path):
    """In progress 0/0/0, attained at rest 1/1/0 (bits 10/12/13); bit 12 in CSP is "follows"."""
    with sim_on_virtual(tmp_path, initial_q=(50.0, -200.0, 0.9, 0.0), homed=False,
                        edit=_switch_at_2_mm) as (path, sim):
        drive = sim.drives[0]
        seen = []
        result, _ = _home(path, 0, HomingConfig(21, 2.0, **FAST),
                          stop_requested=lambda: seen.append(drive.statusword()) and False)
        assert result.homed
        bits = {(bool(sw & SW_TARGET_REACHED), bool(sw & SW_HOMING_ATTAINED), bool(sw & SW_HOMING_ERROR))
                for sw in seen}
        assert (False, False, False) in bits            # in progress
        assert all(not error for _, _, error in bits)
        drive.mode = 6                                  # done: 1/1/0
        assert drive.statusword() & 0x3400 == SW_TARGET_REACHED | SW_HOMING_ATTAINED


def _switch_at_2_mm(data):
    data["simulator"]["home_switch"] = [2.0, -145.0, 0.0, 0.0]


def test_a_timeout_halts_and_disables_the_drive_not_homed(tmp_path):
    with sim_on_virtual(tmp_path, initial_q=(50.0, -200.0, 0.9, 0.0), homed=False,
                        edit=_switch_at_2_mm) as (path, sim):
        slow = HomingConfig(21, 2.0, speed_switch=5.0, speed_zero=1.0, acceleration=100.0, timeout_s=0.3)
        result, _ = _home(path, 0, slow)
        assert not result.homed and "not attained within timeout_s = 0.3 s" in result.detail
        drive = sim.drives[0]
        assert drive.state is PowerState.SWITCH_ON_DISABLED and drive.mode == 8
        assert not drive.homing.homed
        assert abs(drive.velocity) == 0.0


def test_a_switch_beyond_the_travel_is_a_homing_error(tmp_path):
    """The edge below q1's hardware limit: the search reaches the limit, the drive faults
    (0x8612) with statusword bit 13; the homing fails and names it."""
    def edit(data):
        data["simulator"]["home_switch"] = [-50.0, -145.0, 0.0, 0.0]
    with sim_on_virtual(tmp_path, initial_q=(5.0, -200.0, 0.9, 0.0), homed=False, edit=edit) as (path, sim):
        result, _ = _home(path, 0, HomingConfig(21, 2.0, **FAST))
        assert not result.homed
        assert "homing error" in result.detail or "left OPERATION ENABLED" in result.detail
        assert sim.drives[0].state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE)
        assert not sim.drives[0].homing.homed


def test_ctrl_c_halts_the_homing(tmp_path):
    with sim_on_virtual(tmp_path, initial_q=(50.0, -200.0, 0.9, 0.0), homed=False,
                        edit=_switch_at_2_mm) as (path, sim):
        drive = sim.drives[0]
        # Ctrl-C once the search has moved the axis 5 mm (from 50 mm towards the switch at 2 mm):
        # the request comes while the drive is certainly moving, however slow the host.
        moved_5_mm = 45.0 * drive.scale.counts_per_unit
        result, _ = _home(path, 0, HomingConfig(21, 2.0, **FAST),
                          stop_requested=lambda: drive.position < moved_5_mm)
        assert not result.homed and "interrupted" in result.detail
        assert drive.state is PowerState.SWITCH_ON_DISABLED and drive.velocity == 0.0
        assert 5.0 < result.position < 45.0             # it had moved, and stopped before the switch


def test_the_simulator_refuses_a_method_it_does_not_implement(tmp_path):
    with sim_on_virtual(tmp_path, homed=False) as (path, sim):
        result, _ = _home(path, 0, HomingConfig(1, 0.0, **FAST))
        assert not result.homed and "0x6098" in result.detail


def test_check_config_names_a_homing_method_the_simulator_does_not_implement(tmp_path, capsys):
    data = yaml.safe_load(config_mod.DEFAULT_CONFIG_PATH.read_text())
    data["drives"]["axes"][1]["homing"]["method"] = 1      # limit switch: real drives only
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["check-config", str(path)]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines()
                if line.startswith("warning:") and "homing method" in line]
    assert len(warnings) == 1, warnings
    assert "drives.axes[1] (q2): homing method 1" in warnings[0] and "0x06090030" in warnings[0]
    assert main(["check-config", str(config_mod.DEFAULT_CONFIG_PATH)]) == 0
    assert "homing method" not in capsys.readouterr().err     # the shipped methods: all simulated


# --------------------------------------------------------------------------- the run
def _tip_q(path):
    return hil.initial_q_of_tip(path, config_mod.load_config(path).initial_tip_mm)


def test_a_run_refuses_an_axis_not_homed_since_power_on(tmp_path, capsys):
    q0 = _tip_q(config_mod.DEFAULT_CONFIG_PATH)
    with sim_on_virtual(tmp_path, initial_q=q0, homed=False) as (path, _):
        code = cli("run", "--config", str(path), *SCENARIO, "--out", str(tmp_path / "r1"))
        err = capsys.readouterr().err
        assert code == 5, err
        assert "q1 (node 1), q2 (node 2), q3 (node 3), q4 (node 4): needs homing" in err
        assert "--allow-unhomed" in err and "athena-hil home" in err


@pytest.mark.slow
def test_allow_unhomed_runs_and_home_homes_first(tmp_path, capsys):
    q0 = _tip_q(config_mod.DEFAULT_CONFIG_PATH)
    with sim_on_virtual(tmp_path, initial_q=q0, homed=False) as (path, sim):
        code = cli("run", "--config", str(path), *SCENARIO, "--allow-unhomed",
                   "--out", str(tmp_path / "r2"))
        captured = capsys.readouterr()
        assert code == 0, captured.err
        assert "not homed since power-on; starting anyway" in captured.err
        assert not any(d.homing.homed for d in sim.drives)
    with sim_on_virtual(tmp_path, homed=False) as (path, sim):
        # from the middle of the joint limits: homed, the pose is the start tip and the run starts
        assert cli("run", "--config", str(path), *SCENARIO, "--home", "--out", str(tmp_path / "r3")) == 0
        assert all(d.homing.homed for d in sim.drives)


def test_a_config_without_homing_is_not_checked(tmp_path, capsys):
    def edit(data):
        for axis in data["drives"]["axes"]:
            axis["homing"] = "none"
    q0 = _tip_q(config_mod.DEFAULT_CONFIG_PATH)
    with sim_on_virtual(tmp_path, initial_q=q0, homed=False, edit=edit) as (path, _):
        code = cli("run", "--config", str(path), *SCENARIO, "--out", str(tmp_path / "r4"))
        assert code == 0, capsys.readouterr().err
        assert "0x6098" not in (tmp_path / "r4" / "can.log").read_text()


def test_run_sim_starts_homed(tmp_path, capsys):
    """The quick start: the in-process simulator stands at the start pose, homed."""
    code = cli("run", "--sim", "--duration", "0.3", "--out", str(tmp_path / "r5"))
    assert code == 0, capsys.readouterr().err


# --------------------------------------------------------------------------- home, two processes
def _frames_of(monitor, cob):
    return [f for f in monitor.frames() if f.arbitration_id == cob]


@pytest.mark.slow
def test_home_homes_every_axis_that_needs_it_against_sim_drives(tmp_path):
    with hil_sim_drives_unhomed(tmp_path) as (endpoint, config_path, monitor):
        done = subprocess.run([sys.executable, "-m", "athena_hil.cli.main", "home", "--config",
                               str(config_path)], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        lines = done.stdout.splitlines()
        assert [ln.split(" method")[0] for ln in lines] == [f"q{i} (node {i})" for i in range(1, 5)]
        assert all(" homed in " in ln for ln in lines), done.stdout
        assert "position 49.0" in lines[0] and "position -194.6" in lines[1]
        assert "position 1.028 rad" in lines[2] and "position 0 rad" in lines[3]
        # every drive's last controlword (SDO download of 0x6040) is disable voltage, and it
        # went back to CSP (0x6060 = 8) after it
        for node in range(1, 5):
            downloads = [f.data for f in _frames_of(monitor, 0x600 + node)
                         if f.data[0] & 0xE0 == 0x20]
            controlwords = [d[4] for d in downloads if d[1:3] == b"\x40\x60"]
            modes = [d[4] for d in downloads if d[1:3] == b"\x60\x60"]
            assert controlwords[-1] == 0x00 and 0x1F in controlwords
            assert modes[-1] == 8


@pytest.mark.slow
def test_ctrl_c_during_home_halts_and_disables_the_drive(tmp_path):
    with hil_sim_drives_unhomed(tmp_path, _switch_at_2_mm) as (endpoint, config_path, monitor):
        proc = subprocess.Popen([sys.executable, "-m", "athena_hil.cli.main", "home", "--config",
                                 str(config_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # q1 searches its switch 48 mm away at 20 mm/s: interrupt it on the way
        assert monitor.wait_for(lambda frames: any(f.arbitration_id == 0x601 and f.data[1:3] == b"\x40\x60"
                                                   and f.data[4] == 0x1F for f in frames), 20.0)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
        assert proc.returncode == 130, stderr
        assert "q1 (node 1) method 21: FAILED" in stdout and "interrupted (Ctrl-C)" in stdout
        assert "halting and disabling" in stderr
        downloads = [f.data for f in _frames_of(monitor, 0x601) if f.data[0] & 0xE0 == 0x20]
        controlwords = [d[4] | d[5] << 8 for d in downloads if d[1:3] == b"\x40\x60"]
        assert controlwords[-2:] == [0x010F, 0x0000]          # halt, then disable voltage
        assert not any(f.arbitration_id == 0x602 for f in monitor.frames())   # q2 never started


def test_home_refuses_a_drive_in_fault_unless_told_to_reset_it(tmp_path, capsys):
    personality = parse_personality("power_on_fault:4=0x2310", [1, 2, 3, 4])
    with sim_on_virtual(tmp_path, personalities=[personality]) as (path, sim):
        assert cli("home", "--config", str(path), "--axis", "q4") == 4
        out = capsys.readouterr().out
        assert "q4 (node 4) method 37: FAILED" in out and "0x603F = 0x2310" in out
        assert "--fault-reset" in out and not sim.drives[3].homing.homed
        assert cli("home", "--config", str(path), "--axis", "q4", "--fault-reset") == 0
        assert sim.drives[3].homing.homed and sim.drives[3].state is PowerState.SWITCH_ON_DISABLED


def test_home_axis_with_homing_none_is_refused(tmp_path, capsys):
    def edit(data):
        data["drives"]["axes"][3]["homing"] = "none"
    with sim_on_virtual(tmp_path, edit=edit) as (path, _):
        assert cli("home", "--config", str(path), "--axis", "q4") == 5
        assert "q4: its config says homing: none" in capsys.readouterr().err



@contextlib.contextmanager
def hil_sim_drives_unhomed(tmp_path, edit=None):
    """``sim-drives`` in its own process, powered on at the middle of the joint limits (no
    --initial-q: not homed), on python-can-remote, with a frame monitor; ``edit(data)``
    changes the config first."""
    with contextlib.ExitStack() as stack:
        server = hil.RemoteCanServer(tmp_path / "can_remote.log")
        stack.callback(server.stop)
        config_path = hil.write_hil_config(tmp_path / "robot.yaml", server.endpoint, edit)
        monitor = hil.FrameMonitor(server.endpoint)
        stack.callback(monitor.stop)
        sim = hil.SimDrives(server.endpoint, config_path, tmp_path / "sim-drives.log")
        stack.callback(sim.stop)
        if not monitor.wait_for(lambda _: {1, 2, 3, 4} <= monitor.boot_ups() or not sim.alive(),
                                hil.SIM_BOOT_TIMEOUT_S):
            raise AssertionError(f"sim-drives did not boot: {sim.log()}")
        yield server.endpoint, config_path, monitor

