"""Transformed rewards (docs/math.md §3): closed form = autodiff = finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewardrisk.errors import CoherenceWarning, RewardRiskError
from rewardrisk.risk import measures as m
from rewardrisk.risk import objectives as o

pytestmark = pytest.mark.usefixtures("x64")


def sample(seed=0, n=9):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.normal(size=n)), jnp.asarray(rng.uniform(0.1, 1.0, size=n))


def all_objectives():
    return [
        o.Neutral(),
        o.MeanRMAD(0.0),
        o.MeanRMAD(0.37),
        o.RCVaR(0.3),
        o.RCVaR(1.0),
        o.MeanVolatility(0.8),
        o.MeanSqrtVolatility(0.6),
        o.MeanSqrtSemiVolatility(0.9),
    ]


@pytest.mark.parametrize("obj", all_objectives(), ids=lambda ob: f"{ob.name}{ob.params}")
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_closed_form_equals_autodiff_exactly(obj, seed):
    r, w = sample(seed)
    closed = obj.transform(r, obj.stats(r, w))
    np.testing.assert_allclose(closed, obj.transform_autodiff(r, w), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("obj", all_objectives(), ids=lambda ob: f"{ob.name}{ob.params}")
def test_closed_form_matches_finite_differences(obj):
    """R~(r_i) = d eta / d w_i of the raw sum form at sum w = 1; the normalised
    measure's derivative is the same up to the common constant sum_j w_j R~_j."""
    r, w = sample(3)
    w = w / w.sum()
    closed = np.asarray(obj.transform(r, obj.stats(r, w)))
    eps = 1e-6
    raw_fd, norm_fd = [], []
    for i in range(len(r)):
        e = jnp.zeros_like(w).at[i].set(eps)
        raw_fd.append((obj._raw(r, w + e) - obj._raw(r, w - e)) / (2 * eps))
        norm_fd.append((obj.value(r, w + e) - obj.value(r, w - e)) / (2 * eps))
    np.testing.assert_allclose(raw_fd, closed, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(norm_fd, closed - np.sum(np.asarray(w) * closed), rtol=1e-6, atol=1e-6)


def test_rcvar_offset_variants_differ_by_rho():
    r, w = sample(4)
    with_offset, without = o.RCVaR(0.4), o.RCVaR(0.4, offset=False)
    rho = m.rvar(r, w, 0.4)
    diff = with_offset.transform(r, with_offset.stats(r, w)) - without.transform(r, without.stats(r, w))
    np.testing.assert_allclose(diff, jnp.full_like(r, rho), rtol=1e-14)
    np.testing.assert_allclose(
        without.transform_autodiff(r, w) - rho, without.transform(r, without.stats(r, w)), atol=1e-12
    )


@pytest.mark.parametrize("obj", all_objectives(), ids=lambda ob: f"{ob.name}{ob.params}")
def test_transform_at_other_rewards(obj):
    """R~ at rewards outside the batch (e.g. an absorbing reward) as a zero-weight atom."""
    r, w = sample(5)
    at = jnp.array([-3.0, 0.1, 2.5])
    np.testing.assert_allclose(obj.transform_autodiff(r, w, at=at), obj.transform(at, obj.stats(r, w)), atol=1e-12)


def test_custom_measure_from_library_matches_closed_form():
    r, w = sample(6)
    for custom, closed in [
        (o.Custom(m.mean_rmad, (0.3,)), o.MeanRMAD(0.3)),
        (o.Custom(m.rcvar, (0.25,)), o.RCVaR(0.25)),
        (o.Custom(m.mean_volatility, (2.0,)), o.MeanVolatility(2.0)),
    ]:
        np.testing.assert_allclose(custom.value(r, w), closed.value(r, w), rtol=1e-14)
        np.testing.assert_allclose(
            custom.transform(r, custom.stats(r, w)), closed.transform(r, closed.stats(r, w)), atol=1e-12
        )


def test_custom_user_measure_normalising_itself_is_right_up_to_a_constant():
    def mean_minus_half_mad(r, w):  # the user normalises inside
        p = w / w.sum()
        j = jnp.sum(p * r)
        return j - 0.5 * jnp.sum(p * jnp.abs(r - j))

    r, w = sample(7)
    user = o.Custom(mean_minus_half_mad)
    ours = o.MeanRMAD(0.5)
    diff = user.transform(r, user.stats(r, w)) - ours.transform(r, ours.stats(r, w))
    np.testing.assert_allclose(diff, jnp.full_like(diff, diff[0]), atol=1e-12)


def test_custom_entropic_closed_form():
    r, w = sample(8)
    theta = 1.7
    p = np.asarray(w / w.sum())
    expected = -np.exp(-theta * np.asarray(r)) / (theta * np.sum(p * np.exp(-theta * np.asarray(r))))
    obj = o.Custom(m.entropic, (theta,))
    np.testing.assert_allclose(obj.transform(r, obj.stats(r, w)), expected, rtol=1e-12)


def test_vmap_over_risk_levels_and_jit():
    r, w = sample(9)
    lams = jnp.array([0.0, 0.2, 0.5])
    obj = o.MeanRMAD(lams)
    values = jax.jit(jax.vmap(lambda ob: ob.value(r, w)))(obj)
    np.testing.assert_allclose(values, [float(m.mean_rmad(r, w, lam)) for lam in lams], rtol=1e-12)
    transformed = jax.vmap(lambda ob: ob.transform(r, ob.stats(r, w)))(obj)
    assert transformed.shape == (3, 9)
    np.testing.assert_allclose(transformed[1], o.MeanRMAD(0.2).transform(r, o.MeanRMAD(0.2).stats(r, w)), rtol=1e-12)
    alphas = jnp.array([0.1, 0.5, 1.0])
    cvars = jax.vmap(lambda ob: ob.value(r, w))(o.RCVaR(alphas))
    np.testing.assert_allclose(cvars, [float(m.rcvar(r, w, a)) for a in alphas], rtol=1e-12)


def test_closed_form_batched_samples():
    r = jnp.stack([sample(10)[0], sample(11)[0]])
    w = jnp.stack([sample(10)[1], sample(11)[1]])
    obj = o.MeanSqrtSemiVolatility(0.5)
    np.testing.assert_allclose(obj.transform(r, obj.stats(r, w)), obj.transform_autodiff(r, w), atol=1e-12)


def test_degenerate_sample_no_nan():
    r, w = jnp.ones(4), jnp.ones(4)
    for obj in all_objectives():
        assert np.all(np.isfinite(obj.transform(r, obj.stats(r, w))))


def test_alpha_curriculum():
    alpha_bar, tau = 0.2, 10 * (1 - 0.2)
    np.testing.assert_allclose(o.alpha_curriculum(0, alpha_bar, tau), 1.0)
    np.testing.assert_allclose(o.alpha_curriculum(tau, alpha_bar, tau), 0.6)
    np.testing.assert_allclose(o.alpha_curriculum(1e6, alpha_bar, tau), alpha_bar)
    ks = jnp.arange(50)
    assert np.all(np.diff(np.asarray(o.alpha_curriculum(ks, alpha_bar, tau))) < 0)


def test_two_channels_on_a_rollout_shaped_batch():
    """Training passes rewards as [T, E]: the channels stack last, [T, E, 2]."""
    obj = o.MeanRMAD(0.5, two_channels=True)
    r = jnp.array([[1.0, 4.0, 2.0], [0.0, 2.0, 3.0]])
    stats = {"J": jnp.asarray(2.0), "psi": jnp.asarray(0.0)}
    out = obj.channel_rewards(r, stats)
    assert out.shape == (2, 3, 2)
    np.testing.assert_allclose(out[..., 0], r)
    np.testing.assert_allclose(out[..., 1], r - 0.5 * jnp.abs(r - 2.0))
    assert o.MeanRMAD(0.5).channel_rewards(r, stats).shape == (2, 3, 1)


def test_bad_parameters():
    with pytest.raises(RewardRiskError, match="alpha"):
        o.RCVaR(0.0)
    with pytest.raises(RewardRiskError, match="lam"):
        o.MeanRMAD(-1.0)
    with pytest.raises(RewardRiskError, match="beta"):
        o.MeanVolatility(-1.0)
    for cls in (o.MeanSqrtVolatility, o.MeanSqrtSemiVolatility):
        with pytest.raises(RewardRiskError, match=r"^beta must be >= 0, got -0.5$"):
            cls(-0.5)
    with pytest.warns(CoherenceWarning, match="beta=1.5 > 1"):
        o.MeanSqrtSemiVolatility(1.5)
    with pytest.raises(RewardRiskError, match=r"^alpha_bar must lie in \(0, 1\], got 1.5$"):
        o.alpha_curriculum(3, 1.5, 1.0)


@pytest.mark.parametrize(
    "objective",
    [o.Neutral(), o.MeanRMAD(lam=0.3), o.RCVaR(alpha=0.25), o.MeanVolatility(beta=0.7), o.MeanSqrtVolatility(beta=0.7)],
    ids=lambda ob: ob.name,
)
def test_an_objective_from_a_policys_measures_is_its_value(objective):
    """`from_measures` (the figures' criteria over fixed policies) agrees with `value` on the sample."""
    r = jnp.array([[1.0, -0.5, 0.25, 2.0], [0.0, 0.5, -1.0, 1.5]])
    w = jnp.array([[0.4, 0.3, 0.2, 0.1], [0.25, 0.25, 0.25, 0.25]])
    measures = {
        "J": m.expected_reward(r, w),
        "rmad": m.rmad(r, w),
        "volatility": m.volatility(r, w),
        "rcvar": {0.1: m.rcvar(r, w, 0.1), 0.25: m.rcvar(r, w, 0.25)},
    }
    assert np.asarray(objective.from_measures(measures)) == pytest.approx(np.asarray(objective.value(r, w)), abs=1e-6)
    assert o.MeanSqrtSemiVolatility(beta=0.5).from_measures(measures) is None  # needs the semi-volatility
    assert o.RCVaR(alpha=0.5).from_measures(measures) is None  # an alpha the measures lack


def test_custom_transform_at_rewards_outside_the_sample_and_of_a_rollouts_shape():
    r, w = sample(6)
    custom, closed = o.Custom(m.mean_rmad, (0.3,)), o.MeanRMAD(0.3)
    at = jnp.array([[-3.0, 0.1], [2.5, 0.7]])  # [T, E], none of them in the sample
    np.testing.assert_allclose(
        custom.transform(at, custom.stats(r, w)), closed.transform(at, closed.stats(r, w)), atol=1e-12
    )


def test_safe_inverse_is_zero_with_a_zero_gradient_at_zero():
    from rewardrisk.risk.objectives import _safe_inverse

    np.testing.assert_array_equal(np.asarray(_safe_inverse(jnp.array([0.0, 0.5, 4.0]))), [0.0, 2.0, 0.25])
    grad = jax.vmap(jax.grad(_safe_inverse))(jnp.array([0.0, 0.5]))
    np.testing.assert_array_equal(np.asarray(grad), [0.0, -4.0])  # finite at 0, where 1/x is not


def test_objectives_from_reported_measures_are_floats_and_rcvar_needs_its_level():
    measures = {"J": [1, 2], "rmad": [1, 0], "volatility": [4, 1], "rcvar": {0.25: [0, 1]}}
    for obj, expected in [
        (o.Neutral(), [1.0, 2.0]),
        (o.MeanRMAD(0.5), [0.5, 2.0]),
        (o.MeanVolatility(0.5), [-1.0, 1.5]),
        (o.MeanSqrtVolatility(0.5), [0.0, 1.5]),
        (o.RCVaR(0.25), [0.0, 1.0]),
    ]:
        value = obj.from_measures(measures)
        assert value.dtype == np.float64 and value.tolist() == expected, obj
    assert o.RCVaR(0.5).from_measures(measures) is None  # reported at other levels only
    assert o.RCVaR(0.25).from_measures({"J": [1.0]}) is None


def test_a_negative_beta_is_refused_by_name():
    for cls in (o.MeanVolatility, o.MeanSqrtVolatility):
        with pytest.raises(RewardRiskError, match="^beta must be >= 0"):
            cls(beta=-0.1)
