"""The optimum of what a fixed-noise run trains (docs/math.md §6, docs/acceptance.md): the bandit's
stochastic policy Normal(mu, std^2), whose actions the env clips, scored exactly by quadrature, and
the main job's table marking each level within or outside the acceptance tolerance.

Monte Carlo references are numpy by hand: rewards drawn from the policy and the env, the measures
taken on the equally weighted draws; tolerances are 4 standard errors of each estimate."""

import numpy as np
import pandas as pd
import pytest

from rewardrisk.envs.bandit import closed_form_objective
from rewardrisk.envs.bandit_stochastic import stochastic_measures, stochastic_objective, stochastic_optimum
from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.store import reaches, summary
from rewardrisk.risk.objectives import Custom, RCVaR
from rewardrisk.rl import get_algorithm

pytestmark = pytest.mark.filterwarnings("ignore::rewardrisk.errors.CoherenceWarning")  # lam > 1/2 on purpose

pytestmark = pytest.mark.filterwarnings("ignore::rewardrisk.errors.CoherenceWarning")  # lam > 1/2 on purpose

STD = float(np.exp(-2.0))  # the bandit config's fixed policy std
N = 400_000


def draws(mu, seed=0):
    rng = np.random.default_rng(seed)
    a = np.clip(mu + STD * rng.standard_normal(N), -1.0, 1.0)
    x = 1.0 - np.abs(a)
    return x + np.sqrt(2.0) * (x**2 + 1e-5) * rng.standard_normal(N)


def by_hand(r, algo, level):
    """The measure of equally weighted draws: Mean-RMAD, RCVaR (the mean of the lowest alpha of them),
    Mean-Volatility, Mean-sqrt-volatility and Mean-sqrt-semi-volatility ((r - J)_- squared)."""
    if algo == "rmad-ppo":
        return r.mean() - level * np.abs(r - r.mean()).mean()
    if algo == "rcvar-ppo":
        return np.sort(r)[: int(level * len(r))].mean()
    if algo == "mean-sqrt-volatility-ppo":
        return r.mean() - level * r.std()
    if algo == "mean-sqrt-semi-volatility-ppo":
        return r.mean() - level * np.sqrt(np.mean(np.minimum(r - r.mean(), 0.0) ** 2))
    return r.mean() - level * r.var()


