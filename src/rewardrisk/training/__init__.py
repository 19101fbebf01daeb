"""The training layer: configs and the paper's presets, the pure `Trainer`, one driver loop
over risk levels x seeds (vmapped and spread over the CPU's cores on JAX envs, run by run on
host envs), and checkpoints."""

from rewardrisk.compute import available_cores, use_cpu_devices
from rewardrisk.training.config import TrainConfig, validate_config
from rewardrisk.training.presets import PAPER, PAPER_LEVELS, paper_config
from rewardrisk.training.runner import TrainedRuns, make_trainer, train
from rewardrisk.training.trainer import RunnerState, Trainer, default_n_envs, make_policy

__all__ = [
    "PAPER",
    "PAPER_LEVELS",
    "RunnerState",
    "TrainConfig",
    "TrainedRuns",
    "Trainer",
    "available_cores",
    "default_n_envs",
    "make_policy",
    "make_trainer",
    "paper_config",
    "train",
    "use_cpu_devices",
    "validate_config",
]
