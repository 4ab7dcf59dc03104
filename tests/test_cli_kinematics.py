"""``athena-hil ik`` and ``athena-hil fk`` through the real entry point."""

from __future__ import annotations

import json
import math

import pytest

from athena_hil.cli.main import EXIT_UNREACHABLE, main

Q0_DOC = (48.988, -194.657, 1.02783)   # kinematics.md at X0 = [200, 150, -100] mm


def run_json(capsys, *argv):
    code = main([*argv, "--json"])
    out = capsys.readouterr().out
    # allow_nan is off in the CLI; parse strictly to prove there is no NaN/Infinity in the text
    return code, json.loads(out, parse_constant=lambda c: pytest.fail(f"non-finite {c} in JSON"))


def test_ik_json_at_x0(capsys):
    code, report = run_json(capsys, "ik", "200", "150", "-100")
    assert code == 0
    assert report["reachable"] is True
    assert report["q"] == pytest.approx(Q0_DOC, abs=1e-3)
    assert report["det_A"] == pytest.approx(-2.08e-3, rel=5e-3)
    assert report["det_A_normalised"] == pytest.approx(150.0 * report["det_A"], rel=1e-12)
    assert report["condition_number"] > 1
    assert set(report["margins"]) == {"l_ins_min", "l_ins_max", "E2", "E2_low", "h", "E3"}
    assert all(m > 0 for m in report["margins"].values())
    assert report["failing"] == []


def test_fk_inverts_ik_through_the_cli(capsys):
    for tip in (("200", "150", "-100"), ("205.5", "143.25", "-92"), ("1.9e2", "155", "-1.05e2")):
        code, ik = run_json(capsys, "ik", *tip)
        assert code == 0
        code, fk = run_json(capsys, "fk", *(repr(v) for v in ik["q"]))
        assert code == 0
        assert fk["tip_mm"] == pytest.approx([float(c) for c in tip], abs=1e-9)
        assert fk["q"] == ik["q"]


def test_ik_unreachable_names_the_condition_with_exit_3(capsys):
    code, report = run_json(capsys, "ik", "215", "161", "-108")      # beyond E3 along X0
    assert code == EXIT_UNREACHABLE == 3
    assert report["reachable"] is False and report["q"] is None
    assert report["failing"] == ["E3"] and report["conditions"] == ["E3: D >= 2 l2"]
    assert report["margins"]["E3"] < 0 and report["det_A"] is None

    code = main(["ik", "215", "161", "-108"])
    out = capsys.readouterr().out
    assert code == 3 and "reachable: NO" in out and "E3: D >= 2 l2" in out
    assert "nan" not in out.lower()


def test_ik_undefined_margins_are_null_not_nan(capsys):
    code, report = run_json(capsys, "ik", "0", "0", "0")
    assert code == 3 and report["failing"] == ["l_ins_min"]
    assert report["margins"]["E3"] is None and report["margins"]["l_ins_max"] == 400.0
    code = main(["ik", "0", "0", "0"])
    out = capsys.readouterr().out
    assert "E3 undefined" in out and "nan" not in out.lower() and "inf" not in out.lower()


def test_ik_human_output_at_x0(capsys):
    assert main(["ik", "200", "150", "-100"]) == 0
    out = capsys.readouterr().out
    assert "reachable: yes" in out
    values = dict(part.split(": ") for part in out.splitlines()[1].split("  "))
    assert float(values["q1_mm"]) == pytest.approx(Q0_DOC[0], abs=1e-3)
    assert float(values["q3_rad"]) == pytest.approx(Q0_DOC[2], abs=1e-5)


@pytest.mark.parametrize("argv", [
    ["ik", "nan", "150", "-100"], ["ik", "200", "inf", "-100"], ["ik", "200", "150", "-inf"],
    ["ik", "200", "150", "abc"], ["fk", "48", "-nan", "1"], ["fk", "48", "-194", "1", "--guess", "1", "inf", "2"],
])
def test_non_finite_arguments_are_refused(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "not a finite number" in err or "not a number" in err


@pytest.mark.parametrize("q,why", [
    (("-150", "50", "1"), "working mode"),
    (("150", "-250", "1"), "l3"),
    (("48.988", "-194.657", "2.9"), ""),
])
def test_fk_without_a_tip_is_an_error_exit(capsys, q, why):
    assert main(["fk", *q]) == EXIT_UNREACHABLE
    cap = capsys.readouterr()
    assert cap.err.startswith("athena-hil fk: error: forward kinematics") and why in cap.err
    code, report = run_json(capsys, "fk", *q)
    assert code == 3 and report["tip_mm"] is None and report["error"]


def test_fk_human_output_and_guess(capsys):
    assert main(["fk", "48.987853", "-194.65666462", "1.02783042", "--guess", "203", "148", "-99"]) == 0
    out = capsys.readouterr().out
    tip = [float(v) for v in out.splitlines()[0].split(":")[1].split()]
    assert tip == pytest.approx([200.0, 150.0, -100.0], abs=1e-5)
    assert math.isfinite(float(out.splitlines()[1].split()[1]))


def test_bad_config_path_is_a_usage_error(capsys, tmp_path):
    assert main(["ik", "200", "150", "-100", "--config", str(tmp_path / "missing.yaml")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_a_reader_that_goes_away_is_not_a_traceback():
    """`athena-hil ik ... | head`: the pipe closes before we write; exit 0, nothing on stderr."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "athena_hil", "ik", "200", "150", "-100", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()                      # the reader is gone before the child writes
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and b"Traceback" not in err, err.decode()
