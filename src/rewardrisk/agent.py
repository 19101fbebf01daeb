"""`Agent`: one risk-averse agent in Stable-Baselines3's shape.

    agent = rewardrisk.Agent("rmad-ppo", "gym:Pendulum-v1", lam=0.5, seed=0, batch_size=2000)
    agent.learn(100_000, callback=None, progress=True)     # callback(metrics) each iteration
    action, state = agent.predict(obs, state, episode_start, deterministic=True)
    agent.save("pendulum.npz");  agent = rewardrisk.Agent.load("pendulum.npz")
    agent.evaluate(episodes=20)        # every measure of docs/math.md §2

`env` is a bundled env's name (the JAX envs train through the compiled path),
`gym:ID`, a robot (`hopper`, ...), a `gymnasium.Env` (one that `gymnasium.make`
rebuilds from its spec trains through copies, any other is the run's one env),
or a constructor returning one. `predict` takes the env's own observation, as
SB3's does; where the policy sees the time remaining, `state` carries each env's
step count. Keyword hyper-parameters are `TrainConfig` fields (`batch_size`, `n_envs`,
`gamma`, `log_std_init`, `normalize_obs`, ...) or fields of the algorithm's
optimiser (`learning_rate`, `n_epochs`, `max_kl`, ...); the defaults are the
paper's for a bundled env (docs/math.md §6). Calling `learn` again continues
from the trained parameters with a fresh learning-rate schedule over the new
steps. A checkpoint is data (arrays and JSON); an agent of a user's own env is
loaded with `Agent.load(path, env=...)`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import gymnasium
import jax
import numpy as np

from rewardrisk import envs
from rewardrisk.envs.base import Box
from rewardrisk.envs.host import USER_PREFIX
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation import policy_episodes
from rewardrisk.evaluation.episodes import evaluate_episodes
from rewardrisk.io import load_arrays, restore_tree, save_arrays
from rewardrisk.rl import get_algorithm
from rewardrisk.rl.host_rollout import ObsNorm, normalise_obs
from rewardrisk.training import TrainConfig, Trainer, paper_config, train_runs
from rewardrisk.training.config import TRAIN_FIELDS
from rewardrisk.training.tensorboard import EventLog, next_run_directory

AGENT_FORMAT = 1


class Agent:
    """One risk-averse agent: train, act, evaluate, save (see the module docstring).

    Args:
      algo: an algorithm name (`ppo`, `rmad-ppo`, `rcvar-trpo`, ...; `rewardrisk.rl.ALGORITHMS`).
      env: a bundled env's name, `gym:ID`, a robot, a `gymnasium.Env` or a constructor of one.
      lam, alpha, beta: the risk level, of the one parameter the algorithm takes.
      seed: the run's seed (parameters, rollouts, action noise).
      horizon: the episode length of a user's env without a `TimeLimit`; without one either,
        the env is an infinite-horizon task (no time feature; docs/math.md §5.1).
      tensorboard_log: a directory for TensorBoard: each iteration's metrics, as SB3 writes them
        (`<dir>/<algo>_<n>`, one per agent; needs tensorboardX: `pip install 'rewardrisk[tensorboard]'`).
      **hyperparameters: `TrainConfig` fields and the algorithm's optimiser fields by name,
        each checked (`TrainConfig.with_overrides`).
    """

    def __init__(
        self,
        algo: str,
        env,
        *,
        lam: float | None = None,
        alpha: float | None = None,
        beta: float | None = None,
        seed: int = 0,
        horizon: int | None = None,
        tensorboard_log: str | Path | None = None,
        **hyperparameters,
    ):
        self.algorithm = get_algorithm(algo)
        self.level = self._level(lam, alpha, beta)
        self.seed = int(seed)
        if isinstance(env, str):
            name, self._env = envs.canonical(env), None
            base = paper_config(name, self.algorithm.name)
        else:
            self._env = envs.as_env(env, horizon=horizon, gamma=hyperparameters.get("gamma"))
            name = self._env.name
            base = TrainConfig(env=name, algo=self.algorithm.name)
        self.config = self._configure(base, hyperparameters)
        self.trainer = Trainer(self.config, env=self._env)  # validates everything before any training
        self.env = self.trainer.env
        self.policy = self.trainer.policy
        state = self.trainer.init(jax.random.PRNGKey(self.seed))  # what learn() starts from
        self.policy_params, self.critic_params = state.policy_params, state.critic_params
        # with normalisation (gymnasium envs), the rollout's state is the observation statistics
        self.obs_norm: ObsNorm | None = state.env if self.config.normalize_obs else None
        self.num_timesteps = 0
        self.metrics: dict[str, np.ndarray] | None = None
        self._trained = False
        self._rng = np.random.default_rng([self.seed, 11])
        self._act = jax.jit(self._act_fn, static_argnums=3)
        self.tensorboard_log = None if tensorboard_log is None else Path(tensorboard_log)
        self._tensorboard_run: Path | None = None  # this agent's own directory under it, made on first learn
        self._iterations = 0

    def _level(self, lam, alpha, beta) -> float | None:
        levels = self.algorithm.levels(lam, alpha, beta, spelling="{}=")
        if levels is None:
            return None
        if len(levels) != 1:
            raise RewardRiskError(f"an Agent trains at one risk level; got {len(levels)}: {levels}")
        return levels[0]

    def _configure(self, base: TrainConfig, hyperparameters: dict) -> TrainConfig:
        """TrainConfig fields and this algorithm's optimiser fields, by name (`clip=0.1`)."""
        return base.with_overrides(hyperparameters, flat=True, unknown="hyper-parameter", exclude=("total_steps",))

    # --- training -------------------------------------------------------------------------
    def learn(
        self,
        total_steps: int | None = None,
        callback=None,
        progress: bool = True,
        *,
        total_timesteps: int | None = None,
    ) -> Agent:
        """Train for `total_steps` env steps more (rounded to whole iterations) and return self.

        Args:
          total_steps: env steps of this call (SB3's `total_timesteps=` also works); a second call
            continues from the trained parameters with a fresh learning-rate schedule.
          callback: `callback(metrics)` after each iteration, `metrics` a dict of that iteration's
            numbers (those of `agent.metrics`, with `iteration` and `num_timesteps`); training stops
            there when it returns False (None goes on).
          progress: show a progress bar (stderr).

        Returns:
          The agent, trained; `agent.metrics` holds the learning curve, one entry per iteration
          (`J`, `objective`, `rmad`, `rcvar`, `kl`, `entropy`, `value_loss`, `env_steps`, ...).
        """
        if total_timesteps is not None:
            if total_steps is not None:
                raise RewardRiskError("give total_steps or total_timesteps, not both")
            total_steps = total_timesteps
        if total_steps is None or total_steps < 1:
            raise RewardRiskError(f"total_steps must be >= 1, got {total_steps}")
        if callback is not None and not callable(callback):
            raise RewardRiskError(f"callback must be callable, got {type(callback).__name__}")
        config = self.config.replace(total_steps=int(total_steps))
        init = (self.policy_params, self.critic_params, self.obs_norm) if self._trained else None
        log = self._tensorboard_log()
        try:
            result = train_runs(
                config,
                [self.level] if self.level is not None else [],
                [self.seed],
                progress=progress,
                chunks=config.total_steps if callback is not None else 20,  # a callback sees every iteration
                env=self._env,
                init_params=init,
                on_chunk=self._iteration_hook(callback, log) if callback or log else None,
            )
        finally:
            if log is not None:
                log.close()
        first = lambda tree: jax.tree.map(lambda x: np.asarray(x[0]), tree)  # noqa: E731
        self.policy_params, self.critic_params = first(result.state.policy_params), first(result.state.critic_params)
        if self.config.normalize_obs:  # the rollout's state: the observation statistics
            self.obs_norm = ObsNorm(*(np.asarray(x[0], np.float64) for x in result.state.env))
        metrics = {k: v[0] for k, v in result.metrics.items()}
        if self.metrics is not None:
            metrics = {k: np.concatenate([self.metrics[k], v]) for k, v in metrics.items()}
        self.metrics = metrics
        self.num_timesteps += int(result.metrics["env_steps"][0, -1])
        self._iterations = len(metrics["env_steps"])
        self._trained = True
        return self

    def _iteration_hook(self, callback, log: EventLog | None):
        """`train_runs`' on_chunk: each iteration of the chunk to TensorBoard and the callback."""
        start_steps, start_iterations = self.num_timesteps, self._iterations
        clock = [time.perf_counter()]

        def on_chunk(done, total, chunk_metrics) -> bool:
            n_done = done // self.trainer.batch_size
            n = next(iter(chunk_metrics.values())).shape[1]
            now = time.perf_counter()
            rate = n * self.trainer.batch_size / max(now - clock[0], 1e-9)
            clock[0] = now
            for i in range(n):
                numbers = {k: float(np.asarray(v[0, i]).mean()) for k, v in chunk_metrics.items()}
                numbers["iteration"] = start_iterations + n_done - n + i + 1
                numbers["num_timesteps"] = start_steps + int(numbers["env_steps"])
                if log is not None:
                    extra = {"steps_per_second": rate} | ({"level": self.level} if self.level is not None else {})
                    log.iteration(numbers | extra, int(numbers["num_timesteps"]))
                said = None if callback is None else callback(numbers)
                if said is not None and not said:  # None (nothing returned) goes on; False stops
                    return False
            return True

        return on_chunk

    def _tensorboard_log(self) -> EventLog | None:
        if self.tensorboard_log is None:
            return None
        if self._tensorboard_run is None:  # one directory per agent, SB3's `<dir>/<algo>_<n>`
            self._tensorboard_run = next_run_directory(self.tensorboard_log, self.algorithm.name)
        return EventLog(self._tensorboard_run)

    # --- acting ---------------------------------------------------------------------------
    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        """The policy's action(s), with Stable-Baselines3's signature.

        Args:
          observation: one observation or a batch [N, ...], as the env returns it (a gymnasium
            env's own; a Dict or Discrete one is flattened), or as the policy sees it (the time
            remaining appended).
          state: where the policy sees the time remaining (a gymnasium env, docs/math.md §5.1): each
            env's step count in its episode, as the last call returned it (None: every env at step 0).
          episode_start: True where an env has just been reset (its count starts again at 0).
          deterministic: the mean (or most likely) action instead of a sample.

        Returns:
          (action, state): the action(s), clipped to a Box's bounds, and the step counts to pass back
          with the next observation (None where the policy needed none; as given, if any).
        """
        obs, single = self._flat_observation(observation)
        obs, state = self._with_time_remaining(obs, state, episode_start)
        obs = normalise_obs(self.obs_norm, obs)
        key = jax.random.PRNGKey(int(self._rng.integers(2**31 - 1)))
        action = np.asarray(self._act(self.policy_params, obs, key, deterministic))
        if isinstance(self.env.action_space, Box):
            action = np.clip(action, np.asarray(self.env.action_space.low), np.asarray(self.env.action_space.high))
        if single:
            return action[0], None if state is None else state[0]
        return action, state

    def _flat_observation(self, observation) -> tuple[np.ndarray, bool]:
        """-> (observations [N, size], whether one was given)."""
        space: gymnasium.spaces.Space | None = getattr(self.env, "raw_observation_space", None)  # a gymnasium env's own
        if space is not None and not (isinstance(space, gymnasium.spaces.Box) and len(space.shape) == 1):
            if isinstance(observation, dict) or space.contains(observation):
                return np.asarray(gymnasium.spaces.flatten(space, observation), np.float32)[None], True
            flat_sizes = (gymnasium.spaces.flatdim(space), self.env.observation_size)
            if isinstance(observation, (list, tuple)) or np.shape(observation)[-1:] not in [(n,) for n in flat_sizes]:
                flat = [np.asarray(gymnasium.spaces.flatten(space, o), np.float32) for o in observation]  # a batch
                return np.stack(flat), False
        obs = np.asarray(observation, np.float32)
        if obs.ndim not in (1, 2):
            raise RewardRiskError(f"observation must be one observation or a batch [N, obs], got shape {obs.shape}")
        return np.atleast_2d(obs), obs.ndim == 1

    def _with_time_remaining(self, obs: np.ndarray, state, episode_start):
        """The policy's observations: a gymnasium env's own ones get (T - k) / T appended, k each
        env's step count (`state`), as the `TimeRemaining` wrapper does -> (observations, next state)."""
        size, n = self.env.observation_size, obs.shape[0]
        if obs.shape[-1] == size:
            return obs, state
        appends = self.env.appends_time_remaining
        if obs.shape[-1] != size - 1 or not appends:
            sizes = f"{size - 1} (the env's own) or {size} (with the time remaining)" if appends else size
            raise RewardRiskError(f"observation has size {obs.shape[-1]}; this env's has size {sizes}")
        steps = np.zeros(n, np.int64) if state is None else np.broadcast_to(np.asarray(state, np.int64), (n,)).copy()
        if episode_start is not None:
            steps[np.broadcast_to(np.asarray(episode_start, bool), (n,))] = 0
        if np.any(steps < 0):
            raise RewardRiskError(f"state must hold step counts >= 0, got {state}")
        horizon = self.env.horizon
        remaining = np.array([(horizon - k) / horizon for k in steps], np.float32)
        return np.concatenate([obs, remaining[:, None]], axis=1), steps + 1

    def _act_fn(self, params, obs, key, deterministic):
        dist = self.policy.distribution(params, obs)
        return self.policy.mode(dist) if deterministic else self.policy.sample(key, dist)

    # --- evaluation -----------------------------------------------------------------------
    def evaluate(self, episodes: int = 100, deterministic: bool = True, seed: int = 12345, alphas=None) -> dict:
        """Every reward- and return-based measure (docs/math.md §2) of the trained policy.

        Args:
          episodes: how many complete episodes (an env may fix them: the trading task plays each
            validation day once).
          deterministic: evaluate the mean action instead of the stochastic policy.
          seed: the episodes' seed.
          alphas: the RCVaR levels to report (default: `risk.summary.DEFAULT_ALPHAS`).

        Returns:
          A dict: the measures with bootstrap intervals, the agent's own objective (`objective`),
          `termination_rate`, `episode_length`, any step metrics, and `episodes`.
        """
        if episodes < 1:
            raise RewardRiskError(f"episodes must be >= 1, got {episodes}")
        objective = self.algorithm.make_objective(self.level)
        eps = policy_episodes(
            self.env,
            self.policy,
            self.policy_params,
            episodes,
            seed,
            deterministic=deterministic,
            obs_norm=self.obs_norm,
        )
        tail = np.asarray(eps.tail_reward) if self.env.absorbing_termination else None
        kwargs = {"alphas": alphas} if alphas is not None else {}
        out = evaluate_episodes(
            np.asarray(eps.rewards),
            np.asarray(eps.lengths),
            self.trainer.gamma,
            horizon=self.env.horizon,
            absorbing_reward=tail,
            objective=objective,
            **kwargs,
        )
        out["termination_rate"] = float(np.mean(np.asarray(eps.terminated)))
        out["episode_length"] = float(np.mean(np.asarray(eps.lengths)))
        out.update(eps.step_means())  # a robot's mean forward velocity
        out["episodes"] = int(np.asarray(eps.lengths).shape[0])
        return out

    # --- files ----------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write parameters, critic and observation statistics (arrays) with the config (JSON),
        atomically, to `path`; returns the path. `Agent.load` reads it back."""
        path = Path(path)
        meta = {
            "format": AGENT_FORMAT,
            "algo": self.algorithm.name,
            "level": self.level,
            "seed": self.seed,
            "config": self.config.to_dict(),
            "num_timesteps": self.num_timesteps,
            "obs_norm": self.obs_norm is not None,
            "trained": self._trained,
            "env_spec": getattr(self.env, "spec", None),  # a gymnasium env's, to rebuild it
            "horizon": None if self.env.infinite_horizon else self.env.horizon,  # None: no time limit
        }
        save_arrays(path, (self.policy_params, self.critic_params, self.obs_norm), meta)
        return path

    @classmethod
    def load(cls, path, env: gymnasium.Env | Callable | str | None = None) -> Agent:
        """An agent saved by `save`, with the stored config whole.

        Args:
          path: the checkpoint (data only: arrays and JSON, nothing unpickled).
          env: the env of an agent trained on a user's env (a bundled env is rebuilt by name).

        Returns:
          The agent, ready to `predict`, `evaluate` or `learn` on.
        """
        leaves, meta = load_arrays(path)
        if meta.get("format") != AGENT_FORMAT:
            raise RewardRiskError(
                f"{path}: not a rewardrisk Agent checkpoint (use checkpoint.load_policy for a policy file)"
            )
        config = TrainConfig.from_dict(meta["config"])
        named = not config.env.startswith(USER_PREFIX)
        if env is None and not named:
            raise RewardRiskError(
                f"{path}: the agent was trained on a user's env ({config.env}); pass it: Agent.load(path, env=...)"
            )
        hyper = {k: getattr(config, k) for k in TRAIN_FIELDS if k != "total_steps"}  # the stored config, whole
        hyper["optimiser"] = config.optimiser
        risk_param = get_algorithm(meta["algo"]).risk_param
        level_kw = {risk_param: meta["level"]} if risk_param and meta["level"] is not None else {}
        agent = cls(
            meta["algo"],
            env if env is not None else config.env,
            seed=meta["seed"],
            horizon=meta["horizon"] if env is not None and not isinstance(env, str) else None,
            **level_kw,
            **hyper,
        )
        template = (agent.policy_params, agent.critic_params, agent.obs_norm)
        agent.policy_params, agent.critic_params, norm = restore_tree(template, leaves, str(path))
        agent.obs_norm = None if norm is None else ObsNorm(*(np.asarray(x, np.float64) for x in norm))
        agent.num_timesteps, agent._trained = int(meta["num_timesteps"]), bool(meta["trained"])
        return agent
