"""Every relation of docs/math.md §2.1 on random batches of complete, equal-length episodes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rewardrisk.risk import measures as m
from rewardrisk.risk.occupancy import episode_sample
from rewardrisk.risk.summary import episode_returns

pytestmark = pytest.mark.usefixtures("x64")

ALPHAS = np.array([0.01, 0.1, 0.25, 0.5, 0.77, 1.0])


def batch(seed, n, t, kind):
    rng = np.random.default_rng(seed)
    if kind == "normal":
        return rng.normal(size=(n, t))
    if kind == "heavy":
        return rng.standard_t(2, size=(n, t))
    return rng.integers(-2, 3, size=(n, t)).astype(float)  # atoms and ties


episodes = st.tuples(
    st.integers(0, 2**32 - 1),
    st.sampled_from([1, 2, 7, 16]),  # N
    st.sampled_from([1, 3, 10]),  # T
    st.floats(0.05, 0.99),  # gamma
    st.sampled_from(["normal", "heavy", "atoms"]),
)


def le(a, b, scale=1.0):
    assert np.all(np.asarray(a) <= np.asarray(b) + 1e-9 * (1 + scale)), (a, b)


sample, returns = jax.jit(episode_sample), jax.jit(m.discounted_returns)  # compiled once per shape, as below


@jax.jit
def measured(r, w, g):
    """Every measure the relations compare, in one compiled program per batch shape (op by op, each
    shape hypothesis draws would compile every operation again: most of these tests' time)."""
    alphas = jnp.asarray(ALPHAS)
    return {
        "j": m.expected_reward(r, w),
        "omega": m.rmad(r, w),
        "nu2": m.volatility(r, w),
        "semi": m.semi_rmad(r, w),
        "semi_nu2": m.semi_volatility(r, w),
        "rcvar": jax.vmap(lambda a: m.rcvar(r, w, a))(alphas),
        "cvar_g": jax.vmap(lambda a: m.return_cvar(g, a))(alphas),
        "mad_g": m.return_mad(g),
        "j_g": m.return_mean(g),
        "var_g": m.return_variance(g),
        "std_g": m.return_std(g),
        "semi_var_g": m.return_semi_variance(g),
        "mean_rmad_at": jax.vmap(lambda a: m.mean_rmad.raw(r, w / w.sum(), 1 / (2 * a)))(alphas),
    }


def check_relations(r, w, g, s):
    v = {k: np.asarray(x) for k, x in measured(r, w, g).items()}
    j, omega, nu2, semi = float(v["j"]), float(v["omega"]), float(v["nu2"]), float(v["semi"])
    nu_minus = np.sqrt(float(v["semi_nu2"]))
    scale = float(np.max(np.abs(g))) + 1
    rcvar, cvar_g = v["rcvar"], v["cvar_g"]
    mad_g, j_g = float(v["mad_g"]), float(v["j_g"])

    np.testing.assert_allclose(j_g, s * j, rtol=1e-9, atol=1e-9)
    le(mad_g, s * omega, scale)
    le(s * rcvar, cvar_g, scale)
    le(float(v["var_g"]), s**2 * nu2, scale**2)
    le(float(v["std_g"]), s * np.sqrt(nu2), scale)
    le(float(v["semi_var_g"]), s**2 * nu_minus**2, scale**2)
    mean_rmad_at = v["mean_rmad_at"]
    le(mean_rmad_at, rcvar, scale)
    le(omega**2, nu2, scale)
    np.testing.assert_allclose(omega, 2 * semi, rtol=1e-9, atol=1e-12)
    le(semi, nu_minus, scale)
    le(omega, 2 * nu_minus, scale)
    le(j_g - mad_g / (2 * ALPHAS), cvar_g, scale)


@given(episodes)
def test_relations_complete_episodes(spec):
    seed, n, t, gamma, kind = spec
    rewards = batch(seed, n, t, kind)
    r, w = sample(rewards, gamma)
    g = returns(rewards, gamma)
    check_relations(np.asarray(r), np.asarray(w), np.asarray(g), (1 - gamma**t) / (1 - gamma))


@given(episodes, st.floats(-3, 3))
def test_relations_with_absorbing_tails(spec, r_abs):
    """Terminated episodes with an analytic absorbing tail count as complete ones."""
    seed, n, t, gamma, kind = spec
    rewards = batch(seed, n, t, kind)
    lengths = np.random.default_rng(seed + 1).integers(1, t + 1, size=n)
    r, w = sample(rewards, gamma, lengths=lengths, horizon=t, absorbing_reward=r_abs)
    g = episode_returns(rewards, gamma, lengths, t, r_abs)
    check_relations(np.asarray(r), np.asarray(w), np.asarray(g), (1 - gamma**t) / (1 - gamma))
