"""What the algorithms learn, end to end, with fixed seeds and stated tolerances.

Bandit: every risk algorithm, two seeds each, ends within 0.02 of the exact optimum
of its objective (closed form of the trained mean action against the best fixed
action). Bridge: risk-neutral PPO takes the short bridge, RCVaR-PPO the long one
(exact evaluation of the greedy policy). The optima are computed here from the
bandit's reward law, not by the library.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from rewardrisk.evaluation.tabular import classify, occupancy_distribution, policy_table
from rewardrisk.training import Trainer, paper_config, train


def bandit_objective(action, algo, level):
    """Exact objective of the fixed action a: the reward is Normal(x, sigma^2), x = 1 - |a|,
    sigma = sqrt(2) (x^2 + 1e-5)."""
    x = 1.0 - np.abs(np.clip(action, -1, 1))
    sigma = math.sqrt(2.0) * (x**2 + 1e-5)
    if algo.startswith("rmad"):
        return x - level * sigma * math.sqrt(2 / math.pi)  # E|Z - mu| = sigma sqrt(2 / pi)
    if algo.startswith("rcvar"):
        return x - sigma * stats.norm.pdf(stats.norm.ppf(level)) / level
    return x - level * sigma**2  # Mean-Volatility


def bandit_optimum(algo, level):
    grid = np.linspace(0, 1, 100_001)
    values = bandit_objective(grid, algo, level)  # vectorised over the actions
    return grid[values.argmax()], values.max()


def trained_mean_actions(result):
    trainer = Trainer(result.config)
    obs = trainer.env.observe(trainer.env.reset(jax.random.PRNGKey(0))[1])
    mode = jax.vmap(lambda p: trainer.policy.mode(trainer.policy.distribution(p, obs))[0])(result.state.policy_params)
    return np.abs(np.asarray(mode)).reshape(len(result.levels), len(result.seeds))


@pytest.mark.parametrize(
    "algo, level",
    [
        ("rmad-ppo", 0.58),  # one PPO and one TRPO algorithm in the default suite, every one in the slow one
        pytest.param("rmad-trpo", 0.73, marks=pytest.mark.slow),
        pytest.param("rcvar-ppo", 0.44, marks=pytest.mark.slow),
        ("rcvar-trpo", 0.62),
        pytest.param("trvo", 0.6, marks=pytest.mark.slow),
        pytest.param("mvpi-ppo", 2.0, marks=pytest.mark.slow),
    ],
)
def test_bandit_algorithms_reach_the_exact_optimum(algo, level):
    """From the initial mean action 0.8, 40k steps (a tenth of the paper's budget), two seeds.
    RMAD-TRPO with its default, first-order line search (docs/math.md §4.1)."""
    result = train(paper_config("bandit", algo, total_steps=40_000), [level], seeds=[0, 1], progress=False)
    best_action, best_value = bandit_optimum(algo, level)
    assert 0.15 < best_action < 0.75  # an interior optimum, away from the start 0.8
    for a in trained_mean_actions(result)[0]:
        gap = best_value - bandit_objective(a, algo, level)
        assert gap < 0.02, (algo, level, a, best_action, gap)


@pytest.mark.slow  # the risk-neutral limit; the default suite keeps the risk-averse ones
def test_risk_neutral_ppo_and_trpo_go_to_the_zero_action():
    for algo in ("ppo", "trpo"):
        result = train(paper_config("bandit", algo, total_steps=40_000), None, seeds=[0, 1], progress=False)
        assert np.all(trained_mean_actions(result) < 0.15), algo


@pytest.mark.slow  # a monotone sweep of levels; each level's optimum is checked in the default suite
def test_more_risk_aversion_means_a_safer_bandit_action():
    """rmad-ppo at lam 0, 0.58, 1.2 and 10 in one vmapped program: the mean action rises with lam."""
    result = train(
        paper_config("bandit", "rmad-ppo", total_steps=40_000), [0.0, 0.58, 1.2, 10.0], seeds=[0], progress=False
    )
    actions = trained_mean_actions(result)[:, 0]
    assert np.all(np.diff(actions) > 0.05), actions


def greedy_behaviour(result, i):
    trainer = Trainer(result.config)
    env = trainer.env
    params = jax.tree.map(lambda x: x[i], result.state.policy_params)
    table = policy_table(env.tabular_model(), trainer.policy, params, deterministic=True)
    r, w = occupancy_distribution(env.P, env.R, env.start, table, env.gamma, env.horizon)
    return classify(env, table), r, w


@pytest.mark.slow  # a learning check of 100k steps per run
def test_bridge_ppo_takes_the_short_bridge_and_rcvar_ppo_the_long_one():
    """The categorical policy in the loop. Risk-neutral, the short bridge is worth more
    (J 0.51 vs 0.37); at alpha 0.6, trained for the paper's budget (300k steps), the long one is
    (RCVaR -0.06 vs -0.35)."""
    from rewardrisk.risk import measures as m

    neutral = train(paper_config("bridge", "ppo", total_steps=100_000), None, seeds=[0, 1], progress=False)
    for i in range(2):
        kind, r, w = greedy_behaviour(neutral, i)
        assert kind["behaviour"] == "short-bridge", kind
        assert float(m.expected_reward(r, w)) > 0.45
    averse = train(paper_config("bridge", "rcvar-ppo"), [0.6], seeds=[0, 1], progress=False)
    for i in range(2):
        kind, r, w = greedy_behaviour(averse, i)
        assert kind["behaviour"] == "long-bridge", kind
        assert float(m.rcvar(r, w, 0.6)) > -0.1


def mean_semi_deviation(r, w, c):
    """A user's measure, J - c sqrt(E[((r - J)_-)^2]), with every expectation a sum over w."""
    J = jnp.sum(w * r, axis=-1, keepdims=True)
    return J[..., 0] - c * jnp.sqrt(jnp.sum(w * jnp.maximum(J - r, 0.0) ** 2, axis=-1))


@pytest.mark.slow  # a learning check; a custom objective's R~ is the closed form's in test_objectives
def test_a_custom_objective_trains_like_its_closed_form():
    """The user's measure gets R~ by autodiff; the library's Mean-sqrt-Semi-Volatility has the same
    measure in closed form. Trained with the same seeds they agree step by step, and both reach
    the exact optimum of J - sigma / sqrt(2) within 0.01."""
    from rewardrisk.envs import Bandit
    from rewardrisk.evaluation.optimum import closed_form_optimum
    from rewardrisk.risk import objectives as o
    from rewardrisk.rl import custom_algorithm

    config = paper_config("bandit", "ppo", total_steps=40_000)
    algo = custom_algorithm("ppo", lambda c: o.Custom(mean_semi_deviation, (c,)))
    custom = train(config, [1.0], seeds=[0], progress=False, algorithm=algo)
    library = train(config.replace(algo="mean-sqrt-semi-volatility-ppo"), [1.0], seeds=[0], progress=False)
    np.testing.assert_allclose(custom.metrics["objective"], library.metrics["objective"], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(trained_mean_actions(custom), trained_mean_actions(library), atol=1e-3)
    env, target = Bandit(), o.MeanSqrtSemiVolatility(1.0)
    best = closed_form_optimum(env, target)
    assert 0.45 < best["exact_action"] < 0.55
    gap = best["exact_value"] - float(env.closed_form(trained_mean_actions(custom)[0, 0], target))
    assert 0 <= gap < 0.01, gap
