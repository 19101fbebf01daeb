"""The functional environment API (gymnax-style), shared by every JAX-native env,
and the capabilities an env may offer to evaluation (docs/math.md §5-§6).

    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

`params` is a frozen pytree dataclass, so one compiled rollout serves every
parameterisation, and everything vmaps over keys and params. Episodes have a
fixed horizon T; `truncated` is True exactly at the horizon (docs/math.md §1.2:
nothing is bootstrapped there). A termination before the horizon is always
absorbing (docs/math.md §1.2): the tail pays `absorbing_reward` a step until the
horizon, 0 unless the env declares another (or overrides `tail_reward` when it
depends on the terminal state). An env whose episodes never terminate says so
with `absorbing_termination = False`, which spares its batches the tail samples.
Observations end with the "time remaining" feature (T - k) / T.

Capabilities (each None / False / empty unless an env has it):
  - `policy_family()`: a one-parameter family of fixed policies, brute-forced for the optimum;
  - `tabular_model()`: an exact model (P, R, start, named fixed policies), evaluated by DP;
  - `closed_form(action, objective)`: the exact objective of a fixed action, and
    `closed_form_measures(action)` its exact J, RMAD and volatility; with them,
    `stochastic_closed_form(mean, std, objective)`, the exact objective of the Gaussian policy
    Normal(mean, std^2), and `stochastic_optimum(std, objective)`, its best mean and value;
  - `renders`: it has pictures, `render_frames(pictured, width, height)` of what `picture(state)`
    keeps of each step's state (the Brax robots, by MuJoCo; a host env that renders `rgb_array`);
  - `holds_positions`, `reports_start_action`, `ends_early`: what its evaluation adds (the
    trading task's positions, the action at the start, the falls and episode lengths);
  - `evaluation_columns`: what its evaluations add to a sweep's index (a robot's
    `termination_rate`, `episode_length` and the mean of each of its `step_metrics`,
    per-step quantities of `step_info` such as the forward velocity);
  - `evaluation_params`, `evaluation_episode_count`, `evaluation_starts`: the episodes
    it is evaluated on (by default fresh resets of the training distribution; the
    trading task visits each of its validation days once);
  - `normalizable_observations`: whether a run may normalise its observations (gymnasium envs);
  - `single_instance`: one env a run, a user's instance that cannot be copied (gymnasium envs);
  - `appends_time_remaining`: the env's own observation lacks the time remaining, which the
    run appends (gymnasium envs: the `TimeRemaining` wrapper; the JAX suites' envs, `envs.suites`:
    their observation); a bundled JAX env's includes it;
  - `infinite_horizon`: a gymnasium env with no time limit, trained as an infinite-horizon task.
`Env` is the protocol the layers above program against, implemented by `FunctionalEnv`
and by `envs.host.HostEnv`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np


def time_remaining(time, horizon):
    """The time feature (T - k) / T of step k of an episode with horizon T (docs/math.md §1.2, §5.1): in
    the JAX envs' observations, the `TimeRemaining` wrapper's and a trained policy's."""
    return (horizon - time) / horizon


class EnvState(NamedTuple):
    """Every env's state: its own physical state plus the in-episode time index."""

    inner: Any
    time: jax.Array  # k, the 0-based index of the next step


@dataclasses.dataclass(frozen=True)
class Box:
    low: Any  # a float, or a tuple with one per component
    high: Any
    shape: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class Discrete:
    n: int


@dataclasses.dataclass(frozen=True)
class PolicyFamily:
    """Fixed policies indexed by one parameter: `actor(p)` is `act(key, obs) -> action`."""

    param_name: str
    grid: np.ndarray
    actor: Callable[[Any], Callable]


@dataclasses.dataclass(frozen=True, eq=False)
class TabularModel:
    """A finite MDP, exactly: transitions P[s, a, s'], rewards R[s, a, s'], the initial
    distribution, the observation of each (t, s), named fixed policies pi[s, a], and the
    states that count as a bad end (grass, ravine) and as the goal."""

    P: np.ndarray
    R: np.ndarray
    start: np.ndarray
    gamma: float
    horizon: int
    observations: np.ndarray  # [T, S, observation]
    policies: dict[str, np.ndarray]
    bad: np.ndarray  # [S] bool
    goal: np.ndarray  # [S] bool


@runtime_checkable
class Env(Protocol):
    """What the layers above see of a task, on either rollout path: a `FunctionalEnv` (stepped by
    `lax.scan` inside the training program) or an `envs.host.HostEnv` (a gymnasium env stepped on
    the host). Which path an env takes is its type; the rest are declared capabilities."""

    name: str
    action_space: Box | Discrete
    observation_size: int  # including the time-remaining feature
    horizon: int
    gamma: float
    absorbing_reward: float  # paid a step after a termination, until the horizon (docs/math.md §1.2)
    absorbing_termination: bool  # False: episodes end only at the horizon (no tails to count)
    evaluation_columns: tuple[str, ...]  # what its evaluations report beyond the measures
    renders: bool  # it has pictures of its episodes (`experiments.gait`)
    holds_positions: bool  # the trading task: the positions held on the validation days
    reports_start_action: bool  # the mean |action| at the start (the bandit, a Point Reacher's speed)
    ends_early: bool  # episodes can end before the horizon: falls, lengths, step metrics
    has_closed_form: bool  # `closed_form(action, objective)` and `closed_form_measures(action)`
    normalizable_observations: bool  # unbounded observations a run may normalise (`normalize_obs`)
    validation_episodes: int  # `rewardrisk train`'s default number of evaluation episodes
    single_instance: bool  # one env a run: a user's instance that cannot be copied
    appends_time_remaining: bool  # the env's own observation lacks the time feature the policy sees
    infinite_horizon: bool  # no time limit: its horizon is where gamma^k vanishes (docs/math.md §5.1)

    def policy_family(self) -> PolicyFamily | None: ...

    def tabular_model(self) -> TabularModel | None: ...


