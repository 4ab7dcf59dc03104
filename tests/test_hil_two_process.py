"""The master's hardware path against ``athena-hil sim-drives`` in another process, over a
real python-can interface (python-can-remote on 127.0.0.1 here; SocketCAN vcan0 where the
kernel has it).  The harness is :mod:`tests.hil`."""

import pytest

from athena_hil.cli.main import main
from tests.e2e_helpers import summary
from tests.hil import hil_bench, vcan0_missing

pytestmark = [pytest.mark.realtime, pytest.mark.slow]

TABLE1 = ("--input", "scenario", "--scenario", "paper-table1")
VCAN0_MISSING = vcan0_missing()


@pytest.fixture(scope="module")
def sim_end_tip(tmp_path_factory):
    """The end tip of Table 1 on the in-process stepped simulator (``run --sim --fast``)."""
    out = tmp_path_factory.mktemp("sim") / "run"
    assert main(["run", "--sim", "--fast", "--out", str(out), *TABLE1]) == 0
    return summary(out)["final_tip_mm"]


def _completes_table1(bench, sim_end_tip):
    result = bench.run_master(*TABLE1)
    assert result.returncode == 0, (f"exit {result.returncode}\nstdout:\n{result.stdout}\n"
                                    f"stderr:\n{result.stderr}\n{bench.diagnostics()}")
    done = result.summary()
    assert done["outcome"] == "completed" and done["mode"] == "hardware real-time"
    assert done["final_tip_mm"] == pytest.approx(sim_end_tip, abs=1e-3)
    assert bench.sim.alive(), bench.diagnostics()
    return result


def test_default_drives_complete_table1_over_python_can_remote(tmp_path, sim_end_tip):
    with hil_bench(tmp_path) as bench:
        _completes_table1(bench, sim_end_tip)
        assert bench.sim.stop() == 0
    assert "SYNCs served" in bench.sim.log()


@pytest.mark.skipif(VCAN0_MISSING is not None, reason=VCAN0_MISSING or "")
def test_default_drives_complete_table1_on_vcan0(tmp_path, sim_end_tip):
    with hil_bench(tmp_path, vcan0=True) as bench:
        _completes_table1(bench, sim_end_tip)
