"""The recorder: nothing lost, never overwrites, survives SIGKILL, reports a full disk."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from athena_hil.shell.recorder import (Recorder, RecorderError, StreamSpec, prepare_run_dir,
                                 read_csv_rows)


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
    to within 100 ms of the kill (the issue's bound), and every row must be whole."""
    run = tmp_path / "run"
    child = textwrap.dedent(f"""
        import time, sys
        from athena_hil.shell.recorder import Recorder, StreamSpec, prepare_run_dir
        rec = Recorder(prepare_run_dir({str(run)!r}), [StreamSpec("t.csv", ("tick", "t_ns"))])
        print("ready", flush=True)
        k = 0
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
