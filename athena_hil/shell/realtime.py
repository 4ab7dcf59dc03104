"""Real-time settings of a run: SCHED_FIFO for every thread and process the cycle depends on,
the loop thread's CPU affinity, locked memory and a frozen garbage collector.

:func:`apply_realtime` is called on the loop's thread once the system has started (the
drives, the in-process simulator's receive thread, the recorder's writer process) and
before the first cycle.  What it puts under SCHED_FIFO, each at its
``loop.realtime`` priority (docs/performance.md, section 6, says why each is where it is):

- the calling thread, which runs the loop (``fifo_priority``);
- the in-process drive simulator's receive thread of a real-time ``--sim`` run, found by its
  name among :func:`threading.enumerate` (``simulator_priority``);
- python-can's receive (Notifier) threads, found the same way (``bus_receive_priority``);
- the recorder's writer process, by its pid, and the can.log writer thread, by its name
  (``recorder_priority``, the lowest): the thread shares the loop's GIL, and under normal
  scheduling a CPU hog could keep it off a CPU while it holds the GIL, and the loop with it.

Every setting is tried on its own and a failure never stops the run.  ``loop.realtime.enabled``
decides what a failure is: ``auto`` gathers the settings this user may not make into one
note line, ``true`` reports each failure as a problem (a stderr line each, and
``realtime_problems`` in summary.json), ``false`` tries nothing.  Each policy is set with
SCHED_RESET_ON_FORK, so a process started from a real-time thread starts with normal
scheduling.  :meth:`RealtimeSession.restore` gives the calling thread and process back what
they had (scheduling, affinity, memory locking, the collector): an in-process caller (a test,
a tool) goes on as before the run.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
import resource
import threading
from dataclasses import dataclass
from typing import NamedTuple, Sequence

from athena_hil.config import RealtimeConfig, RealtimeMode
from athena_hil.drivers.buslog import WRITER_THREAD_NAME as BUS_LOG_THREAD_NAME

_MCL_CURRENT, _MCL_FUTURE = 1, 2

# The threads of this process that the cycle depends on, by the names their creators give them.
SIMULATOR_THREAD_NAME = "drive-simulator"        # drivers/simulator.py, DriveSimulator.start
BUS_RECEIVE_THREAD_PREFIX = "Notifier for bus"   # python-can's can.Notifier reader threads

FIFO_PERMISSION = "SCHED_FIFO needs root, CAP_SYS_NICE or an rtprio limit in limits.conf"
MLOCK_PERMISSION = "mlockall needs CAP_IPC_LOCK or a memlock limit"
MEMORY_LOCKING = "memory locking"
SIMULATOR_ROLE = "drive simulator thread"


class Target(NamedTuple):
    """One thread or process to put under SCHED_FIFO."""
    role: str           # "loop thread", "drive simulator thread", "recorder writer"
    id_text: str        # "tid 1234", "pid 1240"
    tid: int            # the id for sched_setscheduler; 0 is the calling thread
    priority: int

    @property
    def label(self) -> str:
        return f"{self.role} ({self.id_text})"


class Failure(NamedTuple):
    """A setting that could not be made."""
    setting: str        # what was tried: "recorder writer (pid 1240): SCHED_FIFO 40"
    what: str           # the same in a few words: "recorder writer", "memory locking"
    reason: str         # why, in words
    not_permitted: bool  # lacking permission (root, a capability or a limit), not a fault


@dataclass(frozen=True, slots=True)
class RealtimeReport:
    """What :func:`apply_realtime` made and what it could not make."""
    mode: RealtimeMode
    applied: tuple[str, ...] = ()
    problems: tuple[str, ...] = ()          # one stderr line each; summary.json realtime_problems
    not_permitted: tuple[str, ...] = ()     # auto: settings this user may not make (one note line)
    not_permitted_what: tuple[str, ...] = ()    # the same in a few words, for the note line
    not_tried: str | None = None            # why nothing was tried (mode false, a stepped clock)

    def summary_fields(self) -> dict:
        """The ``realtime_*`` keys of summary.json."""
        return {"realtime_mode": self.mode.value, "realtime_applied": list(self.applied),
                "realtime_problems": list(self.problems),
                "realtime_not_permitted": list(self.not_permitted),
                "realtime_not_tried": self.not_tried}

    def stderr_lines(self) -> list[str]:
        """One ``warning:`` line per problem; in auto mode one ``note:`` line for everything
        this user may not make."""
        lines = [f"warning: real-time: {p}" for p in self.problems]
        if self.not_permitted:
            fifo = [w for w in self.not_permitted_what if w != MEMORY_LOCKING]
            parts = []
            if fifo:
                parts.append(f"the {_joined(fifo)} {'run' if len(fifo) > 1 else 'runs'} with "
                             f"normal scheduling ({FIFO_PERMISSION})")
            if MEMORY_LOCKING in self.not_permitted_what:
                parts.append(f"memory is not locked ({MLOCK_PERMISSION})")
            lines.append(f"note: real-time: not permitted for this user: {'; '.join(parts)}")
        return lines


def _joined(words: Sequence[str]) -> str:
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} and {words[-1]}"


class _Made(NamedTuple):
    """The settings of one kind that were made and those that failed."""
    applied: list[str]
    failures: list[Failure]


class _Saved(NamedTuple):
    """The calling thread's scheduling before :func:`apply_realtime`."""
    policy: int
    priority: int
    affinity: frozenset[int]


