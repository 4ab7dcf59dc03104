"""Timing statistics of a run: known synthetic records give the exact figures; bad records
give one-line errors (exit 2, no traceback); the CLI, the tool script and --plot work."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import can
import pytest

from athena_hil.analysis import stats as stats_mod
from athena_hil.analysis.stats import RunRecordError, analyse_run, summarise
from athena_hil.cli import main as cli

REPO = Path(__file__).resolve().parents[1]
PERIOD_NS = 10_000_000                       # t_s = 10 ms
INPUT_PERIOD_S = 0.05
OFFSET_NS = 1_700_000_000_000_000_000        # wall = loop + offset (a 2023 epoch)
START_NS = 5_000_000_000
SKIPPED_INDEX = 15                           # deadline n = 15 is never served
N_ROWS = 30
HEADER = ("tick", "deadline_ns", "wake_ns", "compute_done_ns", "sent_ns", "frames_sent",
          "input_sampled", "input_change_ns", "input_age_ns", "reports_drained")


def _ceil_us(t_ns: int) -> int:
    return -(-t_ns // 1000) * 1000


def synthetic_cycles() -> list[dict]:
    """30 cycles with irregular, known times; deadline 15 skipped; sampled every 5th row."""
    slots = [n for n in range(N_ROWS + 1) if n != SKIPPED_INDEX]
    rows = []
    for i, n in enumerate(slots):
        deadline = START_NS + n * PERIOD_NS
        wake = deadline + (i * 37 % 50) * 1000 + 123 + (40_000 if i == 7 else 0)
        compute_done = wake + 20_000 + i * 100
        sent = compute_done + 5_000 + i * 10
        rows.append({"tick": i, "deadline_ns": deadline, "wake_ns": wake,
                     "compute_done_ns": compute_done, "sent_ns": sent, "frames_sent": 5,
                     "input_sampled": int(i % 5 == 0), "input_change_ns": -1,
                     "input_age_ns": -1, "reports_drained": 0})
    # row 0: nothing yet; 5: change c1; 10: same c1; 15: c2; 20: c3; 25: c3 again
    c1 = rows[5]["wake_ns"] - 3_000_000
    c2 = rows[15]["wake_ns"] - 17_250_000
    c3 = rows[20]["wake_ns"] - 1_234_567
    for i, c in ((5, c1), (10, c1), (15, c2), (20, c3), (25, c3)):
        rows[i]["input_change_ns"] = c
    return rows


def bus_frames(rows: list[dict]) -> list[tuple[int, int, bool]]:
    """(loop ns, arbitration id, extended) of every frame: enable-phase SYNCs, per cycle four
    RPDO1 then SYNC then TPDO answers, a foreign extended frame, and SYNCs after the loop."""
    frames = [(rows[0]["wake_ns"] - k * 10_000_000, 0x080, False) for k in (5, 4, 3)]
    for r in rows:
        t0 = _ceil_us(r["compute_done_ns"])
        frames += [(t0 + j * 1000, 0x201 + j, False) for j in range(4)]
        frames.append((t0 + 4000, 0x080, False))
        frames += [(t0 + 6000 + j * 1000, 0x181 + j, False) for j in range(4)]
    frames.append((rows[3]["wake_ns"] + 1000, 0x201, True))    # extended id: not an RPDO1
    frames += [(rows[-1]["sent_ns"] + k * 10_000_000, 0x080, False) for k in (2, 3)]
    return frames


def write_run(run: Path, rows: list[dict], *, mode: str = "sim real-time", frames=None,
              summary_changes: dict | None = None) -> Path:
    run.mkdir(parents=True, exist_ok=True)
    header = HEADER + tuple(c for c in ("sync_deadline_ns",) if c in rows[0])
    lines = [",".join(header)] + [",".join(str(r[c]) for c in header) for r in rows]
    (run / "timing.csv").write_text("\n".join(lines) + "\n")
    summary = {"rate_hz": 1e9 / PERIOD_NS, "setpoint_period_s": PERIOD_NS / 1e9,
               "input_period_s": INPUT_PERIOD_S, "accel_time_s": 0.25, "cycles": len(rows),
               "overruns": 1, "skipped_deadlines": 1, "mode": mode,
               "monotonic_to_wall_offset_ns": OFFSET_NS, "config": "config/robot.yaml"}
    summary.update(summary_changes or {})
    (run / "summary.json").write_text(json.dumps(summary))
    if frames is not None:
        writer = can.CanutilsLogWriter(run / "can.log", channel="vcan0")
        for t_ns, can_id, ext in frames:
            data = b"" if can_id == 0x080 else bytes(8)
            writer.on_message_received(can.Message(
                timestamp=(t_ns + OFFSET_NS) / 1e9, arbitration_id=can_id, is_extended_id=ext,
                data=data))
        writer.stop()
    return run


# --------------------------------------------------------------------------- expectations
def expected_stats(values: list[float]) -> dict:
    """Nearest-rank by hand, on a sorted list."""
    s = sorted(values)
    n = len(s)
    median = s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) / 2
    return {"count": n, "min": s[0], "max": s[-1], "mean": sum(s) / n, "median": median,
            "p99": s[math.ceil(0.99 * n - 1e-9) - 1], "p999": s[math.ceil(0.999 * n - 1e-9) - 1]}


def assert_record(got: dict, values: list[float]) -> None:
    want = expected_stats(values)
    assert got["count"] == want["count"]
    for key in ("min", "mean", "median", "p99", "p999", "max"):
        assert got[key] == pytest.approx(want[key], rel=1e-12, abs=1e-12), key


@pytest.fixture
def rows():
    return synthetic_cycles()


@pytest.fixture
def rt_run(tmp_path, rows):
    return write_run(tmp_path / "rt", rows, frames=bus_frames(rows))


def test_real_time_run_gives_the_known_figures(rt_run, rows):
    report = analyse_run(rt_run).as_dict()
    assert_record(report["wake_latency_us"],
                  [(r["wake_ns"] - r["deadline_ns"]) / 1e3 for r in rows])
    assert_record(report["compute_us"], [(r["sent_ns"] - r["wake_ns"]) / 1e3 for r in rows])
    jitter = [(b["wake_ns"] - a["wake_ns"] - PERIOD_NS) / 1e3 for a, b in itertools.pairwise(rows)
              if b["deadline_ns"] - a["deadline_ns"] == PERIOD_NS]
    assert len(jitter) == N_ROWS - 2
    assert_record(report["period_jitter_us"], jitter)
    assert report["period_pairs_excluded"] == 1 and report["skipped_deadlines"] == 1

    sync_t = [_ceil_us(r["compute_done_ns"]) + 4000 for r in rows]
    sync_jitter = [(sync_t[i] - sync_t[i - 1] - PERIOD_NS) / 1e3 for i in range(1, N_ROWS)
                   if i != SKIPPED_INDEX]
    assert_record(report["sync_jitter_us"], sync_jitter)
    assert report["sync_frames_cyclic"] == N_ROWS and report["sync_frames_total"] == N_ROWS + 5
    assert report["sync_pairs_excluded"] == 1 and report["sync_outside_cycle_window"] == 0

    delays = [(_ceil_us(rows[i]["compute_done_ns"]) - rows[i]["input_change_ns"]) / 1e6
              for i in (5, 15, 20)]
    assert_record(report["input_delay_ms"], delays)
    assert report["input_changes"] == 3 and report["input_delay_unmatched"] == 0
    assert "can.log" in report["input_delay_source"]

    computes = sorted(r["sent_ns"] - r["wake_ns"] for r in rows)
    median_s = (computes[14] + computes[15]) / 2 / 1e9
    assert report["note2_estimate_ms"] == pytest.approx(
        (INPUT_PERIOD_S + PERIOD_NS / 1e9 + median_s) * 1e3, rel=1e-12)
    assert report["cycles"] == N_ROWS and report["overruns"] == 1
    assert report["nominal_period_us"] == PERIOD_NS / 1e3
    assert report["warnings"] == []


def test_stepped_run_uses_compute_done_and_does_not_measure_the_bus(tmp_path, rows):
    run = write_run(tmp_path / "fast", rows, mode="sim stepped")   # no can.log needed
    report = analyse_run(run).as_dict()
    assert_record(report["input_delay_ms"],
                  [(rows[i]["compute_done_ns"] - rows[i]["input_change_ns"]) / 1e6
                   for i in (5, 15, 20)])
    assert "compute_done_ns" in report["input_delay_source"]
    # no wall clock: what needs it is not measured (null), never 0
    for name in ("wake_latency_us", "period_jitter_us", "compute_us", "sync_jitter_us"):
        assert report[name] is None, name
        assert report["sources"][name].startswith("not measured (stepped clock)"), name
    assert report["note2_estimate_ms"] is None
    assert "not measured (stepped clock)" in report["note2_estimate_method"]
    assert report["period_pairs_excluded"] == 1 and report["skipped_deadlines"] == 1


def test_a_real_stepped_run_says_what_it_could_not_measure(tmp_path, capsys):
    run = tmp_path / "fast"
    assert cli.main(["run", "--sim", "--fast", "--duration", "1", "--out", str(run)]) == 0
    capsys.readouterr()
    assert cli.main(["stats", str(run)]) == 0
    table = capsys.readouterr().out
    for name in ("wake_latency_us", "period_jitter_us", "compute_us", "sync_jitter_us"):
        line = next(x for x in table.splitlines() if x.startswith(name))
        assert line.endswith("not measured (stepped clock)") and "0.000" not in line, line
    assert next(x for x in table.splitlines() if x.startswith("input_delay_ms")).split()[2] != "-"
    assert "Note 2 estimate not measured (stepped clock)" in table
    assert cli.main(["stats", "--json", str(run)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["compute_us"] is None and report["input_delay_ms"]["count"] >= 1
    pytest.importorskip("matplotlib")
    assert cli.main(["stats", str(run), "--plot", str(tmp_path / "h.png")]) == 0
    assert (tmp_path / "h.png").read_bytes()[:4] == b"\x89PNG"


def test_nearest_rank_percentiles_of_a_known_population():
    # 1..2000 µs: p99 is the 1980th sample, p999 the 1998th, the median between 1000 and 1001
    got = summarise([k * 1000 for k in range(2000, 0, -1)], 1e3)
    assert got == {"count": 2000, "min": 1.0, "mean": 1000.5, "median": 1000.5,
                   "p99": 1980.0, "p999": 1998.0, "max": 2000.0}
    few = summarise([3000, 1000, 2000], 1e3)
    assert few["p99"] == few["p999"] == few["max"] == 3.0 and few["median"] == 2.0
    assert summarise([], 1e3)["mean"] is None


def test_a_sync_outside_its_cycle_and_a_lost_rpdo_are_reported(tmp_path, rows):
    frames = bus_frames(rows)
    rpdo_20 = _ceil_us(rows[20]["compute_done_ns"])
    frames = [f for f in frames if not (f[1] in (0x201, 0x202, 0x203, 0x204)
                                        and rpdo_20 <= f[0] <= rpdo_20 + 3000)]
    frames.append((rows[8]["wake_ns"] + 1000, 0x080, False))   # an extra SYNC before compute
    report = analyse_run(write_run(tmp_path / "r", rows, frames=frames)).as_dict()
    assert report["input_delay_unmatched"] == 1 and report["input_delay_ms"]["count"] == 2
    assert report["sync_outside_cycle_window"] == 1
    assert report["sync_pairs_excluded"] == 2          # the skipped deadline and the duplicate
    assert len(report["warnings"]) == 2


def test_skipped_deadlines_disagreeing_with_the_summary_are_a_warning(tmp_path, rows, capsys):
    run = write_run(tmp_path / "r", rows, frames=bus_frames(rows),
                    summary_changes={"skipped_deadlines": 3})
    report = analyse_run(run)
    assert report.scalars["skipped_deadlines"] == 1          # what the record shows
    assert report.warnings == (f"{run / 'timing.csv'} shows 1 skipped deadlines, "
                               "summary.json counts 3",)
    assert cli.main(["stats", str(run)]) == 0
    assert "warning: " in capsys.readouterr().out


# --------------------------------------------------------------------------- send policy deadline
def deadline_cycles() -> tuple[list[dict], list[int]]:
    """The synthetic cycles as the deadline policy records them: each row's frames go out at
    the next wake-up (its sync_deadline_ns), the last row's at one more wake-up; and the
    wake-up times that sent them."""
    rows = synthetic_cycles()
    send_wakes = []
    for i, r in enumerate(rows):
        if i + 1 < len(rows):
            r["sync_deadline_ns"], wake = rows[i + 1]["deadline_ns"], rows[i + 1]["wake_ns"]
        else:
            r["sync_deadline_ns"] = r["deadline_ns"] + PERIOD_NS
            wake = r["sync_deadline_ns"] + 777
        r["sent_ns"] = wake + 6_000 + i * 10
        send_wakes.append(wake)
    return rows, send_wakes


def deadline_frames(rows: list[dict], send_wakes: list[int]) -> list[tuple[int, int, bool]]:
    """Wake-up 0 sends the start setpoint before row 0's compute; every later wake-up the
    frames of the row before, first thing: four RPDO1 then SYNC, then the TPDO answers."""
    frames = [(rows[0]["wake_ns"] - k * 10_000_000, 0x080, False) for k in (5, 4, 3)]
    for wake in [rows[0]["wake_ns"], *send_wakes]:
        t0 = _ceil_us(wake)
        frames += [(t0 + j * 1000, 0x201 + j, False) for j in range(4)]
        frames.append((t0 + 4000, 0x080, False))
        frames += [(t0 + 6000 + j * 1000, 0x181 + j, False) for j in range(4)]
    frames += [(rows[-1]["sent_ns"] + k * 10_000_000, 0x080, False) for k in (2, 3)]
    return frames


def test_a_deadline_run_matches_each_cycle_to_the_sync_that_carried_it(tmp_path):
    rows, send_wakes = deadline_cycles()
    run = write_run(tmp_path / "dl", rows, frames=deadline_frames(rows, send_wakes))
    report = analyse_run(run).as_dict()
    assert report["send_policy"] == "deadline" and report["warnings"] == []
    assert_record(report["compute_us"], [(r["compute_done_ns"] - r["wake_ns"]) / 1e3 for r in rows])
    sync_delay = [(r["sent_ns"] - r["sync_deadline_ns"]) / 1e3 for r in rows]
    assert_record(report["sync_delay_us"], sync_delay)
    # SYNC jitter: the start setpoint's SYNC and one per row, paired across consecutive deadlines
    sync_t = [_ceil_us(w) + 4000 for w in [rows[0]["wake_ns"], *send_wakes]]
    deadlines = [rows[0]["deadline_ns"], *(r["sync_deadline_ns"] for r in rows)]
    jitter = [(sync_t[i] - sync_t[i - 1] - PERIOD_NS) / 1e3 for i in range(1, len(sync_t))
              if deadlines[i] - deadlines[i - 1] == PERIOD_NS]
    assert len(jitter) == N_ROWS - 1
    assert_record(report["sync_jitter_us"], jitter)
    assert report["sync_frames_cyclic"] == N_ROWS + 1 and report["sync_pairs_excluded"] == 1
    assert report["sync_outside_cycle_window"] == 0
    # input delay: to the first RPDO1 of the next wake-up, the one that carried the setpoint
    delays = [(_ceil_us(send_wakes[i]) - rows[i]["input_change_ns"]) / 1e6 for i in (5, 15, 20)]
    assert_record(report["input_delay_ms"], delays)
    assert report["input_delay_unmatched"] == 0 and "sync_deadline_ns" in report["input_delay_source"]
    # Note 2: one more t_s, and the deadline-to-SYNC time in place of the compute
    s = sorted(sync_delay)
    median_s = (s[14] + s[15]) / 2 / 1e6
    assert report["note2_estimate_ms"] == pytest.approx(
        (INPUT_PERIOD_S + 2 * PERIOD_NS / 1e9 + median_s) * 1e3, rel=1e-12)
    assert "2 t_s" in report["note2_estimate_method"]


def test_a_stepped_deadline_run_takes_the_delay_to_sent_ns(tmp_path):
    rows, _ = deadline_cycles()
    report = analyse_run(write_run(tmp_path / "fast", rows, mode="sim stepped")).as_dict()
    assert_record(report["input_delay_ms"],
                  [(rows[i]["sent_ns"] - rows[i]["input_change_ns"]) / 1e6 for i in (5, 15, 20)])
    assert report["sync_delay_us"] is None and report["note2_estimate_ms"] is None


def test_a_record_mixing_the_send_policies_is_refused(tmp_path):
    rows, send_wakes = deadline_cycles()
    rows[7]["sync_deadline_ns"] = rows[7]["deadline_ns"]       # this row sent after its compute
    run = write_run(tmp_path / "mixed", rows, frames=deadline_frames(rows, send_wakes))
    with pytest.raises(RunRecordError, match="line 9: expected compute_done_ns <= sync_deadline_ns "
                                             "<= sent_ns in every row"):
        analyse_run(run)


# --------------------------------------------------------------------------- bad records
def _drop_column(run: Path, column: str) -> None:
    lines = (run / "timing.csv").read_text().splitlines()
    idx = lines[0].split(",").index(column)
    out = [",".join(v for j, v in enumerate(line.split(",")) if j != idx) for line in lines]
    (run / "timing.csv").write_text("\n".join(out) + "\n")


def _set_cell(run: Path, row: int, column: str, value: str) -> None:
    lines = (run / "timing.csv").read_text().splitlines()
    idx = lines[0].split(",").index(column)
    cells = lines[row + 1].split(",")
    cells[idx] = value
    lines[row + 1] = ",".join(cells)
    (run / "timing.csv").write_text("\n".join(lines) + "\n")


BAD_RECORDS = {
    "no timing": (lambda r: (r / "timing.csv").unlink(), "timing.csv: file not found"),
    "no summary": (lambda r: (r / "summary.json").unlink(), "summary.json: file not found"),
    "no can.log": (lambda r: (r / "can.log").unlink(), "can.log: file not found"),
    "missing column": (lambda r: _drop_column(r, "sent_ns"), "missing column(s) sent_ns"),
    "non-integer": (lambda r: _set_cell(r, 1, "wake_ns", "5010000123.5"),
                    "line 3: wake_ns = '5010000123.5', expected an integer"),
    "deadline back": (lambda r: _set_cell(r, 4, "deadline_ns", str(START_NS)),
                      "line 6: deadline_ns 5000000000 does not increase"),
    "off the grid": (lambda r: _set_cell(r, 2, "deadline_ns", str(START_NS + 2 * PERIOD_NS - 7)),
                     "not a multiple of the period"),
    "ragged": (lambda r: (r / "timing.csv").write_text(
        (r / "timing.csv").read_text().replace(",5,", ",", 1)), "line 2: 9 values, expected 10"),
    "empty run": (lambda r: (r / "timing.csv").write_text(",".join(HEADER) + "\n"),
                  "no cycles recorded"),
    "truncated": (lambda r: (r / "timing.csv").write_text(
        "\n".join((r / "timing.csv").read_text().splitlines()[:12]) + "\n"),
                  "11 rows, but summary.json counts 30 cycles"),
    "foreign summary": (lambda r: (r / "summary.json").write_text('{"cycles": 30}'),
                        "missing key 'rate_hz'"),
    "not json": (lambda r: (r / "summary.json").write_text("cycles: 30"), "summary.json: not JSON"),
    "bad mode": (lambda r: (r / "summary.json").write_text(json.dumps(
        {**json.loads((r / "summary.json").read_text()), "mode": "warp"})), "mode = 'warp'"),
    "garbage can.log": (lambda r: (r / "can.log").write_text("this is no candump log\n"),
                        "can.log: not a python-can log"),
    "empty can.log": (lambda r: (r / "can.log").write_text(""), "can.log: no frames logged"),
    "rows disordered": (lambda r: _set_cell(r, 3, "sent_ns", "1"),
                        "line 5: expected deadline_ns <= wake_ns <= compute_done_ns <= sent_ns"),
}


@pytest.mark.parametrize("case", sorted(BAD_RECORDS))
def test_bad_records_give_one_line_errors_with_exit_2(rt_run, case, capsys):
    damage, message = BAD_RECORDS[case]
    damage(rt_run)
    with pytest.raises(RunRecordError, match="^" + str(rt_run).replace("\\", "\\\\")):
        analyse_run(rt_run)
    assert cli.main(["stats", str(rt_run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("athena-hil stats: error: ") and message in err


def test_not_a_directory(tmp_path, capsys):
    assert stats_mod.main([str(tmp_path / "nowhere")]) == 2
    assert "not a run directory" in capsys.readouterr().err


# --------------------------------------------------------------------------- entry points
def test_cli_table_and_json(rt_run, rows, capsys):
    assert cli.main(["stats", str(rt_run)]) == 0
    table = capsys.readouterr().out
    for name in stats_mod.RECORDS:
        assert any(line.startswith(name) for line in table.splitlines()), name
    assert "cycles 30  overruns 1  skipped deadlines 1" in table
    assert cli.main(["stats", "--json", str(rt_run)]) == 0
    report = json.loads(capsys.readouterr().out)
    for name in stats_mod.RECORDS:
        assert set(report[name]) == {"count", "min", "mean", "median", "p99", "p999", "max"}
    assert report["wake_latency_us"]["max"] == max(r["wake_ns"] - r["deadline_ns"]
                                                   for r in rows) / 1e3


def test_tool_script_prints_the_same_json(rt_run):
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "timing_stats.py"), str(rt_run),
                           "--json"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == analyse_run(rt_run).as_dict()


@pytest.mark.parametrize("argv", [[str(REPO / "tools" / "timing_stats.py")], ["-m", "athena_hil", "stats"]])
def test_a_reader_that_goes_away_is_no_broken_pipe_error(rt_run, argv):
    """`tools/timing_stats.py RUN --json | head`: the pipe is closed before the output is
    written; no BrokenPipeError, and the exit status is the command's (0)."""
    proc = subprocess.Popen([sys.executable, *argv, str(rt_run), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and b"BrokenPipeError" not in err, err.decode()


def test_plot_writes_a_png(rt_run, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    png = tmp_path / "hist.png"
    assert cli.main(["stats", str(rt_run), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_without_matplotlib_says_how_to_install(rt_run, tmp_path, capsys, monkeypatch):
    # matplotlib is installed here; hiding it is the only way to see the message of a bare install
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    assert cli.main(["stats", str(rt_run), "--plot", str(tmp_path / "x.png")]) == 2
    out = capsys.readouterr()
    assert "wake_latency_us" in out.out                     # the table is still printed
    assert "athena-hil[plot]" in out.err and not (tmp_path / "x.png").exists()


def test_the_setpoint_frames_are_the_rpdos_of_any_layout(tmp_path):
    """A layout may map the target position into RPDO2..4 (drives.axes[i].pdo): the input
    delay ends at the cycle's first RPDO of the predefined set, never at a drive's TPDO."""
    path = tmp_path / "can.log"
    frames = [(0.010, 0x080), (0.011, 0x302), (0.012, 0x402), (0.013, 0x182), (0.014, 0x382),
              (0.015, 0x282), (0.016, 0x57F), (0.017, 0x702), (0.018, 0x201)]
    with can.Logger(str(path)) as log:
        for t_s, cob in frames:
            log.on_message_received(can.Message(timestamp=t_s, arbitration_id=cob, data=b"\x00" * 6,
                                                is_extended_id=False))
    sync_ns, rpdo_ns = stats_mod.load_bus_times(path, 0)
    assert sync_ns == [10_000_000]
    assert rpdo_ns == [11_000_000, 12_000_000, 16_000_000, 18_000_000]
