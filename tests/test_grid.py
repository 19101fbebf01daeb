"""Garden and Bridge (docs/math.md §5): hand-counted transitions, the exact
evaluation against Monte Carlo, and docs/math.md §5's claims about the fixed policies."""

import json

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rewardrisk.envs  # noqa: F401  (gymnasium registration)
from rewardrisk import envs
from rewardrisk.cli import main
from rewardrisk.errors import quiet_coherence
from rewardrisk.evaluation.episodes import evaluate_episodes, rollout_episodes
from rewardrisk.evaluation.optimum import exact_policy_atoms, exact_policy_values
from rewardrisk.evaluation.tabular import classify, exact_measures, occupancy_distribution
from rewardrisk.risk import measures as m

GARDEN, BRIDGE = envs.make("garden"), envs.make("bridge")


def action(env, direction, speed=1):
    return env.actions.index((direction, speed))


def p(env, src, a, dst):
    return env.P[env.cell_index(src), a, env.cell_index(dst)]


def r(env, src, a, dst):
    return env.R[env.cell_index(src), a, env.cell_index(dst)]


# --- layouts and tables, by hand ----------------------------------------------------------------


def test_garden_transitions_and_rewards_by_hand():
    g, start = GARDEN, (7, 0)
    assert g.shape == (10, 10) and g.start_cell == start and g.goal == (7, 9) and g.horizon == 14 and g.gamma == 0.92
    right1, down2, right2, up2 = action(g, "right"), action(g, "down", 2), action(g, "right", 2), action(g, "up", 2)
    assert p(g, start, right1, (7, 1)) == pytest.approx(0.9)
    for dst in [(6, 0), (8, 0), start]:  # up, down, and left into the border (stays)
        assert p(g, start, right1, dst) == pytest.approx(0.1 / 3)
    assert r(g, start, right1, (7, 1)) == pytest.approx(0.375 + 0.2)  # D 9 -> 8
    assert r(g, start, right1, (6, 0)) == pytest.approx(-0.375 + 0.2)  # D 9 -> 10
    assert r(g, start, right1, start) == pytest.approx(0.2)
    assert p(g, start, down2, (9, 0)) == pytest.approx(0.86) and r(g, start, down2, (9, 0)) == -1.0  # quit
    assert p(g, start, right2, (7, 2)) == pytest.approx(0.86) and r(g, start, right2, (7, 2)) == pytest.approx(0.95)
    assert p(g, start, right2, (9, 0)) == pytest.approx(0.14 / 3)  # a speed-2 slip onto the lawn
    assert p(g, (6, 4), up2, (5, 4)) == pytest.approx(0.86)  # stops on the flower bed, not beyond it
    assert p(g, (7, 8), right2, (7, 9)) == pytest.approx(0.86) and r(g, (7, 8), right2, (7, 9)) == 2.5
    for cell, reward in [((7, 9), 2.5), ((9, 3), -1.0), ((5, 5), -1.0)]:  # absorbing until the horizon
        s = g.cell_index(cell)
        assert np.all(g.P[s, :, s] == 1.0) and np.all(g.R[s, :, s] == reward)
    np.testing.assert_allclose(g.P.sum(-1), 1.0)
    assert g.R.min() == -1.0  # the grass pays the lowest reward


def test_bridge_transitions_and_rewards_by_hand():
    b, start = BRIDGE, (2, 1)
    assert b.shape == (5, 6) and b.goal == (2, 4) and b.horizon == 7 and b.gamma == 0.86
    right, up = action(b, "right"), action(b, "up")
    assert p(b, start, right, (2, 2)) == pytest.approx(0.7)  # stepping onto the short bridge
    assert p(b, start, right, (3, 1)) == pytest.approx(0.1) and r(b, start, right, (3, 1)) == -1.0
    assert p(b, (2, 2), right, (2, 3)) == pytest.approx(0.7)
    assert p(b, (2, 2), right, (1, 2)) + p(b, (2, 2), right, (3, 2)) == pytest.approx(0.2)  # both ravine
    assert r(b, start, right, (2, 2)) == pytest.approx(0.5 + 0.2)  # D 3 -> 2
    assert p(b, start, up, (1, 1)) == pytest.approx(0.97) and r(b, start, up, (1, 1)) == pytest.approx(-0.3)
    assert p(b, (0, 2), right, (0, 3)) == pytest.approx(0.97)  # the long bridge is firm
    assert r(b, (2, 3), right, (2, 4)) == 2.5
    np.testing.assert_allclose(b.P.sum(-1), 1.0)


