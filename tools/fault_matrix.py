#!/usr/bin/env python3
"""The fault matrix: every fault kind run in simulation, its reaction checked from the bus.

    python3 tools/fault_matrix.py              # the table; exit 1 if any row fails
    python3 tools/fault_matrix.py --json       # the rows as JSON
    python3 tools/fault_matrix.py --hazards    # the table, then per hazard its bounds and the worst measured
    python3 tools/fault_matrix.py --list       # the rows, nothing run
    python3 tools/fault_matrix.py --only emcy --keep   # some rows; keep their run directories

The implementation is athena_hil/sim/faultmatrix.py (the rows, the columns), matrix_checks.py
and matrix_bus.py (the checks every run gets), matrix_cases.py (the slide and start-up rows)
and matrix_hazards.py (the hazard bounds); docs/safety.md section 4 describes them.
"""

import sys

from athena_hil.sim.faultmatrix import main

if __name__ == "__main__":
    sys.exit(main())
