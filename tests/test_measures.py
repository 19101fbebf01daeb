"""Exact vectors worked by hand (docs/math.md §1-§2), batching, vmap and jit."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from rewardrisk.errors import CoherenceWarning, RewardRiskError
from rewardrisk.risk import measures as m

pytestmark = pytest.mark.usefixtures("x64")

R4 = np.array([1.0, 2.0, 3.0, 4.0])
U4 = np.ones(4)


def close(a, b, tol=1e-12):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)


def test_uniform_four_points():
    close(m.expected_reward(R4, U4), 2.5)
    close(m.rmad(R4, U4), 1.0)
    close(m.mean_sign_deviation(R4, U4), 0.0)
    close(m.volatility(R4, U4), 1.25)
    close(m.semi_rmad(R4, U4), 0.5)
    close(m.semi_volatility(R4, U4), 0.625)
    close(m.mean_rmad(R4, U4, 0.5), 2.0)
    close(m.mean_volatility(R4, U4, 2.0), 0.0)
    close(m.mean_sqrt_volatility(R4, U4, 1.0), 2.5 - math.sqrt(1.25))
    close(m.mean_sqrt_semi_volatility(R4, U4, 1.0), 2.5 - math.sqrt(0.625))


@pytest.mark.parametrize(
    "alpha, var, cvar",
    [
        (0.1, 1.0, 1.0),
        (0.25, 1.0, 1.0),  # cumulative weight reaches alpha exactly at the first point
        (0.26, 2.0, 2.0 - (0.25 * 1.0) / 0.26),
        (0.375, 2.0, (0.25 * 1 + 0.125 * 2) / 0.375),  # mean of the lowest 37.5 %
        (0.5, 2.0, 1.5),
        (1.0, 4.0, 2.5),  # RCVaR_1 is the mean
    ],
)
def test_rvar_rcvar_uniform(alpha, var, cvar):
    close(m.rvar(R4, U4, alpha), var)
    close(m.rcvar(R4, U4, alpha), cvar)


def test_ties_and_atoms():
    r = jnp.array([5.0, 0.0, 1.0, 0.0])  # an atom of mass 1/2 at 0, unsorted
    w = jnp.ones(4)
    close(m.rvar(r, w, 0.4), 0.0)
    close(m.rvar(r, w, 0.5), 0.0)
    close(m.rvar(r, w, 0.51), 1.0)
    close(m.rcvar(r, w, 0.5), 0.0)
    close(m.rcvar(r, w, 0.75), 1.0 / 3.0)
    close(m.rcvar(r, w, 0.6), (0.5 * 0.0 + 0.1 * 1.0) / 0.6)  # mean of the lowest 60 %
    close(m.mean_sign_deviation(r, w), (1 + -1 + -1 + -1) / 4)  # J = 1.5


def test_unnormalised_weights():
    r = jnp.array([-1.0, 0.0, 3.0])
    w = jnp.array([2.0, 1.0, 1.0])  # normalised: 1/2, 1/4, 1/4
    close(m.expected_reward(r, w), 0.25)
    close(m.rmad(r, w), 1.375)
    close(m.mean_sign_deviation(r, w), -0.5)
    close(m.volatility(r, w), 2.6875)
    close(m.rvar(r, w, 0.5), -1.0)
    close(m.rcvar(r, w, 0.5), -1.0)
    close(m.rcvar(r, w, 0.6), -0.5 / 0.6)
    close(m.rvar(r, 10 * w, 0.6), 0.0)  # scale-free in w


def test_rvar_rounding_of_cumulative_weights():
    # ten weights of 0.1 sum in floating point to 0.30000000000000004 or 0.2999...
    r = jnp.arange(10.0)
    w = jnp.full(10, 0.1)
    for i in range(1, 11):
        close(m.rvar(r, w, i / 10), i - 1.0)


def _rvar_by_definition(r, w, alpha):
    """The lower alpha-quantile by its definition (docs/math.md §2): a stable argsort, then running
    sums of the weights in r's precision (whole-number weights, so that every sum is exact)."""
    order = np.argsort(r, kind="stable")
    cum = np.cumsum(w[order]).astype(r.dtype)
    slack = r.dtype.type(16 * np.finfo(r.dtype).eps)
    return r[order][np.argmax(cum / cum[-1] >= r.dtype.type(alpha) - slack)]


