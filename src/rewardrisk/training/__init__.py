"""The training layer: configs and the paper's presets, the pure `Trainer`, one driver loop
over risk levels x seeds (vmapped and spread over the CPU's cores on JAX envs, run by run on
host envs), and checkpoints."""

from rewardrisk.training.config import TrainConfig, validate_config
from rewardrisk.training.devices import available_cores, use_cpu_devices
from rewardrisk.training.presets import PAPER, PAPER_LEVELS, paper_config
from rewardrisk.training.runner import RunsResult, TrainResult, train, train_runs
from rewardrisk.training.trainer import RunnerState, Trainer, default_n_envs, make_policy

__all__ = [
    "PAPER",
    "PAPER_LEVELS",
    "RunnerState",
    "RunsResult",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "available_cores",
    "default_n_envs",
    "make_policy",
    "paper_config",
    "train",
    "train_runs",
    "use_cpu_devices",
    "validate_config",
]
