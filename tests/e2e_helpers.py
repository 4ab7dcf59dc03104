"""Helpers for end-to-end runs: write scenario files, run `athena-hil run`, read the files back."""

from __future__ import annotations

import csv
import json
import subprocess
import time
from pathlib import Path
from typing import Callable

import yaml

from athena_hil import config as C
from athena_hil.cli.main import main


def write_scenario(path: Path, events, duration_s: float, initial_tip_mm=None,
                   name: str = "test") -> Path:
    """A scenario file; ``events`` is a list of (time_s, [x, y, z(, twist)])."""
    data = {"name": name, "description": "written by a test", "duration_s": duration_s,
            "events": [{"time_s": t, "deflection": list(d)} for t, d in events]}
    if initial_tip_mm is not None:
        data["initial_tip_mm"] = list(initial_tip_mm)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def write_config(path: Path, edit) -> Path:
    """A copy of the shipped robot.yaml changed by ``edit(data)``."""
    data = yaml.safe_load(C.DEFAULT_CONFIG_PATH.read_text())
    edit(data)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run_sim(out: Path, *args: str) -> int:
    """`athena-hil run --sim --fast --out OUT ARGS...` in-process; returns the exit code."""
    return main(["run", "--sim", "--fast", "--out", str(out), *args])


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def column(table, name: str) -> list[float]:
    return [float(r[name]) for r in table]


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


# Overruns in a row that a real-time test run tolerates: on a busy machine the loop may
# stall for many periods, and a test about something else must not end in an overrun stop.
TOLERATED_OVERRUNS = 1_000_000


def tolerant_config(path: Path) -> Path:
    """The shipped robot.yaml with the overrun stop out of reach (:data:`TOLERATED_OVERRUNS`)."""
    return write_config(path, lambda d: d["watchdog"].update(
        max_consecutive_overruns=TOLERATED_OVERRUNS))


def wait_for_row(proc: subprocess.Popen, path: Path, predicate: Callable[[dict], bool],
                 timeout_s: float) -> dict:
    """Poll the CSV file a running child writes until a whole row satisfies ``predicate``;
    returns that row.  Fails if the child ends first or ``timeout_s`` passes."""
    from athena_hil.shell.recorder import RecorderError, read_csv_rows

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the child ended (exit {proc.returncode}) before {path.name} "
                                 "had the row waited for")
        try:
            table = read_csv_rows(path, ["tick"])[1]
        except RecorderError:       # not there yet, or its header still being written
            table = []
        found = next((r for r in table if predicate(r)), None)
        if found is not None:
            return found
        time.sleep(0.05)
    raise AssertionError(f"{path.name} had no such row within {timeout_s:g} s")
