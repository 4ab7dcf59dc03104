"""``athena-hil probe``: the nodes on the bus with their NMT state, heartbeat, identity, CiA
402 state, errors, modes and configured objects; it never enables a drive (checked on the
frames it sends); against ``sim-drives`` in another process and in this one."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest

from athena_hil import config as config_mod
from athena_hil.drivers.constants import OD_PRODUCER_HEARTBEAT
from athena_hil.drivers.faults import parse_personality
from athena_hil.drivers.master import CiA402Drives
from athena_hil.drivers.sdosession import SdoSession
from tests import hil
from tests.bringup_helpers import Listener, cli, sim_on_virtual
from tests.test_homing import hil_sim_drives_unhomed

CONTROLWORD_ENABLE_BITS = 0x0F      # switch on, enable voltage, quick stop, enable operation


def _probe_json(capsys, path, *extra):
    code = cli("probe", "--json", "--config", str(path), *extra)
    out = capsys.readouterr()
    return code, json.loads(out.out) if out.out.strip() else None, out.err


def _no_enable_sent(frames, node_ids) -> None:
    """Nothing that could enable a drive: no SDO download of 0x6040 (controlword), no RPDO, no
    SYNC, no NMT command; SDO requests are uploads (command specifier 2) only."""
    for f in frames:
        cob = f.arbitration_id
        assert cob != 0x000, "an NMT command was sent"
        assert cob != 0x080 or len(f.data) != 0, "a SYNC was sent"
        assert not any(cob in (0x200 + n, 0x300 + n, 0x400 + n, 0x500 + n) for n in node_ids), \
            f"an RPDO was sent: {f}"
        if any(cob == 0x600 + n for n in node_ids):
            assert f.data[0] & 0xE0 == 0x40, f"an SDO request other than an upload: {bytes(f.data).hex()}"
            assert not (f.data[1:3] == b"\x40\x60" and f.data[0] & 0xE0 == 0x20 and
                        f.data[4] & CONTROLWORD_ENABLE_BITS), "a controlword with enable bits"


@pytest.mark.slow
def test_probe_lists_four_nodes_with_identity_and_state_against_sim_drives(tmp_path):
    with hil_sim_drives_unhomed(tmp_path) as (endpoint, config_path, monitor):
        mark = max((f.t_s for f in monitor.frames()), default=0.0)
        done = subprocess.run([sys.executable, "-m", "athena_hil.cli.main", "probe", "--json",
                               "--config", str(config_path)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        nodes = json.loads(done.stdout)
        assert [n["node_id"] for n in nodes] == [1, 2, 3, 4]
        assert [n["axis"] for n in nodes] == ["q1", "q2", "q3", "q4"]
        for n in nodes:
            assert n["answers_sdo"] and n["device_type"] == 0x00020192
            assert (n["vendor_id"], n["product_code"], n["revision"]) == (0, 0x402, 0x00010000)
            assert n["cia402_state"] == "SWITCH ON DISABLED (statusword 0x0250)"
            assert n["error_code"] == 0 and n["error_register"] == 0 and n["error_history"] == []
            assert n["modes"] == ["hm", "csp"]
            assert n["heartbeat_producer_ms"] == 0 and n["nmt_state"] is None   # power-on: no heartbeat
            assert n["objects"] and not n["errors"]
        _no_enable_sent([f for f in monitor.frames(after_s=mark)], [1, 2, 3, 4])
        table = subprocess.run([sys.executable, "-m", "athena_hil.cli.main", "probe",
                                "--config", str(config_path)], capture_output=True, text=True, timeout=60)
        rows = [ln for ln in table.stdout.splitlines() if ln[:4].strip().isdigit()]
        assert [int(r.split()[0]) for r in rows] == [1, 2, 3, 4]
        assert all("SWITCH ON DISABLED" in r and "hm,csp" in r for r in rows)


def test_probe_reads_back_the_configuration_and_the_heartbeat(tmp_path, capsys):
    """After the master's configuration (NMT OPERATIONAL, heartbeat every 0x1017 = 100 ms)
    every configured object reads back as configured."""
    with sim_on_virtual(tmp_path) as (path, _):
        cfg = config_mod.load_config(path)
        drives = CiA402Drives.from_config(cfg)
        try:
            drives.configure()
            code, nodes, err = _probe_json(capsys, path, "--listen", "0.35")
        finally:
            drives.close()
        assert code == 0, err
        for n in nodes:
            assert n["nmt_state"] == "OPERATIONAL"
            assert n["heartbeat_period_s"] == pytest.approx(0.1, abs=0.03)
            assert all(o["as_configured"] for o in n["objects"]), [o for o in n["objects"]
                                                                   if not o["as_configured"]]


def test_probe_shows_a_drive_in_fault_with_its_error_history(tmp_path, capsys):
    personality = parse_personality("power_on_fault:2=0x2310", [1, 2, 3, 4])
    with sim_on_virtual(tmp_path, personalities=[personality]) as (path, _):
        code = cli("probe", "--config", str(path))
        out = capsys.readouterr().out
        row = next(ln for ln in out.splitlines() if ln.startswith("   2"))
        assert "FAULT (statusword 0x0218)" in row and "0x2310" in row
        assert "node 2: error history 0x1003 0x00002310 (newest first)" in out
        assert code == 0


def test_probe_scan_finds_the_nodes_beyond_the_config(tmp_path, capsys):
    def edit(data):         # configure three of the four drives
        data["drives"]["axes"][3]["node_id"] = 9
    with sim_on_virtual(tmp_path) as (path, sim):
        # the simulator has the four drives of the shipped ids; the config knows 1, 2, 3 and 9
        cfg_path = hil.write_hil_config(tmp_path / "other.yaml",
                                        hil.CanEndpoint("virtual", config_mod.load_config(path).bus.channel), edit)
        code, nodes, _ = _probe_json(capsys, cfg_path, "--scan", "--listen", "0")
        assert [(n["node_id"], n["axis"], n["answers_sdo"]) for n in nodes] == [
            (1, "q1", True), (2, "q2", True), (3, "q3", True), (9, "q4", False), (4, None, True)]
        assert code == 5            # a configured node does not answer
        assert nodes[4]["objects"] == []


def test_probe_never_sends_an_enable(tmp_path, capsys):
    with sim_on_virtual(tmp_path) as (path, sim):
        listener = Listener(path)
        try:
            assert cli("probe", "--config", str(path), "--listen", "0") == 0
        finally:
            listener.stop()
        assert listener.frames
        _no_enable_sent(listener.frames, [1, 2, 3, 4])
        assert all(d.state.name == "SWITCH_ON_DISABLED" for d in sim.drives)


def test_probe_explains_a_node_left_stopped(tmp_path, capsys):
    with sim_on_virtual(tmp_path) as (path, sim):
        cfg = config_mod.load_config(path)
        bus = can.Bus(interface="virtual", channel=cfg.bus.channel)
        with SdoSession(cfg, bus) as session:
            session.sdo[1].write(OD_PRODUCER_HEARTBEAT, 0, 50)
            session.nodes[1].nmt.send_command(0x02)         # NMT stop
        bus.shutdown()
        code = cli("probe", "--config", str(path), "--listen", "0.2")
        out = capsys.readouterr().out
        assert "node 1: STOPPED, where a node serves no SDO" in out
        assert code == 5


def test_a_bus_that_cannot_be_opened_is_one_line(tmp_path, capsys):
    code = cli("probe", "-i", "no-such-interface", "-c", "x")
    err = capsys.readouterr().err
    assert code == 5 and len(err.strip().splitlines()) == 1
    assert "no-such-interface" in err


def test_the_heartbeat_period_is_the_mean_over_the_frames_timestamps():
    """A heartbeat that reaches the listener late does not stretch the period: it is timed by
    the frame's timestamp, and the period is the mean from the first to the last beat; a
    boot-up starts the count again, and a frame without a timestamp is timed on arrival."""
    from athena_hil.drivers.sdosession import HeartbeatWatch

    watch = HeartbeatWatch()
    assert watch.period_s is None and watch.state is None
    watch.on_frame(0x701, b"\x05", 10.000)
    assert watch.period_s is None and watch.state == 0x05     # one beat: no period yet
    for t_s in (10.130, 10.200, 10.300):                       # the second one 30 ms late
        watch.on_frame(0x701, b"\x85", t_s)                    # the toggle bit is masked
    assert watch.state == 0x05
    assert watch.period_s == pytest.approx(0.100, abs=1e-9)
    watch.on_frame(0x701, b"\x00", 20.0)                       # boot-up: a new count
    assert watch.state == 0 and watch.period_s is None
    watch.on_frame(0x701, b"\x7f", 20.1)
    assert watch.period_s == pytest.approx(0.1, abs=1e-9)
    watch.on_frame(0x701, b"", 20.2)                           # no state byte: ignored
    assert watch.state == 0x7F and watch.period_s == pytest.approx(0.1, abs=1e-9)
    untimed = HeartbeatWatch()
    untimed.on_frame(0x702, b"\x05", 0.0)
    untimed.on_frame(0x702, b"\x05", 0.0)
    assert untimed.period_s is not None and 0.0 <= untimed.period_s < 1.0
