"""Every relation of docs/math.md §2 on random batches of complete, equal-length episodes."""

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


def check_relations(r, w, g, s):
    j, omega = float(m.expected_reward(r, w)), float(m.rmad(r, w))
    nu2, semi = float(m.volatility(r, w)), float(m.semi_rmad(r, w))
    nu_minus = np.sqrt(float(m.semi_volatility(r, w)))
    scale = float(np.max(np.abs(g))) + 1
    rcvar = np.array([float(m.rcvar(r, w, a)) for a in ALPHAS])
    cvar_g = np.array([float(m.return_cvar(g, a)) for a in ALPHAS])
    mad_g, j_g = float(m.return_mad(g)), float(m.return_mean(g))

    np.testing.assert_allclose(j_g, s * j, rtol=1e-9, atol=1e-9)
    le(mad_g, s * omega, scale)
    le(s * rcvar, cvar_g, scale)
    le(float(m.return_variance(g)), s**2 * nu2, scale**2)
    le(float(m.return_std(g)), s * np.sqrt(nu2), scale)
    le(float(m.return_semi_variance(g)), s**2 * nu_minus**2, scale**2)
    mean_rmad_at = np.array([float(m.mean_rmad.raw(r, w / w.sum(), 1 / (2 * a))) for a in ALPHAS])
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
    r, w = episode_sample(rewards, gamma)
    g = m.discounted_returns(rewards, gamma)
    check_relations(np.asarray(r), np.asarray(w), np.asarray(g), (1 - gamma**t) / (1 - gamma))


@given(episodes, st.floats(-3, 3))
def test_relations_with_absorbing_tails(spec, r_abs):
    """Terminated episodes with an analytic absorbing tail count as complete ones."""
    seed, n, t, gamma, kind = spec
    rewards = batch(seed, n, t, kind)
    lengths = np.random.default_rng(seed + 1).integers(1, t + 1, size=n)
    r, w = episode_sample(rewards, gamma, lengths=lengths, horizon=t, absorbing_reward=r_abs)
    g = episode_returns(rewards, gamma, lengths, t, r_abs)
    check_relations(np.asarray(r), np.asarray(w), np.asarray(g), (1 - gamma**t) / (1 - gamma))
