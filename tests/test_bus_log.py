"""The bus log (can.log) of a run: every frame, a short stable channel name, readable by
python-can's LogReader and by can-utils' log2asc; on simulated and on real drives (here the
hardware path against ``athena-hil sim-drives`` in another process, tests/hil.py)."""

from __future__ import annotations

import shutil
import subprocess
import uuid
from pathlib import Path

import can
import pytest

from athena_hil.cli.main import main
from athena_hil.drivers.buslog import MAX_CHANNEL_CHARS, SIM_CHANNEL, BusLog, LoggingBus, log_channel
from tests.e2e_helpers import summary
from tests.hil import hil_bench
from tests.test_bus_config import _eds_variants

LOG2ASC = shutil.which("log2asc")
NO_LOG2ASC = "log2asc (Debian package can-utils, installed by .ci/run) is not installed here"


def _frames(path: Path) -> list[can.Message]:
    with can.LogReader(str(path)) as reader:
        return list(reader)


def _log2asc(path: Path, channel: str, tmp_path: Path) -> str:
    """``log2asc -I can.log -O out.asc CHANNEL``, as can-utils reads it; the ASC text."""
    out = tmp_path / f"{path.stem}-{channel}.asc"
    done = subprocess.run([LOG2ASC, "-I", str(path), "-O", str(out), channel],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return out.read_text()


def _asc_frames(asc: str) -> list[str]:
    return [line for line in asc.splitlines() if " Rx " in line or " Tx " in line]


# --------------------------------------------------------------------------- channel names
@pytest.mark.parametrize("configured,logged", [
    ("can0", "can0"), ("vcan0", "vcan0"), ("PCAN_USBBUS1", "PCAN_USBBUS1"), (0, "0"),
    ("/dev/ttyACM0", "can0"), ("ws://127.0.0.1:5000/", "can0"), ("a-very-long-channel-name", "can0"),
    (None, "can0"),
])
def test_the_log_channel_is_the_configured_one_when_it_fits_an_interface_name(configured, logged):
    assert log_channel(configured) == logged
    assert len(log_channel(configured)) <= MAX_CHANNEL_CHARS


# --------------------------------------------------------------------------- the writer
def test_every_frame_sent_and_received_is_logged_with_its_data_at_send(tmp_path):
    channel = f"buslog-{uuid.uuid4().hex[:8]}"
    peer = can.Bus(interface="virtual", channel=channel)
    bus = LoggingBus(can.Bus(interface="virtual", channel=channel), BusLog(tmp_path / "can.log", "vcan0"))
    reused = can.Message(arbitration_id=0x201, data=bytearray(6), is_extended_id=False)
    try:
        for k in range(3):              # the master packs its frames in place: each send is kept
            reused.data[0] = k
            bus.send(reused)
        bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        peer.send(can.Message(arbitration_id=0x181, data=bytes.fromhex("3712e8030000"), is_extended_id=False))
        peer.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
        peer.send(can.Message(arbitration_id=0x281, is_remote_frame=True, dlc=0, is_extended_id=False))
        received = [bus.recv(1.0) for _ in range(3)]
        assert all(m is not None for m in received)
    finally:
        bus.shutdown()
        peer.shutdown()
    assert bus.log.error is None and (bus.log.frames, bus.log.frames_lost) == (7, 0)
    frames = _frames(tmp_path / "can.log")
    assert [(m.arbitration_id, bytes(m.data)) for m in frames[:4]] == [
        (0x201, bytes([k, 0, 0, 0, 0, 0])) for k in range(3)] + [(0x080, b"")]
    assert (frames[4].arbitration_id, bytes(frames[4].data)) == (0x181, bytes.fromhex("3712e8030000"))
    assert frames[5].is_extended_id and frames[5].arbitration_id == 0x1ABCDE
    assert frames[6].is_remote_frame and frames[6].arbitration_id == 0x281
    assert {m.channel for m in frames} == {"vcan0"}
    assert frames[4].timestamp == pytest.approx(received[0].timestamp, abs=1e-6)
    if LOG2ASC:
        assert len(_asc_frames(_log2asc(tmp_path / "can.log", "vcan0", tmp_path))) == 7


def test_a_log_that_cannot_be_written_is_reported_not_raised(tmp_path):
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full here to fill the disk with")
    log = BusLog(Path("/dev/full"), "can0")
    for k in range(20_000):
        log.record(float(k), can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    log.close()
    assert log.error is not None and "/dev/full" in log.error


# --------------------------------------------------------------------------- simulated runs
def test_a_simulated_runs_log_is_channel_sim0_and_read_unchanged(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--sim", "--fast", "--duration", "0.3", "--out", str(out)]) == 0
    frames = _frames(out / "can.log")
    assert {m.channel for m in frames} == {SIM_CHANNEL}
    assert len(SIM_CHANNEL) <= MAX_CHANNEL_CHARS
    assert sum(m.arbitration_id == 0x080 for m in frames) >= 30         # SYNC every cycle
    assert summary(out)["can_log"]["frames"] == len(frames)
    if not LOG2ASC:
        pytest.skip(NO_LOG2ASC)
    assert len(_asc_frames(_log2asc(out / "can.log", SIM_CHANNEL, tmp_path))) == len(frames)


# --------------------------------------------------------------------------- the hardware path
def _sdo_downloads(frames, node: int) -> list[tuple[int, int, int]]:
    """(index, subindex, value) of every expedited SDO download to ``node`` in the log."""
    out = []
    for m in frames:
        data = bytes(m.data)
        if m.arbitration_id == 0x600 + node and len(data) == 8 and data[0] & 0xE3 == 0x23:
            size = 4 - ((data[0] >> 2) & 3)
            out.append((int.from_bytes(data[1:3], "little"), data[3],
                        int.from_bytes(data[4:4 + size], "little")))
    return out


def _hardware_edit(variants: list[Path]):
    def edit(data):
        axes = data["drives"]["axes"]
        for axis, eds in zip(axes, variants, strict=True):
            axis["eds"] = str(eds)
            axis["homing"] = "none"
        axes[1]["sdo"] = [{"index": 0x2010, "value": 140}, {"index": 0x2011, "value": 3500}]
        axes[1]["pdo"] = {"rpdo2": [0x607A, 0x6040], "tpdo3": [0x6064, 0x6041]}
        axes[2]["pdo"] = {"rpdo1": [0x6040, 0x607A], "tpdo1": [0x6041, 0x6064], "tpdo3": [0x603F]}
        axes[3]["sdo"] = [{"index": 0x2011, "value": 2000}]
    return edit


@pytest.mark.realtime
@pytest.mark.slow
def test_four_drives_of_their_own_eds_run_on_the_hardware_path_and_their_log_shows_it(tmp_path):
    """Four EDS, extra SDO writes and a non-default PDO layout, end to end against
    sim-drives in another process; the master's can.log shows the writes, the mapping
    procedure and the cyclic frames, and stats reads it."""
    variants = _eds_variants(tmp_path)
    with hil_bench(tmp_path, edit_config=_hardware_edit(variants)) as bench:
        result = bench.run_master("--input", "scenario", "--scenario", "paper-table1", "--duration", "1.5")
        assert result.returncode == 0, f"{result.stderr}\n{bench.diagnostics()}"
    log = result.out / "can.log"
    frames = _frames(log)
    channels = {m.channel for m in frames}
    assert channels == {"can0"} and all(len(c) <= MAX_CHANNEL_CHARS for c in channels)
    assert summary(result.out)["can_log"] == {"frames": len(frames), "frames_lost": 0, "error": None}
    writes2 = _sdo_downloads(frames, 2)
    # The vendor writes, in order, after the standard configuration (heartbeat producer last).
    assert [w for w in writes2 if w[0] in (0x2010, 0x2011)] == [(0x2010, 0, 140), (0x2011, 0, 3500)]
    assert writes2.index((0x2010, 0, 140)) > writes2.index(next(w for w in writes2 if w[0] == 0x1017))
    assert (0x2011, 0, 2000) in _sdo_downloads(frames, 4)
    # The mapping procedure of node 2's TPDO3 (what the drive already holds is not written):
    # the entries while invalid, then the count, then the COB-ID made valid.
    tpdo3 = [w for w in writes2 if w[0] in (0x1802, 0x1A02)]
    steps = [(0x1A02, 1, 0x60640020), (0x1A02, 2, 0x60410010), (0x1A02, 0, 2), (0x1802, 1, 0x382)]
    assert [w for w in tpdo3 if w in steps] == steps, tpdo3
    # The cyclic frames where the layouts put them.
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x080) >= 100
    rpdo2 = [bytes(m.data) for m in frames if m.arbitration_id == 0x302]
    assert rpdo2 and all(len(d) == 6 for d in rpdo2)
    assert 0x202 not in ids                                   # node 2's RPDO1 is not used
    assert ids.count(0x382) >= 50 and ids.count(0x383) >= 50  # node 2's feedback, node 3's 0x603F
    assert main(["stats", str(result.out)]) == 0
    if not LOG2ASC:
        pytest.skip(NO_LOG2ASC)
    assert len(_asc_frames(_log2asc(log, "can0", tmp_path))) == len(frames)
