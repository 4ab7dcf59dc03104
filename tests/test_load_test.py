"""tools/load_test.py: CPU hogs, a real-time simulated run and cyclictest in the same minute;
its JSON and markdown figures, its time limit, and that nothing it started is left running,
after a normal end and after SIGINT."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.realtime

TOOL = Path(__file__).resolve().parent.parent / "tools" / "load_test.py"
needs_cyclictest = pytest.mark.skipif(shutil.which("cyclictest") is None,
                                      reason="cyclictest (rt-tests) not installed")


def _tool_module():
    spec = importlib.util.spec_from_file_location("load_test", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules["load_test"] = module             # its dataclasses look their module up
    sys.path.insert(0, str(TOOL.parent))          # its import of cyclictest_hist
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(TOOL.parent))
    return module


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _naming(text: str) -> list[int]:
    """Pids of live processes whose command line contains ``text``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if text.encode() in (entry / "cmdline").read_bytes() and _alive(int(entry.name)):
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


def _descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                children = {int(c) for c in (task / "children").read_text().split()}
            except OSError:
                continue
            todo += sorted(children - out)
            out |= children
    return out


@needs_cyclictest
def test_brief_run_gives_every_figure_and_leaves_nothing_running(tmp_path):
    out = tmp_path / "lt"
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, str(TOOL), "--duration", "3", "--hogs", "1",
                           "--rate-hz", "100", "--json", "--out", str(out)],
                          capture_output=True, text=True, timeout=3 + 30 + 15)
    elapsed = time.monotonic() - t0
    assert done.returncode == 0, done.stderr
    assert elapsed < 3 + 30                            # ends by itself within duration + 30 s
    r = json.loads(done.stdout)
    assert (r["rate_hz"], r["duration_s"], r["hogs"]) == (100.0, 3.0, 1)
    assert r["outcome"] == "completed" and r["stop_category"] == "scenario", r
    assert r["cycles"] >= 300 and isinstance(r["overruns"], int)
    ct = r["cyclictest"]
    assert "error" not in ct, ct
    assert "-i10000" in ct["command"] and ct["samples"] >= 200
    for key in ("wake_p99_us", "sync_jitter_p99_us", "compute_p99_us"):
        assert isinstance(r[key], float) and r[key] >= 0, (key, r[key])
    if isinstance(ct["p99_us"], str):
        # cyclictest's p99 fell among the histogram's overflows (a stalled machine): no ratio.
        assert ct["p99_us"].startswith("> ") and r["wake_ratio"] is None, (ct, r["wake_ratio"])
    else:
        assert isinstance(ct["p99_us"], int) and ct["p99_us"] > 0
        assert r["wake_ratio"] == round(r["wake_p99_us"] / ct["p99_us"], 2)
        assert r["sync_jitter_ratio"] == round(r["sync_jitter_p99_us"] / ct["p99_us"], 2)
    # the run is the tool's own, in its own directory, and its statistics agree with stats
    assert Path(r["run_dir"]) == out / "run" and (out / "run" / "can.log").is_file()
    from athena_hil.analysis.stats import analyse_run
    assert analyse_run(out / "run").as_dict()["wake_latency_us"]["p99"] == r["wake_p99_us"]
    # nothing left: the hog, the run (and its recorder writer), cyclictest
    assert len(r["hog_pids"]) == 1 and r["left_running"] == []
    assert not any(_alive(pid) for pid in r["hog_pids"])
    assert _naming(str(out)) == []
    # the same result as a table row of docs/performance.md
    row = _tool_module().format_markdown_row(r)
    assert row.startswith("| 100 Hz | 1 | 3 | ") and row.count(" | ") == 13
    assert f"**{r['wake_ratio']:.2f}**" in row


@needs_cyclictest
def test_sigint_stops_everything_it_started(tmp_path):
    out = tmp_path / "lt"
    proc = subprocess.Popen([sys.executable, str(TOOL), "--duration", "30", "--hogs", "2",
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 30
        while not (out / "run" / "timing.csv").exists():       # the run is in its loop
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        started = _descendants(proc.pid)
        assert len(started) >= 5     # 2 hogs, the run, its recorder writer, cyclictest
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 128 + signal.SIGINT, stderr
    assert "interrupted by SIGINT" in stderr and stdout == ""
    time.sleep(0.2)
    assert [pid for pid in started if _alive(pid)] == []
    assert _naming(str(out)) == []


def test_missing_cyclictest_names_the_package(tmp_path):
    env = {**os.environ, "PATH": str(tmp_path)}      # neither cyclictest nor yes on it
    done = subprocess.run([sys.executable, str(TOOL), "--duration", "3"], capture_output=True,
                          text=True, env=env, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "load_test.py: error: cyclictest not found on PATH: install rt-tests (Debian/Ubuntu: "
        "sudo apt-get install rt-tests; Fedora: sudo dnf install realtime-tests)"]


@pytest.mark.parametrize("args,says", [
    (["--hogs", "-1"], "--hogs: found -1, expected 0..64 CPU hogs"),
    (["--duration", "0.5"], "--duration: found 0.5, expected 1..3600 s"),
    (["--rate-hz", "0"], "--rate-hz: found 0, expected a rate in 1..10000 Hz"),
])
def test_bad_arguments_are_one_line(args, says):
    done = subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.strip().splitlines() == [f"load_test.py: error: {says}"]


def test_markdown_header_matches_the_rows():
    done = subprocess.run([sys.executable, str(TOOL), "--markdown-header"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0
    header, rule = done.stdout.strip().splitlines()
    assert header.count("|") == rule.count("|") == 15
    assert "wake / cyclictest" in header and "load avg" in header
