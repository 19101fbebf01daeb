"""GAE with docs/math.md §1.2's bootstraps, TRPO's pieces, and the RMAD-TRPO channels, by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewardrisk.errors import RewardRiskError
from rewardrisk.risk import objectives as o
from rewardrisk.rl.advantages import gae, tail_value
from rewardrisk.rl.algorithms import ALGORITHMS, get_algorithm
from rewardrisk.rl.networks import CategoricalPolicy, GaussianPolicy
from rewardrisk.rl.ppo import Batch
from rewardrisk.rl.trpo import TRPOConfig, conjugate_gradient, trpo_policy_step

pytestmark = pytest.mark.usefixtures("x64")


def col(x):
    return jnp.asarray(x, jnp.float64)[:, None, None]  # [T, E=1, C=1]


def test_gae_by_hand():
    """Steps: 0 ordinary, 1 terminates (absorbing tail worth 7), 2 reaches the
    horizon (no bootstrap), 3 is cut by the end of the rollout (critic's 50)."""
    rewards, values = col([1.0, 2.0, 3.0, 4.0]), col([10.0, 20.0, 30.0, 40.0])
    terminated = jnp.array([[False], [True], [False], [False]])
    truncated = jnp.array([[False], [False], [True], [False]])
    tails = col([0.0, 7.0, 0.0, 0.0])
    last = jnp.array([[50.0]])
    # gamma 0.5, lambda 1: deltas 1, -14.5, -27, -11; A0 = 1 + 0.5 * (-14.5)
    adv, targets = gae(rewards, values, last, terminated, truncated, tails, 0.5, 1.0)
    np.testing.assert_allclose(adv[:, 0, 0], [-6.25, -14.5, -27.0, -11.0])
    np.testing.assert_allclose(targets[:, 0, 0], [3.75, 5.5, 3.0, 29.0])
    adv, _ = gae(rewards, values, last, terminated, truncated, tails, 0.5, 0.5)
    np.testing.assert_allclose(adv[:, 0, 0], [1 + 0.25 * -14.5, -14.5, -27.0, -11.0])


def test_gae_keeps_a_float32_critics_type_beside_float64_tails():
    """Under x64 the tails' values are float64 (`discount_sum` of a Python gamma); the advantages
    and targets stay in the critic's float32, the float64 numbers rounded."""
    f32 = lambda x: col(x).astype(jnp.float32)  # noqa: E731
    rewards, values = f32([1.0, 2.0, 3.0, 4.0]), f32([10.0, 20.0, 30.0, 40.0])
    terminated = jnp.array([[False], [True], [False], [False]])
    truncated = jnp.array([[False], [False], [True], [False]])
    tails = col([0.0, 7.0, 0.0, 0.0])
    adv, targets = gae(rewards, values, jnp.array([[50.0]], jnp.float32), terminated, truncated, tails, 0.5, 1.0)
    assert adv.dtype == targets.dtype == jnp.float32
    np.testing.assert_allclose(adv[:, 0, 0], [-6.25, -14.5, -27.0, -11.0])
    np.testing.assert_allclose(targets[:, 0, 0], [3.75, 5.5, 3.0, 29.0])


def test_gae_cut_bootstraps_from_its_own_value_and_stops_the_trace():
    """A host env's own truncation at step 1 (not the horizon): bootstrap from the final
    observation's value 100, and the trace does not run back across the cut."""
    rewards, values = col([1.0, 2.0, 3.0]), col([10.0, 20.0, 30.0])
    no = jnp.zeros((3, 1), bool)
    cut = jnp.array([[False], [True], [False]])
    cut_values = col([0.0, 100.0, 0.0])
    last = jnp.array([[40.0]])
    # gamma 0.5, lambda 1: deltas 1 + 0.5 * 20 - 10 = 1, 2 + 0.5 * 100 - 20 = 32, 3 + 0.5 * 40 - 30 = -7
    adv, targets = gae(rewards, values, last, no, no, jnp.zeros_like(rewards), 0.5, 1.0, cut, cut_values)
    np.testing.assert_allclose(adv[:, 0, 0], [1 + 0.5 * 32, 32.0, -7.0])
    np.testing.assert_allclose(targets[:, 0, 0], [27.0, 52.0, 23.0])
    plain, _ = gae(rewards, values, last, no, no, jnp.zeros_like(rewards), 0.5, 1.0)
    np.testing.assert_allclose(
        plain[:, 0, 0], [1 + 0.5 * (2 + 0.5 * 30 - 20 + 0.5 * -7), 2 + 0.5 * 30 - 20 + 0.5 * -7, -7]
    )


def test_gae_channels_and_envs_are_independent():
    rng = np.random.default_rng(0)
    shape = (6, 3, 2)
    r, v = jnp.asarray(rng.normal(size=shape)), jnp.asarray(rng.normal(size=shape))
    last = jnp.asarray(rng.normal(size=shape[1:]))
    term = jnp.asarray(rng.uniform(size=shape[:2]) < 0.2)
    trunc = jnp.asarray(rng.uniform(size=shape[:2]) < 0.2) & ~term
    tails = jnp.asarray(rng.normal(size=shape))
    adv, _ = gae(r, v, last, term, trunc, tails, 0.9, 0.95)
    for e in range(3):
        for c in range(2):
            single, _ = gae(
                r[:, e : e + 1, c : c + 1],
                v[:, e : e + 1, c : c + 1],
                last[e : e + 1, c : c + 1],
                term[:, e : e + 1],
                trunc[:, e : e + 1],
                tails[:, e : e + 1, c : c + 1],
                0.9,
                0.95,
            )
            np.testing.assert_allclose(adv[:, e, c], single[:, 0, 0], rtol=1e-12)


def test_tail_value():
    # R~(r_abs) = 2 paid for L = 3 absorbing steps: 2 (1 + .5 + .25)
    np.testing.assert_allclose(tail_value(2.0, 0.5, 3), 3.5)
    np.testing.assert_allclose(tail_value(2.0, 0.5, 0), 0.0)


def test_conjugate_gradient_on_a_quadratic():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(8, 8))
    a = jnp.asarray(m @ m.T + 0.5 * np.eye(8))
    b = jnp.asarray(rng.normal(size=8))
    x = conjugate_gradient(lambda v: a @ v, b, iters=15)
    np.testing.assert_allclose(x, np.linalg.solve(np.asarray(a), np.asarray(b)), rtol=1e-6, atol=1e-8)


