#!/usr/bin/env python3
"""Timing-jitter and input-delay statistics of a recorded run.

    python tools/timing_stats.py RUN_DIR [--json] [--plot FILE.png]

The same as ``athena-hil stats RUN_DIR``; the logic lives in athena_hil/analysis/stats.py
(records, percentile method and error rules are documented there).
"""

import sys

from athena_hil.analysis.stats import main

if __name__ == "__main__":
    sys.exit(main())
