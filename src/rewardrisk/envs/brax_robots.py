"""The paper's noisy Hopper and Walker2d as JAX functional envs, simulated by Brax
(docs/math.md §5), so that the robots, the risk levels and the seeds train in one
compiled program.

    env = envs.make("hopper-brax")                        # backend "positional"
    env = envs.make("walker-brax", backend="generalized")   # or "mjx"

The paper's modifications are written once, as pure functions shared by both robots
(`envs.robot_rewards`), and mirror the host wrappers of `envs.wrappers`:
  - `noisy_action`: the env receives a + Normal(0, a^6) per component, clipped to [-1, 1];
  - `reward_noise`: +x or -x with probability 1/2, x = min(cap, cap mean(a^6)), a the
    agent's action (before the action noise);
  - `pybullet_costs`: PyBullet's electricity, stall-torque and joints-at-limit terms, computed
    from Brax's state as PyBullet's walkers compute them from theirs;
  - `hopper_reward`, `walker_reward`: Brax's alive and progress with those costs, at the paper's
    re-weighting and floor 0.5 for the Hopper and at PyBullet's own weights for Walker2d (§5);
  - a fall (Brax's unhealthy termination) is absorbing with reward 0 until the horizon
    (§1.2), horizon 500, gamma 0.999, the time remaining in the observation.

Brax is the `brax` extra (`pip install 'rewardrisk[brax]'`); it is imported when a
robot is built, not with `rewardrisk.envs`.
"""

from __future__ import annotations

import contextlib
import functools
import io
import warnings
from collections.abc import Callable
from importlib import metadata

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.envs.base import Box, EnvState, FunctionalEnv
from rewardrisk.envs.rendering import mujoco_frames
from rewardrisk.envs.robot_rewards import (
    REWARD_NOISE_CAP,
    hopper_reward,
    noisy_action,
    pybullet_costs,
    reward_noise,
    walker_reward,
)
from rewardrisk.errors import RewardRiskError, missing_extra

BACKENDS = ("positional", "generalized", "mjx")
HORIZON = 500
GAMMA = 0.999


# --- the envs ---------------------------------------------------------------------------------


@contextlib.contextmanager
def quiet_brax():
    """Brax warns on every model load that it is unmaintained, and MJX prints (to stdout, which
    `--json` owns) that an optional GPU package is missing; neither concerns a user of these envs."""
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.filterwarnings("ignore", message="Brax System, piplines and environments")
        yield


@functools.cache
def _brax_env(brax_name: str, backend: str):
    """Brax's env, built once per process: loading its model takes seconds, and the env object is
    stateless (pure reset and step functions of a fixed system)."""
    if backend not in BACKENDS:
        raise RewardRiskError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    try:
        with quiet_brax():
            import brax.envs
    except ImportError:
        raise missing_extra(f"{brax_name} in Brax", "brax") from None
    with quiet_brax():
        return brax.envs.get_environment(brax_name, backend=backend)


@functools.cache
def _observation_size(brax_name: str, backend: str) -> int:
    """Brax's own `observation_size` runs a reset op by op (1.5 s); its shape alone needs no run."""
    env = _brax_env(brax_name, backend)
    return int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1])


@functools.cache
def _actuated_joints(brax_name: str, backend: str):
    """(position addresses, velocity addresses, lower limits, upper limits) of the joints the
    actuators drive, in the actuators' order (PyBullet's `ordered_joints`), from Brax's model."""
    system = _brax_env(brax_name, backend).sys
    joint = np.asarray(system.actuator_trnid)[:, 0]
    low, high = np.asarray(system.jnt_range, np.float32)[joint].T
    return np.asarray(system.jnt_qposadr)[joint], np.asarray(system.jnt_dofadr)[joint], low, high


