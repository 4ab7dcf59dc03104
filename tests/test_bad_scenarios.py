"""Every broken scenario of tests/data/bad_scenarios/ is refused, naming the key or event:
by ``load_scenario`` (ScenarioError) and by ``athena-hil run --sim --fast --scenario FILE``
(exit 2, one error line, no traceback, nothing started: no run directory with files).

Each file starts with ``# expect: <key or line/column> | <what the message says>``; a second
line ``# refused at: run start`` marks a file that is a valid document but names a start tip
the robot cannot take (refused by the run before any drive starts).  The empty file cannot
carry a comment; its expectation is below.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from athena_hil.cli.main import EXIT_USAGE_ERROR, main
from athena_hil.inputs.scenario import ScenarioError, load_scenario

CORPUS = Path(__file__).parent / "data" / "bad_scenarios"
FILES = sorted(CORPUS.glob("*.yaml"))
EMPTY_EXPECT = ("top level", "found nothing (null)")


def expectation(path: Path) -> tuple[str, str, bool]:
    lines = path.read_bytes().split(b"\n")
    if lines == [b""]:
        return (*EMPTY_EXPECT, False)
    first = lines[0].decode("ascii")
    assert first.startswith("# expect: "), f"{path.name}: no '# expect:' first line"
    key, says = first[len("# expect: "):].split(" | ")
    return key, says, lines[1] == b"# refused at: run start"


def _names(message: str, key: str) -> bool:
    return f"'{key}'" in message if not key.startswith(("line ", "top level")) else key in message


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_load_scenario_refuses_naming_the_key(path):
    key, says, at_run = expectation(path)
    if at_run:
        load_scenario(str(path))        # a valid document: the run refuses it (below)
        return
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    assert _names(message, key), message
    assert says in message, message


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_run_refuses_before_anything_starts(path, tmp_path, capsys):
    key, says, _ = expectation(path)
    out = tmp_path / "run"
    code = main(["run", "--sim", "--fast", "--scenario", str(path), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == EXIT_USAGE_ERROR
    assert "Traceback" not in captured.err
    errors = [line for line in captured.err.splitlines() if " error: " in line]
    assert len(errors) == 1, captured.err       # one line (warnings may precede it)
    assert _names(errors[0], key) and says in errors[0], errors[0]
    assert str(path) in errors[0]
    # nothing started: no run directory, or an empty one (no can.log, no records)
    assert not out.exists() or not any(out.iterdir())


def test_corpus_covers_the_issue_list():
    stems = {p.stem for p in FILES}
    for prefix in ("unknown_", "missing_", "times_", "time_negative", "time_after_duration",
                   "deflection_two", "deflection_five", "deflection_element_string",
                   "deflection_element_bool", "deflection_element_nan", "deflection_element_inf",
                   "deflection_element_too_big", "initial_tip_two", "initial_tip_unreachable",
                   "syntax_", "empty", "not_utf8"):
        assert any(s.startswith(prefix) for s in stems), prefix