def _batch(policy, params, key, n=256, scale=100.0):
    k_obs, k_act, k_adv = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, (n, 3))
    dist = policy.distribution(params, obs)
    action = policy.sample(k_act, dist)
    adv = scale * jax.random.normal(k_adv, (n,))
    return Batch(obs, action, policy.log_prob(dist, action), adv, adv[:, None], jnp.zeros((n, 1)))


def _mean_surrogate(ratio, a):
    return jnp.mean(ratio * a[..., 0])


# one compiled TRPO step per policy for the line-search tests (op by op, a step is 200 compiles)
_trpo_step = jax.jit(trpo_policy_step, static_argnums=(0, 3, 4))
_GAUSSIAN = GaussianPolicy(2, log_std_init=-0.5)


@pytest.mark.parametrize("policy", [_GAUSSIAN, CategoricalPolicy(4)], ids=["gaussian", "categorical"])
@pytest.mark.parametrize("seed", range(4))
def test_line_search_never_exceeds_max_kl(policy, seed):
    key = jax.random.PRNGKey(seed)
    params = policy.init(key, 3)
    batch = _batch(policy, params, key)
    cfg = TRPOConfig(max_kl=0.003)
    surrogate = _mean_surrogate
    new, info = _trpo_step(policy, params, batch, cfg, surrogate)
    kl = jnp.mean(policy.kl(policy.distribution(params, batch.obs), policy.distribution(new, batch.obs)))
    assert float(kl) <= cfg.max_kl * (1 + 1e-6)
    np.testing.assert_allclose(float(kl), float(info["kl"]), rtol=1e-6, atol=1e-12)
    if info["step_accepted"]:
        old_value = surrogate(jnp.ones(256), batch.advantages)
        new_dist = policy.distribution(new, batch.obs)
        ratio = jnp.exp(policy.log_prob(new_dist, batch.action) - batch.log_prob)
        assert surrogate(ratio, batch.advantages) > old_value