class BraxRobot(FunctionalEnv):
    """A Brax robot with the paper's noise (see the module docstring). The inner state is Brax's
    own `State` (physics, observation, reward components); `forward_velocity` is reported per step."""

    brax_name: str
    reward_terms: Callable  # (healthy, forward, work, stall, at_limit) -> reward: `hopper_reward`, `walker_reward`
    horizon = HORIZON
    gamma = GAMMA
    absorbing_reward = 0.0  # a fall
    ends_early = True
    evaluation_columns = ("termination_rate", "episode_length", "forward_velocity")
    step_metrics = ("forward_velocity",)  # averaged over the evaluation episodes' steps
    validation_episodes = 50  # the paper's; `rewardrisk train`'s default for the robots

    def __init__(self, backend: str = "positional", noise: bool = True, reward_noise_cap: float = REWARD_NOISE_CAP):
        self.backend = backend
        self.noise = bool(noise)
        self.reward_noise_cap = float(reward_noise_cap)
        self.brax = _brax_env(self.brax_name, backend)
        n_actions = self.brax.action_size
        self.action_space = Box(-1.0, 1.0, (n_actions,))
        n_obs = _observation_size(self.brax_name, backend)
        self.observation_size = n_obs + 1
        inf = float("inf")
        self.observation_bounds = ((-inf,) * n_obs + (0.0,), (inf,) * n_obs + (1.0,))
        self.joints = _actuated_joints(self.brax_name, backend)
        self.frame_rate = 1.0 / float(self.brax.dt)  # steps a second: Brax's control step is 8 ms on both robots

    def program_identity(self) -> dict:
        """What its traced programs are a function of (`compute.programs.describe`): the robot, its
        settings and the simulator's versions. Brax's env object is not plain data; without this the
        robots' training and evaluation programs were traced anew by every command (15 s for an
        evaluation's) instead of read back from disk."""
        return {
            "name": self.name,
            "backend": self.backend,
            "noise": self.noise,
            "reward_noise_cap": self.reward_noise_cap,
            "versions": {package: metadata.version(package) for package in ("brax", "mujoco")},
        }

    def _reset(self, key, params):
        return self.brax.reset(key)

    def _step(self, key, inner, action, params):
        k_action, k_reward = jax.random.split(key)
        a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        received = noisy_action(k_action, a) if self.noise else a
        nxt = self.brax.step(inner, received)
        reward = self._reward(nxt, received)
        if self.noise:
            reward = reward + reward_noise(k_reward, a, self.reward_noise_cap)
        return nxt, reward, nxt.done > 0.5

    def costs(self, state, received):
        """`pybullet_costs` of Brax's `state` after a step in which the robot received `received`."""
        q_address, qd_address, low, high = self.joints
        physics = state.pipeline_state
        return pybullet_costs(received, physics.q[q_address], physics.qd[qd_address], low, high)

    def _reward(self, state, received):
        """The robot's `reward_terms` of Brax's alive and progress and PyBullet's costs (docs/math.md §5)."""
        metrics = state.metrics
        return self.reward_terms(metrics["reward_healthy"], metrics["reward_forward"], *self.costs(state, received))

    def _observe(self, inner, params):
        return inner.obs

    def step_info(self, state: EnvState, params=None) -> dict:
        return {"forward_velocity": state.inner.metrics["x_velocity"]}

    # --- pictures -------------------------------------------------------------------------------
    renders = True

    def picture(self, state: EnvState):
        """What a frame shows of `state`: the joint positions q (the torso's x first)."""
        return state.inner.pipeline_state.q

    def torso_x(self, pictured) -> float:
        return float(pictured[0])

    def render_frames(self, pictured, width: int = 320, height: int = 240) -> list[np.ndarray]:
        """Frames [height, width, 3] (uint8) of the robot at each joint position of `pictured` [n, nq]
        (`envs.rendering.mujoco_frames`)."""
        return mujoco_frames(self.brax.sys.mj_model, pictured, width, height, self.name)


class HopperBrax(BraxRobot):
    name = "hopper-brax"
    brax_name = "hopper"
    reward_terms = staticmethod(hopper_reward)


class WalkerBrax(BraxRobot):
    name = "walker-brax"
    brax_name = "walker2d"
    reward_terms = staticmethod(walker_reward)
