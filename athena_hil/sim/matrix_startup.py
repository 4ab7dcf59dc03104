"""A run that gets SIGINT or SIGTERM in its start-up window, for the fault matrix.

    python -m athena_hil.sim.matrix_startup SIGNAL POINT -- athena-hil run arguments

runs ``athena-hil run`` in this process and sends this process SIGNAL at POINT of the
start, after the signal handlers are installed and before the loop's first cycle:

- ``configured``: the drives are configured and their position measured, not yet enabled;
- ``enabled``: the enable has completed (every drive in OPERATION ENABLED, the master
  keeping SYNC going), the loop has not run its first cycle.

The signal is delivered by the kernel like one from outside (``os.kill`` of this process),
at a point no timing of an outside signal can hit reliably.  The exit status is that of
``athena-hil run``.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Callable, Sequence

POINTS = ("configured", "enabled")


def _after(fn: Callable, sig: signal.Signals) -> Callable:
    def wrapped(*args, **kwargs):
        result = fn(*args, **kwargs)
        os.kill(os.getpid(), sig)
        return result
    return wrapped


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) < 3 or argv[2] != "--" or argv[1] not in POINTS or argv[0] not in ("SIGINT", "SIGTERM"):
        print(f"usage: python -m athena_hil.sim.matrix_startup SIGINT|SIGTERM {'|'.join(POINTS)} -- "
              "run arguments", file=sys.stderr)
        return 2
    sig, point, run_args = signal.Signals[argv[0]], argv[1], argv[3:]
    from athena_hil.cli.main import main as cli_main
    from athena_hil.shell import run as run_mod

    if point == "configured":
        run_mod.start_run = _after(run_mod.start_run, sig)
    else:
        run_mod.enable_drives = _after(run_mod.enable_drives, sig)
    return cli_main(["run", *run_args])


if __name__ == "__main__":   # pragma: no cover
    sys.exit(main())
