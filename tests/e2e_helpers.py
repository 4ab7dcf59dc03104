"""Helpers for end-to-end runs: write scenario files, run `athena-hil run`, read the files back."""

from __future__ import annotations

import csv
import json
from pathlib import Path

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
