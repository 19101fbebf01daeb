"""Where a `rewardrisk` command's time goes: the command run in this process with a timer around
each phase (imports, training, the evaluation's parts, the optimum, the figures and report).

    .venv/bin/python benchmarks/command_phases.py train --env bandit --algo rmad-ppo --lam 0.58 --steps 4000 --out DIR
    .venv/bin/python benchmarks/command_phases.py reproduce bandit --quick --out DIR --no-progress

Prints each phase's seconds (summed over its calls) and the command's total in process; the
interpreter's start and exit are the difference to `time` of the same line.
"""

import collections
import functools
import sys
import time

started = time.perf_counter()
import rewardrisk.cli as cli  # noqa: E402

imported = time.perf_counter() - started

from rewardrisk.evaluation import policies  # noqa: E402
from rewardrisk.experiments import report, runs, sweep  # noqa: E402

seconds: collections.Counter = collections.Counter()
calls: collections.Counter = collections.Counter()


def timed(module, name: str, label: str) -> None:
    original = getattr(module, name)

    @functools.wraps(original)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            seconds[label] += time.perf_counter() - t0
            calls[label] += 1

    setattr(module, name, wrapper)


timed(runs, "train", "training")
timed(runs, "evaluate_runs", "evaluation")
timed(policies, "run_evaluations", "  its episodes")
timed(policies, "occupancy_samples", "  its occupancy samples")
timed(policies, "measure_runs", "  its measures and intervals")
timed(policies, "env_extras", "  the env's extras")
timed(sweep, "write_optimum", "optimum")
timed(sweep, "write_family", "fixed-policy family")
timed(report, "write_report", "figures and report")

try:
    cli.main(sys.argv[1:])
except SystemExit:
    pass
total = time.perf_counter() - started
print(f"imports: {imported:.2f} s", file=sys.stderr)
for label in seconds:
    print(f"{label}: {seconds[label]:.2f} s over {calls[label]} call(s)", file=sys.stderr)
print(f"total in process: {total:.2f} s", file=sys.stderr)
