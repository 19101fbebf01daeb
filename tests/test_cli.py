"""`rewardrisk measure`: table, JSON, and one-line errors with exit status 2."""

import json
import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from rewardrisk.cli import main
from rewardrisk.risk.summary import PER_ALPHA, RETURN_MEASURES, REWARD_MEASURES


@pytest.fixture
def reward_csv(tmp_path):
    rng = np.random.default_rng(0)
    rows = [(e, s, float(rng.normal())) for e in range(8) for s in range(5)]
    rng.shuffle(rows)  # row order must not matter
    path = tmp_path / "rewards.csv"
    pd.DataFrame(rows, columns=["episode", "step", "reward"]).to_csv(path, index=False)
    return path


def run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_json_has_every_measure_and_right_values(capsys, reward_csv):
    code, out, err = run(
        capsys, "measure", str(reward_csv), "--gamma", "0.9", "--alpha", "0.1", "--alpha", "0.5", "--json"
    )
    assert code == 0, err
    data = json.loads(out)
    assert set(REWARD_MEASURES + RETURN_MEASURES) <= set(data)
    for key in PER_ALPHA:
        assert set(data[key]) == {"0.1", "0.5"}
    frame = pd.read_csv(reward_csv).sort_values(["episode", "step"])
    rewards = frame.reward.to_numpy().reshape(8, 5)
    # numpy reference: occupancy weights 0.9^k, normalised over all 40 steps
    w = np.tile(0.9 ** np.arange(5), 8)
    w = w / w.sum()
    r = rewards.reshape(-1)
    mean = np.sum(w * r)
    assert data["expected_reward"] == pytest.approx(mean, rel=1e-5)
    assert data["rmad"] == pytest.approx(np.sum(w * np.abs(r - mean)), rel=1e-5)
    assert data["volatility"] == pytest.approx(np.sum(w * (r - mean) ** 2), rel=1e-5)
    assert data["rcvar"]["0.1"] == pytest.approx(lower_tail_mean(r, w, 0.1), rel=1e-5)
    assert data["rcvar"]["0.5"] == pytest.approx(lower_tail_mean(r, w, 0.5), rel=1e-5)
    returns = rewards @ (0.9 ** np.arange(5))
    assert data["return_mean"] == pytest.approx(returns.mean(), rel=1e-5)
    assert data["return_cvar"]["0.5"] == pytest.approx(lower_tail_mean(returns, np.full(8, 1 / 8), 0.5), rel=1e-5)
    assert data["parameters"]["episodes"] == 8 and data["parameters"]["steps"] == 40


def lower_tail_mean(values, weights, alpha):
    """CVaR of a weighted sample: the mean of its lowest alpha of probability mass."""
    order = np.argsort(values)
    v, w = values[order], weights[order] / weights.sum()
    below = np.cumsum(w) - w
    return float(np.sum(np.clip(alpha - below, 0.0, w) * v) / alpha)


def test_table(capsys, reward_csv):
    code, out, _ = run(capsys, "measure", str(reward_csv), "--gamma", "0.9", "--alpha", "0.25")
    assert code == 0
    for name in REWARD_MEASURES + RETURN_MEASURES:
        assert name in out
    assert "alpha=0.25" in out


def test_example_and_parquet(capsys, tmp_path):
    code, out, _ = run(capsys, "measure", "--example", "--gamma", "0.9", "--json")
    assert code == 0 and json.loads(out)["parameters"]["episodes"] == 40
    path = tmp_path / "r.parquet"
    pd.DataFrame({"episode": [0, 0, 1], "step": [0, 1, 0], "reward": [1.0, 2.0, 3.0]}).to_parquet(path)
    code, out, _ = run(
        capsys, "measure", str(path), "--gamma", "0.5", "--horizon", "2", "--absorbing-reward", "0", "--json"
    )
    assert code == 0
    # episode 1 terminated after step 0 and pays 0 at step 1: weights 1, .5, 1, .5 on rewards 1, 2, 3, 0
    assert json.loads(out)["expected_reward"] == pytest.approx((1 + 1 + 3 + 0) / 3.0)