class RealtimeSession:
    """The settings made for one run; :meth:`restore` undoes those of the calling thread
    and process (the other threads and the writer process end with the run)."""

    def __init__(self, report: RealtimeReport, saved: _Saved | None = None,
                 memory_locked: bool = False, gc_frozen: bool = False):
        self.report = report
        self._saved = saved
        self._memory_locked = memory_locked
        self._gc_frozen = gc_frozen

    def restore(self) -> None:
        """Give the calling thread its scheduling and affinity back, unlock memory, and
        turn the collector on again; safe to call more than once."""
        saved, self._saved = self._saved, None
        if saved is not None:
            try:
                os.sched_setscheduler(0, saved.policy, os.sched_param(saved.priority))
            except OSError:
                pass    # lowering one's own policy is always permitted; nothing to report
            try:
                os.sched_setaffinity(0, saved.affinity)
            except OSError:
                pass
        if self._memory_locked:
            self._memory_locked = False
            libc = _libc()
            if libc is not None:
                libc.munlockall()
        if self._gc_frozen:
            self._gc_frozen = False
            gc.enable()
            gc.unfreeze()


def apply_realtime(rt: RealtimeConfig, *, recorder_pid: int | None = None,
                   stepped: bool = False) -> RealtimeSession:
    """Make the settings of ``rt`` for a run whose loop runs on the calling thread.

    ``recorder_pid``: the recorder's writer process.  ``stepped``: the run has no wall
    clock (``--fast``), so nothing is tried: a loop that never sleeps must not take a
    CPU away at real-time priority.  Never raises for a setting that fails: the returned
    session's report says what was made and what was not."""
    if not rt.enabled:
        return RealtimeSession(RealtimeReport(rt.mode, not_tried="loop.realtime.enabled is false"))
    if stepped:
        return RealtimeSession(RealtimeReport(rt.mode, not_tried="stepped clock (--fast)"))
    saved = _Saved(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
                   frozenset(os.sched_getaffinity(0)))
    applied: list[str] = []
    failures: list[Failure] = []
    scheduled: list[Target] = []
    for target in cycle_targets(rt, recorder_pid):
        failure = _set_fifo(target)
        if failure is None:
            applied.append(f"{target.label}: SCHED_FIFO {target.priority}")
            scheduled.append(target)
        else:
            failures.append(failure)
    pinned = _pin(rt, scheduled)
    applied += pinned.applied
    failures += pinned.failures
    memory_locked = False
    if rt.lock_memory:
        failure = _lock_memory()
        memory_locked = failure is None
        if memory_locked:
            applied.append("memory locked (mlockall)")
        else:
            failures.append(failure)
    if rt.freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        applied.append("garbage collector frozen and disabled for the run")
    report = _report(rt.mode, applied, failures)
    return RealtimeSession(report, saved, memory_locked, rt.freeze_gc)


