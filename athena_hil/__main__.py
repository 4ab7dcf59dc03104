import sys

from athena_hil.cli.main import main

sys.exit(main())
