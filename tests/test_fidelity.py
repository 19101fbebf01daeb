"""The objective trained is the objective reported (docs/math.md §1.2, §5.1).

A termination that the env does not declare absorbing is absorbing with reward 0 until the
horizon, in the statistics and in the advantages alike. Checked on a task whose episode length
the policy chooses: at every step the agent either quits (reward 1, the episode terminates) or
stays (reward 0.5). Every deterministic policy is a first quitting time q in 0..T (T: never), and
its occupancy distribution is written down here by hand: rewards 0.5 at k < q, 1 at k = q, and the
tail's 0 on the steps q + 1 .. T - 1, each step k weighted gamma^k. Under that distribution the
best policy stays until the last step and quits there (J = 0.580 for T = 5, gamma = 0.9), while
quitting at once has J = 1 / sum_k gamma^k = 0.244; renormalising a shortened episode's weights
instead would report J = 1 for it, the opposite ranking of what the gradient climbs.
"""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium import spaces

import rewardrisk
from rewardrisk.envs.base import Discrete, FunctionalEnv
from rewardrisk.evaluation.episodes import evaluate_episodes, occupancy_samples, rollout_episodes
from rewardrisk.evaluation.host import host_episodes

T, GAMMA, QUIT, STAY = 5, 0.9, 1.0, 0.5


class QuitOrStay(gymnasium.Env):
    """Action 0 quits (reward 1, terminated), action 1 stays (reward 0.5); no time limit of its own."""

    observation_space = spaces.Box(0.0, 1.0, (1,), np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        quit_ = int(action) == 0
        return np.zeros(1, np.float32), QUIT if quit_ else STAY, quit_, False, {}


class FunctionalQuitOrStay(FunctionalEnv):
    """The same task as a JAX env that declares nothing about its terminations."""

    name, horizon, gamma = "quit-or-stay", T, GAMMA
    action_space, observation_size, observation_bounds = Discrete(2), 2, ((0.0, 0.0), (1.0, 1.0))

    def _reset(self, key, params):
        return jnp.zeros(())

    def _step(self, key, inner, action, params):
        quit_ = action == 0
        return inner, jnp.where(quit_, QUIT, STAY), quit_

    def _observe(self, inner, params):
        return inner[None]


def occupancy_by_hand(q):
    """(r, w) of the policy that quits at step q (q = T: never), tail included, w summing to 1."""
    k = np.arange(T)
    r = np.where(k < q, STAY, np.where(k == q, QUIT, 0.0))  # steps after q are the tail's 0
    w = GAMMA**k
    return r, w / w.sum()


def mean_rmad_by_hand(q, lam):
    r, w = occupancy_by_hand(q)
    J = np.sum(w * r)
    return J - lam * np.sum(w * np.abs(r - J))


def quitting_time(agent):
    """The trained deterministic policy's first quitting step at each time remaining (T - k) / T."""
    obs = np.array([[0.0, (T - k) / T] for k in range(T)], np.float32)
    actions, _ = agent.predict(obs, deterministic=True)
    quits = np.flatnonzero(np.asarray(actions) == 0)
    return int(quits[0]) if quits.size else T


def test_the_library_reports_an_undeclared_termination_with_its_zero_tail():
    """The host evaluation of 'quit at once' and of 'quit at step 2' against the hand-made distribution."""
    env = rewardrisk.envs.as_env(QuitOrStay, horizon=T, gamma=GAMMA)
    assert env.absorbing_termination and env.absorbing_reward == 0.0
    for q in (0, 2):
        act = lambda key, obs, q=q: (np.round((1 - obs[:, -1]) * T) < q).astype(np.int64)  # noqa: E731
        eps = host_episodes(env, act, 4, seed=0)
        out = evaluate_episodes(eps.rewards, eps.lengths, GAMMA, horizon=T, absorbing_reward=eps.tail_reward)
        assert out["expected_reward"] == pytest.approx(mean_rmad_by_hand(q, 0.0), rel=1e-5)
        assert out["mean_rmad"] == pytest.approx(mean_rmad_by_hand(q, 0.5), rel=1e-5)
        if q == 0:  # one reward of 1, then the tail: J = 1 / sum_k gamma^k (renormalised it would be 1)
            assert out["expected_reward"] == pytest.approx((1 - GAMMA) / (1 - GAMMA**T), rel=1e-5)


def test_both_paths_occupancy_samples_draw_the_absorbing_tail():
    """The reward histograms' samples (docs/math.md §5) under 'quit at once': reward 1 at step 0, then
    the tail's 0, so a sample is 1 with probability 1 / sum_k gamma^k = 0.244. Tolerance: 4 sd of the
    share of independent draws."""
    p = (1 - GAMMA) / (1 - GAMMA**T)
    jax_env = FunctionalQuitOrStay()
    jax_episodes = rollout_episodes(jax_env, lambda key, obs: jnp.int32(0), jax.random.PRNGKey(0), 3)
    host_env = rewardrisk.envs.as_env(QuitOrStay, horizon=T, gamma=GAMMA)
    host_episodes_ = host_episodes(host_env, lambda key, obs: np.zeros(len(obs), np.int64), 3, seed=0)
    for env, episodes in ((jax_env, jax_episodes), (host_env, host_episodes_)):
        samples = occupancy_samples(env, episodes, GAMMA, 20_000, seed=0)
        assert set(np.unique(samples)) == {0.0, QUIT}
        assert abs(np.mean(samples == QUIT) - p) < 4 * np.sqrt(p * (1 - p) / len(samples))


@pytest.mark.parametrize(
    "path, algo, lam, weights",
    [("host", "ppo", None, "uniform"), ("jax", "rmad-ppo", 0.25, "uniform"), ("jax", "rmad-trpo", 0.25, "occupancy")],
)
def test_training_climbs_the_reported_objective_to_the_exact_optimum(path, algo, lam, weights):
    """PPO on the host (a gymnasium env with no declaration), RMAD-PPO and RMAD-TRPO (its line search,
    gamma^t-weighted surrogates) on the JAX path (a functional env with none): the training batch's
    J rises, and the trained policy's exact objective is the best of every policy's (within 1e-6).
    On renormalised weights J fell from 0.72 to 0.58 while PPO trained here. (At lam = 1/2, the edge
    of monotonicity, quitting at the last step gains only to second order over never quitting: lam
    0.25 keeps the optimum clear.)"""
    env = QuitOrStay if path == "host" else FunctionalQuitOrStay()
    level = {"lam": lam} if lam is not None else {}
    agent = rewardrisk.Agent(
        algo, env, horizon=T, gamma=GAMMA, batch_size=200, n_envs=8, seed=0, surrogate_weights=weights, **level
    )
    agent.learn(20_000, progress=False)
    J = np.asarray(agent.metrics["J"])
    assert J[-3:].mean() > J[:3].mean() + 0.1, J
    values = [mean_rmad_by_hand(q, lam or 0.0) for q in range(T + 1)]
    best = max(values)
    assert int(np.argmax(values)) == T - 1  # the best policy stays until the last step
    q = quitting_time(agent)
    assert mean_rmad_by_hand(q, lam or 0.0) >= best - 1e-6, q
    reported = agent.evaluate(episodes=8)
    assert reported["objective"] == pytest.approx(mean_rmad_by_hand(q, lam or 0.0), rel=1e-5)
    assert J[-1] == pytest.approx(mean_rmad_by_hand(q, 0.0), abs=0.02)  # the batch's J: nearly deterministic by now