def test_fixed_policies_follow_their_routes():
    g = GARDEN
    fast, slow, quit_ = (g.fixed_policies()[k] for k in ("go-fast", "go-slow", "quit"))
    s = g.cell_index(g.start_cell)
    assert g.actions[int(fast[s].argmax())] == ("right", 2)
    assert g.actions[int(slow[s].argmax())] == ("right", 1)
    assert g.actions[int(quit_[s].argmax())] == ("down", 2)
    b = BRIDGE
    s = b.cell_index(b.start_cell)
    pols = b.fixed_policies()
    assert b.actions[int(pols["short-bridge"][s].argmax())] == ("right", 1)
    assert b.actions[int(pols["long-bridge"][s].argmax())] == ("up", 1)
    assert b.actions[int(pols["fall"][s].argmax())] == ("down", 1)
    assert b.actions[int(pols["long-bridge"][b.cell_index((0, 1))].argmax())] == ("right", 1)


# --- exact evaluation ---------------------------------------------------------------------------


def test_exact_distribution_of_a_two_step_chain_by_hand():
    # s0 -> s1 (prob 0.25, reward 1) or s0 (0.75, reward 0); s1 absorbing with reward 2.
    P = np.array([[[0.75, 0.25]], [[0.0, 1.0]]])
    R = np.array([[[0.0, 1.0]], [[0.0, 2.0]]])
    r_, w = occupancy_distribution(P, R, [1.0, 0.0], np.ones((2, 1)), gamma=0.5, horizon=2)
    # t=0: 0 w.p. .75, 1 w.p. .25 (weight 1); t=1 (weight .5): 0 w.p. .5625, 1 w.p. .1875, 2 w.p. .25
    expected = {0.0: 0.75 + 0.5 * 0.5625, 1.0: 0.25 + 0.5 * 0.1875, 2.0: 0.5 * 0.25}
    np.testing.assert_allclose(r_, sorted(expected))
    np.testing.assert_allclose(w, np.array([expected[k] for k in sorted(expected)]) / 1.5)


@pytest.mark.parametrize("absorbing_termination", [False, True], ids=["held", "terminating"])
@pytest.mark.parametrize("env_name", [pytest.param("garden", marks=pytest.mark.slow), "bridge"])  # 30 s: the same code
def test_monte_carlo_agrees_with_the_exact_evaluation(env_name, absorbing_termination):
    """Simulated episodes against the DP; with absorbing_termination the episodes end on
    entering an absorbing cell and its reward is paid as the analytic tail instead."""
    env = envs.make(env_name, absorbing_termination=absorbing_termination)
    alphas = (0.2, 0.6)
    for name, pi in env.fixed_policies().items():
        table = jnp.asarray(pi.argmax(-1))
        act = lambda key, obs: table[jnp.argmax(obs[:-1])]  # noqa: E731
        episodes = rollout_episodes(env, act, jax.random.PRNGKey(7), 5_000)
        lengths = np.asarray(episodes.lengths)
        assert (lengths.min() < env.horizon) == absorbing_termination
        tails = np.asarray(episodes.tail_reward) if absorbing_termination else None
        mc = evaluate_episodes(
            np.asarray(episodes.rewards),
            lengths,
            env.gamma,
            horizon=env.horizon,
            absorbing_reward=tails,
            alphas=alphas,
            n_bootstrap=100,
            confidence=0.999,
        )
        exact = exact_measures(
            *occupancy_distribution(env.P, env.R, env.start, pi, env.gamma, env.horizon), alphas=alphas
        )
        checks = {
            "expected_reward": exact["J"],
            "rmad": exact["rmad"],
            "volatility": exact["volatility"],
            **{f"rcvar@{a:g}": exact["rcvar"][f"{a:g}"] for a in alphas},
        }
        for key, value in checks.items():
            lo, hi = mc["ci"][key]
            slack = 1e-9 + 1e-3 * (hi - lo)  # an interval of a constant (quit's RCVaR) has width 0
            assert lo - slack <= value <= hi + slack, (env_name, name, key, value, (lo, hi))


# --- docs/math.md §5's claims ------------------------------------------------------------------------------


def values(env_name, algo, grid):
    names, table = exact_policy_values(env_name, algo, grid)
    return dict(zip(names, table.T))


