"""The drives and bus as config describes them: per-axis EDS, SDO writes, PDO layout, identity
and unit factors, checked against the EDS; the bus options; every failure to open a bus as
one line."""

from __future__ import annotations

import argparse
import copy
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest
import yaml

from athena_hil import config as C
from athena_hil.cli.busargs import add_bus_arguments, apply_bus_arguments
from athena_hil.cli.main import main
from athena_hil.drivers import configuration as plan_mod
from athena_hil.drivers.busopen import BusOpenError, open_bus
from athena_hil.drivers.constants import EDS_PATH
from athena_hil.drivers.simsystem import start_simulated_system
from athena_hil.drivers.units import axis_scales

EDS_DIR = EDS_PATH.parent
MERIDIAN = EDS_DIR / "meridian_mdx20.eds"
EXAMPLE = C.CONFIG_DIR / "examples" / "meridian_mdx20.yaml"


@pytest.fixture(scope="module")
def raw() -> dict:
    return yaml.safe_load(C.DEFAULT_CONFIG_PATH.read_text())


def _load(tmp_path: Path, raw: dict, edit) -> C.RobotConfig:
    data = copy.deepcopy(raw)
    edit(data)
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return C.load_config(path)


def _refused(tmp_path: Path, raw: dict, edit, *needles: str) -> str:
    with pytest.raises(C.ConfigError) as info:
        _load(tmp_path, raw, edit)
    msg = str(info.value)
    assert "\n" not in msg, msg
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"
    return msg


def _axis(i: int, **keys):
    def edit(data):
        data["drives"]["axes"][i].update(keys)
    return edit


# --------------------------------------------------------------------------- EDS
def test_shipped_axes_use_the_shipped_eds():
    cfg = C.load_config()
    assert [Path(a.eds) for a in cfg.drives.axes] == [EDS_PATH] * 4
    assert all(a.pdo is None and a.sdo == () and a.identity is None for a in cfg.drives.axes)


def test_eds_is_resolved_relative_to_the_config_file(tmp_path, raw):
    shutil.copy(MERIDIAN, tmp_path / "vendor.eds")
    cfg = _load(tmp_path, raw, _axis(1, eds="vendor.eds"))
    assert Path(cfg.drives.axes[1].eds) == (tmp_path / "vendor.eds").resolve()
    assert Path(cfg.drives.axes[0].eds) == EDS_PATH


def test_a_missing_eds_is_one_line_naming_key_and_file(tmp_path, raw):
    _refused(tmp_path, raw, _axis(2, eds="nowhere/drive.eds"),
             "key 'drives.axes[2].eds'", "drive.eds not found")


def test_an_unparsable_eds_is_one_line(tmp_path, raw):
    (tmp_path / "broken.eds").write_text("[1000]\nParameterName=Device type\nObjectType=zz\n")
    _refused(tmp_path, raw, _axis(0, eds="broken.eds"), "key 'drives.axes[0].eds'",
             "not a usable EDS or DCF file")


def test_an_eds_without_an_object_the_master_writes_is_refused(tmp_path, raw):
    text = MERIDIAN.read_text().replace("[6065]", "[6F65]")      # following error window gone
    (tmp_path / "no6065.eds").write_text(text)
    _refused(tmp_path, raw, _axis(0, eds="no6065.eds"), "0x6065:00")


def test_the_example_config_loads_the_second_drive():
    cfg = C.load_config(EXAMPLE)
    assert {Path(a.eds).name for a in cfg.drives.axes} == {"meridian_mdx20.eds"}
    assert cfg.drives.identity == C.DriveIdentity(0x0C1A, 0x2014)
    assert cfg.drives.axes[0].sdo == (C.SdoSetting(0x2010, 0, 140), C.SdoSetting(0x2011, 0, 3500))
    assert [m.label for m in cfg.drives.axes[0].pdo] == ["RPDO1", "TPDO1", "TPDO3"]


def test_the_example_config_runs_on_simulated_mdx20_drives(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--sim", "--fast", "--config", str(EXAMPLE), "--duration", "0.3",
                 "--out", str(out)]) == 0
    with can.LogReader(str(out / "can.log")) as reader:
        frames = [(m.arbitration_id, bytes(m.data)) for m in reader]
    # node 1: the vendor writes (expedited downloads of 0x2010 = 140, 0x2011 = 3500) ...
    assert (0x601, bytes.fromhex("2b1020008c000000")) in frames
    assert (0x601, bytes.fromhex("23112000ac0d0000")) in frames
    # ... and TPDO3 (0x603F error code 0, 0x6061 mode display 8) with every feedback
    assert frames.count((0x381, bytes.fromhex("000008"))) >= 20
    assert (0x581, bytes.fromhex("4318100214200000")) in frames     # 0x1018:02 read: the MDX-20


