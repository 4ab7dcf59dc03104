"""Real-time settings of a run (athena_hil/shell/realtime.py): SCHED_FIFO for the loop's
thread, the in-process simulator's thread, python-can receive threads and the recorder's
writer process, read back from /proc while the run is in its loop; ``auto`` / ``true`` /
``false``; a user without the permission (the capabilities dropped with setpriv) gets one
note line and a completed run; the calling thread gets its scheduling back afterwards."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.e2e_helpers import run_sim, summary, tolerant_config, write_config

pytestmark = pytest.mark.realtime

SCHED_OTHER, SCHED_FIFO = 0, 1
# Root without these two capabilities: SCHED_FIFO and mlockall are refused as for a normal user.
DROP_CAPS = ["setpriv", "--bounding-set=-sys_nice,-ipc_lock", "--inh-caps=-sys_nice,-ipc_lock"]


def _fifo_permitted() -> bool:
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


FIFO_PERMITTED = _fifo_permitted()
needs_fifo = pytest.mark.skipif(not FIFO_PERMITTED, reason="SCHED_FIFO not permitted here")
needs_setpriv = pytest.mark.skipif(not (FIFO_PERMITTED and shutil.which("setpriv")),
                                   reason="needs SCHED_FIFO permission to drop and setpriv")


def _sched(pid: int, tid: int) -> tuple[int, int]:
    """(policy, rt_priority) of a thread from /proc (fields 41 and 40 of its stat line)."""
    stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
    fields = stat.rsplit(")", 1)[1].split()        # after "pid (comm)": field 3 is index 0
    return int(fields[38]), int(fields[37])


def _cpus(pid: int, tid: int) -> str:
    """The CPUs a thread may run on, as /proc lists them ("0-1", "1")."""
    for line in Path(f"/proc/{pid}/task/{tid}/status").read_text().splitlines():
        if line.startswith("Cpus_allowed_list:"):
            return line.split(":", 1)[1].strip()
    raise AssertionError(f"no Cpus_allowed_list for thread {tid}")


def _run_cmd(out: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "athena_hil.cli.main", "run", "--sim", "--out", str(out), *args]


def _start(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_start_summary(proc: subprocess.Popen, out: Path, timeout_s: float = 20.0) -> dict:
    """summary.json as written before the first cycle (the run is then in its loop)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (exit {proc.returncode}) before its start "
                                 f"summary: {proc.stderr.read()}")
        try:
            return json.loads((out / "summary.json").read_text())
        except (OSError, ValueError):
            time.sleep(0.02)
    raise AssertionError("no start summary within the time allowed")


def _ids(applied: list[str]) -> dict[str, tuple[int, int]]:
    """role -> (thread or process id, priority) from realtime_applied lines."""
    out = {}
    for line in applied:
        m = re.fullmatch(r"(.+) \((?:tid|pid) (\d+)\): SCHED_FIFO (\d+)", line)
        if m:
            out[m.group(1)] = (int(m.group(2)), int(m.group(3)))
    return out


def _starved(fault: dict) -> bool:
    """A stop that a run at normal priority meets when other jobs on the machine run at
    real-time priority: stale feedback, overruns, or the drives' heartbeat consumer
    (EMCY 0x8130) missing the master's heartbeat."""
    kind = fault.get("kind")
    return kind in ("drive_feedback_stale", "overruns") or (
        kind == "drive_emcy" and "0x8130" in fault.get("detail", ""))


def _run_without_permission(tmp_path: Path, *args: str) -> tuple[Path, subprocess.CompletedProcess]:
    """The run without CAP_SYS_NICE and CAP_IPC_LOCK; made again (up to three times) when
    it was starved into a stop, a timing figure and not the settings under test."""
    for attempt in (1, 2, 3):
        out = tmp_path / f"run{attempt}"
        done = subprocess.run(DROP_CAPS + _run_cmd(out, *args), capture_output=True, text=True,
                              timeout=120)
        fault = (summary(out).get("first_fault") or {}) if (out / "summary.json").exists() else {}
        if not (done.returncode == 4 and _starved(fault)):
            break
    return out, done


def _realtime_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if "real-time:" in line]


