"""`python -m rewardrisk`: the command line, as the `rewardrisk` script runs it."""

from rewardrisk.cli import run

run()
