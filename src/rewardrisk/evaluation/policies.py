"""The one evaluation of trained policies, for `rewardrisk train`, sweeps and `Agent.evaluate`
(docs/math.md §6), with one settings type and one set of defaults.

    settings = EvaluationSettings(episodes=200)          # the defaults otherwise
    records = evaluate(policies, env, objectives, gamma, levels=[0.5], seeds=[0], settings=settings)

Every run's policy (a `TrainedPolicy`, runs stacked) plays its validation episodes; its
policy (the deterministic one unless told otherwise) gets every measure of docs/math.md §2
with bootstrap intervals, RCVaR at `settings.alphas` and the run's own alpha, and a histogram
of rewards drawn from its episodes' occupancy measure (the sample those measures are taken
on, §5); the stochastic policy gets its objective; the env's capabilities add their entries
(`evaluation.records`: an exact score, positions, falls, ...).
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Sequence

import jax
import numpy as np

from rewardrisk.compute.devices import MIN_WIDTH
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation.episodes import occupancy_samples, run_evaluations
from rewardrisk.evaluation.measured import EpisodeBatch, at_alphas, measure_runs
from rewardrisk.evaluation.records import Context, Evaluation, env_extras
from rewardrisk.risk.summary import format_alpha

EVALUATION_ALPHAS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
HISTOGRAM_BINS = 40


@dataclasses.dataclass(frozen=True)
class EvaluationSettings:
    """How trained policies are evaluated: the same defaults for `rewardrisk train`, a sweep's
    [evaluation] table and `Agent.evaluate`.

    Fields:
      episodes: validation episodes per policy; None: the env's `validation_episodes` (2000 on the
        JAX envs, 50 on the Brax robots, 20 on gymnasium envs; an env may fix them, as trading
        plays each validation day once).
      alphas: the RCVaR levels reported (the run's own alpha is added).
      histogram_samples: rewards drawn from the occupancy measure for the histogram.
      bootstrap: bootstrap resamples of the intervals (0: none).
      seed: the episodes' seed: on a JAX env run i plays key i of `split(PRNGKey(seed), n_runs)` (both
        policies), on a host env seed + i (deterministic) and seed + n_runs + i (stochastic).
      optimum_episodes: a sweep's fixed-policy optimum, episodes per policy of the family.
      deterministic: measure the deterministic policy (the mean or most likely action), else the stochastic one.
    """

    episodes: int | None = None
    alphas: tuple[float, ...] = EVALUATION_ALPHAS
    histogram_samples: int = 20_000
    bootstrap: int = 200
    seed: int = 12345
    optimum_episodes: int = 20_000
    deterministic: bool = True

    def __post_init__(self):
        object.__setattr__(self, "alphas", tuple(float(a) for a in self.alphas))  # frozen: normalised once, here

    def validate(self, where: str = "evaluation") -> EvaluationSettings:
        """Raises `RewardRiskError` naming the first bad field as the caller's user spells it (a TOML
        table's `evaluation.<field>`, `--eval-episodes`, or "" for keywords); returns the settings."""

        def label(name: str) -> str:
            if where.startswith("--"):
                return where if name == "episodes" else f"{where} {name}"
            return f"{where}.{name}" if where else name

        for name, least in (("episodes", 1), ("histogram_samples", 1), ("optimum_episodes", 1), ("bootstrap", 0)):
            value = getattr(self, name)
            if value is None and name == "episodes":
                continue  # the env's
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < least:
                raise RewardRiskError(f"{label(name)} must be an integer >= {least}, got {value!r}")
        if not self.alphas or any(not 0 < a <= 1 for a in self.alphas):
            raise RewardRiskError(f"{label('alphas')} must be values in (0, 1], got {list(self.alphas)}")
        if isinstance(self.seed, (bool, np.bool_)) or not isinstance(self.seed, numbers.Integral):
            raise RewardRiskError(f"{label('seed')} must be an integer, got {self.seed!r}")
        if not isinstance(self.deterministic, (bool, np.bool_)):
            raise RewardRiskError(f"{label('deterministic')} must be true or false, got {self.deterministic!r}")
        return self

    def episodes_for(self, env) -> int:
        """The number of validation episodes asked of `env`."""
        return int(self.episodes if self.episodes is not None else env.validation_episodes)


