"""`athena-hil plot`: a real stepped run drawn to PNG and to a self-contained HTML page; what
a stepped run cannot measure is left out with a note; bad input is one line, exit 2."""

from __future__ import annotations

import base64
import json
import re
import shutil
import sys
from pathlib import Path

import pytest

from athena_hil import config as C
from athena_hil.analysis import plot as plot_mod
from athena_hil.cli.main import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def emcy_run(tmp_path_factory) -> Path:
    """A stepped run with an EMCY at 1 s: a stop, two events, details with commas."""
    out = tmp_path_factory.mktemp("plot") / "run"
    main(["run", "--sim", "--fast", "--duration", "3", "--fault", "emcy@1:1", "--out", str(out)])
    assert (out / "trajectory.csv").is_file()
    return out


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_MAGIC
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_plot_writes_a_png_of_a_real_run(emcy_run, tmp_path, capsys):
    out = tmp_path / "run.png"
    assert main(["plot", str(emcy_run), "--out", str(out)]) == 0
    width, height = _png_size(out.read_bytes())
    assert width > 1000 and height > 1500 and out.stat().st_size > 50_000
    printed = capsys.readouterr().out
    assert f"{out}: plot of" in printed and "not measured (stepped clock)" in printed


def test_plot_html_is_one_self_contained_page(emcy_run, tmp_path):
    out = tmp_path / "run.html"
    assert main(["plot", str(emcy_run), "--out", str(out)]) == 0
    page = out.read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    sources = re.findall(r'(?:src|href)="([^"]*)"', page)
    assert len(sources) == 1 and sources[0].startswith("data:image/png;base64,")   # nothing external
    _png_size(base64.b64decode(sources[0].split(",", 1)[1]))
    assert "drive_emcy" in page and "EMCY 0x2310 (Current), error register 0x" in page


def test_the_default_output_is_plot_png_in_the_run(emcy_run, tmp_path):
    run = tmp_path / "copy"
    shutil.copytree(emcy_run, run)
    assert main(["plot", str(run)]) == 0
    _png_size((run / "plot.png").read_bytes())


def test_the_figure_draws_every_panel_and_marks_the_events(emcy_run):
    run = plot_mod.load_run(emcy_run)
    assert run.timing_us is None and plot_mod.TIMING_NOT_MEASURED in run.notes
    assert [e.kind for e in run.events] == ["drive_emcy", "drive_fault"]
    fig = plot_mod.draw(run)
    titles = [ax.get_title() for ax in fig.axes]
    for wanted in ("tip x-y", "tip x-z", "tip y-z", "q1_mm against its limits", "q3_rad against",
                   "tip velocity", "tip acceleration", "det(A) normalised", "joint speed",
                   "joint acceleration", "watchdog state and events (2)"):
        assert any(t.startswith(wanted) for t in titles), wanted
    assert not any("timing" in t for t in titles)            # stepped: no wall-clock panel
    states = next(ax for ax in fig.axes if ax.get_title().startswith("watchdog state"))
    assert {t.get_text() for t in states.texts} == {"drive_emcy", "drive_fault"}
    assert {t.get_text() for t in states.get_yticklabels()} >= {"RUNNING", "QUICK_STOP"}
    xy = next(ax for ax in fig.axes if ax.get_title().startswith("tip x-y"))
    labels = [t.get_text() for t in xy.get_legend().get_texts()]
    assert "workspace limit" in labels and any(lb.startswith("slowdown zone") for lb in labels)


def test_a_real_time_run_gets_its_timing_panel(emcy_run, tmp_path):
    run_dir = tmp_path / "rt"
    shutil.copytree(emcy_run, run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    (run_dir / "summary.json").write_text(json.dumps({**summary, "mode": "sim real-time"}))
    run = plot_mod.load_run(run_dir)
    assert run.timing_us is not None and len(run.timing_us["compute_us"]) == summary["cycles"]
    titles = [ax.get_title() for ax in plot_mod.draw(run).axes]
    assert "per-cycle timing (wall clock)" in titles


def test_workspace_margin_is_the_distance_to_the_nearest_configured_limit():
    cfg = C.load_config()
    l_x0 = (200.0 ** 2 + 150.0 ** 2 + 100.0 ** 2) ** 0.5
    assert plot_mod.workspace_margin_mm(cfg, 200.0, 150.0, -100.0) == pytest.approx(280.0 - l_x0)
    assert plot_mod.workspace_margin_mm(cfg, 200.0, 150.0, -85.0) == pytest.approx(5.0)   # box z_max
    assert plot_mod.workspace_margin_mm(cfg, 216.0, 150.0, -100.0) < 0
    clearance, zone = plot_mod.slowdown_zone_mm(cfg)
    assert (clearance, zone) == (0.5, 0.5 + 10.0 * 0.5)


def test_a_run_whose_config_is_gone_is_drawn_without_limits(emcy_run, tmp_path, capsys):
    run_dir = tmp_path / "moved"
    shutil.copytree(emcy_run, run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    (run_dir / "summary.json").write_text(json.dumps({**summary, "config": str(tmp_path / "gone.yaml")}))
    assert main(["plot", str(run_dir), "--out", str(tmp_path / "p.png")]) == 0
    assert "note: limits not drawn" in capsys.readouterr().out
    assert main(["plot", str(run_dir), "--config", str(C.DEFAULT_CONFIG_PATH),
                 "--out", str(tmp_path / "q.png")]) == 0
    assert "limits not drawn" not in capsys.readouterr().out


@pytest.mark.parametrize("case", ["not a run", "bad suffix", "bad config", "no trajectory"])
def test_bad_input_is_one_line_with_exit_2(emcy_run, tmp_path, capsys, case):
    run_dir = tmp_path / "r"
    shutil.copytree(emcy_run, run_dir)
    argv, message = {
        "not a run": ([str(tmp_path / "nowhere")], "not a run directory"),
        "bad suffix": ([str(run_dir), "--out", str(tmp_path / "p.svg")],
                       "expected a file name ending in .png or .html"),
        "bad config": ([str(run_dir), "--config", str(tmp_path / "no.yaml")], "file not found"),
        "no trajectory": ([str(run_dir)], "trajectory.csv: file not found"),
    }[case]
    if case == "no trajectory":
        (run_dir / "trajectory.csv").unlink()
    assert main(["plot", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("athena-hil plot: error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_without_matplotlib_the_plot_says_how_to_install(emcy_run, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    assert main(["plot", str(emcy_run), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "athena-hil[plot]" in err and not (tmp_path / "x.png").exists()
