"""The installed package, not the checkout: a wheel built from the repository, installed into an
empty folder, runs from anywhere with its shipped robot files and puts no generic name on the path."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The wheel of the checkout installed (without its dependencies, which this venv has)
    into a folder of its own; returns that folder."""
    base = tmp_path_factory.mktemp("wheel")
    wheel_dir = base / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "-w", str(wheel_dir), str(REPO)], check=True, capture_output=True, text=True)
    (wheel,) = wheel_dir.glob("athena_hil-*.whl")
    target = base / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
                    str(wheel)], check=True, capture_output=True, text=True)
    return target


def _run(installed: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(installed)}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


def test_the_wheel_holds_every_module_and_the_shipped_files_under_the_package(installed):
    wheels = list((installed.parent / "dist").glob("*.whl"))
    names = zipfile.ZipFile(wheels[0]).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"athena_hil"}                       # no top-level drivers/ or config/
    sources = {p.relative_to(REPO).as_posix() for p in (REPO / "athena_hil").rglob("*.py")}
    for src in sources:
        assert src in names, f"{src} is not in the wheel (pyproject.toml's package list)"
    for src in (REPO / "drivers").glob("*.py"):
        assert f"athena_hil/drivers/{src.name}" in names
    for data in ("athena_hil/defaults/robot.yaml", "athena_hil/defaults/profiles/low-latency.yaml",
                 "athena_hil/defaults/scenarios/paper-table1.yaml",
                 "athena_hil/defaults/scenarios/input-steps.yaml",
                 "athena_hil/drivers/eds/athena_axis.eds", "athena_hil/drivers/udev/99-3dconnexion.rules"):
        assert data in names


def test_the_installed_package_runs_from_an_empty_folder(installed, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    where = _run(installed, empty, "-c", "import athena_hil, athena_hil.config as c; "
                                         "print(athena_hil.__file__); print(c.DEFAULT_CONFIG_PATH)")
    assert where.returncode == 0, where.stderr
    module_file, config_path = where.stdout.split()
    assert Path(module_file).is_relative_to(installed)
    assert Path(config_path).is_relative_to(installed) and Path(config_path).is_file()
    check = _run(installed, empty, "-m", "athena_hil", "check-config")
    assert check.returncode == 0, check.stderr
    for scenario in ("paper-table1", "input-steps"):
        out = empty / f"run-{scenario}"
        run = _run(installed, empty, "-m", "athena_hil", "run", "--sim", "--fast", "--scenario", scenario,
                   "--duration", "0.5", "--out", str(out))
        assert run.returncode == 0, run.stderr
        assert (out / "summary.json").is_file()


def test_no_generic_top_level_module_is_installed(installed, tmp_path):
    probe = _run(installed, tmp_path, "-c", "import drivers")
    assert probe.returncode != 0 and "No module named 'drivers'" in probe.stderr
