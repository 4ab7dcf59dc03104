"""`athena-hil run` answers every input: bad arguments in one line (exit 2, no run
directory), refused starts (exit 5, no directory or one marked refused), long --fast runs
only when asked, run directories never shared, exit statuses kept through a closed pipe;
`sim-drives` refuses what it cannot run."""

from __future__ import annotations

import argparse
import datetime
import os
import subprocess
import sys
from pathlib import Path

import pytest

from athena_hil import config as C
from athena_hil.cli.main import main
from athena_hil.shell import run as run_mod
from athena_hil.shell.outcome import EXIT_FAULT_STOP, EXIT_REFUSED, EXIT_USAGE_ERROR
from tests.e2e_helpers import summary

CFG = C.load_config()


def _error_line(err: str) -> str:
    """The one error line of a refusal (warnings may come before it); no traceback."""
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if " error: " in line]
    assert len(errors) == 1, err
    return errors[0]


def _run_dirs(folder: Path) -> list[Path]:
    return sorted((folder / "runs").glob("*")) if (folder / "runs").exists() else []


# --------------------------------------------------------------------------- bad arguments
@pytest.mark.parametrize("tip,expected", [
    (("nan", "150", "-100"), "expected three finite numbers"),
    (("200", "inf", "-100"), "expected three finite numbers"),
    (("200", "150", "-300"), "is unreachable"),
])
def test_a_start_tip_that_cannot_be_is_one_line_and_leaves_no_run_directory(
        tmp_path, monkeypatch, capsys, tip, expected):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--sim", "--fast", "--sim-initial-tip", *tip]) == EXIT_USAGE_ERROR
    line = _error_line(capsys.readouterr().err)
    assert "--sim-initial-tip" in line and expected in line
    assert _run_dirs(tmp_path) == []


@pytest.mark.parametrize("spec,expected", [
    ("emcy@1.0:9", "node 9"),
    ("bogus@1.0", "unknown kind 'bogus'"),
    ("emcy@-1:2", "-1"),
    ("overrun@x", "overrun@TIME[=COUNT]"),
    ("hid_silent@1.0:2", "a space mouse has no node"),
])
def test_a_bad_fault_spec_is_one_line_exit_2_and_leaves_no_run_directory(
        tmp_path, monkeypatch, capsys, spec, expected):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--sim", "--fast", "--fault", spec]) == EXIT_USAGE_ERROR
    line = _error_line(capsys.readouterr().err)
    assert f"--fault {spec!r}" in line and expected in line
    assert _run_dirs(tmp_path) == []


def test_a_fault_after_the_end_of_the_run_is_a_warning(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--sim", "--fast", "--duration", "0.5", "--out", str(out),
                 "--fault", "emcy@2:1", "--fault", "overrun@3=2"]) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("warning: fault ")]
    assert len(warnings) == 2, err
    assert "emcy@2:1" in warnings[0] and "overrun@3=2" in warnings[1]
    assert all("end of the run at 0.5 s" in w for w in warnings)
    assert summary(out)["outcome"] == "completed"


@pytest.mark.parametrize("args", [
    ["--duration", "4000"],                          # past an hour of simulated time
    ["--rate-hz", "1000", "--duration", "1500"],     # 1.5e6 cycles: past 1 GB of records
])
def test_a_long_fast_run_needs_yes_long(tmp_path, monkeypatch, capsys, args):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--sim", "--fast", *args]) == EXIT_USAGE_ERROR
    line = _error_line(capsys.readouterr().err)
    assert "--fast" in line and "--yes-long" in line and "GB" in line
    assert _run_dirs(tmp_path) == []
    # with --yes-long it is planned (nothing is started by the plan)
    parser = argparse.ArgumentParser()
    run_mod.add_run_arguments(parser)
    plan = run_mod.plan_run(parser.parse_args(["--sim", "--fast", "--yes-long", *args]))
    assert plan.duration_ticks * plan.cfg.timing.setpoint_period_s == pytest.approx(float(args[-1]))


def test_the_record_size_estimate_is_the_size_of_a_real_run(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--sim", "--fast", "--out", str(out)]) == 0
    s = summary(out)
    real = sum((out / f).stat().st_size for f in ("trajectory.csv", "timing.csv", "can.log"))
    estimate = run_mod.estimated_record_bytes(CFG, s["cycles"], can_log=True)
    assert 0.5 < estimate / real < 2.0, (estimate, real)


# --------------------------------------------------------------------------- refused starts
def test_a_refused_start_that_wrote_nothing_leaves_no_run_directory(tmp_path, monkeypatch, capsys):
    """Without --sim the space mouse is the input; none can be opened here."""
    monkeypatch.chdir(tmp_path)
    assert main(["run"]) == EXIT_REFUSED
    line = _error_line(capsys.readouterr().err)
    assert "start refused" in line and "space mouse" in line
    assert _run_dirs(tmp_path) == []


def test_a_refused_start_that_wrote_something_is_marked_refused_and_stats_says_so(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--sim", "--fast", "--out", str(out),
                 "--fault", "sdo_refuse@0:3=0x6065"]) == EXIT_REFUSED
    line = _error_line(capsys.readouterr().err)
    assert "start refused" in line and "0x6065" in line and str(out) in line
    s = summary(out)
    assert (s["outcome"], s["stop_category"], s["exit_code"]) == ("refused", "drive", EXIT_REFUSED)
    assert "0x6065" in s["refused"] and s["ended"] is True
    assert sorted(p.name for p in out.iterdir()) == ["can.log", "summary.json"]
    assert main(["stats", str(out)]) == EXIT_USAGE_ERROR
    line = _error_line(capsys.readouterr().err)
    assert "refused" in line and "no cycle" in line and "0x6065" in line