def test_line_search_rejects_when_nothing_improves():
    params = _GAUSSIAN.init(jax.random.PRNGKey(0), 3)
    batch = _batch(_GAUSSIAN, params, jax.random.PRNGKey(1), scale=0.0)  # zero advantages: no strict improvement
    new, info = _trpo_step(_GAUSSIAN, params, batch, TRPOConfig(max_kl=0.003), _mean_surrogate)
    assert float(info["step_accepted"]) == 0.0
    jax.tree.map(np.testing.assert_array_equal, new, params)


def test_rmad_trpo_channels_direction_and_line_search_by_hand():
    algo = get_algorithm("rmad-trpo")
    assert algo.n_channels == 2 and algo.update == "trpo"
    obj = algo.make_objective(0.5)
    assert obj.two_channels and obj.n_channels == 2
    r = jnp.array([1.0, 4.0])
    stats = {"J": jnp.asarray(2.0), "psi": jnp.asarray(0.2)}
    # r - lam |r - J| = 1 - 0.5 * 1 and 4 - 0.5 * 2
    np.testing.assert_allclose(obj.channel_rewards(r, stats), [[1.0, 0.5], [4.0, 3.0]])
    adv = jnp.array([[1.0, 2.0], [3.0, -1.0]])  # columns: A (of r), A^lam (of r - lam |r - J|)
    np.testing.assert_allclose(obj.direction_advantage(adv, stats), [2.0 + 0.1 * 1.0, -1.0 + 0.1 * 3.0])
    ratio = jnp.array([1.1, 0.9])
    flipped = adv.at[:, 0].multiply(-1.0)  # A = -1, -3
    # the default, first-order: mean(ratio A^lam) + lam psi mean((ratio - 1) A) = 0.65 + 0.5 0.2 (0.1 - 0.3) / 2
    assert obj.line_search == "first-order"
    np.testing.assert_allclose(obj.surrogate(ratio, adv, stats), 0.65 - 0.01, rtol=1e-6)
    np.testing.assert_allclose(obj.surrogate(ratio, flipped, stats), 0.65 + 0.01, rtol=1e-6)
    # the bound: mean(ratio A^lam) - lam |mean((ratio - 1) A)| = (2.2 - 0.9) / 2 - 0.5 |0.1 - 0.3| / 2
    bound = algo.make_objective(0.5, line_search="bound")
    np.testing.assert_allclose(bound.surrogate(ratio, adv), 0.65 - 0.05, rtol=1e-6)
    # and with mean((ratio - 1) A) > 0 the absolute value gives the same
    np.testing.assert_allclose(bound.surrogate(ratio, flipped), 0.65 - 0.05, rtol=1e-6)
    assert get_algorithm("rmad-ppo").n_channels == 1


