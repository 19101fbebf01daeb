"""What stops a training from outside: non-finite numbers, and envs that fail (`EnvError`).

Non-finite numbers stop training, never the policy.

Every iteration's update (both rollout paths) checks, inside its compiled program and with one
reduction each, the segment's rewards and observations, the losses and the updated parameters.
Where anything is non-finite the run keeps its parameters from before that update, and the
iteration's metrics say what and where: `FAULT_CODE` (a bit per kind of number, `KINDS`),
`FAULT_STEP` and `FAULT_ENV` (the first rollout step and env with a non-finite reward or
observation, -1 for none). `training.runner` reads them after each chunk, before anything is
checkpointed, and stops with one line (`check_chunk`). They never reach the metrics files.

An env that raises stops its run the same way (`env_failure`): one line with the env's message, the
run and the iteration; the last chunk's checkpoint stays, so the same command resumes from it once
the env is fixed.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.errors import EnvError, RewardRiskError

FAULT_CODE, FAULT_STEP, FAULT_ENV = "nonfinite", "nonfinite_step", "nonfinite_env"
FAULT_KEYS = (FAULT_CODE, FAULT_STEP, FAULT_ENV)
KINDS = ("reward", "observation", "loss", "parameters")  # bit i of FAULT_CODE


class NonFiniteError(RewardRiskError):
    """Training met a non-finite number; the run's last good checkpoint is kept."""


def _any_nonfinite(tree) -> jax.Array:
    leaves = [jnp.any(~jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.any(jnp.stack(leaves)) if leaves else jnp.zeros((), bool)


def fault_metrics(transitions, info, new_params) -> dict[str, jax.Array]:
    """The iteration's FAULT_* metrics from its segment [n_steps, E], the update's losses and the
    parameters it produced."""
    n_steps, n_envs = transitions.reward.shape
    bad_reward = ~jnp.isfinite(transitions.reward) | ~jnp.isfinite(transitions.tail_reward)
    obs = transitions.obs.reshape(n_steps, n_envs, -1)
    inexact = jnp.issubdtype(obs.dtype, jnp.inexact)  # integer observations are always finite
    bad_obs = jnp.any(~jnp.isfinite(obs), axis=-1) if inexact else jnp.zeros_like(bad_reward)
    bad_loss = ~jnp.isfinite(info["policy_loss"]) | ~jnp.isfinite(info["value_loss"])
    flags = (jnp.any(bad_reward), jnp.any(bad_obs), bad_loss, _any_nonfinite(new_params))
    code = jnp.sum(jnp.stack([flag.astype(jnp.int32) << bit for bit, flag in enumerate(flags)]))
    bad_step = (bad_reward | bad_obs).reshape(-1)
    first = jnp.argmax(bad_step)
    found = bad_step[first]
    return {
        FAULT_CODE: code,
        FAULT_STEP: jnp.where(found, first // n_envs, -1).astype(jnp.int32),
        FAULT_ENV: jnp.where(found, first % n_envs, -1).astype(jnp.int32),
    }


def keep_if_faulty(faults, old, new):
    """`new` (a pytree), or `old` where the iteration met a non-finite number."""
    bad = faults[FAULT_CODE] != 0
    return jax.tree.map(lambda a, b: jnp.where(bad, a, b), old, new)


def first_fault(chunk: dict[str, np.ndarray]) -> tuple[int, int] | None:
    """(run, iteration in the chunk) of the chunk's first fault [runs, iterations], or None."""
    codes = np.asarray(chunk[FAULT_CODE])
    bad = np.argwhere(codes != 0)
    if bad.size == 0:
        return None
    run, iteration = min(bad.tolist(), key=lambda ri: (ri[1], ri[0]))  # the earliest iteration first
    return run, iteration


def describe(code: int) -> str:
    """What was non-finite, by its cause: a reward or observation makes the loss and parameters
    non-finite too, a loss the parameters; only the first of these is named."""
    inputs = [kind for bit, kind in enumerate(KINDS[:2]) if code >> bit & 1]
    if inputs:
        return " and ".join(inputs)
    return "loss" if code >> 2 & 1 else "parameters after the update"


def check_chunk(chunk: dict[str, np.ndarray], run: RunContext) -> None:
    """Raise `NonFiniteError` if the chunk [runs, iterations] (whose first iteration is `run.done`)
    met a non-finite number: which env, run, iteration and step, and what."""
    found = first_fault(chunk)
    if found is None:
        return
    index, i = found
    code = int(chunk[FAULT_CODE][index, i])
    step, env_index = int(chunk[FAULT_STEP][index, i]), int(chunk[FAULT_ENV][index, i])
    where = f", rollout step {step} of env {env_index}" if step >= 0 else ""
    raise NonFiniteError(
        f"non-finite {describe(code)} in {run.algo} on {run.env} ({run.name(index)}) at iteration {run.done + i}"
        f"{where}: training stopped before that update, its parameters untouched{run.kept()}"
    )


def env_failure(err: EnvError, run: RunContext) -> EnvError:
    """`err` with the run it stopped: which one, at which iteration, and what was kept."""
    at = f" at iteration {run.done + err.iteration}" if err.iteration is not None else " as it started"
    return EnvError(f"{err} in {run.algo} ({run.name(0)}){at}; training stopped{run.kept()}")


@dataclasses.dataclass
class RunContext:
    """A group of runs as a message names them: `levels`/`seeds` [runs], `done` iterations before the chunk."""

    algo: str
    env: str
    levels: np.ndarray
    seeds: np.ndarray
    risk: bool
    checkpointed: bool
    done: int = 0

    def name(self, index: int) -> str:
        seed = f"seed {int(self.seeds[index])}"
        return f"run level {float(self.levels[index]):g}, {seed}" if self.risk else f"run {seed}"

    def kept(self) -> str:
        if not self.checkpointed:
            return ""
        if not self.done:
            return "; nothing checkpointed yet"
        return f"; its checkpoint after {self.done} iteration{'s' if self.done > 1 else ''} kept"


def drop_fault_keys(chunk: dict) -> dict:
    return {k: v for k, v in chunk.items() if k not in FAULT_KEYS}