# --------------------------------------------------------------------------- run directories
def test_an_existing_out_is_refused_whatever_it_is(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for out, expected in ((empty, "exists already"), (a_file, "is not a directory")):
        assert main(["run", "--sim", "--fast", "--duration", "0.2", "--out", str(out)]) == EXIT_USAGE_ERROR
        assert expected in _error_line(capsys.readouterr().err)
    assert list(empty.iterdir()) == [] and a_file.read_text() == "x"


def test_default_run_directories_are_unique_and_a_clash_takes_another_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    names = iter(["same", "same", "other"])
    monkeypatch.setattr(run_mod, "default_run_name", lambda now, suffix: next(names))
    first = run_mod.create_run_dir(None)
    (first / "mine").write_text("kept")
    second = run_mod.create_run_dir(None)
    assert (first, second) == (Path("runs/same"), Path("runs/other"))
    assert (first / "mine").read_text() == "kept"


def test_a_default_run_name_sorts_by_time_to_the_microsecond_and_carries_a_suffix():
    name = run_mod.default_run_name(datetime.datetime(2026, 1, 2, 3, 4, 5, 67), "ab12cd")
    assert name == "20260102-030405.000067-ab12cd"


@pytest.mark.slow
def test_eight_concurrent_runs_from_one_folder_get_eight_directories(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = [subprocess.Popen([sys.executable, "-m", "athena_hil", "run", "--sim", "--fast",
                               "--duration", "0.5"], cwd=tmp_path, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(8)]
    results = [p.communicate(timeout=600) for p in procs]
    for p, (_out, err) in zip(procs, results, strict=True):
        assert p.returncode == 0, err.decode()
    dirs = _run_dirs(tmp_path)
    assert len(dirs) == 8
    announced = {line.split("recording to ")[1].split("/ (")[0] for out, _ in results
                 for line in out.decode().splitlines() if line.startswith("run: started")}
    assert announced == {str(d.relative_to(tmp_path)) for d in dirs}
    for d in dirs:
        s = summary(d)
        assert s["ended"] is True and s["outcome"] == "completed"
        assert s["records"]["records_lost"] == 0 and s["can_log"]["frames_lost"] == 0


# --------------------------------------------------------------------------- closed pipes
def _with_closed_output(*args: str, cwd: Path) -> int:
    """The exit status of `python -m athena_hil ARGS` whose stdout and stderr are a pipe
    nobody reads (its read end closed before the command starts)."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run([sys.executable, "-m", "athena_hil", *args], stdout=w, stderr=w,
                              cwd=cwd, timeout=300).returncode
    finally:
        os.close(w)


@pytest.mark.parametrize("args,code", [
    (("fk", "0", "0", "100", "--json"), 3),
    (("ik", "200", "150", "-300", "--json"), 3),
    (("ik", "200", "150", "-100"), 0),
    (("check-config", "--json"), 0),
    (("stats", "no-such-run"), EXIT_USAGE_ERROR),
    (("run", "--sim", "--fast", "--fault", "bogus@1"), EXIT_USAGE_ERROR),
    (("--help",), 0),
])
def test_a_closed_output_pipe_keeps_the_exit_status(tmp_path, args, code):
    assert _with_closed_output(*args, cwd=tmp_path) == code


def test_a_run_whose_output_pipe_is_closed_runs_to_its_end(tmp_path):
    out = tmp_path / "run"
    code = _with_closed_output("run", "--sim", "--fast", "--fault", "emcy@1:2", "--out", str(out),
                               cwd=tmp_path)
    assert code == EXIT_FAULT_STOP
    s = summary(out)
    assert s["ended"] is True and s["first_fault"]["node_id"] == 2


# --------------------------------------------------------------------------- sim-drives
@pytest.mark.parametrize("args,expected", [
    (["--duration-s", "-1"], "--duration-s: found -1, expected a number of seconds > 0"),
    (["--duration-s", "0"], "--duration-s: found 0"),
    (["--initial-q", "0", "0", "0", "9"], "limits.joints.q2_mm"),
    (["--initial-q", "50", "-200", "1.2", "9"], "q4 = 9 rad is outside the joint limit limits.joints.q4_rad"),
    (["--bitrate", "0"], "--bitrate"),
])
def test_sim_drives_refuses_what_it_cannot_run(capsys, args, expected):
    assert main(["sim-drives", "--interface", "virtual", "--channel", "h5a-refused", *args]) \
        == EXIT_USAGE_ERROR
    assert expected in _error_line(capsys.readouterr().err)


def test_sim_drives_runs_from_an_initial_q_inside_the_limits(capsys):
    q = [str((lo + hi) / 2) for lo, hi in CFG.limits.joints.position]
    assert main(["sim-drives", "--interface", "virtual", "--channel", f"h5a-ok-{os.getpid()}",
                 "--initial-q", *q, "--duration-s", "0.2"]) == 0
    assert "SYNCs served" in capsys.readouterr().err
