"""JAX env suites in the compiled path: Brax's envs as `brax:NAME`, gymnax's as `gymnax:ID`,
and a user's instance of either (docs/math.md §5.3).

    env = envs.make("brax:ant")                                  # backend "positional"
    env = envs.make("brax:hopper", backend="generalized", episode_length=500)
    env = envs.make("gymnax:CartPole-v1")
    env = envs.make("gymnax:Pendulum-v1", params={"max_steps_in_episode": 100})
    env = envs.as_env(gymnax_env, env_params=params)             # a gymnax Environment
    env = envs.as_env(brax_env)                                  # a Brax Env

Each becomes a `FunctionalEnv`, so it trains like the bundled envs: one compiled program over
risk levels x seeds. What the suite's own step would blur is kept apart:
  - the time limit is the horizon T (Brax's `episode_length`, 1000 by default; gymnax's
    `max_steps_in_episode`): `truncated` at T, never bootstrapped;
  - a termination before T (Brax's `done`, gymnax's `terminated`) is absorbing with reward 0
    until T (docs/math.md §1.2), its tail counted;
  - the library resets episodes itself: the suite's unwrapped step (Brax's env without its
    training wrappers, gymnax's `step_env`) never resets to a cached state;
  - the time remaining (T - k) / T is appended to the observation, which is flattened
    (a gymnax `Discrete` observation one-hot).
Brax is the `brax` extra and gymnax the `gymnax` extra; each is imported when an env of its
suite is built, not with `rewardrisk.envs`.
"""

from __future__ import annotations

import difflib
import functools
import math
import sys
from collections.abc import Callable
from importlib import metadata
from typing import Any, NamedTuple

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs.base import Box, Discrete, FunctionalEnv
from rewardrisk.envs.brax_robots import quiet_brax
from rewardrisk.envs.host import USER_PREFIX
from rewardrisk.envs.rendering import mujoco_frames
from rewardrisk.errors import RewardRiskError, missing_extra

BRAX_PREFIX = "brax:"
GYMNAX_PREFIX = "gymnax:"
SUITE_GAMMA = 0.99  # the suites' envs have no discount of their own; `--gamma` sets another
BRAX_EPISODE_LENGTH = 1000  # Brax's own default time limit (`brax.envs.create`)
BRAX_BACKEND = "positional"  # the fastest of Brax's pipelines on CPU, as the paper's robots use
DOWNLOADING = {"MNISTBandit-bsuite": "MNIST"}  # gymnax ids whose env downloads data when built


class SuiteState(NamedTuple):
    """The inner state of a suite's env: the suite's own state and its observation, flattened."""

    env: Any
    obs: jax.Array


class SuiteEnv(FunctionalEnv):
    """What both suites' envs share: the suite's env object, and what their programs are a function of."""

    appends_time_remaining = True  # the suite's own observations lack it: a trained policy appends it
    raw_observation_space: gymnasium.spaces.Space | None = None  # where the suite's is not a flat Box
    identity: dict | None = None  # by name: the name, kwargs and versions (programs kept on disk); None: an instance

    def program_identity(self) -> dict | None:
        """Plain data that determines this env's traced programs (`compute.programs.describe`), or None
        for a user's instance, whose code is the user's (its programs are never kept on disk)."""
        return self.identity


def _versions(*packages: str) -> dict[str, str]:
    return {p: metadata.version(p) for p in packages}


def _scalar(x, dtype) -> jax.Array:
    """A suite's reward or termination flag as a scalar (gymnax's Pendulum returns shape (1,))."""
    return jnp.reshape(jnp.asarray(x), ()).astype(dtype)


def _unknown(suite: str, name: str, valid: list[str]) -> RewardRiskError:
    """One line: the unknown name, the closest valid ones (else the first few) and how many there are."""
    close = difflib.get_close_matches(name, valid, n=4, cutoff=0.5) or valid[:6]
    return RewardRiskError(
        f"unknown {suite} env {name!r}; valid: {', '.join(close)}, ... ({len(valid)} in all: "
        f"rewardrisk.envs.suites.{suite}_{'ids' if suite == 'gymnax' else 'names'}())"
    )


# --- gymnax -----------------------------------------------------------------------------------


def _import_gymnax(what: str):
    try:
        import gymnax
        import gymnax.wrappers.purerl  # noqa: F401  (not imported by gymnax itself)
    except ImportError:
        raise missing_extra(what, "gymnax") from None
    return gymnax


