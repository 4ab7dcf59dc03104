"""The recorder: nothing lost, never overwrites, survives SIGKILL, reports a full disk."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from athena_hil.shell.recorder import Recorder, RecorderError, StreamSpec, prepare_run_dir, read_csv_rows


def test_rows_round_trip_bit_exact(tmp_path):
    run = prepare_run_dir(tmp_path / "run")
    rec = Recorder(run, [StreamSpec("t.csv", ("tick", "x_mm", "state"))])
    values = [0.1 * k + 1e-13 * k * k for k in range(5000)]
    for k, x in enumerate(values):
        rec.record(0, (k, x, "RUNNING"))
    report = rec.close()
    assert report["records_lost"] == 0 and report["rows_written"] == [5000]
    _, rows = read_csv_rows(run / "t.csv", ["tick", "x_mm"])
    assert [float(r["x_mm"]) for r in rows] == values  # repr floats: bit-exact
    assert [int(r["tick"]) for r in rows] == list(range(5000))


def test_the_writer_is_its_own_process_and_ends_with_close(tmp_path):
    rec = Recorder(prepare_run_dir(tmp_path / "run"), [StreamSpec("t.csv", ("tick",))])
    pid = rec.writer_pid
    assert pid != os.getpid()
    os.kill(pid, 0)                 # alive while the recorder is open
    rec.close()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)             # reaped by close


def test_existing_run_directory_is_never_overwritten(tmp_path):
    run = prepare_run_dir(tmp_path / "run")
    (run / "trajectory.csv").write_text("precious\n")
    with pytest.raises(RecorderError, match="already holds a run"):
        prepare_run_dir(run)
    assert (run / "trajectory.csv").read_text() == "precious\n"
    prepare_run_dir(tmp_path / "empty-dir-is-fine")


def test_foreign_and_truncated_files_give_clear_errors(tmp_path):
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(RecorderError, match="missing column"):
        read_csv_rows(bad, ["tick"])
    bad.write_text("tick,x\n1,2\n3\n4,5\n")
    with pytest.raises(RecorderError, match="line 3: 1 values, expected 2"):
        read_csv_rows(bad, ["tick"])
    bad.write_text("tick,x\n1,2\n3,")  # cut short by a kill: the partial last line is dropped
    assert len(read_csv_rows(bad, ["tick"])[1]) == 1
    with pytest.raises(RecorderError, match="file not found"):
        read_csv_rows(tmp_path / "nope.csv", ["tick"])


def test_sigkilled_run_keeps_rows_up_to_its_last_moments(tmp_path):
    """A child records a row every 1 ms with its clock; SIGKILL it; the file must reach
    to within 100 ms of the kill, and every row must be whole.  The child says it is ready
    once its writer process has the file open (on a loaded machine starting that process
    takes a while), so the kill always hits a running recording."""
    run = tmp_path / "run"
    child = textwrap.dedent(f"""
        import os, time, sys
        from athena_hil.shell.recorder import Recorder, StreamSpec, prepare_run_dir
        rec = Recorder(prepare_run_dir({str(run)!r}), [StreamSpec("t.csv", ("tick", "t_ns"))])
        rec.record(0, (0, time.monotonic_ns()))
        give_up = time.monotonic() + 30
        while not os.path.exists({str(run / "t.csv")!r}) and time.monotonic() < give_up:
            time.sleep(0.01)
        print("ready", flush=True)
        k = 1
        while True:
            rec.record(0, (k, time.monotonic_ns()))
            k += 1
            time.sleep(0.001)
    """)
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(0.6)
    killed_ns = time.monotonic_ns()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 5
    rows = []
    while time.monotonic() < deadline:  # the writer process finishes on end-of-file
        _, rows = read_csv_rows(run / "t.csv", ["tick", "t_ns"])
        if rows and killed_ns - int(rows[-1]["t_ns"]) <= 100_000_000:
            break
        time.sleep(0.05)
    assert rows, "nothing recorded"
    assert killed_ns - int(rows[-1]["t_ns"]) <= 100_000_000
    assert [int(r["tick"]) for r in rows] == list(range(len(rows)))  # no gaps, no torn rows


def _mount_tiny_tmpfs(path: Path) -> bool:
    path.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(path)],
                            capture_output=True)
    return result.returncode == 0


def test_full_disk_is_reported(tmp_path):
    mnt = tmp_path / "tiny"
    if not _mount_tiny_tmpfs(mnt):
        pytest.skip("cannot mount a 16 KiB tmpfs here (needs root); full-disk test not run")
    try:
        rec = Recorder(prepare_run_dir(mnt / "run"), [StreamSpec("t.csv", ("tick", "x"))])
        deadline = time.monotonic() + 10
        k = 0
        while rec.error is None and time.monotonic() < deadline:
            rec.record(0, (k, 0.123456789 * k))
            k += 1
            if k % 100 == 0:
                time.sleep(0.01)
        assert rec.error is not None and "disk full" in rec.error
        report = rec.close()
        assert report["records_lost"] > 0  # counted, not hidden
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


# --------------------------------------------------------------------------- well-formed CSV
NASTY_DETAILS = ("node 1 (q1): EMCY 0x2310 (Current), error register 0x01",
                 'a "quoted" word, and a comma', "two\nlines", "carriage\rreturn", "crlf\r\nend",
                 "", " leading space", "trailing,", '"', "ünïcødé ✓")


def test_values_with_commas_quotes_and_line_breaks_read_back_exactly(tmp_path):
    run = prepare_run_dir(tmp_path / "run")
    rec = Recorder(run, [StreamSpec("events.csv", ("tick", "time_s", "kind", "detail"))])
    for k, detail in enumerate(NASTY_DETAILS):
        rec.record(0, (k, k * 0.01, "drive_emcy", detail))
    assert rec.close()["records_lost"] == 0
    header, rows = read_csv_rows(run / "events.csv", ["tick", "detail"])
    assert header == ["tick", "time_s", "kind", "detail"]
    assert [r["detail"] for r in rows] == list(NASTY_DETAILS)
    assert [float(r["time_s"]) for r in rows] == [k * 0.01 for k in range(len(NASTY_DETAILS))]
    with open(run / "events.csv", newline="", encoding="utf-8") as f:   # any CSV reader agrees
        assert [r[3] for r in list(csv.reader(f))[1:]] == list(NASTY_DETAILS)


def test_plain_rows_are_written_as_before_repr_floats_unquoted(tmp_path):
    run = prepare_run_dir(tmp_path / "run")
    rec = Recorder(run, [StreamSpec("t.csv", ("tick", "x_mm", "state"))])
    rows = [(0, 0.1 + 0.2, "RUNNING"), (1, -1e-300, "STOPPED"), (2, float("nan"), "SLOWING")]
    for row in rows:
        rec.record(0, row)
    rec.close()
    assert (run / "t.csv").read_text() == (
        "tick,x_mm,state\n0,0.30000000000000004,RUNNING\n1,-1e-300,STOPPED\n2,nan,SLOWING\n")


def test_a_record_cut_inside_quotes_is_dropped_and_bad_quoting_is_refused(tmp_path):
    bad = tmp_path / "e.csv"
    bad.write_text('tick,detail\n1,"whole, row"\n2,"cut short\n')   # killed mid-record
    assert [r["detail"] for r in read_csv_rows(bad, ["tick"])[1]] == ["whole, row"]
    bad.write_text('tick,detail\n1,"whole, row"\n2,"cut')
    assert len(read_csv_rows(bad, ["tick"])[1]) == 1
    bad.write_text('tick,detail\n1,"bad"quote\n')
    with pytest.raises(RecorderError, match=r"line 2: not a CSV record"):
        read_csv_rows(bad, ["tick"])
    bad.write_text('tick,detail\n1,"two\nlines"\n2\n')
    with pytest.raises(RecorderError, match="line 4: 1 values, expected 2"):
        read_csv_rows(bad, ["tick"])
    bad.write_text("tick,det")
    with pytest.raises(RecorderError, match="header row is cut short"):
        read_csv_rows(bad, ["tick"])


def test_every_file_of_a_run_with_an_emcy_reads_strictly(tmp_path):
    """An EMCY's detail has commas: events.csv must still be one row per event."""
    import can

    from athena_hil.cli.main import main
    from athena_hil.shell.records import STREAMS

    out = tmp_path / "run"
    main(["run", "--sim", "--fast", "--duration", "3", "--fault", "emcy@1:1", "--out", str(out)])
    for spec in STREAMS:
        header, rows = read_csv_rows(out / spec.filename, spec.columns)
        assert tuple(header) == spec.columns and rows, spec.filename
    summary = json.loads((out / "summary.json").read_text())
    _, events = read_csv_rows(out / "events.csv", ["tick", "kind", "detail"])
    assert [(int(e["tick"]), e["kind"], e["detail"]) for e in events] == [
        (e["tick"], e["kind"], e["detail"]) for e in summary["watchdog_events"]]
    assert any("," in e["detail"] and e["kind"] == "drive_emcy" for e in events)
    _, trajectory = read_csv_rows(out / "trajectory.csv", ["tick"])
    assert len(trajectory) == summary["cycles"]
    with can.CanutilsLogReader(out / "can.log") as log:
        assert sum(1 for _ in log) == summary["can_log"]["frames"]
