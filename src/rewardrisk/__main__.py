"""`python -m rewardrisk`: the command line, as the `rewardrisk` script runs it."""

import sys

from rewardrisk.cli import main

sys.exit(main())