def _pin(rt: RealtimeConfig, scheduled: Sequence[Target]) -> _Made:
    """CPU affinity: the loop's thread on ``cpu_affinity``; with the in-process simulator
    (``simulator_on_loop_cpu``, both threads under SCHED_FIFO) the loop and the simulator's
    thread on one CPU: the one the loop's thread runs on once it is under SCHED_FIFO (where
    the kernel's real-time balancer put it, so that runs started side by side spread out),
    if ``cpu_affinity`` allows it, else the lowest of ``cpu_affinity``.  The two threads
    share the GIL, so a second CPU gives them no parallelism, only a second CPU's stalls: on
    one CPU a stall holds up both (the loop then overruns once) instead of the simulator
    alone (its feedback then goes stale while the loop goes on).  Without SCHED_FIFO they
    are left where the kernel's balancer puts them."""
    loop = Target("loop thread", f"tid {threading.get_native_id()}", 0, rt.fifo_priority)
    fifo_loop = any(t.tid == 0 for t in scheduled)
    shared = [t for t in scheduled if t.role == SIMULATOR_ROLE]
    if rt.simulator_on_loop_cpu and fifo_loop and shared:
        allowed = set(rt.cpu_affinity or os.sched_getaffinity(0))
        cpu = _current_cpu()
        cpu = cpu if cpu in allowed else min(allowed)
        pins = [(t, {cpu}) for t in (loop, *shared)]
    elif rt.cpu_affinity:
        pins = [(loop, set(rt.cpu_affinity))]
    else:
        return _Made([], [])
    applied: list[str] = []
    failures: list[Failure] = []
    for target, cpus in pins:
        setting = f"{target.label}: CPU affinity {sorted(cpus)}"
        try:
            os.sched_setaffinity(target.tid, cpus)
            applied.append(setting)
        except (OSError, ValueError) as exc:
            failures.append(Failure(setting, "CPU affinity", _reason(exc), False))
    return _Made(applied, failures)


def cycle_targets(rt: RealtimeConfig, recorder_pid: int | None = None,
                  threads: Sequence[threading.Thread] | None = None) -> list[Target]:
    """The calling thread (the loop), the simulator's and python-can's receive threads and
    the can.log writer among ``threads`` (default: every thread of the process), and the
    recorder writer."""
    targets = [Target("loop thread", f"tid {threading.get_native_id()}", 0, rt.fifo_priority)]
    current = threading.current_thread()
    for thread in threading.enumerate() if threads is None else threads:
        if thread is current or thread.native_id is None or not thread.is_alive():
            continue
        if thread.name == SIMULATOR_THREAD_NAME:
            role, priority = SIMULATOR_ROLE, rt.simulator_priority
        elif thread.name.startswith(BUS_RECEIVE_THREAD_PREFIX):
            role, priority = "bus receive thread", rt.bus_receive_priority
        elif thread.name == BUS_LOG_THREAD_NAME:
            role, priority = "can.log writer thread", rt.recorder_priority
        else:
            continue
        targets.append(Target(role, f"tid {thread.native_id}", thread.native_id, priority))
    if recorder_pid is not None:
        targets.append(Target("recorder writer", f"pid {recorder_pid}", recorder_pid,
                              rt.recorder_priority))
    return targets


def _set_fifo(target: Target) -> Failure | None:
    setting = f"{target.label}: SCHED_FIFO {target.priority}"
    try:
        os.sched_setscheduler(target.tid, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                              os.sched_param(target.priority))
    except PermissionError:
        return Failure(setting, target.role, FIFO_PERMISSION, True)
    except (OSError, AttributeError) as exc:
        return Failure(setting, target.role, _reason(exc), False)
    return None


def _current_cpu() -> int | None:
    """The CPU the calling thread runs on (sched_getcpu), or None if it cannot be told."""
    libc = _libc()
    cpu = libc.sched_getcpu() if libc is not None else -1
    return cpu if cpu >= 0 else None


def _libc():
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else None


def _lock_memory() -> Failure | None:
    setting = "memory locked (mlockall)"
    libc = _libc()
    if libc is None:
        return Failure(setting, MEMORY_LOCKING, "no C library found to call mlockall", False)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
        return None
    err = ctypes.get_errno()
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    # Without CAP_IPC_LOCK, mlockall fails with EPERM (a zero limit) or ENOMEM (over the limit).
    if err == errno.EPERM or (err == errno.ENOMEM and soft != resource.RLIM_INFINITY):
        limit = "" if soft == resource.RLIM_INFINITY else f" (memlock limit {soft // 1024} kB)"
        return Failure(setting, MEMORY_LOCKING, MLOCK_PERMISSION + limit, True)
    return Failure(setting, MEMORY_LOCKING,
                   f"mlockall failed: {os.strerror(err) if err else 'unknown error'}", False)


def _reason(exc: BaseException) -> str:
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)


def _report(mode: RealtimeMode, applied: list[str], failures: list[Failure]) -> RealtimeReport:
    """``true``: every failure is a problem; ``auto``: a lacking permission is only noted."""
    quiet = mode is RealtimeMode.AUTO
    problems = tuple(f"{f.setting}: not made: {f.reason}" for f in failures
                     if not (quiet and f.not_permitted))
    noted = [f for f in failures if quiet and f.not_permitted]
    return RealtimeReport(mode, tuple(applied), problems, tuple(f.setting for f in noted),
                          tuple(dict.fromkeys(f.what for f in noted)))