def test_rmad_trpo_line_search_penalty_is_zero_at_the_old_policy_whatever_the_batch_mean():
    """Delta J = 0 at theta_k (docs/math.md §4.1), in both line searches. On a batch with mean A = 2
    and no gain in A^lam, a step ratio = 1 + d (1, -1) has Delta J = -d: the bound changes by
    -lam |d| (rejected), the first-order estimate by -lam psi d, Mean-RMAD's own first-order change;
    the raw |mean(ratio A)| = 2 - d would have changed the bound by +lam d, accepting a step that
    gains nothing."""
    bound = get_algorithm("rmad-trpo").make_objective(0.5, line_search="bound")
    first = get_algorithm("rmad-trpo").make_objective(0.5)
    stats = {"psi": jnp.asarray(0.2)}
    adv = jnp.array([[1.0, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(bound.surrogate(jnp.ones(2), adv), 0.0)
    np.testing.assert_allclose(first.surrogate(jnp.ones(2), adv, stats), 0.0)
    for d in (0.01, 0.1, -0.05):
        ratio = 1.0 + d * jnp.array([1.0, -1.0])
        np.testing.assert_allclose(bound.surrogate(ratio, adv), -0.5 * abs(d), rtol=1e-5)
        assert bound.surrogate(ratio, adv) < bound.surrogate(jnp.ones(2), adv)  # the line search rejects it
        np.testing.assert_allclose(first.surrogate(ratio, adv, stats), -0.5 * 0.2 * d, rtol=1e-5)


def test_rmad_trpo_first_order_line_search_accepts_what_the_bound_rejects():
    """The bound's slope along a step is g_lam - lam |g_J|, Mean-RMAD's own g_lam + lam psi g_J
    (docs/math.md §4.1). With psi = 0, A = (1, -1), A^lam = (0.6, -0.6) and ratio = 1 + d (1, -1):
    Delta J = d, the lam-channel gains 0.6 d; at lam = 1.2 the bound changes by 0.6 d - 1.2 |d| < 0
    (rejected), the first-order estimate by 0.6 d (accepted), whose sign is Mean-RMAD's."""
    adv = jnp.array([[1.0, 0.6], [-1.0, -0.6]])
    stats = {"psi": jnp.asarray(0.0)}
    bound = get_algorithm("rmad-trpo").make_objective(1.2, line_search="bound")
    first = get_algorithm("rmad-trpo").make_objective(1.2)  # the default
    assert (bound.line_search, first.line_search) == ("bound", "first-order")
    ones = jnp.ones(2)
    for d in (0.05, -0.05):
        ratio = 1.0 + d * jnp.array([1.0, -1.0])
        np.testing.assert_allclose(
            bound.surrogate(ratio, adv, stats) - bound.surrogate(ones, adv, stats), 0.6 * d - 1.2 * abs(d), rtol=1e-5
        )
        np.testing.assert_allclose(
            first.surrogate(ratio, adv, stats) - first.surrogate(ones, adv, stats), 0.6 * d, rtol=1e-5
        )
    # with psi != 0 the first-order estimate adds lam psi Delta J
    ratio = 1.0 + 0.05 * jnp.array([1.0, -1.0])
    np.testing.assert_allclose(
        first.surrogate(ratio, adv, {"psi": jnp.asarray(-0.5)})
        - first.surrogate(ones, adv, {"psi": jnp.asarray(-0.5)}),
        0.6 * 0.05 - 1.2 * 0.5 * 0.05,
        rtol=1e-5,
    )
    with pytest.raises(RewardRiskError, match="line_search must be one of bound, first-order"):
        get_algorithm("rmad-trpo").make_objective(0.5, line_search="linear")


def test_single_channel_algorithms_use_the_transformed_reward():
    r = jnp.array([0.0, 1.0, 4.0])
    w = jnp.ones(3)
    for name in ("rmad-ppo", "rcvar-ppo", "rcvar-trpo", "trvo", "mvpi-ppo", "ppo", "trpo"):
        algo = ALGORITHMS[name]
        obj = algo.make_objective(0.4)
        stats = obj.stats(r, w)
        np.testing.assert_allclose(obj.channel_rewards(r, stats)[..., 0], obj.transform(r, stats))
        adv = jnp.array([[1.0, 9.0], [-2.0, 9.0], [0.5, 9.0]])  # a second column the one-channel path ignores
        np.testing.assert_allclose(obj.direction_advantage(adv, stats), [1.0, -2.0, 0.5])
        ratio = jnp.array([1.2, 0.5, 2.0])
        np.testing.assert_allclose(obj.surrogate(ratio, adv), (1.2 - 1.0 + 1.0) / 3)
    assert ALGORITHMS["rcvar-trpo"].make_objective(0.3, offset=False).offset is False
    assert ALGORITHMS["rcvar-trpo"].make_objective(0.3).offset is True  # the offset form by default
    start = ALGORITHMS["rcvar-ppo"].make_objective(0.2, curriculum_tau=8.0)  # iteration 0 by default
    np.testing.assert_allclose(start.alpha, 1.0)  # the curriculum starts at alpha = 1
    curriculum = ALGORITHMS["rcvar-ppo"].make_objective(0.2, iteration=8, curriculum_tau=8.0)
    np.testing.assert_allclose(curriculum.alpha, 0.6)  # 0.5 (1 - 0.2) + 0.2
    assert float(ALGORITHMS["rcvar-ppo"].make_objective(0.2, iteration=8).alpha) == 0.2  # no curriculum


def test_the_algorithm_table_is_every_objective_times_every_policy_update():
    from rewardrisk.risk.objectives import OBJECTIVES
    from rewardrisk.rl import UPDATES

    assert len(ALGORITHMS) == len(OBJECTIVES) * len(UPDATES)
    assert list(ALGORITHMS)[:8] == [
        "ppo",
        "trpo",
        "rmad-ppo",
        "rmad-trpo",
        "rcvar-ppo",
        "rcvar-trpo",
        "trvo",
        "mvpi-ppo",
    ]
    semi = ALGORITHMS["mean-sqrt-semi-volatility-trpo"]
    assert (semi.update, semi.risk_param, type(semi.make_objective(0.3)).__name__) == (
        "trpo",
        "beta",
        "MeanSqrtSemiVolatility",
    )
    assert ALGORITHMS["trvo"].objective_name == "mean_volatility"


def test_custom_algorithm_takes_any_level_and_objective():
    from rewardrisk.rl import custom_algorithm

    algo = custom_algorithm("ppo", lambda level: o.Custom(lambda r, w, c: jnp.sum(w * r) - c, (level,)))
    assert algo.name == "custom-ppo" and algo.risk_param == "level"
    np.testing.assert_allclose(algo.check_levels([-3.0, 7.0]), [-3.0, 7.0])
    obj = algo.make_objective(2.0)
    np.testing.assert_allclose(obj.value(jnp.array([1.0, 3.0]), jnp.ones(2)), 0.0)
    assert algo.update == "ppo" and custom_algorithm("trpo", lambda level: o.Neutral()).update == "trpo"
    with pytest.raises(RewardRiskError, match="^unknown policy update 'sgd'; valid: ppo, trpo$"):
        custom_algorithm("sgd", lambda level: o.Neutral())


def test_trainer_objective_follows_the_curriculum_scale():
    """The Bridge preset scales tau with the target: tau = 10 (1 - alpha)."""
    from rewardrisk.training import Trainer, paper_config

    trainer = Trainer(paper_config("bridge", "rcvar-ppo"))
    assert trainer.config.curriculum_scale == 10.0 and trainer.config.curriculum_tau is None
    for alpha, k in ((0.6, 4), (0.2, 8), (0.9, 1)):
        tau = 10 * (1 - alpha)
        expected = 0.5 ** (k / tau) * (1 - alpha) + alpha
        np.testing.assert_allclose(float(trainer.objective(alpha, k).alpha), expected, rtol=1e-6)
    np.testing.assert_allclose(float(trainer.objective(1.0, 3).alpha), 1.0)  # target 1: no curriculum
    fixed = Trainer(paper_config("bridge", "rcvar-ppo", curriculum_tau=2.0))
    np.testing.assert_allclose(float(fixed.objective(0.2, 2).alpha), 0.5 * 0.8 + 0.2, rtol=1e-6)
    short = Trainer(paper_config("bridge", "rcvar-ppo", curriculum_tau=0.5))  # a half-life under one iteration
    np.testing.assert_allclose(float(short.objective(0.2, 1).alpha), 0.25 * 0.8 + 0.2, rtol=1e-6)
    assert fixed.objective(0.2, 2).offset is True
    assert Trainer(paper_config("bridge", "rcvar-ppo", offset=False)).objective(0.2, 2).offset is False
    mad = Trainer(paper_config("bridge", "rmad-ppo"))
    np.testing.assert_allclose(float(mad.objective(0.3, 5).lam), 0.3)


def test_check_levels_refuses_what_an_algorithm_does_not_take():
    np.testing.assert_array_equal(get_algorithm("ppo").check_levels(None), [0.0])
    np.testing.assert_array_equal(get_algorithm("ppo").check_levels([]), [0.0])
    with pytest.raises(RewardRiskError, match="^algorithm ppo is risk-neutral and takes no risk parameter$"):
        get_algorithm("ppo").check_levels([0.5])
    for empty in (None, []):
        with pytest.raises(RewardRiskError, match=r"^algorithm rcvar-ppo needs --alpha \(one or more values\)$"):
            get_algorithm("rcvar-ppo").check_levels(empty)
    levels = get_algorithm("rcvar-ppo").check_levels([1, 0.5])
    assert levels.dtype == np.float64 and levels.tolist() == [1.0, 0.5]
    assert get_algorithm("rcvar-ppo").check_levels([1]).dtype == np.float64  # integers too
    with pytest.raises(RewardRiskError, match=r"alpha must lie in \(0, 1\]"):
        get_algorithm("rcvar-trpo").check_levels([0.5, 1.5])
    with pytest.raises(RewardRiskError, match="beta must be >= 0"):
        get_algorithm("mean-sqrt-volatility-ppo").check_levels([-1.0])


def test_unknown_algorithm_lists_valid_ones():
    with pytest.raises(RewardRiskError, match="valid: ppo, trpo, rmad-ppo"):
        get_algorithm("sac")


def test_one_level_parser_for_the_cli_the_agent_and_configs():
    """`Algorithm.levels` checks what a user gave, in the user's own spelling."""
    rmad, ppo = get_algorithm("rmad-ppo"), get_algorithm("ppo")
    assert rmad.levels(lam=0.5) == (0.5,) and rmad.levels(lam=[0.0, 0.25]) == (0.0, 0.25)
    assert ppo.levels() is None and ppo.levels(lam=[]) is None
    with pytest.raises(RewardRiskError, match=r"^algorithm rmad-ppo takes --lam, not --alpha$"):
        rmad.levels(alpha=[0.5], spelling="--{}")
    with pytest.raises(RewardRiskError, match=r"^algorithm ppo is risk-neutral and takes no risk level, not lam=$"):
        ppo.levels(lam=0.1, spelling="{}=")
    with pytest.raises(RewardRiskError, match=r"^algorithm rmad-ppo needs its risk level: lam \(one or more\)$"):
        rmad.levels()
    with pytest.raises(RewardRiskError, match=r"^lam must be a number or a list of numbers, got 'high'$"):
        rmad.levels(lam="high")
    with pytest.raises(RewardRiskError, match=r"lam must be >= 0"):
        rmad.levels(lam=[0.1, -1.0])
    with pytest.raises(RewardRiskError, match=r"^algorithm rmad-ppo takes --lam, not --alpha, --beta$"):
        rmad.levels(alpha=0.5, beta=[1.0], spelling="--{}")
    for bad in ((v for v in (0.1,)), [True], [0.2, "x"], [0.2, None]):  # no length; a bool; not numbers
        with pytest.raises(RewardRiskError, match=r"^lam must be a number or a list of numbers, got"):
            rmad.levels(lam=bad)
    assert rmad.levels(lam=np.array([0.5, 0.25], np.float32)) == (0.5, 0.25)  # numpy numbers are numbers
    assert rmad.levels(lam=0) == (0.0,) and isinstance(rmad.levels(lam=0)[0], float)
