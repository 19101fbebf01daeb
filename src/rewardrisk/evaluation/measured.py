"""Every run's measures on its validation episodes, with bootstrap intervals, as one compiled
program (docs/math.md §6), its runs cut into one block per device as training's are.

Op by op, one run's measures and intervals lowered some 300 small programs, most of a short
command's time; here a whole evaluation is one program, compiled once per shape and cached on
disk with training's. Runs go one after another inside it (`lax.map`), so memory is that of one
run's bootstrap resamples however many runs there are.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.compute import programs
from rewardrisk.compute.devices import join_runs, split_runs, training_devices
from rewardrisk.risk import measures as m
from rewardrisk.risk.occupancy import episode_sample
from rewardrisk.risk.summary import PER_ALPHA, episode_measures, episode_returns, format_alpha, measures_dict

BOOTSTRAPPED = ("expected_reward", "rmad", "volatility", "return_mean")  # and RCVaR at each alpha, the objective


class EpisodeBatch(NamedTuple):
    """Episodes as the program takes them: rewards [..., N, T], lengths [..., N] and the absorbing
    tail's reward [..., N] (None: the env's episodes never end in an absorbing tail)."""

    rewards: Any
    lengths: Any
    tail_reward: Any = None


def bootstrap_indices(n_episodes: int, n_bootstrap: int, seed: int) -> np.ndarray:
    """The episodes of each bootstrap resample [n_bootstrap, n_episodes], drawn with replacement."""
    return np.random.default_rng(seed).integers(0, n_episodes, size=(n_bootstrap, n_episodes))


def _sample(episodes: EpisodeBatch, gamma, horizon):
    return episode_sample(
        episodes.rewards, gamma, lengths=episodes.lengths, horizon=horizon, absorbing_reward=episodes.tail_reward
    )


def _one_run(episodes, stochastic, objective, indices, alphas, gamma, lam, beta, horizon, confidence):
    values = episode_measures(
        episodes.rewards, gamma, episodes.lengths, horizon, episodes.tail_reward, alphas, lam, beta
    )
    out: dict[str, Any] = {"measures": values}
    if objective is not None:
        out["objective"] = objective.value(*_sample(episodes, gamma, horizon))
    if stochastic is not None:
        out["stochastic_objective"] = objective.value(*_sample(stochastic, gamma, horizon))
    if indices is not None:  # every measure of every resample [B], then its percentile interval
        resampled = jax.tree.map(lambda x: x[indices], episodes)
        rs, ws = _sample(resampled, gamma, horizon)
        g = episode_returns(resampled.rewards, gamma, resampled.lengths, horizon, resampled.tail_reward)
        draws = {
            "expected_reward": m.expected_reward(rs, ws),
            "rmad": m.rmad(rs, ws),
            "volatility": m.volatility(rs, ws),
            "return_mean": m.return_mean(g),
            "rcvar": m.rcvar(rs[:, None], ws[:, None], alphas[None]),  # [B, A]
        }
        if objective is not None:
            draws["objective"] = jax.vmap(objective.value)(rs, ws)
        q = jnp.asarray([100 * (1 - confidence) / 2, 100 * (1 + confidence) / 2])
        out["ci"] = {k: jnp.percentile(v, q, axis=0) for k, v in draws.items()}  # [2] or [2, A]
    return out


@functools.lru_cache(maxsize=32)
def _measure_program(horizon: int, confidence: float) -> programs.CachedProgram:
    """(episodes, stochastic, objectives, indices, alphas, gamma, lam, beta) -> every run's measures,
    the runs one after another (`lax.map`); compiled once per horizon and confidence."""

    def measure_runs(episodes, stochastic, objectives, indices, alphas, gamma, lam, beta):
        def one(run):
            det, sto, objective = run
            return _one_run(det, sto, objective, indices, alphas, gamma, lam, beta, horizon, confidence)

        return jax.lax.map(one, (episodes, stochastic, objectives))

    return programs.CachedProgram(measure_runs, programs.key_of(horizon, confidence), "measures")


def measure_runs(
    episodes: EpisodeBatch,
    gamma: float,
    horizon: int,
    alphas: Sequence[float],
    *,
    objectives: Sequence | None = None,
    stochastic: EpisodeBatch | None = None,
    n_bootstrap: int = 200,
    seed: int = 0,
    confidence: float = 0.95,
    lam: float = 0.5,
    beta: float = 1.0,
    devices: int | None = None,
    min_width: int = 1,
) -> list[dict]:
    """Every run's measures (`episodes` stacked [n_runs, N, T]): per run the dict of
    `risk.summary.measure_episodes`, with "objective" (`objectives[i]`'s value) and, given
    `stochastic` episodes, "stochastic_objective" (the same objective on them), and with
    `n_bootstrap` resamples (the same episode draws for every run, from `seed`) "ci": each
    bootstrapped measure's percentile interval at `confidence` ("rcvar@<alpha>" for RCVaR)."""
    n_runs, n_episodes = np.shape(episodes.rewards)[:2]
    alphas = [float(a) for a in alphas]
    stacked = None
    if objectives is not None:  # one pytree [n_runs, ...]: an objective's risk parameters are its leaves
        stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *objectives)
    indices = bootstrap_indices(n_episodes, n_bootstrap, seed) if n_bootstrap else None
    dtype = jnp.result_type(float)
    shared = (indices, *(np.asarray(x, dtype) for x in (alphas, gamma, lam, beta)))
    placed = training_devices(n_runs, devices)
    blocks = split_runs((episodes, stochastic, stacked), len(placed), min_width)  # (a run of a group: MIN_WIDTH)
    program = _measure_program(int(horizon), float(confidence))
    results = [
        program(*jax.device_put(block, device), *jax.device_put(shared, device))
        for block, device in zip(blocks, placed)
    ]  # all dispatched before any is awaited
    joined = join_runs(results, n_runs)
    return [_run_dict(jax.tree.map(lambda x: x[i], joined), alphas) for i in range(n_runs)]


def _run_dict(values: dict, alphas: list[float]) -> dict:
    out = measures_dict(values["measures"], alphas)
    for key in ("objective", "stochastic_objective"):
        if key in values:
            out[key] = float(values[key])
    if "ci" in values:
        ci = {k: [float(lo), float(hi)] for k, (lo, hi) in values["ci"].items() if k != "rcvar"}
        lows, highs = values["ci"]["rcvar"]
        for a, lo, hi in zip(alphas, lows, highs):
            ci[f"rcvar@{format_alpha(a)}"] = [float(lo), float(hi)]
        out["ci"] = {k: ci[k] for k in (*BOOTSTRAPPED, *(f"rcvar@{format_alpha(a)}" for a in alphas))}
        if "objective" in ci:
            out["ci"]["objective"] = ci["objective"]
    return out


def at_alphas(run: dict, alphas: Sequence[float]) -> dict:
    """One run's dict of `measure_runs` with its per-alpha entries (and intervals) at `alphas` only,
    a subset of those it was measured at: as if measured at these."""
    names = [format_alpha(a) for a in alphas]
    out = {k: {a: v[a] for a in names} if k in PER_ALPHA else v for k, v in run.items()}
    if "ci" in run:
        kept = [*BOOTSTRAPPED, *(f"rcvar@{a}" for a in names), *(["objective"] if "objective" in run["ci"] else [])]
        out["ci"] = {k: run["ci"][k] for k in kept}
    return out