class FunctionalEnv:
    """Subclasses implement `_reset(key, params) -> inner`, `_step(...)`, `_observe(inner, params)`."""

    name: str
    action_space: Box | Discrete
    observation_size: int  # including the time-remaining feature
    observation_bounds: tuple[tuple[float, ...], tuple[float, ...]]  # (low, high) per component
    horizon: int
    gamma: float
    absorbing_reward: float = 0.0  # paid a step after a termination, until the horizon (docs/math.md §1.2)
    absorbing_termination: bool = True  # False: episodes end only at the horizon (no tails to count)
    step_metrics: tuple[str, ...] = ()  # the entries of `step_info`, averaged over evaluation episodes' steps
    default_params: Any = None

    def tail_reward(self, state: EnvState, params=None):
        """The reward paid at every step after a termination that ended in `state`."""
        return jnp.asarray(self.absorbing_reward, jnp.float32)

    # Capabilities (see the module docstring) ---------------------------------------------
    evaluation_columns: tuple[str, ...] = ()
    renders: bool = False
    holds_positions: bool = False
    reports_start_action: bool = False
    ends_early: bool = False
    has_closed_form: bool = False
    normalizable_observations: bool = False  # bounded observations, scaled by the env itself
    validation_episodes: int = 2000  # `rewardrisk train`'s default number of evaluation episodes
    single_instance: bool = False  # as many envs as a run asks for
    appends_time_remaining: bool = False  # the observation includes the time remaining
    infinite_horizon: bool = False  # a finite horizon, the task's own

    def policy_family(self) -> PolicyFamily | None:
        return None

    def tabular_model(self) -> TabularModel | None:
        return None

    # pictures (`renders`): what a frame keeps of a state, and the frames of those kept ------------
    frame_rate: float = 30.0  # steps a second of simulated time

    def picture(self, state: EnvState):
        raise NotImplementedError(f"{self.name} has no pictures")

    def render_frames(self, pictured, width: int = 320, height: int = 240) -> list[np.ndarray]:
        raise NotImplementedError(f"{self.name} has no pictures")

    def torso_x(self, pictured) -> float | None:
        return None

    def closed_form(self, action, objective) -> np.ndarray:
        raise NotImplementedError(f"{self.name} has no closed-form objective")

    def closed_form_measures(self, action) -> dict:
        raise NotImplementedError(f"{self.name} has no closed-form measures")

    def stochastic_closed_form(self, mean_action, std, objective) -> np.ndarray:
        raise NotImplementedError(f"{self.name} has no closed-form objective of a stochastic policy")

    def stochastic_optimum(self, std, objective) -> tuple[float, float]:
        raise NotImplementedError(f"{self.name} has no closed-form objective of a stochastic policy")

    @property
    def evaluation_params(self):
        return self.default_params

    def evaluation_episode_count(self, requested: int) -> int:
        return requested

    def evaluation_starts(self, key, n_episodes: int, params=None):
        """(obs, state) of the first step of `n_episodes` evaluation episodes, stacked."""
        return jax.vmap(lambda k: self.reset(k, params))(jax.random.split(key, n_episodes))

    def reset(self, key, params=None):
        params = self.default_params if params is None else params
        inner = self._reset(key, params)
        state = EnvState(inner=inner, time=jnp.zeros((), jnp.int32))
        return self.observe(state, params), state

    def step(self, key, state: EnvState, action, params=None):
        params = self.default_params if params is None else params
        inner, reward, terminated = self._step(key, state.inner, action, params)
        time = state.time + 1
        truncated = jnp.logical_and(time >= self.horizon, jnp.logical_not(terminated))
        new_state = EnvState(inner=inner, time=time)
        return (
            self.observe(new_state, params),
            new_state,
            reward,
            terminated,
            truncated,
            self.step_info(new_state, params),
        )

    def step_info(self, state: EnvState, params=None) -> dict:
        """Per-step quantities evaluation reports (`step_metrics`), read off the state a step reached."""
        return {}

    def observe(self, state: EnvState, params=None):
        params = self.default_params if params is None else params
        remaining = time_remaining(state.time, self.horizon).astype(jnp.float32)
        return jnp.concatenate(
            [jnp.atleast_1d(self._observe(state.inner, params)).astype(jnp.float32), remaining[None]]
        )

    # Subclass hooks --------------------------------------------------------------------
    def _reset(self, key, params):
        raise NotImplementedError

    def _step(self, key, inner, action, params):
        """-> (inner, reward, terminated)."""
        raise NotImplementedError

    def _observe(self, inner, params):
        raise NotImplementedError

    def clip_action(self, action):
        if isinstance(self.action_space, Box):
            as_bound = lambda b: jnp.asarray(b, jnp.float32) if isinstance(b, tuple) else b  # noqa: E731  (one per component)
            return jnp.clip(action, as_bound(self.action_space.low), as_bound(self.action_space.high))
        return action
