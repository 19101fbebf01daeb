"""The evaluation layer: validation episodes and bootstrap intervals, exact scores (dynamic
programming, closed forms) and the fixed-policy optimum (docs/math.md §6); `evaluate` is the
one evaluation of trained policies, `EvaluationSettings` its settings."""

from rewardrisk.evaluation import host as _host  # noqa: F401  (registers the host envs' evaluation)
from rewardrisk.evaluation.episodes import run_evaluations
from rewardrisk.evaluation.policies import EVALUATION_ALPHAS, EvaluationSettings, evaluate

__all__ = ["EVALUATION_ALPHAS", "EvaluationSettings", "evaluate", "run_evaluations"]
