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


def _counts(indices, n_episodes: int, dtype):
    """How many times each episode is drawn in each resample: indices [B, N] -> [B, N]."""
    rows = jnp.arange(indices.shape[0])[:, None]
    return jnp.zeros((indices.shape[0], n_episodes), dtype).at[rows, indices].add(1)


def _resampled_weights(w, counts, t_max: int, tails: bool):
    """The weights [B, n] that each resample's episodes give the batch's sample (r, w) [n].

    A resample's weighted sample is the batch's, each episode's points counted as often as the
    episode is drawn, renormalised (the occupancy weights are normalised over the whole batch:
    docs/math.md §1): every measure of the resample is the measure of (r, w * copies / sum).
    So the resampled episodes are never built, and the sample is sorted once for every resample.
    An episode not drawn stays in with weight 0, as padding steps do: the measures (and an objective's
    value) are functions of the weighted distribution, which points of weight 0 do not change."""
    n_episodes = counts.shape[-1]
    episode_of = jnp.repeat(jnp.arange(n_episodes), t_max)  # the step samples, episode by episode
    if tails:  # then one absorbing tail pseudo-sample per episode
        episode_of = jnp.concatenate([episode_of, jnp.arange(n_episodes)])
    ws = counts[:, episode_of] * w
    return ws / jnp.sum(ws, axis=-1, keepdims=True)


def resampled_rcvar(r, ws, alphas):
    """RCVaR at each alpha of one sample r [n] under each of the weightings ws [B, n]: [B, A], the
    value of `risk.measures.rcvar` on each, from one sort of r.

    The quantile rho (RVaR, the smallest r_i whose weight at or below it reaches alpha, with
    `risk.measures`' slack of 16 ulps) is found in each weighting's cumulative sum over the sorted
    sample; the tail sum is taken as `rcvar` takes it."""
    order = jnp.argsort(r)
    r_sorted = r[order]
    cumulative = jnp.cumsum(ws[:, order], axis=-1)  # [B, n]
    target = alphas - 16 * jnp.finfo(r.dtype).eps
    first = jax.vmap(lambda c: jnp.searchsorted(c, target * c[-1], side="left"))(cumulative)  # [B, A]
    rho = r_sorted[jnp.minimum(first, r.shape[-1] - 1)]
    total = jnp.sum(ws, axis=-1, keepdims=True)  # [B, 1]
    # alpha by alpha: [B, n] at a time, not [B, A, n]
    tail = jax.lax.map(lambda rho_a: jnp.sum(ws * m.negative_part(r - rho_a[:, None]), axis=-1), rho.T).T
    return rho * total - tail / alphas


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
        r, w = _sample(episodes, gamma, horizon)
        counts = _counts(indices, episodes.rewards.shape[-2], w.dtype)  # [B, N]: each episode's copies
        ws = _resampled_weights(w, counts, episodes.rewards.shape[-1], episodes.tail_reward is not None)
        rs = jnp.broadcast_to(r, ws.shape)
        g = episode_returns(episodes.rewards, gamma, episodes.lengths, horizon, episodes.tail_reward)
        draws = {
            "expected_reward": m.expected_reward(rs, ws),
            "rmad": m.rmad(rs, ws),
            "volatility": m.volatility(rs, ws),
            "return_mean": counts @ g / counts.shape[-1],
            "rcvar": resampled_rcvar(r, ws, alphas),  # [B, A]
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
