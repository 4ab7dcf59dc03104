"""Replay of run records (``run --input replay``): a whole run is repeated to its last row, the
stop at its end included; truncated or corrupted records are read by replay and ``athena-hil
stats`` up to their last whole line, or refused with one line naming the file and the problem
(exit 2), never a traceback, and a refused replay starts nothing."""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import pytest

from athena_hil.cli.main import EXIT_USAGE_ERROR, main
from athena_hil.shell.records import TimingRow, TrajectoryRow
from tests.e2e_helpers import rows, run_sim, summary, write_scenario

# What a run writes before its first cycle (run.py); a killed run keeps only this summary.
START_KEYS = ("start_tip_mm", "start_q", "input", "mode", "config", "rate_hz",
              "setpoint_period_s", "input_period_s", "accel_time_s", "faults",
              "realtime_applied", "realtime_problems", "monotonic_to_wall_offset_ns")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "run"
    assert run_sim(out) == 0            # paper-table1, 3 s, stepped
    return out


@pytest.fixture
def run(recorded, tmp_path):
    copy = tmp_path / "damaged"
    shutil.copytree(recorded, copy)
    return copy


def _cut_last_line(path: Path) -> None:
    """Cut the file in the middle of its last line, as a kill during a write would."""
    data = path.read_bytes()
    start = data.rstrip(b"\n").rfind(b"\n") + 1
    path.write_bytes(data[:start + (len(data) - start) // 2])


def _killed(r: Path) -> None:
    summary = json.loads((r / "summary.json").read_text())
    (r / "summary.json").write_text(json.dumps({"ended": False, **{k: summary[k] for k in START_KEYS}}))
    for name in ("trajectory.csv", "timing.csv", "events.csv"):
        _cut_last_line(r / name)


def _ragged(r: Path) -> None:
    for name in ("trajectory.csv", "timing.csv"):
        lines = (r / name).read_text().split("\n")
        lines[100] = lines[100].rsplit(",", 1)[0]          # line 101 loses its last value
        (r / name).write_text("\n".join(lines))


def _drop_column(path: Path, column: str) -> None:
    lines = path.read_text().splitlines()
    i = lines[0].split(",").index(column)
    path.write_text("".join(",".join(c for j, c in enumerate(line.split(",")) if j != i) + "\n"
                            for line in lines))


def _both(content: bytes):
    def damage(r: Path) -> None:
        for name in ("trajectory.csv", "timing.csv"):
            (r / name).write_bytes(content)
    return damage


def _header_only(r: Path) -> None:
    for name in ("trajectory.csv", "timing.csv"):
        (r / name).write_text((r / name).read_text().split("\n", 1)[0] + "\n")


BINARY = bytes(random.Random(7).randrange(256) for _ in range(4096))

# damage -> (replay: None = replays, else the message), (stats: None = analysed, else the message)
CASES = {
    "killed mid-line": (_killed, None, None),
    "ragged row": (_ragged, f"trajectory.csv: line 101: {len(TrajectoryRow._fields) - 1} values, "
                            f"expected {len(TrajectoryRow._fields)}",
                   f"timing.csv: line 101: {len(TimingRow._fields) - 1} values, expected {len(TimingRow._fields)}"),
    "missing columns": (lambda r: (_drop_column(r / "trajectory.csv", "in_x"),
                                   _drop_column(r / "timing.csv", "wake_ns")),
                        "trajectory.csv: line 1: missing column(s) in_x",
                        "timing.csv: not a run record: missing column(s) wake_ns"),
    "foreign csv": (_both(b"name,age\nbob,3\n"), "missing column(s) tick, input_sampled",
                    "timing.csv: not a run record: missing column(s) tick"),
    "empty files": (_both(b""), "trajectory.csv: empty file", "timing.csv: empty file"),
    "header only": (_header_only, "no data rows after the header", "no cycles recorded"),
    "binary files": (_both(BINARY), "trajectory.csv: not a text file (binary or not UTF-8",
                     "timing.csv: not a text file (binary or not UTF-8"),
    "no summary.json": (lambda r: (r / "summary.json").unlink(), None,
                        "summary.json: file not found"),
    "no trajectory.csv": (lambda r: (r / "trajectory.csv").unlink(),
                          "trajectory.csv: no such file", None),
}


def _error_line(err: str) -> str:
    errors = [line for line in err.splitlines() if " error: " in line]
    assert len(errors) == 1 and "Traceback" not in err, err
    return errors[0]


@pytest.mark.parametrize("case", sorted(CASES))
def test_replay_of_a_damaged_record(case, run, tmp_path, capsys):
    damage, expected, _ = CASES[case]
    damage(run)
    out = tmp_path / "replayed"
    code = main(["run", "--sim", "--fast", "--input", "replay", "--replay", str(run),
                 "--out", str(out)])
    err = capsys.readouterr().err
    if expected is None:
        assert code == 0, err
        assert rows(out / "trajectory.csv")
    else:
        assert code == EXIT_USAGE_ERROR
        line = _error_line(err)
        assert str(run) in line and expected in line, line
        assert not out.exists() or not any(out.iterdir())      # nothing started


@pytest.mark.parametrize("case", sorted(CASES))
def test_stats_of_a_damaged_record(case, run, capsys):
    damage, _, expected = CASES[case]
    damage(run)
    code = main(["stats", str(run)])
    captured = capsys.readouterr()
    if expected is None:
        assert code == 0, captured.err
        assert "cycles" in captured.out
    else:
        assert code == EXIT_USAGE_ERROR
        line = _error_line(captured.err)
        assert str(run) in line and expected in line, line


def test_a_killed_run_is_read_up_to_its_last_whole_line(recorded, run, tmp_path, capsys):
    whole = rows(recorded / "trajectory.csv")
    _killed(run)
    kept = rows(run / "trajectory.csv")[:-1]        # csv.DictReader keeps the cut line; the tools do not
    assert len(kept) == len(whole) - 1
    # stats: the cycles on record, with a warning that the run did not end
    assert main(["stats", "--json", str(run)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cycles"] == len(whole) - 1
    assert any("did not end" in w for w in report["warnings"])
    # replay: the same setpoints, bit for bit, over every recorded cycle but the last
    # (where the replay's own end begins its stop)
    out = tmp_path / "replayed"
    assert main(["run", "--sim", "--fast", "--input", "replay", "--replay", str(run),
                 "--out", str(out)]) == 0
    replayed = rows(out / "trajectory.csv")
    cols = ("q1_mm", "q2_mm", "q3_rad", "q4_rad")
    n = len(whole) - 2
    assert [[r[c] for c in cols] for r in replayed[:n]] == [[r[c] for c in cols] for r in whole[:n]]


MOVING_AT_THE_END = [(0.1, (1.0, 0.0, 0.0)), (0.5, (0.0, -0.8, 0.3)), (1.3, (-0.3, 1.0, 0.0))]


def test_a_run_still_moving_at_its_end_replays_to_its_last_row(tmp_path):
    """The scenario ends at 1.5 s with the tip moving at full speed: the run's controlled stop
    after its end is part of the record, and a replay without --duration repeats the run to
    its last row, stop included: the same rows, setpoints and final tip, bit for bit."""
    scenario = write_scenario(tmp_path / "moving.yaml", MOVING_AT_THE_END, duration_s=1.5)
    original, replayed = tmp_path / "original", tmp_path / "replayed"
    assert run_sim(original, "--scenario", str(scenario)) == 0
    a = rows(original / "trajectory.csv")
    stopping = [r for r in a if r["state"] == "STOPPING"]
    assert stopping and int(stopping[0]["tick"]) == 150 and len(a) > 151   # moving when it ended
    assert main(["run", "--sim", "--fast", "--input", "replay", "--replay", str(original),
                 "--out", str(replayed)]) == 0
    b = rows(replayed / "trajectory.csv")
    assert len(b) == len(a)
    cols = ("tick", "x_mm", "y_mm", "z_mm", "q1_mm", "q2_mm", "q3_rad", "q4_rad", "state", "sent")
    assert [[r[c] for c in cols] for r in b] == [[r[c] for c in cols] for r in a]
    sa, sb = summary(original), summary(replayed)
    for key in ("cycles", "final_tip_mm", "final_q"):
        assert sb[key] == sa[key], key
    assert sb["stop_reason"] == sa["stop_reason"] == "stop_requested: scenario complete"
