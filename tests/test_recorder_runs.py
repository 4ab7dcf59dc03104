"""The recorder in whole runs: a SIGKILLed real-time run keeps its record
up to its last moments and the tools read it; a run directory is never overwritten; a full
disk stops the robot with a controlled stop and says so; ``record()`` never blocks."""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from athena_hil.cli.main import EXIT_USAGE_ERROR, main
from athena_hil.shell.outcome import EXIT_RECORDER_FAILURE
from athena_hil.shell.recorder import Recorder, StreamSpec, prepare_run_dir, read_csv_rows
from tests.e2e_helpers import run_sim, tolerant_config, write_scenario

KILL_BOUND_NS = 100_000_000     # the bound: on disk up to 100 ms before the kill


def _long_scenario(path: Path, duration_s: float = 60.0) -> Path:
    return write_scenario(path, [(0.1, [0.3, 0.0, 0.0]), (3.0, [0.0, 0.3, 0.0]),
                                 (6.0, [0.0, 0.0, 0.0])], duration_s=duration_s)


def _rows_or_none(path: Path, required):
    try:
        return read_csv_rows(path, required)[1]
    except Exception:
        return None


def _read_line(child: subprocess.Popen, timeout_s: float) -> str:
    """The next line the child prints on stdout, waiting at most ``timeout_s``."""
    with selectors.DefaultSelector() as sel:
        sel.register(child.stdout, selectors.EVENT_READ)
        if not sel.select(timeout_s):
            pytest.fail(f"the child printed no line in {timeout_s:g} s")
    return child.stdout.readline().decode()