def gymnax_ids() -> list[str]:
    """Every gymnax id `gymnax:ID` builds (those that would download data are left out)."""
    return [i for i in _import_gymnax("gymnax envs").registered_envs if i not in DOWNLOADING]


def _box_bounds(space) -> tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...]]:
    shape = tuple(int(n) for n in space.shape)
    low, high = (np.broadcast_to(np.asarray(b, np.float64), shape).ravel() for b in (space.low, space.high))
    return tuple(float(x) for x in low), tuple(float(x) for x in high), shape


def _observation_encoder(space, what: str) -> tuple[Callable, tuple[float, ...], tuple[float, ...]]:
    """(encode(obs) -> a flat float32 vector, lows, highs) for a gymnax observation space: a Box
    flattened, a Discrete one-hot, a Tuple's or a Dict's parts in order."""
    kind = type(space).__name__
    if kind == "Box":
        low, high, _ = _box_bounds(space)
        return (lambda obs: jnp.ravel(obs).astype(jnp.float32)), low, high
    if kind == "Discrete":
        n = int(space.n)
        return (lambda obs: jax.nn.one_hot(jnp.reshape(obs, ()), n, dtype=jnp.float32)), (0.0,) * n, (1.0,) * n
    if kind in ("Tuple", "Dict"):  # a Dict's parts in the order of its keys, as gymnasium flattens one
        parts = sorted(space.spaces.items()) if kind == "Dict" else list(enumerate(space.spaces))
        encoders = [(key, *_observation_encoder(part, what)) for key, part in parts]

        def encode(obs):
            return jnp.concatenate([enc(obs[key]) for key, enc, _, _ in encoders])

        return encode, sum((e[2] for e in encoders), ()), sum((e[3] for e in encoders), ())
    raise RewardRiskError(f"{what}: observation space {kind} is not supported (Box, Discrete, Tuple, Dict)")


def _gymnasium_space(space):
    """The gymnasium space of a gymnax observation space, so that a trained policy flattens the
    suite's own observations as the env does (`rl.trained`)."""
    kind = type(space).__name__
    if kind == "Box":
        low, high, shape = _box_bounds(space)
        dtype = np.dtype(space.dtype)
        lows, highs = (np.reshape(np.asarray(b, np.float64), shape).astype(dtype) for b in (low, high))
        return gymnasium.spaces.Box(lows, highs, shape, dtype)
    if kind == "Discrete":
        return gymnasium.spaces.Discrete(int(space.n))
    if kind == "Tuple":
        return gymnasium.spaces.Tuple([_gymnasium_space(part) for part in space.spaces])
    return gymnasium.spaces.Dict({key: _gymnasium_space(part) for key, part in space.spaces.items()})


