#!/usr/bin/env python3
"""The fault matrix: every fault kind run in simulation, its reaction checked.

    python3 tools/fault_matrix.py            # the table; exit 1 if any row fails
    python3 tools/fault_matrix.py --json     # the rows as JSON
    python3 tools/fault_matrix.py --list     # the rows, nothing run
    python3 tools/fault_matrix.py --only emcy --keep   # some rows; keep their run directories

The implementation (and the definitions of the columns) is athena_hil/faultmatrix.py.
"""

import sys

from athena_hil.sim.faultmatrix import main

if __name__ == "__main__":
    sys.exit(main())