@pytest.mark.realtime
@pytest.mark.slow
def test_sigkilled_real_time_run_is_on_disk_to_its_last_moments(tmp_path, capsys):
    """A real `python -m athena_hil run --sim` (real-time clock, CLOCK_MONOTONIC, as this
    test's time.monotonic_ns) is killed with SIGKILL in the middle of a 60 s scenario.

    The child is certainly running when killed: it says it started (its first line on
    stdout), its record shows the cyclic phase, and its config allows any number of
    overruns in a row, so a busy machine cannot end it early with an overrun stop."""
    run = tmp_path / "killed"
    scenario = _long_scenario(tmp_path / "long.yaml")
    cfg = tolerant_config(tmp_path / "robot.yaml")
    child = subprocess.Popen([sys.executable, "-m", "athena_hil", "run", "--sim", "--config",
                              str(cfg), "--scenario", str(scenario), "--out", str(run)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        line = _read_line(child, 60)
        assert line.startswith("run: started, recording to "), (line, child.poll())
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:        # wait for the cyclic phase: 100+ cycles
            rows = _rows_or_none(run / "timing.csv", ["tick"])
            if rows and len(rows) > 100:
                break
            assert child.poll() is None, child.stderr.read().decode()
            time.sleep(0.05)
        else:
            pytest.fail("the run did not reach 100 cycles in 60 s")
        time.sleep(0.37)
        assert child.poll() is None, child.stderr.read().decode()
        killed_ns = time.monotonic_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL
    # The writer process sees end-of-file and writes what reached the pipe.
    deadline = time.monotonic() + 5
    timing = None
    while time.monotonic() < deadline:
        timing = _rows_or_none(run / "timing.csv", ["tick", "wake_ns"])
        if timing and killed_ns - int(timing[-1]["wake_ns"]) <= KILL_BOUND_NS:
            break
        time.sleep(0.05)
    last_wake_ns = int(timing[-1]["wake_ns"])
    assert last_wake_ns < killed_ns
    assert killed_ns - last_wake_ns <= KILL_BOUND_NS, (killed_ns - last_wake_ns) / 1e6
    # every file whole and consecutive up to there
    _, traj = read_csv_rows(run / "trajectory.csv", ["tick", "q1_mm"])
    assert [int(r["tick"]) for r in timing] == list(range(len(timing)))
    assert [int(r["tick"]) for r in traj] == list(range(len(traj)))
    assert abs(len(traj) - len(timing)) <= 1        # rows of the cycle being recorded
    read_csv_rows(run / "events.csv", ["tick", "kind"])
    assert json.loads((run / "summary.json").read_text())["ended"] is False
    # readable by the tools: stats (with its warning) and replay
    assert main(["stats", "--json", str(run)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cycles"] == len(timing)
    assert any("did not end" in w for w in report["warnings"])
    replayed = tmp_path / "replayed"
    assert run_sim(replayed, "--input", "replay", "--replay", str(run)) == 0
    _, again = read_csv_rows(replayed / "trajectory.csv", ["tick"])
    assert len(again) >= len(traj)


def test_out_of_an_existing_run_is_refused_and_its_files_untouched(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_sim(out, "--duration", "0.5") == 0
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()}
    assert set(before) >= {"trajectory.csv", "timing.csv", "events.csv", "can.log", "summary.json"}
    capsys.readouterr()
    assert run_sim(out, "--duration", "0.5") == EXIT_USAGE_ERROR
    err = capsys.readouterr().err
    assert "already holds a run" in err and str(out) in err and "Traceback" not in err
    after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()}
    assert after == before


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_full_disk_during_a_run_stops_the_robot_and_says_so(tmp_path, capsys):
    mnt = tmp_path / "tiny"
    if not _mount_tmpfs(mnt, "256k"):
        pytest.skip("cannot mount a 256 KiB tmpfs here (needs root or CAP_SYS_ADMIN); "
                    "the full-disk run is not tested")
    try:
        scenario = _long_scenario(tmp_path / "long.yaml", duration_s=20.0)
        out = mnt / "run"
        code = run_sim(out, "--scenario", str(scenario))
        captured = capsys.readouterr()
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
    assert "Traceback" not in captured.err
    # the robot stopped, the record is incomplete: the recorder failure's exit status
    assert code == EXIT_RECORDER_FAILURE
    assert "outcome: fault_stop (recorder); first fault stop_requested" in captured.out
    stop = [line for line in captured.out.splitlines() if line.startswith("stop: ")]
    assert len(stop) == 1
    # the stop names the cause, and it was the controlled stop, down to standstill
    assert "recorder failed: writing" in stop[0] and "disk full" in stop[0]
    assert "at standstill at" in stop[0]
    assert "stopped: at rest after the controlled stop" in captured.out
    lost = [line for line in captured.out.splitlines() if line.startswith("records lost: ")]
    assert lost and int(lost[0].split()[2].rstrip(";")) > 0
    # the drives were disabled without trouble (the loop reports a failed disable)
    assert "disabling the drives failed" not in captured.err
    assert "summary.json" in captured.err           # it could not be written: said so
    # the stop came long before the scenario's end
    still_s = float(stop[0].split("at standstill at ")[1].split()[0])
    assert still_s < 20.0


def test_record_never_blocks_while_the_writer_is_stopped(tmp_path):
    """SIGSTOP the writer process: the pipe fills, ``record()`` keeps returning at once
    (the rows wait in memory), and after SIGCONT every row reaches the file."""
    run = prepare_run_dir(tmp_path / "run")
    rec = Recorder(run, [StreamSpec("t.csv", ("tick", "x_mm", "state"))])
    n = 60_000                                      # ~2 MB of frames: many pipe-fulls
    os.kill(rec._proc.pid, signal.SIGSTOP)          # the writer process this Recorder started

    def blocked(signum, frame):
        raise AssertionError("record() blocked on the full pipe")

    old_handler = signal.signal(signal.SIGALRM, blocked)
    signal.alarm(20)                                # a blocking write would hang forever
    try:
        worst_ns = 0
        for k in range(n):
            t0 = time.perf_counter_ns()
            rec.record(0, (k, 0.1 * k, "RUNNING"))
            worst_ns = max(worst_ns, time.perf_counter_ns() - t0)
        assert len(rec._pending) > 0                # the pipe is full: rows wait in memory
        assert rec.error is None
        # Not a speed benchmark: one second is ~1e5 times a record() call.
        assert worst_ns < 1_000_000_000
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old_handler)
        os.kill(rec._proc.pid, signal.SIGCONT)
    report = rec.close()
    assert report["records_lost"] == 0 and report["rows_written"] == [n]
    _, rows = read_csv_rows(run / "t.csv", ["tick", "x_mm"])
    assert [int(r["tick"]) for r in rows] == list(range(n))
    assert [float(r["x_mm"]) for r in rows] == [0.1 * k for k in range(n)]