class GymnaxEnv(SuiteEnv):
    """A gymnax `Environment` with its params, stepped by `step_env` (no auto-reset): `terminated`
    is the env's own, the horizon `params.max_steps_in_episode` (see the module docstring)."""

    gamma = SUITE_GAMMA
    absorbing_reward = 0.0
    ends_early = True
    evaluation_columns = ("termination_rate", "episode_length")
    validation_episodes = 200

    def __init__(self, env, params=None, *, name: str | None = None):
        gymnax = _import_gymnax("a gymnax env")
        if isinstance(env, gymnax.wrappers.purerl.GymnaxWrapper):
            raise RewardRiskError(
                f"{type(env).__name__} is a gymnax wrapper: pass the Environment it wraps (rewardrisk "
                "flattens observations and resets episodes itself)"
            )
        if not isinstance(env, gymnax.environments.environment.Environment):
            raise RewardRiskError(f"expected a gymnax Environment, got {type(env).__name__}")
        self.suite = env
        self.default_params = env.default_params if params is None else params
        self.name = name or USER_PREFIX + type(env).__name__
        limit = getattr(self.default_params, "max_steps_in_episode", None)
        if limit is None or not math.isfinite(float(limit)) or int(limit) < 1:
            raise RewardRiskError(f"{self.name}: params.max_steps_in_episode must be a whole number >= 1, got {limit}")
        self.horizon = int(limit)
        self.action_space, self._suite_action = self._actions(env.action_space(self.default_params))
        space = env.observation_space(self.default_params)
        encode, low, high = _observation_encoder(space, self.name)
        self._encode = encode
        self.raw_observation_space = _gymnasium_space(space)
        self.observation_size = len(low) + 1
        self.observation_bounds = (low + (0.0,), high + (1.0,))

    @classmethod
    def from_id(cls, env_id: str, params: dict | None = None, **kwargs) -> GymnaxEnv:
        """`gymnax.make(env_id, **kwargs)`, its default params with `params`' fields replaced."""
        gymnax = _import_gymnax(GYMNAX_PREFIX + env_id)
        if env_id in DOWNLOADING:
            raise RewardRiskError(
                f"{GYMNAX_PREFIX}{env_id} downloads {DOWNLOADING[env_id]} when it is built, and rewardrisk "
                "never downloads: pass the env as an instance once its data is on disk"
            )
        if env_id not in gymnax.registered_envs:
            raise _unknown("gymnax", env_id, gymnax_ids())
        env, default = gymnax.make(env_id, **kwargs)
        if params:
            if not isinstance(params, dict):
                raise RewardRiskError(f"{GYMNAX_PREFIX}{env_id}: params must be a table of fields, got {params!r}")
            fields = sorted(default.__dataclass_fields__)
            unknown = sorted(set(params) - set(fields))
            if unknown:
                raise RewardRiskError(
                    f"{GYMNAX_PREFIX}{env_id}: params has no field {', '.join(unknown)}; "
                    f"its fields: {', '.join(fields)}"
                )
            default = default.replace(**params)
        made = cls(env, default, name=GYMNAX_PREFIX + env_id)
        values = {f: getattr(default, f) for f in sorted(default.__dataclass_fields__)}
        made.identity = {"id": env_id, "kwargs": kwargs, "params": values, "versions": _versions("gymnax")}
        return made

    def _actions(self, space) -> tuple[Box | Discrete, Callable]:
        """Our action space and the map of a policy's action to the suite's."""
        kind = type(space).__name__
        if kind == "Discrete":
            return Discrete(int(space.n)), lambda a: jnp.reshape(a, ()).astype(jnp.int32)
        if kind == "Box":
            low, high, shape = _box_bounds(space)
            return Box(low, high, (len(low),)), lambda a: jnp.reshape(a, shape).astype(jnp.float32)
        raise RewardRiskError(f"{self.name}: action space {kind} is not supported (Box, Discrete)")

    def _reset(self, key, params):
        obs, state = self.suite.reset_env(key, params)
        return SuiteState(state, self._encode(obs))

    def _step(self, key, inner, action, params):
        obs, state, reward, terminated, _ = self.suite.step_env(key, inner.env, self._suite_action(action), params)
        return SuiteState(state, self._encode(obs)), _scalar(reward, jnp.float32), _scalar(terminated, jnp.bool_)

    def _observe(self, inner, params):
        return inner.obs


# --- Brax -------------------------------------------------------------------------------------


def _import_brax(what: str):
    try:
        with quiet_brax():
            import brax.envs
    except ImportError:
        raise missing_extra(what, "brax") from None
    return brax.envs


def brax_names() -> list[str]:
    """Every Brax env `brax:NAME` builds."""
    return sorted(_import_brax("Brax envs")._envs)


@functools.cache
def _brax_env(name: str, frozen_kwargs: tuple):
    """Brax's env, built once per process (loading its model takes seconds; the env is stateless)."""
    brax_envs = _import_brax(BRAX_PREFIX + name)
    if name not in brax_envs._envs:
        raise _unknown("brax", name, brax_names())
    with quiet_brax():
        return brax_envs.get_environment(name, **dict(frozen_kwargs))


def _training_wrappers():
    from brax.envs import wrappers

    return wrappers.training