@settings(max_examples=200)  # also under `make mutate`, whose verdicts for _rvar rest on these examples
@given(
    st.lists(
        st.tuples(st.sampled_from([-2.0, -1.0, -0.0, 0.0, 0.5, 3.0]) | st.floats(-10, 10, width=32), st.integers(0, 4)),
        min_size=1,
        max_size=40,
    ),
    st.floats(2**-20, 1.0, width=32),
    st.sampled_from([np.float32, np.float64]),
)
def test_rvar_is_the_lower_quantile_by_its_definition(pairs, alpha, dtype):
    """Ties, zero weights, both zeros, either precision: the sorted integer keys and the bisection
    give the value a stable argsort and running sums give."""
    r = np.array([v for v, _ in pairs], dtype)
    w = np.array([c for _, c in pairs], dtype)
    assume(w.sum() > 0)
    got = m.rvar.raw(jnp.asarray(r), jnp.asarray(w), alpha)
    assert got.dtype == dtype
    assert float(got) == float(_rvar_by_definition(r, w, alpha))


def test_rvar_sorts_nan_last_and_its_gradient_reaches_the_sample_it_returns():
    for nan in (np.nan, -np.nan):  # either sign bit
        r, w = jnp.array([1.0, nan, -2.0, 0.5]), jnp.ones(4)
        assert [float(m.rvar(r, w, a)) for a in (0.25, 0.5, 0.75)] == [-2.0, 0.5, 1.0]
        assert np.isnan(m.rvar(r, w, 1.0))  # as in jnp.sort, a NaN is the largest value
    r = jnp.array([3.0, -1.0, 2.0, 5.0, 2.0])
    np.testing.assert_array_equal(jax.grad(lambda r: m.rvar(r, jnp.ones(5), 0.5))(r), [0, 0, 1, 0, 0])  # the first 2
    levels = jax.jacobian(lambda r: m.rvar(r[None], jnp.ones((1, 5)), jnp.array([0.2, 1.0])))(r)
    np.testing.assert_array_equal(levels, [[0, 1, 0, 0, 0], [0, 0, 0, 1, 0]])
    np.testing.assert_array_equal(jax.grad(lambda w: m.rvar(r, w, 0.5))(jnp.ones(5)), np.zeros(5))


def test_rvar_slack_is_sixteen_ulps_of_one():
    """Two float32 samples of weight 1/2: the first value is reached while alpha <= 1/2 + 16 eps."""
    r, w = jnp.array([0.0, 1.0], jnp.float32), jnp.ones(2, jnp.float32)
    eps = float(jnp.finfo(jnp.float32).eps)
    assert [float(m.rvar(r, w, 0.5 + k * eps)) for k in (15.5, 16.0, 16.5)] == [0.0, 0.0, 1.0]


def test_zero_weight_samples_are_ignored():
    r = jnp.array([-100.0, 1.0, 2.0, 100.0])
    w = jnp.array([0.0, 1.0, 1.0, 0.0])
    close(m.expected_reward(r, w), 1.5)
    close(m.rvar(r, w, 0.01), 1.0)
    close(m.rcvar(r, w, 0.5), 1.0)
    close(m.entropic(r, w, 1.0), -math.log(0.5 * (math.exp(-1) + math.exp(-2))))


def test_entropic():
    r = jnp.array([0.0, math.log(2.0)])
    close(m.entropic(r, jnp.ones(2), 1.0), -math.log(0.75))
    # a batch of two samples: each row on its own, -log mean(exp(-r))
    batch = jnp.array([[0.0, math.log(2.0)], [1.0, 3.0]])
    np.testing.assert_allclose(
        m.entropic(batch, jnp.ones((2, 2)), 1.0),
        [-math.log(0.75), -math.log((math.exp(-1) + math.exp(-3)) / 2)],
        rtol=1e-6,
    )
    # large theta tends to the minimum, small theta to the mean; stable for huge theta
    close(m.entropic(R4, U4, 1e4), 1.0 + math.log(4) / 1e4, tol=1e-9)
    close(m.entropic(R4, U4, 1e-6), 2.5, tol=1e-5)


def test_return_based():
    g = jnp.array([4.0, 1.0, 3.0, 2.0])
    close(m.return_mean(g), 2.5)
    close(m.return_mad(g), 1.0)
    close(m.return_mean_mad(g, 0.5), 2.0)
    close(m.return_variance(g), 1.25)
    close(m.return_mean_variance(g, 1.0), 1.25)
    close(m.return_var(g, 0.25), 1.0)
    close(m.return_cvar(g, 0.5), 1.5)
    close(m.return_semi_variance(g), 0.625)
    close(m.return_std(g), math.sqrt(1.25))
    close(m.discounted_returns(jnp.array([[1.0, 1.0, 1.0], [0.0, 0.0, 4.0]]), 0.5), [1.75, 1.0])


