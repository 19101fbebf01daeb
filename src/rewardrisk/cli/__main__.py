"""`python -m rewardrisk.cli`, the same as `rewardrisk`."""

import sys

from rewardrisk.cli import main

sys.exit(main())