def evaluate(
    policies,
    env,
    objectives: Sequence,
    gamma: float,
    *,
    levels: Sequence[float | None],
    seeds: Sequence[int] | np.ndarray,
    settings: EvaluationSettings = EvaluationSettings(),
    metric_alpha: float = 0.1,
    key_indices: Sequence[int] | np.ndarray | None = None,
    group_alphas: Sequence[float] = (),
) -> list[Evaluation]:
    """Every run's evaluation (module docstring).

    Args:
      policies: the runs' `rl.trained.TrainedPolicy`, parameters (and statistics) stacked [n_runs, ...].
      env: the env they were trained on.
      objectives: run i's objective at its target level (`Algorithm.make_objective`).
      gamma: the runs' discount.
      levels: run i's risk level, None for a risk-neutral algorithm (for the record).
      seeds: run i's seed (for the record).
      settings: the evaluation's settings.
      metric_alpha: the RCVaR level reported for objectives without an alpha of their own.
      key_indices: run i's place in its group (default i), for a block of a group's runs: each then
        plays its episodes' keys and is measured as it is in the whole group's evaluation.
      group_alphas: the alphas of the other runs of that group, which share the measures' program.

    Returns:
      One `Evaluation` per run.
    """
    settings.validate()
    episodes, seed = settings.episodes_for(env), settings.seed
    det, sto = run_evaluations(env, policies, episodes, seed, key_indices)
    measured_episodes = det if settings.deterministic else sto
    extras = env_extras(Context(env, policies.network, policies.params, list(objectives), measured_episodes, seed))
    run_alphas = [float(getattr(objective, "alpha", metric_alpha)) for objective in objectives]
    grid = sorted(set(settings.alphas) | set(run_alphas) | set(group_alphas))  # every run's alphas, in one program
    measured = measure_runs(
        _batch(env, measured_episodes),
        gamma,
        env.horizon,
        grid,
        objectives=objectives,
        stochastic=_batch(env, sto),
        n_bootstrap=settings.bootstrap,
        min_width=1 if key_indices is None else MIN_WIDTH,
    )
    out = []
    places = range(len(objectives)) if key_indices is None else [int(i) for i in key_indices]
    for i, (ev, alpha, place) in enumerate(zip(measured, run_alphas, places)):
        ev = at_alphas(ev, sorted(set(settings.alphas) | {alpha}))  # the run's own grid
        run_episodes = jax.tree.map(lambda x: x[i], measured_episodes)
        samples = occupancy_samples(env, run_episodes, gamma, settings.histogram_samples, [seed, place])
        density, edges = np.histogram(samples, bins=HISTOGRAM_BINS, density=True)
        level = levels[i]
        out.append(
            Evaluation(
                level=None if level is None else float(level),
                seed=int(seeds[i]),
                objective=ev["objective"],
                objective_ci=ev["ci"]["objective"] if "ci" in ev else [],
                J=ev["expected_reward"],
                rmad=ev["rmad"],
                volatility=ev["volatility"],
                rcvar_alpha=alpha,
                rcvar=ev["rcvar"][format_alpha(alpha)],
                return_mean=ev["return_mean"],
                stochastic_objective=ev.pop("stochastic_objective"),
                rcvar_curve=dict(ev["rcvar"]),
                histogram={"edges": edges.tolist(), "density": density.tolist()},
                measures=ev,
                extras=extras[i],
            )
        )
    return out


def _batch(env, episodes) -> EpisodeBatch:
    return EpisodeBatch(episodes.rewards, episodes.lengths, episodes.tail_reward if env.absorbing_termination else None)
