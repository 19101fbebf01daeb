"""Hand-built envs of the JAX suites (gymnax and Brax), as a user writes them, for tests/test_suites.py."""

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from flax import struct
from gymnax.environments import environment, spaces


@struct.dataclass
class WalkState(environment.EnvState):
    position: jax.Array


@struct.dataclass
class WalkParams(environment.EnvParams):
    max_steps_in_episode: int = 5
    goal: int = 2


class Walk(environment.Environment):
    """gymnax: action 1 steps forward, 0 stays; reward 1 + the position reached; reaching the goal
    terminates. Its own `step` would also end the episode at `max_steps_in_episode`."""

    @property
    def default_params(self):
        return WalkParams()

    def reset_env(self, key, params):
        state = WalkState(time=0, position=jnp.int32(0))
        return self.get_obs(state), state

    def step_env(self, key, state, action, params):
        position = state.position + action
        state = WalkState(time=state.time + 1, position=position)
        terminated = position >= params.goal
        return self.get_obs(state), state, 1.0 + position.astype(jnp.float32), terminated, {}

    def get_obs(self, state, params=None, key=None):
        return jnp.array([state.position], jnp.float32)

    def action_space(self, params=None):
        return spaces.Discrete(2)

    def observation_space(self, params):
        return spaces.Box(0.0, 10.0, (1,), jnp.float32)


class TupleActions(Walk):
    def action_space(self, params=None):
        return spaces.Tuple([spaces.Discrete(2), spaces.Discrete(2)])


@struct.dataclass
class GambleParams(environment.EnvParams):
    max_steps_in_episode: int = 20


class Gamble(environment.Environment):
    """gymnax, a risky and a safe way: action 0 pays 0.5 a step; action 1 pays 1 with probability
    0.9 and -3 otherwise (mean 0.6, more than the safe 0.5, but a tail of -3)."""

    @property
    def default_params(self):
        return GambleParams()

    def reset_env(self, key, params):
        state = environment.EnvState(time=0)
        return jnp.zeros(1, jnp.float32), state

    def step_env(self, key, state, action, params):
        risky = jnp.where(jax.random.uniform(key) < 0.1, -3.0, 1.0)
        reward = jnp.where(action == 1, risky, 0.5)
        return jnp.zeros(1, jnp.float32), environment.EnvState(time=state.time + 1), reward, jnp.bool_(False), {}

    def action_space(self, params=None):
        return spaces.Discrete(2)

    def observation_space(self, params):
        return spaces.Box(0.0, 1.0, (1,), jnp.float32)


class Rise(brax_base.Env):
    """Brax: the height rises by the action; reward 1 + the height reached; height 2 terminates."""

    def reset(self, rng):
        return brax_base.State(
            pipeline_state=None, obs=jnp.zeros(1), reward=jnp.zeros(()), done=jnp.zeros(()), metrics={}, info={}
        )

    def step(self, state, action):
        height = state.obs + action
        return state.replace(obs=height, reward=1.0 + height[0], done=(height[0] >= 2.0).astype(jnp.float32))

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "none"