def write(tmp_path, text, name="bad.csv"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--alpha", "0"], r"--alpha.*\(0, 1\]"),
        (["--alpha", "1.5"], r"--alpha.*\(0, 1\]"),
        (["--lam", "-1"], "lam must be >= 0"),
        (["--beta", "-0.5"], "beta must be >= 0"),
        (["--theta", "0"], "theta must be > 0"),
        (["--gamma", "1"], r"gamma must lie in \(0, 1\)"),
        (["--gamma", "abc"], "--gamma"),
        (["--horizon", "2"], "beyond --horizon 2"),
        (["--unknown"], "--unknown"),
    ],
)
def test_bad_parameters(capsys, reward_csv, args, message):
    base = ["measure", str(reward_csv), "--gamma", "0.9"]
    code, out, err = run(capsys, *base, *args)
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ")
    assert re.search(message, err), err


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty"),
        ("episode,step\n0,0\n", "missing column"),
        ("episode,step,reward\n", "no rows"),
        ("episode,step,reward\n0,0,1.0\n0,1,2.0,7\n", "malformed CSV.*line 3"),
        ("episode,step,reward\n0,0,1.0\n0,1,nan\n", "NaN or infinite.*row 3"),
        ("episode,step,reward\n0,0,1.0\n0,1,inf\n", "NaN or infinite"),
        ("episode,step,reward\n0,0,abc\n", "reward must be numeric.*'abc'"),
        ("episode,step,reward\n0,0,1\n0,2,1\n", "gaps"),
        ("episode,step,reward\n0,0,1\n0,0,1\n", "step 0 twice"),
        ("episode,step,reward\n0,-1,1\n", "integers >= 0"),
        ("episode,step,reward\n0,0.5,1\n", "integers >= 0"),
    ],
)
def test_bad_files(capsys, tmp_path, text, message):
    code, out, err = run(capsys, "measure", write(tmp_path, text), "--gamma", "0.9")
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1
    assert re.search(message, err), err


def test_missing_file_and_wrong_suffix(capsys, tmp_path):
    code, _, err = run(capsys, "measure", str(tmp_path / "nope.csv"), "--gamma", "0.9")
    assert code == 2 and "no such file" in err
    code, _, err = run(capsys, "measure", write(tmp_path, "x", "r.txt"), "--gamma", "0.9")
    assert code == 2 and "unknown file type" in err


def test_lam_above_half_warns(capsys, reward_csv):
    code, out, err = run(capsys, "measure", str(reward_csv), "--gamma", "0.9", "--lam", "0.8", "--json")
    assert code == 0
    assert "warning:" in err and "no longer coherent" in err
    json.loads(out)


def test_entry_point_no_traceback(reward_csv):
    proc = subprocess.run(
        [sys.executable, "-m", "rewardrisk.cli", "measure", str(reward_csv), "--gamma", "0.9", "--alpha", "2"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert proc.stderr.strip() == "error: Invalid value for '--alpha': must lie in (0, 1], got 2.0"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--set", "clip"], "--set takes KEY=VALUE, got 'clip'"),
        (["--set", "max_kl=0.1"], "--set max_kl: not a hyper-parameter of rmad-ppo; valid: batch_size, clip,"),
        (["--set", "n_epochs=abc"], "ppo.n_epochs must be an integer, got 'abc'"),
        (["--set", "learning_rate=NaN"], "ppo.learning_rate must be a number, got 'NaN'"),
        (["--set", "learning_rate=-1"], "ppo.learning_rate must be > 0, got -1"),
        (["--set", "batch_size=400", "--batch-size", "400"], "--set batch_size: already given by its own option"),
        (["--set", "gamma=0.9", "--gamma", "0.9"], "give --gamma or --set gamma=..., not both"),
        (["--gamma", "1.5"], "gamma must lie in (0, 1), got 1.5"),
        (["--set", "vectorization=fast"], "vectorization must be one of sync, async, got 'fast'"),
    ],
)
def test_train_set_and_gamma_are_checked_before_any_work(capsys, tmp_path, args, message):
    out = tmp_path / "out"
    code, _, err = run(
        capsys, "train", "--env", "bandit", "--algo", "rmad-ppo", "--lam", "0.3", *args, "--out", str(out)
    )
    assert code == 2 and err.startswith(f"error: {message}") and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_hyperparams_lists_what_set_takes(capsys):
    code, out, _ = run(capsys, "hyperparams", "--json")
    rows = json.loads(out)
    assert (
        code == 0
        and rows["gamma"]["applies_to"] == "all"
        and rows["clip"]
        == {
            "type": "float",
            "default": 0.2,
            "applies_to": "ppo",
        }
    )
    assert rows["ent_coef"]["applies_to"] == "ppo, trpo" and "total_steps" not in rows
    code, out, _ = run(capsys, "hyperparams", "--algo", "rcvar-trpo")
    assert code == 0 and "max_kl" in out and "clip" not in out
