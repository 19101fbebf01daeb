"""Training on host (gymnasium) envs: the host rollout feeding the jitted `Trainer.update`.

Runs train one after another, each on its own vector of envs; the update is
compiled once for all of them (the risk level is a traced argument). Every
`chunk` iterations a run saves its checkpoint `training-level<L>-seed<S>.npz`
(parameters, optimiser, observation statistics, metrics so far); started again,
a finished run is read back and an unfinished one continues from its last
checkpoint. Resuming is exact in the learner's state; the envs restart their
episodes (a simulator's internal state is not saved), seeded from the run's seed
and the iteration reached.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk import interrupts
from rewardrisk.rl.host_rollout import HostRollout
from rewardrisk.training import checkpoint
from rewardrisk.training.progress import StepsProgress, chunk_length
from rewardrisk.training.trainer import warm_start


def run_checkpoint_file(level: float, seed: int) -> str:
    return f"training-level{float(level):g}-seed{int(seed)}.npz"


def env_seed(seed: int, iteration: int) -> int:
    """The envs' seed of a run started (or resumed) at `iteration`."""
    return int(np.random.SeedSequence([int(seed), int(iteration)]).generate_state(1)[0])


def train_host_runs(
    trainer,
    run_levels,
    run_seeds,
    *,
    progress=True,
    chunks=20,
    checkpoint_dir=None,
    on_chunk=None,
    init_params=None,
    on_resume=None,
):
    """-> (state with leaves stacked [n_runs, ...], metrics {name: [n_runs, iterations]}, wall seconds)."""
    config = trainer.config
    total, n_runs = trainer.n_iterations, len(run_seeds)
    chunk = chunk_length(total, chunks)
    update = jax.jit(trainer.update)
    states, histories = [], []
    start = time.perf_counter()
    label = f"{trainer.algo.name} on {trainer.env.name}"
    with StepsProgress(progress, label, n_runs * total * trainer.batch_size, 1) as bar:
        for level, seed in zip(run_levels, run_seeds):
            file = run_checkpoint_file(level, seed)
            state, done, history = None, 0, []
            if checkpoint_dir is not None:
                resumed = checkpoint.load_training(checkpoint_dir, config, [level], [seed], trainer.algo.name, file)
                if resumed is not None:
                    state, done, history = checkpoint.restore_state(
                        trainer.init(jax.random.PRNGKey(int(seed))), resumed
                    )
                    history = [{k: v[0] for k, v in h.items()} for h in history]  # stored [1, iterations]
                    if on_resume is not None:
                        on_resume(done, total)
            if state is None:
                state = trainer.init(jax.random.PRNGKey(int(seed)))
                if init_params is not None:
                    state = warm_start(state, init_params)
            bar.advance(done * trainer.batch_size)
            if done < total:
                state, history = _train_one(
                    trainer,
                    update,
                    state,
                    float(level),
                    int(seed),
                    done,
                    total,
                    chunk,
                    history,
                    bar,
                    checkpoint_dir,
                    file,
                    on_chunk,
                )
            states.append(state)
            histories.append({k: np.concatenate([h[k] for h in history]) for k in history[0]})
    stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *states)
    metrics = {k: np.stack([h[k] for h in histories]) for k in histories[0]}
    return stacked, metrics, time.perf_counter() - start


def _train_one(trainer, update, state, level, seed, done, total, chunk, history, bar, checkpoint_dir, file, on_chunk):
    config = trainer.config
    rollout = HostRollout(
        trainer.env,
        trainer.policy,
        trainer.n_envs,
        trainer.gamma,
        env_seed(seed, done),
        asynchronous=config.vectorization == "async",
        normalize_obs=config.normalize_obs,
        obs_norm=state.env,
    )
    level_arr = jnp.asarray(level, jnp.float32)
    try:
        while done < total:
            chunk_metrics = []
            for _ in range(chunk):
                key, k_roll, k_update = jax.random.split(state.key, 3)
                segment = rollout.collect(state.policy_params, state.critic_params, k_roll, trainer.n_steps)
                state, metrics = update(
                    state._replace(key=key),
                    segment.transitions,
                    segment.last_value,
                    level_arr,
                    k_update,
                    segment.cut,
                    segment.cut_value,
                )
                state = state._replace(env=rollout.norm)
                chunk_metrics.append(jax.device_get(metrics))
                bar.advance(trainer.batch_size)
            done += chunk
            history.append({k: np.stack([np.asarray(m[k]) for m in chunk_metrics]) for k in chunk_metrics[0]})
            if checkpoint_dir is not None:
                stored = [{k: v[None] for k, v in h.items()} for h in history]
                checkpoint.save_training(
                    checkpoint_dir, config, [level], [seed], state, done, stored, trainer.algo.name, file
                )
            if on_chunk is not None:
                on_chunk(done * trainer.batch_size, total * trainer.batch_size)
            interrupts.check()
    finally:
        rollout.close()
    return state, history
