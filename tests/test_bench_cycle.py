"""Smoke test of tools/bench_cycle.py: it runs the real loop for a few cycles and reports every
stage (no timing assertions: the figures are the tool's output, not a test's)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench_cycle.py"


def _tool():
    spec = importlib.util.spec_from_file_location("bench_cycle", TOOL)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_cycle"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_bench_reports_every_stage_for_both_configs_and_buses(capsys):
    bench = _tool()
    assert bench.main(["--json", "--cycles", "30", "--repeats", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["configs"]) == 2
    rates = sorted(c["rate_hz"] for c in report["configs"].values())
    assert rates == [100.0, 1000.0]
    for c in report["configs"].values():
        assert set(c["sequences"]) == {"table1", "boundary"}
        for seq in c["sequences"].values():
            for bus in ("null_bus", "virtual_bus"):
                for key in (*bench.STAGES, "total_us", "total_cpu_us"):
                    stats = seq[bus][key]
                    assert stats["count"] >= 30, (bus, key)
                    assert 0.0 <= stats["median"] <= stats["p99"], (bus, key)
            r = seq["ruckig"]
            if r is not None:                 # ruckig is the optional 'bench' extra
                assert r["ticks"] >= 30
                for ref in ("smoothing", "ruckig", "ruckig_with_state"):
                    assert r[f"{ref}_us"]["count"] == r["ticks"]
                    assert r[f"{ref}_replan_us"]["count"] == r["replan_ticks"] >= 1
                # reading the new state is more work than the update alone
                assert r["ruckig_with_state_us"]["mean"] > r["ruckig_us"]["mean"]
                assert set(r["ratio"]) == {"ruckig", "ruckig_with_state"}
    targets = report["targets"]
    for key in ("total_p99_le_100_us", "smoothing_within_3x_ruckig", "sequences"):
        assert set(targets[key]) == {"table1", "boundary"}
    for name, entry in targets["sequences"].items():
        cases = [c["sequences"][name]["null_bus"] for c in report["configs"].values()]
        for case in cases:
            # each tick's least time over the repeats is at most its time in any repeat
            for stat in ("median", "p99", "max"):
                assert case["total_least_of_repeats_us"][stat] <= case["total_us"][stat]
            assert case["total_least_of_repeats_us"]["count"] * report["repeats"] == case["total_us"]["count"]
        assert entry["total_p99_us_worst"] == max(c["total_least_of_repeats_us"]["p99"] for c in cases)
        assert entry["total_p99_us_worst_raw"] == max(c["total_us"]["p99"] for c in cases)
        assert targets["total_p99_le_100_us"][name] == (
            entry["total_p99_us_worst"] <= 100.0 and entry["total_cpu_p99_us_worst"] <= 100.0)
        within = targets["smoothing_within_3x_ruckig"][name]
        if within is not None:
            for ref, verdict in within.items():
                assert verdict["all_ticks"] == (entry[f"over_{ref}_mean_worst"] <= 3.0)
                assert verdict["replan_ticks"] == (entry[f"over_{ref}_replan_mean_worst"] <= 3.0)
