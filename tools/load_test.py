#!/usr/bin/env python3
"""Timing under load: CPU hogs, the simulated main job in real time, and cyclictest beside it.

    python3 tools/load_test.py [--rate-hz N] [--duration S] [--hogs K] [--config FILE]
                               [--out DIR] [--json | --markdown | --markdown-header]

Starts K CPU hogs (``yes > /dev/null`` at normal priority), then at the same moment
``athena-hil run --sim --duration S --rate-hz N`` (real time, its own run directory
``DIR/run``) and ``cyclictest`` at the loop's SCHED_FIFO priority and period
(``loop.realtime.fifo_priority``; priority 0 and no memory locking where this user may not
have SCHED_FIFO, as the run then has neither).  When both have ended it stops the hogs and
prints, from the run directory (``athena-hil stats``: ``timing.csv``, ``can.log``) and
cyclictest's histogram (the same nearest-rank rule, ``tools/cyclictest_hist.py``):

- the run's wake latency p99 and SYNC jitter p99 on the bus, its overruns and skipped
  deadlines, how it ended (outcome, stop reason, first fault);
- cyclictest's p99 in the same minute, and the run's figures as ratios to it;
- the load average at the start (other jobs on the machine), the commit and the date.

``--json`` prints one JSON object; ``--markdown`` prints one row of the table in
docs/performance.md (``--markdown-header`` prints its header), so the table can be
regenerated with a loop over rates and hog counts.

It ends by itself within S + 30 s: the run and cyclictest are stopped (SIGTERM, then SIGKILL)
if they are not done by then.  Everything it starts is stopped on every way out (the end,
an error, SIGINT, SIGTERM), and dies with it even if it is killed outright (PR_SET_PDEATHSIG).

Exit status: 0 measured; 2 bad arguments or a missing program (cyclictest: Debian/Ubuntu
package rt-tests); 3 the run or cyclictest gave no figures (the output says which);
130 / 143 interrupted by SIGINT / SIGTERM (nothing left running).
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import datetime
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from cyclictest_hist import percentiles, read_histogram

REPO = Path(__file__).resolve().parent.parent
END_MARGIN_S = 30.0          # the tool ends within duration + this
STATS_RESERVE_S = 12.0       # of the margin, kept for the statistics and the clean-up
TERM_GRACE_S = 3.0           # SIGTERM, then this long, then SIGKILL
EXIT_MEASURED, EXIT_USAGE, EXIT_NO_FIGURES = 0, 2, 3
_PR_SET_PDEATHSIG = 1

MARKDOWN_HEADER = (
    "| rate | hogs | run s | load avg (1 min) at start | outcome (stop) | overruns | "
    "hypervisor steal ms | wake p99 µs | SYNC jitter p99 µs | cyclictest p99 µs | "
    "wake / cyclictest | SYNC jitter / cyclictest | commit | date (UTC) |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


class UsageError(Exception):
    """Bad arguments or a missing program; one line, exit 2."""


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived; everything started is stopped on the way out."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Plan(NamedTuple):
    rate_hz: float
    duration_s: float
    hogs: int
    config: Path | None
    out: Path
    fifo_priority: int        # cyclictest's priority: the loop's, or 0 without permission
    lock_memory: bool         # cyclictest -m


@dataclass
class Started:
    """Every process the tool started, for the clean-up."""
    hogs: list[subprocess.Popen] = field(default_factory=list)
    run: subprocess.Popen | None = None
    cyclictest: subprocess.Popen | None = None

    def all(self) -> list[subprocess.Popen]:
        return [p for p in (*self.hogs, self.run, self.cyclictest) if p is not None]


# --------------------------------------------------------------------------- processes
def _die_with_parent(sig: int):
    """preexec_fn: the child gets ``sig`` when this tool dies, even by SIGKILL."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)

    def preexec() -> None:
        libc.prctl(_PR_SET_PDEATHSIG, sig)
    return preexec


def _spawn(cmd: list[str], *, death_signal: int, stdout=subprocess.DEVNULL,
           stderr=subprocess.DEVNULL) -> subprocess.Popen:
    # A session of its own: a Ctrl-C at the terminal reaches the tool alone, which stops
    # each child in order (the run first gets SIGTERM, its controlled stop).
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr,
                            start_new_session=True, preexec_fn=_die_with_parent(death_signal))