@pytest.mark.parametrize(
    "algo, level",
    [
        ("rmad-ppo", 0.73),
        ("rcvar-ppo", 0.44),
        ("trvo", 2.0),
        ("mean-sqrt-volatility-ppo", 0.8),
        ("mean-sqrt-semi-volatility-ppo", 0.8),
    ],
)
@pytest.mark.parametrize("mu", [0.3, 0.95])
def test_the_stochastic_objective_is_the_monte_carlo_one(algo, level, mu):
    r = draws(mu)
    objective = get_algorithm(algo).make_objective(level)
    expected = by_hand(r, algo, level)
    # 4 standard errors, from 20 independent batches of the same estimate
    errors = [by_hand(draws(mu, seed)[: N // 20], algo, level) for seed in range(1, 21)]
    tolerance = 4 * np.std(errors) / np.sqrt(20)
    assert float(stochastic_objective(mu, STD, objective)) == pytest.approx(expected, abs=tolerance)


def test_rcvar_at_alpha_one_is_j_and_other_objectives_are_refused():
    m = stochastic_measures(np.array([0.2, 0.7]), STD, alpha=1.0)
    np.testing.assert_array_equal(m["rcvar"], m["J"])  # RCVaR_1 is the mean, exactly
    assert "rcvar" not in stochastic_measures(0.2, STD)
    assert float(stochastic_objective(0.2, STD, RCVaR(alpha=1.0))) == float(stochastic_measures(0.2, STD)["J"])
    # the default noise floor is the bandit's 1e-5: RMAD -> sigma sqrt(2 / pi) as std -> 0
    sigma = np.sqrt(2.0) * (0.8**2 + 1e-5)
    assert float(stochastic_measures(0.2, 1e-7)["rmad"]) == pytest.approx(sigma * np.sqrt(2 / np.pi), abs=1e-6)
    custom = Custom(measure_fn=lambda r, w: (r * w).sum())
    with pytest.raises(RewardRiskError, match="^the bandit has no closed form for the objective 'custom'$"):
        stochastic_objective(0.2, STD, custom)


def test_the_stochastic_objective_tends_to_the_closed_form_as_the_noise_vanishes():
    for algo, level in [("rmad-ppo", 0.73), ("rcvar-ppo", 0.44), ("trvo", 2.0), ("ppo", None)]:
        objective = get_algorithm(algo).make_objective(level)
        for a in (0.2, 0.6):
            exact = float(closed_form_objective(a, objective))
            assert float(stochastic_objective(a, 1e-6, objective)) == pytest.approx(exact, abs=1e-5)


@pytest.mark.parametrize(
    "algo, level, mu_star",
    # the acceptance record's Monte Carlo mu* on a grid of 0.005 (docs/acceptance.md): 0.360, 0.390, 0.435
    [("rmad-ppo", 0.73, 0.364), ("rcvar-ppo", 0.62, 0.396), ("trvo", 0.6, 0.437)],
)
def test_mu_star_is_the_best_mean_action_of_the_fixed_noise_policy(algo, level, mu_star):
    objective = get_algorithm(algo).make_objective(level)
    best, value = stochastic_optimum(STD, objective)
    assert best == pytest.approx(mu_star, abs=0.001)
    assert value == pytest.approx(float(stochastic_objective(best, STD, objective)), abs=1e-12)
    around = stochastic_objective(np.array([best - 0.02, best + 0.02]), STD, objective)
    assert np.all(around < value)
    # below the deterministic optimum: the policy's own noise costs it
    assert value < np.max(closed_form_objective(np.linspace(0.0, 1.0, 1001), objective)) - 0.01


def test_mu_star_on_a_plateau_is_its_least_mean_action():
    """At lam 10 the best is to clip every action to 1 (reward 0, no spread): mu* is where the clip
    takes all but 1e-9 of the objective's plateau, about 1 + 6 std."""
    objective = get_algorithm("rmad-ppo").make_objective(10.0)
    best, value = stochastic_optimum(STD, objective)
    assert 1.0 + 5 * STD < best < 1.0 + 7 * STD
    assert value == pytest.approx(-10 * np.sqrt(2) * 1e-5 * np.sqrt(2 / np.pi), rel=1e-3)
    # the least mean within 1e-9 of the best, 1.7694 (the coarse grid's least was 1.78; the fine grid
    # reaches up to 1.80, every point of it from 1.7694 on within 1e-9)
    assert best == pytest.approx(1.7694, abs=1e-4)


def test_mu_star_at_the_kink_is_non_negative():
    """RCVaR at alpha 0.75: the best mean is just right of the kink of |a| at 0 (mu* = 0.0002); the
    objective is even in mu, so -0.0002 is as good, and the search keeps mu >= 0."""
    best, value = stochastic_optimum(STD, RCVaR(alpha=0.75))
    assert best == pytest.approx(0.0002, abs=1e-9)
    assert value > float(stochastic_objective(0.0, STD, RCVaR(alpha=0.75)))


def test_reaches_marks_the_optimum_the_run_trains_for():
    assert reaches(0.01, None) == "yes"
    assert reaches(0.02, 0.5) == "yes"
    assert reaches(0.174, 0.0) == "yes (mu*)"
    assert reaches(0.05, 0.03) == "no"
    assert reaches(0.05, float("nan")) == "no"
    assert reaches(float("nan"), 0.0) is None
    assert reaches(0.05, 0.03, tolerance=0.06) == "yes"
    frame = pd.DataFrame(
        {
            "algo": ["trvo"] * 2 + ["ppo"],
            "risk_param": ["beta", "beta", None],
            "level": [10.0, 10.0, None],
            "seed": [0, 1, 0],
            "status": ["done"] * 3,
            "objective": [0.0, 0.0, 0.97],
            "optimum": [0.174, 0.174, 1.0],
            "stochastic_gap": [0.001, 0.003, 0.2],
        }
    )
    assert summary(frame).reaches.tolist() == ["yes (mu*)", "no"]


def test_the_noise_floor_reaches_every_measure_and_mu_star():
    """With the reward's floor sigma = sqrt(2)(x^2 + 0.5), every action's reward spreads: RMAD at the
    std -> 0 limit is the closed form's, and mu* moves (Mean-RMAD at lam 1.2: from 0.581 to 0.629)."""
    objective = get_algorithm("rmad-ppo").make_objective(1.2)
    for a in (0.2, 0.7):
        exact = float(closed_form_objective(a, objective, noise_floor=0.5))
        assert float(stochastic_objective(a, 1e-6, objective, noise_floor=0.5)) == pytest.approx(exact, abs=1e-5)
    default, _ = stochastic_optimum(STD, objective)
    floored, value = stochastic_optimum(STD, objective, noise_floor=0.5)
    assert (default, floored) == (pytest.approx(0.581, abs=0.001), pytest.approx(0.629, abs=0.001))
    assert value == pytest.approx(float(stochastic_objective(floored, STD, objective, noise_floor=0.5)), abs=1e-12)


def test_mu_star_beyond_the_clip_at_a_small_std():
    """At std 0.001 and lam 30 the deterministic optimum is a = 0.985, but the policy's own noise there
    costs more than it earns: its mu* is past the clip, 1.0052, where the plateau starts (about 1 + 5
    std); the search reaches it because its grid runs to 1 + 8 std."""
    objective = get_algorithm("rmad-ppo").make_objective(30.0)
    best, value = stochastic_optimum(1e-3, objective)
    assert best == pytest.approx(1.0052, abs=2e-4)
    assert value > float(stochastic_objective(0.985, 1e-3, objective))