# --------------------------------------------------------------------------- sdo:
def test_sdo_writes_follow_the_standard_configuration_in_order(tmp_path, raw):
    shutil.copy(MERIDIAN, tmp_path / "m.eds")
    cfg = _load(tmp_path, raw, _axis(0, eds="m.eds", sdo=[{"index": 0x2011, "value": 1200},
                                                          {"index": 0x2010, "subindex": 0, "value": 7}]))
    writes = plan_mod.sdo_configuration(cfg, 0)
    assert [(w.index, w.sub, w.value) for w in writes[-2:]] == [(0x2011, 0, 1200), (0x2010, 0, 7)]
    assert all(w.verify for w in writes[-2:])
    assert writes[-3].index == 0x1017          # after the standard ones (heartbeat last of those)


@pytest.mark.parametrize("entry,needle", [
    ({"index": 0x2999, "value": 1}, "an object of the axis's EDS"),
    ({"index": 0x2012, "value": 1}, "a writable object (the EDS gives it access 'ro')"),
    ({"index": 0x2010, "value": 70000}, "in 0..65535"),
    ({"index": 0x2010, "value": 1, "sub": 0}, "unknown key 'drives.axes[0].sdo[0].sub'"),
    ({"index": 0x2010}, "'drives.axes[0].sdo[0].value' is missing"),
])
def test_bad_sdo_writes_are_refused_by_key(tmp_path, raw, entry, needle):
    shutil.copy(MERIDIAN, tmp_path / "m.eds")
    _refused(tmp_path, raw, _axis(0, eds="m.eds", sdo=[entry]), needle)


# --------------------------------------------------------------------------- pdo:
def test_a_pdo_layout_replaces_the_default_and_invalidates_the_rest(tmp_path, raw):
    cfg = _load(tmp_path, raw, _axis(1, pdo={"rpdo3": [0x607A, 0x6040], "tpdo2": [0x6064, 0x6041],
                                             "tpdo4": ["0x603F", "0x6061:00"]}))
    pdos = plan_mod.pdo_setups(cfg, 2)
    used = {p.label: p.entries for p in pdos if p.used}
    assert used == {"RPDO3": (0x607A0020, 0x60400010), "TPDO2": (0x60640020, 0x60410010),
                    "TPDO4": (0x603F0010, 0x60610008)}
    assert {p.label for p in pdos if not p.used} == {"RPDO1", "RPDO2", "RPDO4", "TPDO1", "TPDO3"}
    lay = plan_mod.cyclic_layout(pdos)
    assert (lay.controlword.cob_id, lay.controlword.offset, lay.target_position.offset) == (0x402, 4, 0)
    assert (lay.statusword.cob_id, lay.statusword.offset, lay.position_actual.offset) == (0x282, 4, 0)
    assert [t.cob_id for t in lay.other_tpdos] == [0x482]
    # The other axes keep the default layout, unchanged.
    assert plan_mod.pdo_setups(cfg, 1) == plan_mod.pdo_setups(C.load_config(), 1)


