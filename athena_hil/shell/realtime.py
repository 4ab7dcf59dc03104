"""Optional real-time settings for the control PC (SCHED_FIFO, affinity, mlockall, GC).

Each setting is tried on its own; a lacking permission or facility gives a
clear message instead of an exception, so a laptop run still works and says
what it could not do.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os

from athena_hil.config import RealtimeConfig

_MCL_CURRENT, _MCL_FUTURE = 1, 2


def apply_realtime(rt: RealtimeConfig) -> tuple[list[str], list[str]]:
    """Apply the enabled settings; return (applied, problems) as human-readable lines."""
    applied: list[str] = []
    problems: list[str] = []
    if not rt.enabled:
        return applied, problems
    if rt.cpu_affinity:
        try:
            os.sched_setaffinity(0, set(rt.cpu_affinity))
            applied.append(f"CPU affinity {sorted(rt.cpu_affinity)}")
        except (OSError, ValueError) as exc:
            problems.append(f"cannot pin to CPUs {list(rt.cpu_affinity)}: {exc}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.fifo_priority))
        applied.append(f"SCHED_FIFO priority {rt.fifo_priority}")
    except PermissionError:
        problems.append("SCHED_FIFO needs root or CAP_SYS_NICE (or an rtprio limit in "
                        "/etc/security/limits.conf); running with normal scheduling")
    except (OSError, AttributeError) as exc:
        problems.append(f"SCHED_FIFO unavailable: {exc}")
    if rt.lock_memory:
        libc_name = ctypes.util.find_library("c")
        libc = ctypes.CDLL(libc_name, use_errno=True) if libc_name else None
        if libc is not None and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            applied.append("memory locked (mlockall)")
        else:
            err = ctypes.get_errno() if libc is not None else 0
            problems.append(f"mlockall failed ({os.strerror(err) if err else 'no libc'}); needs "
                            "CAP_IPC_LOCK or a memlock limit; page faults may add latency")
    if rt.freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        applied.append("garbage collector frozen and disabled for the run")
    return applied, problems


def restore_gc(rt: RealtimeConfig) -> None:
    """Undo the GC part of :func:`apply_realtime` after the loop."""
    if rt.enabled and rt.freeze_gc:
        gc.enable()
        gc.unfreeze()
