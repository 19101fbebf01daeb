"""Learning curves as TensorBoard event files (tensorboardX, the `tensorboard` extra).

Every metric of an iteration is a scalar `train/<metric>` at the step count of the
run so far (`J`, `objective`, `rmad`, `rcvar`, `kl`, the losses, ...), with the run's
risk `level` and its `steps_per_second`. `EventLog` writes as training goes
(`Agent(..., tensorboard_log=DIR)`); `write_curve` writes a finished run's curve
whole (`rewardrisk train/sweep --tensorboard DIR`), into a temporary directory that
then replaces the run's, so a reader never sees half of one.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from rewardrisk.errors import RewardRiskError, missing_extra
from rewardrisk.io import TEMP_SUFFIX

SKIPPED = ("iteration", "num_timesteps", "seed")  # coordinates, not curves


def _writer(directory: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise missing_extra("TensorBoard logging", "tensorboard") from None
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RewardRiskError(f"tensorboard directory {directory}: {err.strerror or err}") from None
    return SummaryWriter(str(directory))


class EventLog:
    """One run's event file, written an iteration at a time."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        self._writer = _writer(self.directory)

    def iteration(self, numbers: Mapping[str, float], step: int) -> None:
        for name, value in numbers.items():
            if name not in SKIPPED:
                self._writer.add_scalar(f"train/{name}", float(value), int(step))

    def close(self) -> None:
        self._writer.close()


def next_run_directory(root: str | Path, prefix: str) -> Path:
    """SB3's layout: `<root>/<prefix>_<n>`, n one more than the largest there."""
    root = Path(root)
    taken = [p.name[len(prefix) + 1 :] for p in root.glob(f"{prefix}_*")] if root.is_dir() else []
    return root / f"{prefix}_{max((int(t) for t in taken if t.isdigit()), default=0) + 1}"


def write_curve(directory: str | Path, frame: pd.DataFrame, level: float | None, seconds: float) -> None:
    """A finished run's learning curve (`frame`: its rows of metrics.parquet, one per iteration) as
    the event file of `directory`, replacing what was there."""
    directory = Path(directory)
    curve = {k: frame[k].to_numpy() for k in frame.columns if k not in ("level", "seed", "iteration")}
    steps = np.asarray(curve["env_steps"], np.int64)
    rate = float(steps[-1]) / seconds if seconds > 0 and len(steps) else float("nan")
    temporary = directory.with_name(directory.name + TEMP_SUFFIX)
    shutil.rmtree(temporary, ignore_errors=True)
    log = EventLog(temporary)
    try:
        for i, step in enumerate(steps):
            numbers = {name: values[i] for name, values in curve.items() if name not in SKIPPED}
            if level is not None:
                numbers["level"] = level
            if np.isfinite(rate):
                numbers["steps_per_second"] = rate
            log.iteration(numbers, int(step))
    finally:
        log.close()
    shutil.rmtree(directory, ignore_errors=True)
    temporary.rename(directory)