@pytest.mark.parametrize("pdo,needle", [
    ({"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064, 0x6065]}, "mappable into a TPDO"),
    ({"rpdo1": [0x6040, 0x607A, 0x6060], "tpdo1": [0x6041, 0x6064]}, "RPDOs with only what the master writes"),
    ({"rpdo1": [0x6040], "rpdo2": [0x607A], "tpdo1": [0x6041, 0x6064]}, "in the same PDO"),
    ({"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041]}, "0x6064 mapped into a TPDO"),
    ({"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064, 0x606C]}, "at most 64 bits"),
    ({"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064], "tpdo2": [0x606C]},
     "only with drives.velocity_feedback: true"),
    ({"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064], "tpdo2": [0x6041]}, "each object in one PDO only"),
    ({"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064], "tpdo5": [0x603F]}, "unknown key"),
    ({"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064], "tpdo3": ["6041-1"]}, "index:subindex"),
    ({"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064], "tpdo3": []}, "non-empty list"),
])
def test_bad_pdo_layouts_are_refused_by_key(tmp_path, raw, pdo, needle):
    _refused(tmp_path, raw, _axis(0, pdo=pdo), "drives.axes[0]", needle)


def test_pdo_layouts_are_checked_against_the_drives_own_eds(tmp_path, raw):
    shutil.copy(MERIDIAN, tmp_path / "m.eds")
    base = {"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064]}
    _refused(tmp_path, raw, _axis(0, eds="m.eds", pdo={**base, "rpdo3": [0x60B1]}),
             "a PDO the EDS has (it lacks 0x1402")
    _refused(tmp_path, raw, _axis(0, eds="m.eds", pdo={**base, "tpdo3": [0x6061, 0x6061, 0x6061, 0x6061]}),
             "at most 3 objects")


# --------------------------------------------------------------------------- identity, units
def test_an_axis_identity_overrides_the_drives_identity(tmp_path, raw):
    def edit(data):
        data["drives"]["identity"] = {"vendor_id": 0x9A, "product_code": 0x30924}
        data["drives"]["axes"][3]["identity"] = {"vendor_id": 0xC1A, "product_code": 0x2014}
    cfg = _load(tmp_path, raw, edit)
    assert plan_mod.node_plan(cfg, 0).identity == (0x9A, 0x30924)
    plan = plan_mod.node_plan(cfg, 3)
    assert (plan.identity, plan.identity_key) == ((0xC1A, 0x2014), "drives.axes[3].identity")


def test_velocity_and_acceleration_factors_reach_0x60B1_and_0x6085(tmp_path, raw):
    cfg = _load(tmp_path, raw, _axis(0, velocity_counts_per_unit=150.0, acceleration_counts_per_unit=15.0))
    scale = axis_scales(cfg)[0]
    assert scale.velocity_to_counts(2.0) == 300 and scale.velocity_from_counts(300) == 2.0
    assert scale.to_counts(2.0) == 2000                      # position keeps counts_per_unit
    decel = next(w for w in plan_mod.sdo_configuration(cfg, 0) if w.index == 0x6085)
    assert decel.value == round(cfg.limits.joints.max_acceleration[0] * 15.0)


# --------------------------------------------------------------------------- bus:
def test_every_further_bus_key_passes_through_to_can_bus(tmp_path, raw):
    def edit(data):
        data["bus"].update(receive_own_messages=False, fd=False, app_name="athena")
    cfg = _load(tmp_path, raw, edit)
    assert cfg.bus.can_kwargs() == {"interface": "socketcan", "channel": "can0", "bitrate": 1000000,
                                    "receive_own_messages": False, "fd": False, "app_name": "athena"}


def test_python_can_configuration_fills_interface_and_channel(tmp_path, raw, monkeypatch):
    def edit(data):
        data["bus"] = {"use_python_can_config": True, "bitrate": 500000}
    cfg = _load(tmp_path, raw, edit)
    assert cfg.bus.can_kwargs() == {"bitrate": 500000}
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "athena-canrc-test")
    bus = open_bus(cfg.bus)
    try:
        assert bus.channel_info.startswith("Virtual bus channel athena-canrc-test")
    finally:
        bus.shutdown()


def test_without_python_can_config_interface_and_channel_are_required(tmp_path, raw):
    _refused(tmp_path, raw, lambda d: d["bus"].pop("interface"), "'bus.interface' is missing")
    _refused(tmp_path, raw, lambda d: d["bus"].update(channel=True), "key 'bus.channel'")


def test_check_config_warns_of_an_interface_python_can_does_not_know(tmp_path, raw, capsys):
    cfg = _load(tmp_path, raw, lambda d: d["bus"].update(interface="kvaserr"))
    assert any("bus.interface 'kvaserr' is not an interface python-can knows" in w for w in cfg.warnings)
    assert main(["check-config", str(tmp_path / "robot.yaml")]) == 0
    assert "'kvaserr' is not an interface python-can knows" in capsys.readouterr().err
    assert not any("python-can knows" in w for w in C.load_config().warnings)


def _bus_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    return p.parse_args(list(argv))


def test_bus_arguments_override_the_config_and_nothing_else():
    cfg = C.load_config()
    assert apply_bus_arguments(cfg, _bus_args()) is cfg
    changed = apply_bus_arguments(cfg, _bus_args("-i", "virtual", "-c", "vcan3", "-b", "500000"))
    assert (changed.bus.interface, changed.bus.channel, changed.bus.bitrate) == ("virtual", "vcan3", 500000)
    assert changed.drives == cfg.drives
    long = apply_bus_arguments(cfg, _bus_args("--interface", "pcan", "--channel", "PCAN_USBBUS1"))
    assert (long.bus.interface, long.bus.channel, long.bus.bitrate) == ("pcan", "PCAN_USBBUS1", 1000000)


def test_a_bitrate_too_low_for_the_cyclic_traffic_is_refused():
    with pytest.raises(C.ConfigError, match=r"bus.bitrate \(from --bitrate\)"):
        apply_bus_arguments(C.load_config(), _bus_args("-b", "10000"))
    with pytest.raises(C.ConfigError, match=r"--bitrate: found 0, expected a bitrate > 0 bit/s"):
        apply_bus_arguments(C.load_config(), _bus_args("-b", "0"))
    with pytest.raises(SystemExit):
        _bus_args("-b", "fast")


# --------------------------------------------------------------------------- opening the bus
@pytest.mark.parametrize("interface,channel,needles", [
    ("nosuchbus", "x", ("python-can knows no interface 'nosuchbus'", "socketcan")),
    ("kvaser", "0", ("interface kvaser", "CANlib")),
    ("pcan", "PCAN_USBBUS1", ("interface pcan", "PCAN-Basic", "athena-hil[pcan]")),
    ("socketcan", "vcan77", ("interface socketcan channel 'vcan77'", "ip -details link show vcan77")),
])
def test_a_bus_that_cannot_be_opened_is_one_line_naming_what_to_check(interface, channel, needles):
    bus = C.BusConfig(interface, channel, 1000000)
    try:
        opened = open_bus(bus)
    except BusOpenError as exc:
        text = str(exc)
    else:       # a machine with that adapter and its library
        opened.shutdown()
        pytest.skip(f"{interface} {channel} opens here")
    assert "\n" not in text
    for needle in needles:
        assert needle in text, text


@pytest.mark.parametrize("command", [
    ["sim-drives", "--duration-s", "1"],
    ["run", "--duration", "1", "--input", "scenario"],
])
@pytest.mark.parametrize("interface", ["nosuchbus", "kvaser"])
def test_no_command_shows_a_traceback_for_a_bus_it_cannot_open(command, interface):
    done = subprocess.run([sys.executable, "-m", "athena_hil", *command, "-i", interface, "-c", "0"],
                          capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert done.returncode != 0
    assert "Traceback" not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and f"interface {interface}" in errors[0] or "knows no interface" in errors[0], \
        done.stderr


def test_run_refuses_bus_options_with_sim(capsys):
    assert main(["run", "--sim", "--fast", "-i", "virtual"]) == 2
    assert "--sim runs on an in-process virtual bus" in capsys.readouterr().err


# --------------------------------------------------------------------------- in process
def test_four_eds_sdo_writes_and_a_pdo_layout_run_on_the_simulated_drives(tmp_path, raw):
    """Each axis on its own EDS, vendor writes, a non-default layout: configured, enabled,
    moved, the feedback from where the layout puts it."""
    variants = _eds_variants(tmp_path)

    def edit(data):
        axes = data["drives"]["axes"]
        for axis, eds in zip(axes, variants, strict=True):
            axis["eds"] = eds.name
        axes[1]["sdo"] = [{"index": 0x2010, "value": 140}]
        axes[1]["pdo"] = {"rpdo2": [0x607A, 0x6040], "tpdo3": [0x6064, 0x6041]}
        axes[2]["pdo"] = {"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064], "tpdo3": [0x603F]}
    cfg = _load(tmp_path, raw, edit)
    drives, handle = start_simulated_system(cfg, log_path=tmp_path / "can.log")
    with handle:
        drives.configure()
        q0 = drives.measure(0)
        drives.enable(1)
        target = (q0[0], q0[1] + 0.5, q0[2], q0[3])
        for tick in range(2, 60):
            drives.write(tick, target)
            drives.poll_events(tick)
        fb = drives.feedback()
        assert fb[1].position == pytest.approx(q0[1] + 0.5, abs=0.01)
        assert drives.counters["unexpected_frames"] == 0
        products = [handle.simulator.drives[i].value(0x1018, 2) for i in range(4)]
        assert len(set(products)) == 4
        assert handle.simulator.drives[1].value(0x2010) == 140


def _eds_variants(tmp_path: Path) -> list[Path]:
    """Four EDS files, each its own product: the two shipped ones and a variant of each."""
    out = []
    for k, (src, product) in enumerate([(EDS_PATH, None), (MERIDIAN, None), (EDS_PATH, 0x0403),
                                        (MERIDIAN, 0x2015)]):
        text = src.read_text()
        if product is not None:
            old = "0x00000402" if src == EDS_PATH else "0x00002014"
            text = text.replace(f"DefaultValue={old}", f"DefaultValue=0x{product:08X}")
        path = tmp_path / f"axis{k + 1}.eds"
        path.write_text(text)
        out.append(path)
    return out