def test_batch_dimensions_and_broadcast_parameters():
    r = jnp.stack([R4, 2 * R4, R4 - 1])
    w = jnp.ones((3, 4))
    close(m.expected_reward(r, w), [2.5, 5.0, 1.5])
    close(m.rcvar(r, w, jnp.array([0.5, 0.5, 1.0])), [1.5, 3.0, 1.5])
    close(m.mean_rmad(r, w, 0.5), [2.0, 4.0, 1.0])
    close(m.rvar(R4[None], U4[None], jnp.array([0.25, 0.5, 1.0])), [1.0, 2.0, 4.0])
    close(m.rvar(R4, U4, jnp.array([0.25, 0.5, 1.0])), [1.0, 2.0, 4.0])  # one sample, three levels


def test_vmap_over_risk_parameters_and_samples():
    lams = jnp.array([0.0, 0.25, 0.5])
    close(jax.vmap(m.mean_rmad, (None, None, 0))(R4, U4, lams), 2.5 - lams)
    alphas = jnp.array([0.25, 0.5, 1.0])
    close(jax.vmap(m.rcvar, (None, None, 0))(R4, U4, alphas), [1.0, 1.5, 2.5])
    batch = jnp.stack([R4, R4 + 1])
    close(jax.vmap(m.rcvar, (0, None, None))(batch, U4, 0.5), [1.5, 2.5])


def test_jit():
    f = jax.jit(lambda r, w, a, lam: (m.rcvar(r, w, a), m.mean_rmad(r, w, lam)))
    cvar, mr = f(R4, U4, 0.5, 0.5)
    close(cvar, 1.5)
    close(mr, 2.0)


def test_float32_default_dtype():
    with jax.enable_x64(False):
        cvar = m.rcvar(np.array([1, 2, 3, 4]), np.ones(4), 0.5)  # integer rewards: measured as floats
        assert cvar.dtype == jnp.float32 and float(cvar) == 1.5


def test_a_float32_sample_keeps_float32_and_its_own_rounding_slack_under_x64():
    """With 64-bit mode on, a float32 sample's measures stay float32, and the quantile's slack is
    float32's: eight weights of 0.7, normalised and summed in float32, reach 6/8 only within an ulp,
    and alpha = 0.75 still picks the sixth value."""
    r, w = jnp.arange(8, dtype=jnp.float32), jnp.full(8, 0.7, jnp.float32)
    cum = jnp.cumsum(m.normalise(w))
    assert float((cum / cum[-1:])[5]) < 0.75  # the rounding the slack absorbs
    assert float(m.rvar(r, w, 0.75)) == 5.0
    cvar = m.rcvar(r, w, 0.75)
    assert cvar.dtype == jnp.float32
    np.testing.assert_allclose(float(cvar), 2.5, rtol=1e-6)  # (0 + 1 + ... + 5) / 6
    assert m.expected_reward(r, np.ones(8)).dtype == jnp.float32  # float64 weights take the rewards' type


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan")])
def test_bad_alpha(alpha):
    with pytest.raises(RewardRiskError, match=r"alpha must lie in \(0, 1\]"):
        m.rcvar(R4, U4, alpha)


def test_bad_lam_beta_theta():
    with pytest.raises(RewardRiskError, match="lam must be >= 0"):
        m.mean_rmad(R4, U4, -0.1)
    with pytest.raises(RewardRiskError, match="beta must be >= 0"):
        m.mean_volatility(R4, U4, -1.0)
    with pytest.raises(RewardRiskError, match="theta must be > 0"):
        m.entropic(R4, U4, 0.0)


def test_lam_above_half_warns():
    with pytest.warns(CoherenceWarning, match="no longer coherent"):
        m.mean_rmad(R4, U4, 0.6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m.mean_rmad(R4, U4, 0.5)


def test_discounted_returns_of_one_episode_of_a_batch_and_of_a_grid_keep_the_rewards_float_type():
    one = m.discounted_returns(jnp.array([1.0, 2.0, 4.0]), 0.5)
    assert float(one) == pytest.approx(1 + 1 + 1)
    grid = np.arange(24.0).reshape(2, 3, 4)
    expected = np.sum(grid * 0.9 ** np.arange(4), -1)
    np.testing.assert_allclose(m.discounted_returns(jnp.asarray(grid), 0.9), expected, rtol=1e-6)
    with jax.enable_x64(True):
        assert m.discounted_returns(jnp.ones((2, 3), jnp.float32), 0.9).dtype == jnp.float32