@needs_fifo
def test_auto_puts_every_thread_and_process_of_the_cycle_under_fifo(tmp_path):
    out = tmp_path / "run"
    proc = _start(_run_cmd(out, "--duration", "3", "--config", str(tolerant_config(tmp_path / "c.yaml"))))
    try:
        start = _wait_for_start_summary(proc, out)
        ids = _ids(start["realtime_applied"])
        assert set(ids) == {"loop thread", "drive simulator thread", "recorder writer"}, ids
        seen = {role: _sched(proc.pid, tid) for role, (tid, _) in ids.items()
                if role != "recorder writer"}
        writer_pid = ids["recorder writer"][0]
        seen["recorder writer"] = _sched(writer_pid, writer_pid)
        cpus = {role: _cpus(proc.pid, tid) for role, (tid, _) in ids.items()
                if role != "recorder writer"}
    finally:
        stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    # what /proc showed during the loop is what the summary lists, at the configured places
    assert seen == {"loop thread": (SCHED_FIFO, 80), "drive simulator thread": (SCHED_FIFO, 79),
                    "recorder writer": (SCHED_FIFO, 40)}
    assert {role: prio for role, (_, prio) in ids.items()} == {
        "loop thread": 80, "drive simulator thread": 79, "recorder writer": 40}
    # the writer is the run's child: a pid of that process, not of another one
    assert writer_pid != proc.pid
    # the loop and the simulator's thread share one CPU, one this process may use
    cpu = cpus["loop thread"]
    assert cpus == {"loop thread": cpu, "drive simulator thread": cpu}
    assert cpu.isdigit() and int(cpu) in os.sched_getaffinity(0)
    assert f"loop thread (tid {ids['loop thread'][0]}): CPU affinity [{cpu}]" in start["realtime_applied"]
    assert "memory locked (mlockall)" in start["realtime_applied"]
    s = summary(out)
    assert s["realtime_mode"] == "auto" and s["realtime_problems"] == []
    assert s["realtime_not_permitted"] == [] and s["realtime_not_tried"] is None
    assert _realtime_lines(stderr) == []


@needs_fifo
def test_configured_priorities_are_the_ones_applied(tmp_path):
    cfg = write_config(tmp_path / "c.yaml", lambda d: d["loop"]["realtime"].update(
        fifo_priority=70, simulator_priority=75, recorder_priority=12, enabled=True))
    out = tmp_path / "run"
    proc = _start(_run_cmd(out, "--duration", "2", "--config", str(cfg)))
    try:
        ids = _ids(_wait_for_start_summary(proc, out)["realtime_applied"])
        assert _sched(proc.pid, ids["loop thread"][0]) == (SCHED_FIFO, 70)
        assert _sched(proc.pid, ids["drive simulator thread"][0]) == (SCHED_FIFO, 75)
        writer = ids["recorder writer"][0]
        assert _sched(writer, writer) == (SCHED_FIFO, 12)
    finally:
        proc.communicate(timeout=60)
    assert proc.returncode == 0


@needs_setpriv
def test_auto_without_permission_is_one_note_line_and_the_run_completes(tmp_path):
    out, done = _run_without_permission(tmp_path, "--duration", "1.5")
    assert done.returncode == 0, done.stderr
    lines = _realtime_lines(done.stderr)
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith("note: real-time: not permitted for this user: the loop thread, "
                               "drive simulator thread and recorder writer run with normal "
                               "scheduling (SCHED_FIFO needs root, CAP_SYS_NICE")
    assert "memory is not locked (mlockall needs CAP_IPC_LOCK" in lines[0]
    s = summary(out)
    assert s["outcome"] == "completed" and s["realtime_mode"] == "auto"
    assert s["realtime_problems"] == []
    roles = [re.sub(r" \(.*", "", x) for x in s["realtime_not_permitted"]]
    assert roles == ["loop thread", "drive simulator thread", "recorder writer",
                     "memory locked"], s["realtime_not_permitted"]
    # what needs no permission is still made
    assert s["realtime_applied"] == ["garbage collector frozen and disabled for the run"]


@needs_fifo
def test_simulator_on_loop_cpu_false_leaves_the_threads_unpinned(tmp_path):
    cfg = write_config(tmp_path / "c.yaml", lambda d: d["loop"]["realtime"].update(
        simulator_on_loop_cpu=False))
    out = tmp_path / "run"
    proc = _start(_run_cmd(out, "--duration", "1.5", "--config", str(cfg)))
    try:
        start = _wait_for_start_summary(proc, out)
        ids = _ids(start["realtime_applied"])
        cpus = {_cpus(proc.pid, ids[role][0]) for role in ("loop thread", "drive simulator thread")}
    finally:
        proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert cpus == {_cpus(os.getpid(), threading.get_native_id())}
    assert not any("CPU affinity" in a for a in start["realtime_applied"])


@needs_setpriv
def test_true_without_permission_lists_each_failure_as_a_problem(tmp_path):
    cfg = write_config(tmp_path / "c.yaml", lambda d: d["loop"]["realtime"].update(enabled=True))
    out, done = _run_without_permission(tmp_path, "--duration", "1", "--config", str(cfg))
    assert done.returncode == 0, done.stderr
    s = summary(out)
    assert s["realtime_mode"] == "true" and s["realtime_not_permitted"] == []
    assert len(s["realtime_problems"]) == 4, s["realtime_problems"]
    assert all("not made" in p for p in s["realtime_problems"])
    assert [f"warning: real-time: {p}" for p in s["realtime_problems"]] == _realtime_lines(done.stderr)


