"""The paper's modifications of the noisy robots in JAX (docs/math.md §5), as pure functions of
arrays: the action and reward noise, and the reward from a simulator's alive and progress terms
with PyBullet's walker costs. `envs.brax_robots` applies them to Brax's Hopper and Walker2d.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

REWARD_NOISE_CAP = 0.5
HOPPER_FLOOR = 0.5
JOINT_SPEED_SCALE = 0.1  # PyBullet's walkers see a joint's speed as 0.1 times its angular velocity
AT_LIMIT = 0.99  # ... and a joint at its limit beyond 0.99 of its range scaled to [-1, 1]


def noisy_action(key, action):
    """a + eps, eps ~ Normal(0, a^6) per component (std |a|^3), clipped to [-1, 1]; `action` in [-1, 1]."""
    eps = jnp.abs(action) ** 3 * jax.random.normal(key, action.shape, action.dtype)
    return jnp.clip(action + eps, -1.0, 1.0)


def reward_noise(key, action, cap=REWARD_NOISE_CAP):
    """s x with s = +-1 with probability 1/2 and x = min(cap, cap mean(a^6)), a the agent's action."""
    x = jnp.minimum(cap, cap * jnp.mean(action**6))
    return jnp.where(jax.random.bernoulli(key), x, -x)


def pybullet_costs(action, joint_position, joint_velocity, low, high):
    """PyBullet's walker cost terms of one step (docs/math.md §5), per actuated joint j:
    work = mean_j |a_j v_j| with v = 0.1 x angular velocity (its electricity cost is -2 work),
    stall = mean_j a_j^2 (its stall-torque cost -0.1 stall), and at_limit, the number of joints
    whose position scaled to [-1, 1] over [low, high] exceeds 0.99 in size (its cost -0.1 each).
    `action`: what the robot received; positions and velocities: after the step."""
    action = jnp.asarray(action, jnp.float32)
    speed = JOINT_SPEED_SCALE * joint_velocity
    scaled = 2.0 * (joint_position - low) / (high - low) - 1.0
    at_limit = jnp.sum(jnp.abs(scaled) > AT_LIMIT).astype(jnp.float32)
    return jnp.mean(jnp.abs(action * speed)), jnp.mean(action**2), at_limit


def hopper_reward(healthy, forward, work, stall, at_limit, floor=HOPPER_FLOOR):
    """max(floor, 2 healthy + 1.5 forward - 1.5 work - 0.05 stall - 0.1 at_limit): the paper's
    re-weighting of PyBullet's Hopper (alive x 2, progress x 1.5, electricity -1.5 and stall torque
    -0.05 where PyBullet has -2 and -0.1), floored so that a fall's 0 is the lowest reward (§5)."""
    return jnp.maximum(floor, 2.0 * healthy + 1.5 * forward - 1.5 * work - 0.05 * stall - 0.1 * at_limit)


def walker_reward(healthy, forward, work, stall, at_limit):
    """healthy + forward - 2 work - 0.1 stall - 0.1 at_limit: PyBullet's Walker2d weights (§5)."""
    return healthy + forward - 2.0 * work - 0.1 * stall - 0.1 * at_limit
