"""Progress of training runs: a rich bar of env steps, and chunking of iterations."""

from __future__ import annotations

import time

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


def chunk_length(n_iterations: int, target_chunks: int) -> int:
    """The largest divisor of n_iterations not above n_iterations / target_chunks (one compile)."""
    want = max(n_iterations // max(target_chunks, 1), 1)
    return max(d for d in range(1, want + 1) if n_iterations % d == 0)


class StepsProgress:
    """A rich bar of env steps per run, with aggregate env-steps/s over all runs."""

    def __init__(self, enabled, label, total_steps, n_runs):
        self.enabled, self.label, self.total, self.n_runs = enabled, label, total_steps, n_runs

    def __enter__(self):
        if not self.enabled:
            return self
        n = self.n_runs
        self._bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
            TextColumn("x{task.fields[runs]} runs"),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=Console(stderr=True),  # stdout is for results (`--json` prints one document there)
        )
        self._bar.start()
        self._task = self._bar.add_task(self.label, total=self.total, runs=n, rate="")
        self._t0 = time.perf_counter()
        return self

    def advance(self, steps):
        if not self.enabled or steps == 0:
            return
        self._bar.advance(self._task, steps)
        task = self._bar.tasks[0]
        elapsed = time.perf_counter() - self._t0
        rate = task.completed * self.n_runs / max(elapsed, 1e-9)
        self._bar.update(self._task, rate=f"{rate:,.0f} env-steps/s")

    def __exit__(self, *exc):
        if self.enabled:
            self._bar.stop()
        return False
