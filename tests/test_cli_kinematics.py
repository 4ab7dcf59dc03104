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
    assert set(report["margins"]) == {"l_ins_above_rcm", "l_ins_below_L", "E2", "E2_low", "h", "E3"}
    assert all(m > 0 for m in report["margins"].values())
    assert report["failing"] == []
    assert report["allowed"] is True and report["outside_limits"] == []
    assert report["limit_margins"]["limits.workspace.l_ins_mm_max"] == pytest.approx(
        280.0 - math.sqrt(200.0 ** 2 + 150.0 ** 2 + 100.0 ** 2), abs=1e-12)


def _yaml_keys(node, prefix=""):
    for key, value in node.items():
        yield prefix + key
        if isinstance(value, dict):
            yield from _yaml_keys(value, prefix + key + ".")


def test_ik_margin_names_reuse_no_config_key_or_limit_name(capsys):
    """A margin of the kinematics is not a configured limit: its name must not be read as one."""
    import yaml

    from athena_hil import config as C
    from athena_hil.core.kinematics import Kinematics
    from athena_hil.core.watchdog import Watchdog

    cfg = C.load_config()
    keys = set(_yaml_keys(yaml.safe_load(C.DEFAULT_CONFIG_PATH.read_text())))
    taken = keys | {k.rsplit(".", 1)[-1] for k in keys}
    taken |= set(Watchdog(cfg, Kinematics.from_config(cfg)).boundary_names)   # l_ins_min: a limit
    _, report = run_json(capsys, "ik", "200", "150", "-100")
    assert not set(report["margins"]) & taken
    _, report = run_json(capsys, "ik", "0", "0", "0")
    assert report["failing"] == ["l_ins_above_rcm"] and not set(report["failing"]) & taken
    limit_keys = {k.rsplit("_", 1)[0] if k.endswith(("_min", "_max")) else k
                  for k in report["limit_margins"]}
    assert limit_keys <= keys                       # the limits are named by their config keys


def test_ik_of_a_reachable_tip_outside_the_configured_limits(capsys):
    code, report = run_json(capsys, "ik", "216", "150", "-100")   # beyond the box and l_ins max
    assert code == 0 and report["reachable"] is True and report["allowed"] is False
    assert report["outside_limits"] == ["limits.workspace.l_ins_mm_max",
                                        "limits.workspace.box_mm.x_max"]
    assert report["limit_margins"]["limits.workspace.box_mm.x_max"] == pytest.approx(-1.0)
    assert all(m > 0 for k, m in report["limit_margins"].items() if k not in report["outside_limits"])
    assert main(["ik", "216", "150", "-100"]) == 0
    out = capsys.readouterr().out
    assert "allowed: NO, outside limits.workspace.l_ins_mm_max" in out
    assert "limits.workspace.box_mm.x_max (margin -1)" in out


def test_ik_of_an_unreachable_tip_is_not_allowed(capsys):
    code, report = run_json(capsys, "ik", "215", "161", "-108")
    assert code == 3 and report["allowed"] is False
    assert report["limit_margins"]["limits.joints.q1_mm_min"] is None      # no q to check
    assert report["limit_margins"]["limits.workspace.box_mm.x_max"] == pytest.approx(0.0)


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
    assert code == 3 and report["failing"] == ["l_ins_above_rcm"]
    assert report["margins"]["E3"] is None and report["margins"]["l_ins_below_L"] == 400.0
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


def test_fk_of_a_pose_far_from_the_configured_start(capsys):
    code, report = run_json(capsys, "fk", "-1.15655", "-206.318", "1.29883")
    assert code == 0
    assert report["tip_mm"] == pytest.approx([131.753, 137.296, -125.318], abs=1e-3)
    assert report["ik_residual"] <= 1e-12 and report["other_tip_mm"] is None
    assert report["reachable"] is True and report["allowed"] is False
    assert "limits.joints.q1_mm_min" in report["outside_limits"]      # q1 < 0 mm
    assert "limits.workspace.box_mm.x_min" in report["outside_limits"]


def test_fk_shows_the_other_tip_and_chooses_by_the_sign_of_det_a(capsys):
    _, ik = run_json(capsys, "ik", "126", "56", "136")
    q = [repr(v) for v in ik["q"]]
    code, first = run_json(capsys, "fk", *q)
    assert code == 0 and first["tip_mm"] == pytest.approx([126.0, 56.0, 136.0], abs=1e-9)
    assert first["det_A_normalised"] < 0 and first["other_tip_mm"] is not None
    code, second = run_json(capsys, "fk", *q, "--det-sign", "1")
    assert code == 0 and second["det_A_normalised"] > 0
    assert second["tip_mm"] == pytest.approx(first["other_tip_mm"], abs=1e-9)
    assert second["other_tip_mm"] == pytest.approx(first["tip_mm"], abs=1e-9)
    code, again = run_json(capsys, "fk", *q, "--guess", *(repr(c) for c in second["tip_mm"]))
    assert again["tip_mm"] == second["tip_mm"]


def test_fk_failure_names_the_conditions_in_json(capsys):
    code, report = run_json(capsys, "fk", "10", "-10", "1.33")
    assert code == 3 and report["tip_mm"] is None and report["failing"] == ["E3"]
    assert report["allowed"] is False and report["limit_margins"]["limits.joints.q1_mm_min"] == 10.0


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