@needs_fifo
def test_false_tries_nothing(tmp_path):
    cfg = write_config(tmp_path / "c.yaml", lambda d: d["loop"]["realtime"].update(enabled=False))
    out = tmp_path / "run"
    proc = _start(_run_cmd(out, "--duration", "1.5", "--config", str(cfg)))
    try:
        start = _wait_for_start_summary(proc, out)
        policies = {_sched(proc.pid, int(t))[0] for t in os.listdir(f"/proc/{proc.pid}/task")}
    finally:
        stdout, stderr = proc.communicate(timeout=60)
    # normal scheduling on a machine whose other jobs may run at real-time priority
    assert proc.returncode == 0 or _starved(summary(out)["first_fault"] or {}), stderr
    assert policies == {SCHED_OTHER}
    assert start["realtime_applied"] == [] and start["realtime_problems"] == []
    assert start["realtime_not_tried"] == "loop.realtime.enabled is false"
    assert _realtime_lines(stderr) == []


def test_a_stepped_run_tries_nothing(tmp_path):
    assert run_sim(tmp_path / "run", "--duration", "0.5") == 0
    s = summary(tmp_path / "run")
    assert s["realtime_mode"] == "auto" and s["realtime_applied"] == []
    assert s["realtime_not_tried"] == "stepped clock (--fast)"
    assert os.sched_getscheduler(0) == SCHED_OTHER


# The settings made on the calling thread and undone; run in a child so that this test
# process never runs at real-time priority.  A python-can Notifier on a virtual bus and a
# thread named as the simulator's are found by name and get their priorities.
IN_PROCESS = r"""
import dataclasses, gc, json, os, threading
import can
from athena_hil.config import load_config
from athena_hil.shell.realtime import apply_realtime

rt = load_config().loop.realtime
before = (os.sched_getscheduler(0), sorted(os.sched_getaffinity(0)))
bus = can.Bus(interface="virtual", channel="rt-test")
notifier = can.Notifier(bus, [], timeout=0.01)
stop = threading.Event()
sim = threading.Thread(target=stop.wait, name="drive-simulator", daemon=True)
sim.start()
other = threading.Thread(target=stop.wait, name="something-else", daemon=True)
other.start()
import tempfile, pathlib
from athena_hil.drivers.buslog import WRITER_THREAD_NAME, BusLog
bus_log = BusLog(pathlib.Path(tempfile.mkdtemp()) / "can.log", "can0")
session = apply_realtime(dataclasses.replace(rt, cpu_affinity=(0,)))
during = {"loop": os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK,
          "loop_priority": os.sched_getparam(0).sched_priority,
          "affinity": sorted(os.sched_getaffinity(0)), "gc": gc.isenabled(),
          "sim": os.sched_getparam(sim.native_id).sched_priority,
          "sim_affinity": sorted(os.sched_getaffinity(sim.native_id)),
          "other_affinity": sorted(os.sched_getaffinity(other.native_id)),
          "other": os.sched_getscheduler(other.native_id),
          "bus_log": [os.sched_getparam(t.native_id).sched_priority
                      for t in threading.enumerate() if t.name == WRITER_THREAD_NAME],
          "notifier": [os.sched_getparam(t.native_id).sched_priority
                       for t in threading.enumerate() if t.name.startswith("Notifier for bus")]}
session.restore()
session.restore()
after = (os.sched_getscheduler(0), sorted(os.sched_getaffinity(0)))
stop.set(); notifier.stop(); bus.shutdown(); bus_log.close()
print(json.dumps({"before": before, "during": during, "after": after, "gc_after": gc.isenabled(),
                  "applied": session.report.applied}))
"""


@needs_fifo
def test_in_process_settings_are_undone_and_threads_found_by_name():
    done = subprocess.run([sys.executable, "-c", IN_PROCESS], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    r = json.loads(done.stdout)
    assert r["during"]["loop"] == SCHED_FIFO and r["during"]["loop_priority"] == 80
    # cpu_affinity [0]: the loop there, and the simulator's thread with it
    assert r["during"]["affinity"] == [0] and r["during"]["sim_affinity"] == [0]
    assert r["during"]["other_affinity"] == r["before"][1]
    assert r["during"]["gc"] is False
    assert r["during"]["sim"] == 79 and r["during"]["notifier"] == [81]
    assert r["during"]["bus_log"] == [40]       # recorder_priority: it shares the loop's GIL
    assert r["during"]["other"] == SCHED_OTHER           # only the threads the cycle depends on
    assert r["after"] == r["before"] and r["before"][0] == SCHED_OTHER
    assert r["gc_after"] is True
    assert any(a.startswith("loop thread (tid ") and a.endswith(": CPU affinity [0]")
               for a in r["applied"])
    assert any(a.startswith("bus receive thread (tid ") and a.endswith(": SCHED_FIFO 81")
               for a in r["applied"])
    assert any(a.startswith("can.log writer thread (tid ") and a.endswith(": SCHED_FIFO 40")
               for a in r["applied"])