class BraxEnv(SuiteEnv):
    """A Brax `Env` without its training wrappers (time limit, auto-reset, vmap): its `done` is a
    termination, the horizon its `episode_length` (see the module docstring)."""

    gamma = SUITE_GAMMA
    absorbing_reward = 0.0
    ends_early = True
    evaluation_columns = ("termination_rate", "episode_length")
    validation_episodes = 50

    def __init__(self, env, *, name: str | None = None, episode_length: int | None = None):
        base = _import_brax("a Brax env").base
        env, wrapped_length = self._unwrapped(env)
        if not isinstance(env, base.Env):
            raise RewardRiskError(f"expected a Brax Env, got {type(env).__name__}")
        self.suite = env
        self.name = name or USER_PREFIX + type(env).__name__
        length = episode_length if episode_length is not None else wrapped_length or BRAX_EPISODE_LENGTH
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
            raise RewardRiskError(f"{self.name}: episode_length must be a whole number >= 1, got {length!r}")
        self.horizon = int(length)
        self.action_space = Box(-1.0, 1.0, (int(env.action_size),))
        obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs  # Brax's observation_size runs a reset
        if not hasattr(obs, "shape"):
            raise RewardRiskError(f"{self.name}: observations of type {type(obs).__name__} are not supported (arrays)")
        n_obs = int(np.prod(obs.shape))
        if len(obs.shape) != 1:
            self.raw_observation_space = gymnasium.spaces.Box(-np.inf, np.inf, obs.shape, np.float32)
        self.observation_size = n_obs + 1
        inf = float("inf")
        self.observation_bounds = ((-inf,) * n_obs + (0.0,), (inf,) * n_obs + (1.0,))
        dt = getattr(env, "dt", None)  # a PipelineEnv's control step; a user's Env may have none
        if dt is not None:
            self.frame_rate = 1.0 / float(dt)

    @classmethod
    def from_name(cls, name: str, episode_length: int = BRAX_EPISODE_LENGTH, **kwargs) -> BraxEnv:
        """`brax.envs.get_environment(name, backend="positional", **kwargs)` with horizon `episode_length`."""
        kwargs.setdefault("backend", BRAX_BACKEND)
        try:
            frozen = tuple(sorted(kwargs.items()))
            hash(frozen)
        except TypeError:
            raise RewardRiskError(f"{BRAX_PREFIX}{name}: env kwargs must be numbers, strings or booleans") from None
        made = cls(_brax_env(name, frozen), name=BRAX_PREFIX + name, episode_length=episode_length)
        made.identity = {
            "name": name,
            "kwargs": kwargs,
            "horizon": made.horizon,
            "versions": _versions("brax", "mujoco"),
        }
        return made

    @staticmethod
    def _unwrapped(env) -> tuple[Any, int | None]:
        """The env under Brax's training wrappers, and the episode length its `EpisodeWrapper` set."""
        wrappers = _training_wrappers()
        length = None
        while isinstance(env, (wrappers.EpisodeWrapper, wrappers.AutoResetWrapper, wrappers.VmapWrapper)):
            if isinstance(env, wrappers.EpisodeWrapper):
                if env.action_repeat != 1:
                    raise RewardRiskError(
                        f"an EpisodeWrapper with action_repeat {env.action_repeat}: pass the env it wraps"
                    )
                length = int(env.episode_length)
            env = env.env
        return env, length

    def _reset(self, key, params):
        return self.suite.reset(key)

    def _step(self, key, inner, action, params):
        nxt = self.suite.step(inner, jnp.asarray(action, jnp.float32))
        return nxt, _scalar(nxt.reward, jnp.float32), _scalar(nxt.done, jnp.float32) > 0.5

    def _observe(self, inner, params):
        return jnp.ravel(inner.obs)

    # --- pictures: MuJoCo's renderer on the model Brax loaded ----------------------------------------
    @property
    def renders(self) -> bool:  # type: ignore[override]
        return getattr(getattr(self.suite, "sys", None), "mj_model", None) is not None

    def picture(self, state):
        return state.inner.pipeline_state.q

    def torso_x(self, pictured) -> float:
        return float(pictured[0])

    def render_frames(self, pictured, width: int = 320, height: int = 240) -> list[np.ndarray]:
        return mujoco_frames(self.suite.sys.mj_model, pictured, width, height, self.name)


# --- by name and as instances -----------------------------------------------------------------


def make_suite_env(name: str, **kwargs) -> FunctionalEnv:
    """`brax:NAME` or `gymnax:ID` with its keyword arguments (see the module docstring)."""
    if name.startswith(BRAX_PREFIX):
        return BraxEnv.from_name(name[len(BRAX_PREFIX) :], **kwargs)
    return GymnaxEnv.from_id(name[len(GYMNAX_PREFIX) :], **kwargs)


def suite_instance(env, env_params=None) -> FunctionalEnv | None:
    """A gymnax `Environment` (with `env_params`, else its defaults) or a Brax `Env` as a functional
    env; None for anything else. Neither suite is imported here: an instance's is already."""
    if "gymnax" in sys.modules:
        gymnax = _import_gymnax("a gymnax env")
        if isinstance(env, (gymnax.environments.environment.Environment, gymnax.wrappers.purerl.GymnaxWrapper)):
            return GymnaxEnv(env, env_params)
    if "brax.envs" in sys.modules and isinstance(env, sys.modules["brax.envs"].base.Env):
        if env_params is not None:
            raise RewardRiskError("env_params is for a gymnax env; a Brax env carries its own")
        return BraxEnv(env)
    return None
