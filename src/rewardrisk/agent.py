"""`Agent`: one risk-averse agent in Stable-Baselines3's shape.

    agent = rewardrisk.Agent("rmad-ppo", "gym:Pendulum-v1", lam=0.5, seed=0, batch_size=2000)
    agent.learn(100_000, callback=None, progress=True)     # callback(metrics) each iteration
    action, state = agent.predict(obs, state, episode_start, deterministic=True)
    agent.save("pendulum.npz");  agent = rewardrisk.Agent.load("pendulum.npz")
    agent.evaluate()                   # every measure of docs/math.md §2, as `rewardrisk train` reports them

`env` is a bundled env's name (the JAX envs train through the compiled path),
`gym:ID`, a robot (`hopper`, ...), a `gymnasium.Env` (one that `gymnasium.make`
rebuilds from its spec trains through copies, any other is the run's one env),
or a constructor returning one. `predict` takes the env's own observation, as
SB3's does; where the policy sees the time remaining, `state` carries each env's
step count. Keyword hyper-parameters are `TrainConfig` fields (`batch_size`, `n_envs`,
`gamma`, `log_std_init`, `normalize_obs`, ...) or fields of the algorithm's
policy update (`learning_rate`, `n_epochs`, `max_kl`, ...); the defaults are the
paper's for a bundled env (docs/math.md §6). Calling `learn` again continues
from the trained parameters with a fresh learning-rate schedule over the new
steps. A checkpoint is data (arrays and JSON): `Agent.load(path)` predicts without
its env, and rebuilds the env to learn or evaluate on where it has a name or a
gymnasium spec; only a user's env without one is passed back, `Agent.load(path, env=...)`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium
import jax
import numpy as np

from rewardrisk import envs
from rewardrisk.envs.host import USER_PREFIX
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation import EvaluationSettings, evaluate
from rewardrisk.experiments import gait
from rewardrisk.io import load_arrays, restore_tree, save_arrays
from rewardrisk.rl import get_algorithm
from rewardrisk.rl.host_rollout import ObsNorm, init_obs_norm
from rewardrisk.rl.networks import init_critic
from rewardrisk.rl.trained import TrainedPolicy
from rewardrisk.training import TrainConfig, Trainer, paper_config, train
from rewardrisk.training.config import TRAIN_FIELDS
from rewardrisk.training.runner import make_trainer
from rewardrisk.training.tensorboard import EventLog, next_run_directory
from rewardrisk.training.trainer import make_policy

AGENT_FORMAT = 1


class Agent:
    """One risk-averse agent: train, act, evaluate, save (see the module docstring).

    Args:
      algo: an algorithm name (`ppo`, `rmad-ppo`, `rcvar-trpo`, ...; `rewardrisk.rl.ALGORITHMS`).
      env: a bundled env's name, `gym:ID`, `brax:NAME`, `gymnax:ID`, a robot, a gymnax `Environment`,
        a Brax `Env` (both trained in the compiled path), a `gymnasium.Env` or a constructor of one.
      lam, alpha, beta: the risk level, of the one parameter the algorithm takes.
      seed: the run's seed (parameters, rollouts, action noise).
      horizon: the episode length of a user's env without a `TimeLimit`; without one either,
        the env is an infinite-horizon task (no time feature; docs/math.md §5.1).
      env_params: a gymnax env's params (its `default_params` if None); the horizon is their
        `max_steps_in_episode` (docs/math.md §5.3).
      tensorboard_log: a directory for TensorBoard: each iteration's metrics, as SB3 writes them
        (`<dir>/<algo>_<n>`, one per agent; needs tensorboardX: `pip install 'rewardrisk[tensorboard]'`).
      **hyperparameters: `TrainConfig` fields and the algorithm's policy update fields by name,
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
        env_params=None,
        tensorboard_log: str | Path | None = None,
        **hyperparameters,
    ):
        self.algorithm = get_algorithm(algo)
        self.level = self._level(lam, alpha, beta)
        self.seed = int(seed)
        if isinstance(env, str) and env_params is None:
            name, self._env = envs.canonical(env), None
            base = paper_config(name, self.algorithm.name)
        else:
            self._env = envs.as_env(env, horizon=horizon, gamma=hyperparameters.get("gamma"), env_params=env_params)
            name = self._env.name
            base = TrainConfig(env=name, algo=self.algorithm.name)
        self.config = self._configure(base, hyperparameters)
        # the agent's one Trainer, which validates everything before any training
        self.trainer: Trainer | None
        self.trainer, _ = make_trainer(
            self.config, None if self.level is None else [self.level], [self.seed], env=self._env
        )
        self.env = self.trainer.env
        self.policy = self.trainer.policy  # the policy network
        state = self.trainer.init(jax.random.PRNGKey(self.seed))  # what learn() starts from
        self.policy_params, self.critic_params = state.policy_params, state.critic_params
        # with normalisation (gymnasium envs), the rollout's state is the observation statistics
        self.obs_norm: ObsNorm | None = state.env if self.config.normalize_obs else None
        self._interface = TrainedPolicy.of(self.env, self.policy, None)  # what the policy sees of the env
        self._horizon = None if self.env.infinite_horizon else self.env.horizon  # None: no time limit
        self._gym_spec: str | None = None
        self._start()
        self.tensorboard_log: Path | None = None if tensorboard_log is None else Path(tensorboard_log)

    def _start(self) -> None:
        self.num_timesteps = 0
        self.metrics: dict[str, np.ndarray] | None = None
        self._trained = False
        self._rng = np.random.default_rng([self.seed, 11])
        self._tensorboard_run: Path | None = None  # this agent's own directory under it, made on first learn
        self._iterations = 0

    @property
    def trained_policy(self) -> TrainedPolicy:
        """The policy with its current parameters and observation statistics (`rl.trained`)."""
        return dataclasses.replace(self._interface, params=self.policy_params, obs_norm=self.obs_norm)

    def _level(self, lam, alpha, beta) -> float | None:
        levels = self.algorithm.levels(lam, alpha, beta, spelling="{}=")
        if levels is None:
            return None
        if len(levels) != 1:
            raise RewardRiskError(f"an Agent trains at one risk level; got {len(levels)}: {levels}")
        return levels[0]

    def _configure(self, base: TrainConfig, hyperparameters: dict) -> TrainConfig:
        """TrainConfig fields and this algorithm's policy update fields, by name (`clip=0.1`)."""
        return base.with_overrides(hyperparameters, by_name=True, unknown="hyper-parameter", exclude=("total_steps",))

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
        if self.trainer is None:
            raise RewardRiskError(self._needs_env)
        trainer, _ = make_trainer(
            self.config.replace(total_steps=int(total_steps)), self._levels, [self.seed], env=self.env
        )
        init = (self.policy_params, self.critic_params, self.obs_norm) if self._trained else None
        log = self._tensorboard_log()
        try:
            result = train(
                trainer.config,
                self._levels,
                [self.seed],
                progress=progress,
                chunks=trainer.config.total_steps if callback is not None else 20,  # a callback sees every iteration
                trainer=trainer,
                init_params=init,
                on_chunk=self._iteration_hook(callback, log, trainer.batch_size) if callback or log else None,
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

    def _iteration_hook(self, callback, log: EventLog | None, batch: int):
        """`train`'s on_chunk: each iteration of the chunk to TensorBoard and the callback."""
        start_steps, start_iterations = self.num_timesteps, self._iterations
        clock = [time.perf_counter()]

        def on_chunk(done, total, chunk_metrics) -> bool:
            n_done = done // batch
            n = next(iter(chunk_metrics.values())).shape[1]
            now = time.perf_counter()
            rate = n * batch / max(now - clock[0], 1e-9)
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

    @property
    def _levels(self) -> list[float] | None:
        return None if self.level is None else [self.level]

    # --- acting ---------------------------------------------------------------------------
    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        """The policy's action(s), with Stable-Baselines3's signature (`rl.trained.TrainedPolicy.act`).

        Args:
          observation: one observation or a batch [N, ...], as the env returns it (a gymnasium
            env's own; a Dict or Discrete one is flattened), or as the policy sees it (the time
            remaining appended).
          state: where the policy sees the time remaining (a gymnasium env, docs/math.md §5.1): each
            env's step count in its episode, as the last call returned it (None: every env at step 0).
          episode_start: True where an env has just been reset (its count starts again at 0).
          deterministic: the mean (or most likely) action instead of a sample.

        Returns:
          (action, state): the action(s) as the env takes them (clipped to a Box's bounds), and the
          step counts to pass back with the next observation (None where the policy needed none).
        """
        key = jax.random.PRNGKey(int(self._rng.integers(2**31 - 1)))
        return self.trained_policy.act(observation, state, episode_start, key=key, deterministic=deterministic)

    # --- evaluation -----------------------------------------------------------------------
    def evaluate(self, episodes: int | None = None, deterministic: bool = True, seed: int = 12345, alphas=None) -> dict:
        """Every reward- and return-based measure (docs/math.md §2) of the trained policy: the one
        evaluation of `rewardrisk train` and sweeps (`evaluation.evaluate`), at its defaults
        (`evaluation.EvaluationSettings`) unless told otherwise.

        Args:
          episodes: how many complete episodes (default: the env's, as `rewardrisk train`'s; an env
            may fix them: the trading task plays each validation day once).
          deterministic: evaluate the mean action instead of the stochastic policy.
          seed: the episodes' seed.
          alphas: the RCVaR levels to report (default: `evaluation.EVALUATION_ALPHAS`; the
            objective's own alpha is added).

        Returns:
          The run's evaluation as `rewardrisk train` writes it (`evaluation.records.Evaluation`):
          `objective` and its interval `objective_ci`, `J`, `rmad`, `volatility`, `rcvar` (at
          `rcvar_alpha`), `rcvar_curve`, `return_mean`, `stochastic_objective`, every measure with
          its interval under `measures`, the env's own entries (falls, exact scores, ...), and `episodes`.
        """
        if self.trainer is None:
            raise RewardRiskError(self._needs_env)
        if episodes is not None and episodes < 1:
            raise RewardRiskError(f"episodes must be >= 1, got {episodes}")
        defaults = EvaluationSettings()
        settings = dataclasses.replace(
            defaults,
            episodes=episodes,
            deterministic=deterministic,
            seed=int(seed),
            alphas=defaults.alphas if alphas is None else tuple(np.atleast_1d(np.asarray(alphas, float)).tolist()),
        )
        settings.validate("")
        stack = lambda tree: None if tree is None else jax.tree.map(lambda x: np.asarray(x)[None], tree)  # noqa: E731
        norm = stack(self.obs_norm)
        policies = dataclasses.replace(
            self.trained_policy, params=stack(self.policy_params), obs_norm=None if norm is None else ObsNorm(*norm)
        )
        (record,) = evaluate(
            policies,
            self.env,
            [self.algorithm.make_objective(self.level)],
            self.trainer.gamma,
            levels=[self.level],
            seeds=[self.seed],
            settings=settings,
            metric_alpha=self.config.metric_alpha,
        )
        requested = settings.episodes_for(self.env)
        played = getattr(self.env, "evaluation_episode_count", lambda n: n)(requested)  # trading: its days
        return record.to_dict() | {"episodes": int(played)}

    # --- pictures -------------------------------------------------------------------------
    def record(
        self,
        path,
        episodes: int = 1,
        deterministic: bool = True,
        *,
        seed: int = gait.EPISODE_SEED,
        width: int = 320,
        height: int = 240,
    ) -> Path:
        """An animation of the policy on its env (`experiments.gait`): `episodes` seeded episodes one
        after another, in real time, rendered offscreen; GIF, or MP4 where the path ends in .mp4 (the
        `render` extra). Written atomically; returns the path.

        Args:
          path: the file (.gif or .mp4).
          episodes: how many episodes (0, 1, ... of `seed`).
          deterministic: the mean action instead of a sample.
          seed, width, height: the episodes' seed and the frames' size (where the env lets it be chosen).
        """
        if self.trainer is None:
            raise RewardRiskError(self._needs_env)
        if episodes < 1:
            raise RewardRiskError(f"episodes must be >= 1, got {episodes}")
        gait.check_renders(self.env)
        path = Path(path)
        fmt = path.suffix.lstrip(".").lower()
        if fmt not in gait.FORMATS:
            raise RewardRiskError(f"path must end in {' or '.join('.' + f for f in gait.FORMATS)}, got {path.name!r}")
        trained, size = self.trained_policy, {"width": width, "height": height}
        films = [
            gait.record(self.env, trained, episode=i, seed=seed, deterministic=deterministic, **size)
            for i in range(episodes)
        ]
        return gait.write_animation(gait.join(films), path, fmt)

    # --- files ----------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write parameters, critic and observation statistics (arrays) with the config, what the
        policy sees of its env and how to rebuild the env (JSON), atomically, to `path`; returns the
        path. `Agent.load` reads it back."""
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
            "policy": self._interface.describe(),  # to predict without the env
            "gym_spec": _spec_json(self.env) if self.env is not None else self._gym_spec,  # to rebuild it
            "horizon": self._horizon,  # None: no time limit
        }
        save_arrays(path, (self.policy_params, self.critic_params, self.obs_norm), meta)
        return path

    @classmethod
    def load(cls, path, env: gymnasium.Env | Callable | str | None = None) -> Agent:
        """An agent saved by `save`, with the stored config whole.

        Args:
          path: the checkpoint (data only: arrays and JSON, nothing unpickled).
          env: the env of an agent trained on a user's env without a gymnasium spec, to learn or
            evaluate on (a bundled env, a `gym:ID` and an env with a spec are rebuilt).

        Returns:
          The agent, ready to `predict` (and, with its env, to `evaluate` and `learn`).
        """
        leaves, meta = load_arrays(path)
        if meta.get("format") != AGENT_FORMAT:
            raise RewardRiskError(
                f"{path}: not a rewardrisk Agent checkpoint (use checkpoint.load_policy for a policy file)"
            )
        config = TrainConfig.from_dict(meta["config"])
        if env is None and not config.env.startswith(USER_PREFIX):
            env = config.env  # a bundled env or gym:ID, rebuilt by name
        elif env is None and meta.get("gym_spec") is not None:
            env = gymnasium.make(gymnasium.envs.registration.EnvSpec.from_json(meta["gym_spec"]))
        if env is None:
            agent = cls._without_env(meta, config, str(path))
        else:
            hyper = {k: getattr(config, k) for k in TRAIN_FIELDS if k != "total_steps"}  # the stored config, whole
            hyper["update"] = config.update
            risk_param = get_algorithm(meta["algo"]).risk_param
            level_kw = {risk_param: meta["level"]} if risk_param and meta["level"] is not None else {}
            agent = cls(
                meta["algo"],
                env,
                seed=meta["seed"],
                horizon=meta["horizon"] if not isinstance(env, str) else None,
                **level_kw,
                **hyper,
            )
        template = (agent.policy_params, agent.critic_params, agent.obs_norm)
        agent.policy_params, agent.critic_params, norm = restore_tree(template, leaves, str(path))
        agent.obs_norm = None if norm is None else ObsNorm(*(np.asarray(x, np.float64) for x in norm))
        agent.num_timesteps, agent._trained = int(meta["num_timesteps"]), bool(meta["trained"])
        return agent

    @classmethod
    def _without_env(cls, meta: dict, config: TrainConfig, path: str) -> Agent:
        """An agent of a user's env that cannot be rebuilt: it predicts; learning needs the env."""
        try:
            interface = TrainedPolicy.interface(meta["policy"])
        except (KeyError, RewardRiskError) as err:
            raise RewardRiskError(
                f"{path}: the agent was trained on a user's env ({config.env}) and cannot predict without it "
                f"({err}); pass it: Agent.load(path, env=...)"
            ) from None
        agent = cls.__new__(cls)
        agent.algorithm, agent.level, agent.seed = get_algorithm(meta["algo"]), meta["level"], int(meta["seed"])
        agent.config, agent.trainer, agent.env, agent._env = config, None, None, None
        agent.policy = make_policy(interface["action_space"], config)
        agent._interface = TrainedPolicy(agent.policy, None, **interface)
        k_pi, k_v = jax.random.split(jax.random.PRNGKey(0))
        size = interface["observation_size"]
        agent.policy_params = agent.policy.init(k_pi, size)
        agent.critic_params = init_critic(k_v, size, agent.algorithm.n_channels)
        agent.obs_norm = init_obs_norm(size) if meta["obs_norm"] else None
        agent._horizon, agent._gym_spec = meta["horizon"], meta.get("gym_spec")  # kept for its next save
        agent._needs_env = (
            f"the agent was trained on a user's env ({config.env}), which it cannot rebuild: "
            "pass it to learn or evaluate: Agent.load(path, env=...)"
        )
        agent._start()
        agent.tensorboard_log = None
        return agent

    _needs_env = ""  # why an agent loaded without its env can only predict


def _spec_json(env) -> str | None:
    """A gymnasium env's EnvSpec as JSON, where it has one that JSON holds (None otherwise)."""
    spec = getattr(env, "gym_spec", None)
    if spec is None:
        return None
    try:
        text = spec.to_json()
        json.loads(text)
        return text
    except (ValueError, TypeError, AttributeError, gymnasium.error.Error):
        return None