def _stop(proc: subprocess.Popen, first: int = signal.SIGTERM) -> None:
    """Signal the child's process group, wait TERM_GRACE_S, then SIGKILL it; reap it."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, first)
        except ProcessLookupError:
            pass
        try:
            proc.wait(TERM_GRACE_S if first != signal.SIGKILL else 5.0)
            return
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)   # the group: anything the child left behind
    except (ProcessLookupError, PermissionError):
        pass
    if proc.poll() is None:
        proc.wait()


def _stop_all(started: Started) -> None:
    """The run first (a controlled stop), then cyclictest, then the hogs."""
    if started.run is not None:
        _stop(started.run)
    if started.cyclictest is not None:
        _stop(started.cyclictest)
    for hog in started.hogs:
        _stop(hog, signal.SIGKILL)


def _wait(proc: subprocess.Popen, until: float) -> bool:
    """Wait for ``proc`` until the monotonic time ``until``; True if it ended by itself."""
    try:
        proc.wait(max(0.0, until - time.monotonic()))
        return True
    except subprocess.TimeoutExpired:
        return False


def leftovers(started: Started, run_dir: Path) -> list[int]:
    """Pids still alive of what the tool started, or whose command line names the run
    directory (the run's recorder writer process)."""
    alive = [p.pid for p in started.all() if p.poll() is None]
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if str(run_dir).encode() in cmdline:
            alive.append(int(entry.name))
    return sorted(set(alive))


# --------------------------------------------------------------------------- measuring
def _fifo_permitted(priority: int) -> bool:
    probe = f"import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param({priority}))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def _cyclictest_cmd(plan: Plan) -> list[str]:
    period_us = round(1e6 / plan.rate_hz)
    cmd = ["cyclictest", "-q", f"-p{plan.fifo_priority}", "-t1", f"-i{period_us}",
           f"-D{math.ceil(plan.duration_s)}", f"-h{max(1000, period_us)}"]
    return cmd[:1] + ["-m"] + cmd[1:] if plan.lock_memory else cmd


def _run_cmd(plan: Plan) -> list[str]:
    cmd = [sys.executable, "-m", "athena_hil.cli.main", "run", "--sim", "--duration",
           f"{plan.duration_s:g}", "--rate-hz", f"{plan.rate_hz:g}", "--out", str(plan.out / "run")]
    return cmd + (["--config", str(plan.config)] if plan.config is not None else [])


def steal_ms() -> int | None:
    """Time the hypervisor ran something else while this machine's CPUs wanted to run, summed
    over the CPUs (/proc/stat "steal", in clock ticks): a virtual machine's stalls that no
    priority inside it can prevent."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return round(int(fields[8]) * 1000 / os.sysconf("SC_CLK_TCK"))
    except (OSError, IndexError, ValueError):
        return None


def measure(plan: Plan, started: Started) -> dict:
    """Hogs, then the run and cyclictest together; their raw results once both have ended."""
    deadline = time.monotonic() + plan.duration_s + END_MARGIN_S - STATS_RESERVE_S
    steal_at_start = steal_ms()
    for _ in range(plan.hogs):
        started.hogs.append(_spawn(["yes"], death_signal=signal.SIGKILL))
    run_log = open(plan.out / "run.stderr", "w")
    ct_out = open(plan.out / "cyclictest.txt", "w")
    try:
        started.run = _spawn(_run_cmd(plan), death_signal=signal.SIGTERM,
                             stdout=subprocess.DEVNULL, stderr=run_log)
        started.cyclictest = _spawn(_cyclictest_cmd(plan), death_signal=signal.SIGTERM,
                                    stdout=ct_out, stderr=subprocess.STDOUT)
        run_ended = _wait(started.run, deadline)
        ct_ended = _wait(started.cyclictest, deadline)
        _stop_all(started)
    finally:
        run_log.close()
        ct_out.close()
    steal_at_end = steal_ms()
    stolen = None if None in (steal_at_start, steal_at_end) else steal_at_end - steal_at_start
    return {"run_exit_code": started.run.returncode, "run_timed_out": not run_ended,
            "cyclictest_timed_out": not ct_ended, "hog_pids": [h.pid for h in started.hogs],
            "steal_ms": stolen}


def _run_figures(run_dir: Path) -> dict:
    from athena_hil.analysis.stats import RunRecordError, analyse_run

    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        return {"run_error": f"{run_dir}/summary.json: {exc}"}
    out = {key: summary.get(key) for key in (
        "outcome", "stop_category", "stop_reason", "first_fault", "cycles", "overruns",
        "skipped_deadlines", "realtime_mode", "realtime_applied", "realtime_not_permitted",
        "realtime_problems")}
    try:
        report = analyse_run(run_dir).as_dict()
    except RunRecordError as exc:
        return {**out, "run_error": str(exc)}
    for key, name in (("wake_latency_us", "wake_p99_us"), ("sync_jitter_us", "sync_jitter_p99_us"),
                      ("compute_us", "compute_p99_us")):
        out[name] = (report.get(key) or {}).get("p99")
    out["wake_max_us"] = (report.get("wake_latency_us") or {}).get("max")
    return out


def _cyclictest_figures(path: Path, cmd: list[str]) -> dict:
    try:
        buckets, overflows, own = read_histogram(path)
    except (OSError, ValueError) as exc:
        text = path.read_text(errors="replace").strip().splitlines() if path.exists() else []
        return {"command": " ".join(cmd), "error": f"{exc}{': ' + text[-1] if text else ''}"}
    return {"command": " ".join(cmd), **percentiles(buckets, overflows),
            "max_us": own.get("Max Latencies")}


def _ratio(value, reference) -> float | None:
    if not isinstance(value, (int, float)) or not isinstance(reference, (int, float)) or reference <= 0:
        return None
    return round(value / reference, 2)


def _commit() -> str | None:
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if head.returncode != 0:
        return None
    return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def load_test(plan: Plan) -> dict:
    """Measure and return every figure (JSON-ready); stops all it started on every way out."""
    result: dict = {"rate_hz": plan.rate_hz, "duration_s": plan.duration_s, "hogs": plan.hogs,
                    "loadavg_1min_at_start": round(os.getloadavg()[0], 2), "commit": _commit(),
                    "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
                    "out": str(plan.out), "run_dir": str(plan.out / "run")}
    started = Started()
    try:
        result.update(measure(plan, started))
    finally:
        _stop_all(started)
        left = leftovers(started, plan.out / "run")
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        result["left_running"] = left
    result.update(_run_figures(plan.out / "run"))
    ct = _cyclictest_figures(plan.out / "cyclictest.txt", _cyclictest_cmd(plan))
    result["cyclictest"] = ct
    result["wake_ratio"] = _ratio(result.get("wake_p99_us"), ct.get("p99_us"))
    result["sync_jitter_ratio"] = _ratio(result.get("sync_jitter_p99_us"), ct.get("p99_us"))
    return result


# --------------------------------------------------------------------------- output
def _fmt(value, digits: int = 1) -> str:
    if value is None:
        return "n/a"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def _ended(r: dict) -> str:
    if r.get("run_error") and r.get("outcome") is None:
        return f"no result ({r['run_error']})"
    fault = r.get("first_fault")
    kind = fault.get("kind") if isinstance(fault, dict) else fault
    category = r.get("stop_category")
    detail = f": {kind}" if kind and kind != category else ""
    return f"{r.get('outcome')} ({category}{detail})"


def format_table(r: dict) -> str:
    ct = r["cyclictest"]
    lines = [
        f"load test: {r['rate_hz']:g} Hz, {r['duration_s']:g} s, {r['hogs']} hog(s); load average "
        f"{r['loadavg_1min_at_start']} at the start; commit {r['commit']}; {r['date_utc']} UTC",
        f"run {r['run_dir']}: {_ended(r)}; {r.get('cycles')} cycles, {r.get('overruns')} overruns, "
        f"{r.get('skipped_deadlines')} skipped deadlines; stop: {r.get('stop_reason')}",
        f"{'':26}{'p99 us':>10}{'/ cyclictest':>14}",
        f"{'wake latency':26}{_fmt(r.get('wake_p99_us')):>10}{_fmt(r['wake_ratio'], 2):>14}",
        f"{'SYNC jitter (can.log)':26}{_fmt(r.get('sync_jitter_p99_us')):>10}"
        f"{_fmt(r['sync_jitter_ratio'], 2):>14}",
        f"{'compute (wake -> SYNC)':26}{_fmt(r.get('compute_p99_us')):>10}",
        f"{'cyclictest':26}{_fmt(ct.get('p99_us')):>10}   ({ct['command']}"
        f"{'; ' + ct['error'] if 'error' in ct else ''})",
        f"real-time ({r.get('realtime_mode')}): applied {r.get('realtime_applied')}"
        + (f"; not permitted {r['realtime_not_permitted']}" if r.get("realtime_not_permitted") else ""),
        f"CPU time stolen by the hypervisor during the measurement: {_fmt(r.get('steal_ms'))} ms "
        "(all CPUs)",
        f"left running after the clean-up: {r['left_running'] or 'nothing'}",
    ]
    return "\n".join(lines)


def format_markdown_row(r: dict) -> str:
    ct = r["cyclictest"]
    cells = [f"{r['rate_hz']:g} Hz", str(r["hogs"]), f"{r['duration_s']:g}",
             f"{r['loadavg_1min_at_start']:.2f}", _ended(r), _fmt(r.get("overruns")),
             _fmt(r.get("steal_ms")),
             _fmt(r.get("wake_p99_us")), _fmt(r.get("sync_jitter_p99_us")), _fmt(ct.get("p99_us")),
             f"**{_fmt(r['wake_ratio'], 2)}**", f"**{_fmt(r['sync_jitter_ratio'], 2)}**",
             f"`{r['commit']}`", r["date_utc"]]
    return "| " + " | ".join(cells) + " |"


# --------------------------------------------------------------------------- command line
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="load_test.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate-hz", type=float, default=100.0, help="setpoint rate (default 100)")
    ap.add_argument("--duration", type=float, default=60.0, help="run length in s (default 60)")
    ap.add_argument("--hogs", type=int, default=2, help="CPU hogs, `yes > /dev/null` (default 2)")
    ap.add_argument("--config", type=Path, help="robot.yaml for the run (default: the shipped one)")
    ap.add_argument("--out", type=Path, help="a new directory for the run and cyclictest's "
                    "output (default: a new one under the system's temporary directory)")
    form = ap.add_mutually_exclusive_group()
    form.add_argument("--json", action="store_true", help="print one JSON object")
    form.add_argument("--markdown", action="store_true", help="print one row of the markdown table")
    form.add_argument("--markdown-header", action="store_true",
                      help="print the markdown table's header and exit")
    return ap


def make_plan(args: argparse.Namespace) -> Plan:
    if not (math.isfinite(args.rate_hz) and 1 <= args.rate_hz <= 10_000):
        raise UsageError(f"--rate-hz: found {args.rate_hz:g}, expected a rate in 1..10000 Hz")
    if not (math.isfinite(args.duration) and 1 <= args.duration <= 3600):
        raise UsageError(f"--duration: found {args.duration:g}, expected 1..3600 s")
    if not 0 <= args.hogs <= 64:
        raise UsageError(f"--hogs: found {args.hogs}, expected 0..64 CPU hogs")
    for program, hint in (("cyclictest", "install rt-tests (Debian/Ubuntu: sudo apt-get install "
                                         "rt-tests; Fedora: sudo dnf install realtime-tests)"),
                          ("yes", "install coreutils")):
        if shutil.which(program) is None:
            raise UsageError(f"{program} not found on PATH: {hint}")
    from athena_hil.config import ConfigError, load_config

    try:
        cfg = load_config(args.config).with_rate(args.rate_hz)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if args.out is not None and args.out.exists():
        raise UsageError(f"--out: {args.out} exists; expected a new directory")
    try:
        out = args.out or Path(tempfile.mkdtemp(prefix="athena-load-"))
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out: cannot create {args.out or 'a temporary directory'}: "
                         f"{exc.strerror or exc}") from None
    rt = cfg.loop.realtime
    permitted = rt.enabled and _fifo_permitted(rt.fifo_priority)
    return Plan(args.rate_hz, args.duration, args.hogs, args.config, out,
                rt.fifo_priority if permitted else 0, permitted and rt.lock_memory)


_signalled: list[int] = []


def _on_signal(signum, _frame):
    # The first signal unwinds to the clean-up; a second one must not cut the clean-up short.
    _signalled.append(signum)
    if len(_signalled) == 1:
        raise Interrupted(signum)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.markdown_header:
        print(MARKDOWN_HEADER)
        return EXIT_MEASURED
    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        plan = make_plan(args)
        result = load_test(plan)
    except UsageError as exc:
        print(f"load_test.py: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Interrupted as exc:
        print(f"load_test.py: interrupted by {exc}; the hogs, the run and cyclictest are stopped",
              file=sys.stderr)
        return 128 + exc.signum
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    if args.json:
        print(json.dumps(result, indent=2))
    elif args.markdown:
        print(format_markdown_row(result))
    else:
        print(format_table(result))
    complete = "run_error" not in result and "error" not in result["cyclictest"]
    return EXIT_MEASURED if complete else EXIT_NO_FIGURES


if __name__ == "__main__":
    sys.exit(main())