@pytest.mark.parametrize(
    "env_name, fast, safe, quit_, lam, alpha",
    [
        ("garden", "go-fast", "go-slow", "quit", 0.55, 0.6),
        ("bridge", "short-bridge", "long-bridge", "fall", 0.5, 0.6),
    ],
)
def test_the_claims_of_spec_5(env_name, fast, safe, quit_, lam, alpha):
    neutral = values(env_name, "rmad-ppo", [0.0])
    assert max(neutral, key=lambda k: neutral[k][0]) == fast  # risk-neutral optimum: fast / short
    for algo, level in (("rmad-ppo", lam), ("rcvar-ppo", alpha)):
        at = values(env_name, algo, [level])
        assert max(at, key=lambda k: at[k][0]) == safe  # the safe policy at the paper's levels

    lams = np.linspace(0, 0.5, 51)
    v = values(env_name, "rmad-ppo", lams)
    best_other = np.maximum(v[fast], v[safe])
    assert np.all(v[quit_] < best_other - 0.5)  # never optimal for a coherent Mean-RMAD

    alphas = np.linspace(0.001, 1, 1000)
    v = values(env_name, "rcvar-ppo", alphas)
    best_other = np.maximum(v[fast], v[safe])
    assert np.all(v[quit_] <= best_other + 1e-9)  # never better at any alpha ...
    tie = alphas[v[quit_] >= best_other - 1e-9]
    r_, w = exact_policy_atoms(env_name)[safe]
    assert tie.size == 0 or tie.max() <= w[r_ == -1.0].sum() + 1e-3  # ... ties only where alpha <= P(-1 | safe)
    assert np.all(v[quit_][alphas >= 0.05] < best_other[alphas >= 0.05] - 0.1)

    betas = np.linspace(0, 5, 101)
    v = values(env_name, "trvo", betas)
    assert (v[quit_] > np.maximum(v[fast], v[safe])).any()  # Mean-Volatility prefers quitting at large beta
    big_lams = np.linspace(0.5, 4, 71)
    v = values(env_name, "rmad-ppo", big_lams)
    won = big_lams[v[quit_] > np.maximum(v[fast], v[safe])]
    assert won.size and won.min() > 0.5  # and so does Mean-RMAD, once lam is large (incoherent)


@pytest.mark.parametrize(
    "env_name, lam, quoted",
    [
        (
            "garden",
            0.55,
            {
                "go-fast": (1.0637, 0.4720, 0.1719),
                "go-slow": (0.8661, 0.5255, 0.4522),
                "quit": (-0.9661, -1.0025, -1.0000),
            },
        ),
        (
            "bridge",
            0.5,
            {
                "short-bridge": (0.5084, -0.0450, -0.3516),
                "long-bridge": (0.3727, 0.0615, -0.0573),
                "fall": (-0.9925, -0.9999, -1.0000),
            },
        ),
    ],
)
def test_exact_values_at_the_papers_levels(env_name, lam, quoted):
    """The numbers quoted in docs/grids.md: J, Mean-RMAD(lam), RCVaR(0.6), 4 decimals."""
    with quiet_coherence():
        for name, (r_, w) in exact_policy_atoms(env_name).items():
            ms = exact_measures(r_, w, lam=lam, alphas=(0.6,))
            assert (ms["J"], ms["mean_rmad"], ms["rcvar"]["0.6"]) == pytest.approx(quoted[name], abs=5e-5), name


def test_classification_of_the_fixed_policies_themselves():
    for env in (GARDEN, BRIDGE):
        for name, pi in env.fixed_policies().items():
            kind = classify(env, pi)
            assert kind["behaviour"] == name and kind["distance"] == pytest.approx(0.0, abs=1e-12)
    quit_ = classify(GARDEN, GARDEN.fixed_policies()["quit"])
    assert quit_["bad_rate"] > 0.97 and quit_["goal_rate"] < 1e-5
    slow = classify(GARDEN, GARDEN.fixed_policies()["go-slow"])
    assert slow["goal_rate"] > 0.5 and slow["bad_rate"] < 0.05
    # always "left": to the bank's edge, then into the border for 0.2 a step
    stall = classify(BRIDGE, np.eye(len(BRIDGE.actions))[np.full(BRIDGE.n_states, action(BRIDGE, "left"))])
    assert stall["behaviour"] == "stall" and stall["goal_rate"] < 0.01 and 0 < stall["bad_rate"] < 0.1


# --- gymnasium, CLI -----------------------------------------------------------------------------------


@pytest.mark.parametrize("gym_id", ["rewardrisk/Garden-v0", "rewardrisk/Bridge-v0"])
def test_gymnasium_registration_and_checker(gym_id):
    env = gymnasium.make(gym_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert obs.shape == env.observation_space.shape and obs[:-1].sum() == 1.0


def test_optimum_cli_reports_every_fixed_policy_exactly(capsys):
    assert (
        main(["optimum", "--env", "bridge", "--algo", "rcvar-ppo", "--alpha", "0.6", "--alpha", "0.95", "--json"]) == 0
    )
    out = json.loads(capsys.readouterr().out)
    rows = out["optimum"]
    assert [row["policy"] for row in rows] == ["long-bridge", "short-bridge"]
    assert set(rows[0]["values"]) == {"short-bridge", "long-bridge", "fall"}
    r_, w = exact_policy_atoms("bridge")["long-bridge"]
    with jax.enable_x64(True):
        assert rows[0]["value"] == pytest.approx(float(m.rcvar(r_, w, 0.6)), abs=1e-12)
