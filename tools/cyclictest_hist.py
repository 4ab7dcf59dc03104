#!/usr/bin/env python3
"""Percentiles of a cyclictest histogram, with the same nearest-rank rule as ``athena-hil stats``.

    cyclictest -m -q -p0 -t1 -i1000 -D60 -h400 > ct.txt
    python3 tools/cyclictest_hist.py ct.txt [--json]

``-h400`` makes cyclictest print one line per microsecond bucket (``us count``) and
``# Histogram Overflows:`` for samples above 400 us; overflows count as samples above
the last bucket (a percentile that falls among them is reported as "> 400").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def read_histogram(path: Path) -> tuple[list[tuple[int, int]], int, dict[str, int]]:
    """(bucket_us, count) rows, the overflow count and cyclictest's own Min/Avg/Max lines."""
    buckets, overflows, summary = [], 0, {}
    for line in Path(path).read_text().splitlines():
        if line[:1].isdigit():
            us, count = line.split()[:2]
            buckets.append((int(us), int(count)))
        elif line.startswith("# Histogram Overflows:"):
            overflows = int(line.split(":")[1].split()[0])
        elif line.startswith("# ") and "Latencies:" in line:
            name, value = line[2:].split(":", 1)
            summary[name.strip()] = int(value.split()[0])
    if not buckets:
        raise ValueError(f"{path}: no histogram lines; run cyclictest with -h N (and -q)")
    return buckets, overflows, summary


def percentiles(buckets: list[tuple[int, int]], overflows: int) -> dict:
    """Nearest-rank median, p99, p999 in us over all samples (overflows above the last bucket)."""
    n = sum(c for _, c in buckets) + overflows
    out = {"samples": n, "overflows": overflows}
    for key, num, den in (("median_us", 1, 2), ("p99_us", 99, 100), ("p999_us", 999, 1000)):
        rank = max(1, -(-num * n // den))
        acc, value = 0, f"> {buckets[-1][0]}"
        for us, count in buckets:
            acc += count
            if acc >= rank:
                value = us
                break
        out[key] = value
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file", type=Path, help="cyclictest output with -h")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        buckets, overflows, summary = read_histogram(args.file)
    except (OSError, ValueError) as exc:
        print(f"cyclictest_hist: {exc}", file=sys.stderr)
        return 2
    result = {**percentiles(buckets, overflows), "cyclictest_summary_us": summary}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"cyclictest {args.file}: {result['samples']} samples, median {result['median_us']} us, "
              f"p99 {result['p99_us']} us, p999 {result['p999_us']} us, overflows (> "
              f"{buckets[-1][0]} us) {overflows}; its own min/avg/max {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
