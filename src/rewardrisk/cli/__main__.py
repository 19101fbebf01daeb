"""`python -m rewardrisk.cli`, the same as `rewardrisk`."""

from rewardrisk.cli import run

run()
