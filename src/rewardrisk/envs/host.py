"""Host environments: any gymnasium env, trained through the same update as the JAX envs
(docs/math.md §5.1).

    env = HostEnv.from_id("Pendulum-v1")                # envs.make("gym:Pendulum-v1")
    env = HostEnv(lambda: MyEnv(), name="my-env")       # a constructor
    env = HostEnv.from_instance(my_env)                 # copies from its spec, or the one instance
    env = envs.make("hopper")                           # the paper's noisy PyBullet Hopper

A HostEnv describes the task as the trainer sees it, like a functional env does:
`action_space` (Box or Discrete), `observation_size` (the time-remaining feature
included), `horizon`, `gamma`, `absorbing_reward` (what a step of the absorbing
tail after a termination pays: the `AbsorbingTermination` wrapper's, else 0,
docs/math.md §1.2); and it builds the
(vector of) wrapped gymnasium envs that the host rollout steps. The horizon is
the env's time limit unless given; an env with neither is an infinite-horizon task
(docs/math.md §5.1): no time feature, its episodes cut where gamma^k < 1e-7.
Observations that are not a flat Box are flattened (a Discrete one one-hot).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
import math
import os
import sys
import warnings
from collections.abc import Callable

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

from rewardrisk import interrupts
from rewardrisk.envs.base import Box, Discrete
from rewardrisk.envs.vector import GuardedVectorEnv, step_timeout
from rewardrisk.envs.wrappers import (
    AbsorbingTermination,
    ActionNoise,
    HopperReward,
    MujocoHopperReward,
    RewardNoise,
    TimeRemaining,
)
from rewardrisk.errors import RewardRiskError, missing_extra

GYM_PREFIX = "gym:"
USER_PREFIX = "user:"  # the name of a user's env given as an instance or a constructor
DEFAULT_GAMMA = 0.99
NEGLIGIBLE_WEIGHT = 1e-7  # float32's resolution: an infinite-horizon task's episodes end where gamma^k falls below


def effective_horizon(gamma: float) -> int:
    """The first T with gamma^T < NEGLIGIBLE_WEIGHT: an infinite-horizon task's weights beyond it
    change nothing a float32 statistic can hold (docs/math.md §5.1)."""
    if not 0.0 < gamma < 1.0:
        raise RewardRiskError(f"gamma must lie in (0, 1), got {gamma}")
    return math.floor(math.log(NEGLIGIBLE_WEIGHT) / math.log(gamma)) + 1


def _action_space(space, name) -> Box | Discrete:
    if isinstance(space, spaces.Discrete):
        if space.start != 0:
            raise RewardRiskError(f"environment {name!r}: a Discrete action space must start at 0, got {space}")
        return Discrete(int(space.n))
    if isinstance(space, spaces.Box) and len(space.shape) == 1 and np.issubdtype(space.dtype, np.floating):
        low, high = np.broadcast_to(space.low, space.shape), np.broadcast_to(space.high, space.shape)
        return Box(tuple(float(x) for x in low), tuple(float(x) for x in high), tuple(space.shape))
    raise RewardRiskError(
        f"environment {name!r}: unsupported action space {space}; "
        "supported: Box of one dimension (continuous), Discrete"
    )


def _flat_observations(env, name):
    space = env.observation_space
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return env
    try:
        spaces.flatdim(space)
    except (NotImplementedError, ValueError, TypeError):
        raise RewardRiskError(f"environment {name!r}: unsupported observation space {space}") from None
    return gymnasium.wrappers.FlattenObservation(env)


def flat_observations(space, observation, flat_size: int):
    """An env's own observation(s) of a gymnasium `space` that is not a flat Box, flattened (a
    Discrete one one-hot) -> (observations [N, flatdim], whether one was given); None where
    `observation` is flat already (of size flatdim or `flat_size`, the policy's)."""
    if isinstance(observation, dict) or space.contains(observation):
        return np.asarray(spaces.flatten(space, observation), np.float32)[None], True
    sizes = [(spaces.flatdim(space),), (flat_size,)]
    if isinstance(observation, (list, tuple)) or np.shape(observation)[-1:] not in sizes:  # a batch
        return np.stack([np.asarray(spaces.flatten(space, o), np.float32) for o in observation]), False
    return None


def _time_limit(env) -> int | None:
    spec = getattr(env, "spec", None)
    return None if spec is None or spec.max_episode_steps is None else int(spec.max_episode_steps)


class InfiniteHorizonWarning(UserWarning):
    """A gymnasium env without a time limit is trained as an infinite-horizon task."""


@dataclasses.dataclass(eq=False)
class HostEnv:
    """A gymnasium env as a task (see the module docstring)."""

    make_raw: Callable[[], gymnasium.Env]
    name: str
    gamma: float = DEFAULT_GAMMA
    horizon: int = None  # type: ignore[assignment]  # None: the env's own time limit (resolved at once)
    single_instance: bool = False  # an instance was given: one env per run
    spec: dict | None = None  # how to rebuild it (None for a user's constructor or instance)
    gym_spec: gymnasium.envs.registration.EnvSpec | None = None  # an instance's, which `gymnasium.make` rebuilds
    render_mode_option: bool = False  # `make_raw(render_mode="rgb_array")` builds one that draws its frames

    # capabilities (`envs.base.Env`): none exact; evaluations report how often episodes terminate
    # (a robot's falls) and how long they last; unbounded observations may be normalised
    ends_early = True
    holds_positions = reports_start_action = False
    evaluation_columns = ("termination_rate", "episode_length")
    has_closed_form = False
    normalizable_observations = True
    validation_episodes = 20  # a simulator's episodes are slow
    appends_time_remaining = True  # the `TimeRemaining` wrapper (not for an infinite-horizon task)
    infinite_horizon = False  # set from the env: no time limit and no horizon given

    def policy_family(self):
        return None

    def tabular_model(self):
        return None

    def __post_init__(self):
        probe = self._checked_raw()
        limit = _time_limit(probe)
        self.infinite_horizon = self.horizon is None and limit is None  # no time limit, none given
        if self.infinite_horizon:
            self.horizon = effective_horizon(self.gamma)
            warnings.warn(
                f"environment {self.name!r} has no time limit: trained as an infinite-horizon task, weights "
                f"(1 - gamma) gamma^k, no time feature, episodes cut at {self.horizon} steps where gamma^k < "
                f"{NEGLIGIBLE_WEIGHT:g} (docs/math.md §5.1); give horizon=T for a finite-horizon one",
                InfiniteHorizonWarning,
                stacklevel=2,
            )
        elif self.horizon is None:
            self.horizon = limit
        elif self.horizon < 1:
            raise RewardRiskError(f"horizon must be >= 1, got {self.horizon}")
        elif limit is not None and self.horizon > limit:
            raise RewardRiskError(f"environment {self.name!r}: horizon {self.horizon} exceeds its time limit {limit}")
        self.appends_time_remaining = not self.infinite_horizon  # the policy sees T - k only where T is the task's
        self.action_space = _action_space(probe.action_space, self.name)
        self.raw_observation_space = probe.observation_space  # what the env returns, before flattening
        self._render_modes = tuple(getattr(probe, "metadata", {}).get("render_modes", ()))
        self._draws_itself = getattr(probe, "render_mode", None) == "rgb_array"
        wrapped = self._wrap(probe)
        self.observation_size = int(wrapped.observation_space.shape[0])
        try:  # declared by `AbsorbingTermination`; otherwise a termination is absorbing with reward 0 (§1.2)
            self.absorbing_reward = float(wrapped.get_wrapper_attr("absorbing_reward"))
        except AttributeError:
            self.absorbing_reward = 0.0
        if not self.single_instance:
            wrapped.close()
        self._probe = wrapped if self.single_instance else None

    # --- constructors ------------------------------------------------------------------
    @classmethod
    def from_id(cls, env_id: str, *, gamma: float = DEFAULT_GAMMA, horizon: int | None = None, **kwargs) -> HostEnv:
        _import_env_packages(env_id)
        try:
            gymnasium.spec(env_id.rpartition(":")[2])  # `module:ID`: the module, imported above, registers ID
        except gymnasium.error.Error as err:
            raise RewardRiskError(f"unknown gymnasium id {env_id!r}: {err}") from None

        def make_raw(**options):  # also in a subprocess of AsyncVectorEnv, where nothing is registered yet
            _import_env_packages(env_id)
            with quiet_stdout():
                return gymnasium.make(env_id, **kwargs, **options)

        spec = {"id": env_id, "kwargs": kwargs}
        name = GYM_PREFIX + env_id
        return cls(make_raw, name=name, gamma=gamma, horizon=horizon, spec=spec, render_mode_option=True)  # type: ignore[arg-type]

    @classmethod
    def from_instance(
        cls, env: gymnasium.Env, *, name: str | None = None, gamma: float = DEFAULT_GAMMA, horizon: int | None = None
    ) -> HostEnv:
        """An instance that `gymnasium.make` rebuilds from its spec, wrappers and all, trains through
        such copies (as many envs as wanted; the instance is left as it is); any other instance is
        the run's one env."""
        name = name or USER_PREFIX + _env_name(env)
        spec = _copyable_spec(env)
        if spec is not None:
            make_copy = functools.partial(_make_from_spec, spec)
            return cls(make_copy, name=name, gamma=gamma, horizon=horizon, gym_spec=spec, render_mode_option=True)  # type: ignore[arg-type]
        return cls(lambda: env, name=name, gamma=gamma, horizon=horizon, single_instance=True)  # type: ignore[arg-type]

    # --- what the trainer sees ---------------------------------------------------------
    absorbing_termination = True  # a termination before the horizon is followed by its tail (§1.2)

    def make_env(self) -> gymnasium.Env:
        """One wrapped env: flat observations, then the horizon and its time-remaining feature."""
        if self._probe is not None:  # the user's one instance
            return self._probe
        return self._wrap(self._checked_raw())

    # --- pictures (`experiments.gait`) --------------------------------------------------------------
    @property
    def renders(self) -> bool:
        """Whether its frames can be drawn: a gymnasium env of the `rgb_array` render mode."""
        return (self.render_mode_option and "rgb_array" in self._render_modes) or self._draws_itself

    def render_env(self) -> gymnasium.Env:
        """One wrapped env as `make_env` builds it, whose `render()` returns its frame (`rgb_array`)."""
        if not self.renders:
            raise RewardRiskError(f"environment {self.name!r} has no rgb_array render mode: it cannot be drawn")
        if self.render_mode_option:
            return self._wrap(self.make_raw(render_mode="rgb_array"))  # type: ignore[call-arg]
        return self.make_env()  # the user's instance or constructor draws in rgb_array itself

    def vector_env(self, n_envs: int, asynchronous: bool = False):
        if self.single_instance and n_envs != 1:
            raise RewardRiskError(
                f"environment {self.name!r} was given as one instance: n_envs must be 1, or pass a constructor"
            )
        fns = [self.make_env] * n_envs
        mode = AutoresetMode.SAME_STEP
        if asynchronous and not self.single_instance:
            step_timeout()  # a malformed REWARDRISK_ENV_TIMEOUT is refused before any worker starts
            with interrupts.children_ignore_sigint():  # Ctrl-C stops the trainer, which closes its envs
                return GuardedVectorEnv(AsyncVectorEnv(fns, autoreset_mode=mode, context="spawn"), self.name)
        return GuardedVectorEnv(SyncVectorEnv(fns, autoreset_mode=mode), self.name)

    def _checked_raw(self) -> gymnasium.Env:
        try:
            env = self.make_raw()
        except gymnasium.error.Error as err:
            raise RewardRiskError(f"environment {self.name!r}: {err}") from None
        except TypeError as err:
            raise RewardRiskError(f"environment {self.name!r} does not take these arguments: {err}") from None
        except RewardRiskError:
            raise
        except Exception as err:  # a user's constructor, or gymnasium's checks of its arguments
            text = str(err).strip().splitlines()
            raise RewardRiskError(
                f"environment {self.name!r} could not be built: {type(err).__name__}: {text[0] if text else ''}"
            ) from None
        if not isinstance(env, gymnasium.Env):
            raise RewardRiskError(
                f"environment {self.name!r}: the constructor returned {type(env).__name__}, not a gymnasium.Env"
            )
        return env

    def _wrap(self, env):
        flat = _flat_observations(_QuietReset(env), self.name)
        if self.infinite_horizon:  # the episode is cut where its weights vanish; the policy sees no clock
            return gymnasium.wrappers.TimeLimit(flat, self.horizon)
        return TimeRemaining(flat, self.horizon)


class _QuietReset(gymnasium.Wrapper):
    """What an env's C code prints while it resets goes to stderr: PyBullet connects on the first
    reset and prints `argv[0]=` on file descriptor 1, which `--json` owns (here and in the
    subprocesses of async envs, which share it)."""

    def reset(self, **kwargs):
        with quiet_stdout():
            return self.env.reset(**kwargs)


def _copyable_spec(env: gymnasium.Env):
    """The instance's spec when `gymnasium.make(spec)` builds the same stack of wrappers, else None."""
    spec = getattr(env, "spec", None)
    if spec is None or spec.entry_point is None:
        return None
    try:
        copy = _make_from_spec(spec)
    except Exception:  # a user's env that its spec does not rebuild: train the instance itself
        return None
    try:
        return spec if str(copy) == str(env) else None
    finally:
        copy.close()


def _make_from_spec(spec, **options) -> gymnasium.Env:
    with quiet_stdout():
        return gymnasium.make(spec, **options)


def _env_name(env) -> str:
    spec = getattr(env, "spec", None)
    return spec.id if spec is not None else type(env.unwrapped).__name__


def _import_env_packages(env_id: str) -> None:
    """Import what registers `env_id`: gymnasium's `module:ID` form names its module (a user's
    module, found from the working directory too, as `python -m` would); PyBullet's ids register
    on importing its package."""
    module, _, name = env_id.rpartition(":")
    if module:
        _import_user_module(module, env_id)
    if "Bullet" in name:
        try:
            with quiet_stdout():
                import pybullet_envs_gymnasium  # noqa: F401
        except ImportError:
            raise missing_extra(f"gym:{env_id}", "robots") from None


def _import_user_module(module: str, env_id: str) -> None:
    for attempt in range(2):
        try:
            importlib.import_module(module)
            return
        except ModuleNotFoundError as err:
            top_level_missing = err.name == module.split(".")[0]
            if attempt == 0 and top_level_missing and os.getcwd() not in sys.path:
                sys.path.insert(0, os.getcwd())  # the console script does not search the working directory
                continue
            raise RewardRiskError(f"gym:{env_id}: cannot import {module!r}: {err}") from None
        except Exception as err:  # the user's module failed while it ran
            raise RewardRiskError(f"gym:{env_id}: importing {module!r} failed: {type(err).__name__}: {err}") from None


@contextlib.contextmanager
def quiet_stdout():
    """Sends what C code writes to file descriptor 1 to stderr for a while."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


# --- the paper's noisy robots (docs/math.md §5) -----------------------------------------

ROBOT_HORIZON = 500
ROBOT_GAMMA = 0.999
ROBOTS = {
    # name: (gymnasium id, reward re-weighting or None)
    "hopper": ("HopperBulletEnv-v0", HopperReward),
    "walker": ("Walker2DBulletEnv-v0", None),
    "hopper-mujoco": ("Hopper-v5", MujocoHopperReward),
    "walker-mujoco": ("Walker2d-v5", None),
}


def noisy_robot(raw: gymnasium.Env, reweight=None) -> gymnasium.Env:
    """The paper's modifications, innermost first: Hopper's reward re-weighting, action
    noise, reward noise, a fall (termination) absorbing with reward 0."""
    env = reweight(raw) if reweight is not None else raw
    return AbsorbingTermination(RewardNoise(ActionNoise(env)), reward=0.0)


def make_robot(name: str, *, noise: bool = True, horizon: int = ROBOT_HORIZON, gamma: float = ROBOT_GAMMA) -> HostEnv:
    env_id, reweight = ROBOTS[name]
    try:  # the simulator, an extra
        with quiet_stdout():
            importlib.import_module("pybullet_envs_gymnasium" if "Bullet" in env_id else "mujoco")
    except ImportError:
        raise missing_extra(name, "robots") from None
    _import_env_packages(env_id)

    def make_raw(**options):  # also in a subprocess of AsyncVectorEnv, where nothing is registered yet
        _import_env_packages(env_id)
        with quiet_stdout():  # PyBullet's C code prints to the process's stdout, which --json owns
            raw = gymnasium.make(env_id, max_episode_steps=horizon, **options)
        if not noise:
            return AbsorbingTermination(reweight(raw) if reweight else raw, reward=0.0)
        return noisy_robot(raw, reweight)

    spec = {"robot": name, "noise": noise}
    return HostEnv(make_raw, name=name, gamma=gamma, horizon=horizon, spec=spec, render_mode_option=True)
