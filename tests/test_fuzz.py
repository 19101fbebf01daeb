"""Fuzzing what users write: experiment configs (TOML), reward files (CSV, Parquet), price files and
--env-kwargs. Whatever the input, the answer is a valid object or one `RewardRiskError` line (from
the CLI: exit 2, nothing written), never another exception."""

import json
import math
import string

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_cli import run

from rewardrisk import envs
from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.config import load_config
from rewardrisk.risk.reward_files import read_reward_file
from rewardrisk.risk.summary import measure_episodes
from rewardrisk.training import Trainer, paper_config

HOSTILE = st.one_of(
    st.none(),
    st.booleans(),
    st.sampled_from([0, -1, 1, 2, 3, 10**6, 2**63, -(2**70), 0.0, -0.5, 0.5, 1.5, 1e-300, 1e300]),
    st.floats(allow_nan=False, allow_infinity=False, width=32),
    st.sampled_from(["", "x", "nan", "inf", "-inf", "1e999", "0.5", "auto", "async", "🙂", "a" * 300]),
    st.lists(st.sampled_from([0, 0.5, 1, -1, "x", 2.0]), max_size=4),
    st.just({}),
    st.just({"a": 1}),
)


def one_line(err: RewardRiskError) -> bool:
    text = str(err)
    return bool(text) and "\n" not in text and "Traceback" not in text


def assert_one_line_or_ok(thunk):
    try:
        return thunk()
    except RewardRiskError as err:
        assert one_line(err), repr(str(err))
        return None


# --- TOML configs -----------------------------------------------------------------------------


def toml_value(v) -> str:
    if v is None:
        return '""'  # TOML has no null: the nearest a user writes is an empty string
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"


VALID = {"name": "fz", "env": "bandit", "seeds": 2, "total_steps": 800}
TOP = ["name", "env", "seeds", "total_steps", "train", "evaluation", "comparison", "env_kwargs", "nope"]
TRAIN = ["batch_size", "learning_rate", "n_envs", "gamma", "clip", "vectorization", "max_kl", "env_kwargs", "bogus"]
EVAL = ["episodes", "alphas", "histogram_samples", "optimum_episodes", "bootstrap", "extra"]
ALGOS = ["rmad-ppo", "rcvar-trpo", "trvo", "mvpi-ppo", "not-an-algo"]
LEVELS = ["lam", "alpha", "beta", "train", "gamma"]


@st.composite
def configs(draw):
    doc = dict(VALID)
    for key in draw(st.lists(st.sampled_from(TOP), max_size=3, unique=True)):
        if key in ("train", "evaluation", "comparison", "env_kwargs"):
            pool = {"train": TRAIN, "evaluation": EVAL, "comparison": LEVELS, "env_kwargs": ["absorbing", "x"]}[key]
            doc[key] = {k: draw(HOSTILE) for k in draw(st.lists(st.sampled_from(pool), max_size=3, unique=True))}
        else:
            doc[key] = draw(HOSTILE)
    algos = {}
    for algo in draw(st.lists(st.sampled_from(ALGOS), max_size=2, unique=True)):
        algos[algo] = {k: draw(HOSTILE) for k in draw(st.lists(st.sampled_from(LEVELS), max_size=2, unique=True))}
    doc["algorithms"] = algos
    if draw(st.booleans()):  # a profile that changes some of it
        doc["profiles"] = {"quick": {k: draw(HOSTILE) for k in draw(st.lists(st.sampled_from(TOP[:4]), max_size=2))}}
    return doc


def _flatten_tables(doc: dict) -> str:
    """TOML of `doc`: scalars first, then each table (and each sub-table of algorithms/profiles)."""
    head, body = [], []
    for key, value in doc.items():
        if key in ("algorithms", "profiles"):
            for name, inner in value.items():
                body.append(f"[{key}.{name if name.replace('-', '').isalnum() else json.dumps(name)}]")
                body.extend(f"{k} = {toml_value(v)}" for k, v in inner.items() if not isinstance(v, dict))
        elif isinstance(value, dict):
            body.append(f"[{key}]")
            body.extend(f"{k} = {toml_value(v)}" for k, v in value.items())
        else:
            head.append(f"{key} = {toml_value(value)}")
    return "\n".join(head + body) + "\n"


@settings(max_examples=120)
@given(doc=configs(), profile=st.sampled_from([None, "quick", "missing"]))
def test_configs_load_or_give_one_line(tmp_path_factory, doc, profile):
    path = tmp_path_factory.mktemp("toml") / "fz.toml"
    path.write_text(_flatten_tables(doc))
    config = assert_one_line_or_ok(lambda: load_config(path, profile))
    if config is not None:  # a valid one is what it says
        merged = doc | doc.get("profiles", {}).get(profile, {})
        assert config.env == merged["env"] and config.name == merged["name"]
        seeds = merged["seeds"]
        assert config.seeds == (list(range(seeds)) if isinstance(seeds, int) else seeds)


@settings(max_examples=40)
@given(text=st.text(alphabet=string.printable + "[]=\"'é🙂", max_size=200))
def test_any_text_as_a_config_is_one_line(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("toml") / "any.toml"
    path.write_text(text)
    assert_one_line_or_ok(lambda: load_config(path))


def test_a_bad_config_from_the_cli_is_one_line_and_writes_nothing(capsys, tmp_path):
    good = {"top": "seeds = 2\ntotal_steps = 800", "algo": "lam = [0.2]", "tables": ""}
    bad = [
        ({"top": "seeds = 0"}, "seeds"),
        ({"top": 'seeds = 2\ntotal_steps = "many"'}, "total_steps"),
        ({"algo": "lam = [-1.0]"}, "lam"),
        ({"tables": "[train]\nlearning_rate = -1"}, "learning_rate"),
        ({"tables": '[train]\nenv_kwargs = {absorbing = "yes"}'}, "absorbing"),
        ({"tables": "[evaluation]\nalphas = [0.0]"}, "alpha"),
    ]
    for change, word in bad:
        parts = good | change
        text = (
            f'name = "bad"\nenv = "bandit"\n{parts["top"]}\n{parts["tables"]}\n[algorithms.rmad-ppo]\n{parts["algo"]}\n'
        )
        path = tmp_path / "bad.toml"
        path.write_text(text)
        code, out, err = run(capsys, "sweep", str(path), "--out", str(tmp_path / "out"), "--no-progress")
        assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and word in err, (change, err)
        assert not (tmp_path / "out").exists()


# --- reward files ---------------------------------------------------------------------------------

CELLS = st.one_of(
    st.integers(-3, 30).map(str),
    st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr),
    st.sampled_from(["", "x", "NaN", "inf", "1e999", "0x10", " 1 ", "-0"]),
)


@settings(max_examples=80)
@given(
    header=st.lists(st.sampled_from(["episode", "step", "reward", "time", "extra", ""]), min_size=0, max_size=4),
    rows=st.lists(st.lists(CELLS, min_size=0, max_size=4), max_size=12),
    suffix=st.sampled_from([".csv", ".parquet"]),
)
def test_reward_files_read_and_measure_or_give_one_line(tmp_path_factory, header, rows, suffix):
    path = tmp_path_factory.mktemp("rewards") / f"r{suffix}"
    if suffix == ".csv":
        path.write_text("\n".join([",".join(header)] + [",".join(r) for r in rows]) + "\n")
    else:
        columns = list(dict.fromkeys(header)) or ["episode"]
        width = len(columns)
        data = [(r + [""] * width)[:width] for r in rows]
        frame = pd.DataFrame(data, columns=columns)
        for c in frame.columns:  # numbers where they parse, as a user's Parquet would hold them
            frame[c] = pd.to_numeric(frame[c], errors="coerce") if c != "extra" else frame[c]
        frame.to_parquet(path)
    batch = assert_one_line_or_ok(lambda: read_reward_file(path))
    if batch is not None:
        out = assert_one_line_or_ok(lambda: measure_episodes(batch.rewards, 0.9, lengths=batch.lengths))
        if out is not None:
            assert np.isfinite(out["expected_reward"])


# --- price files ------------------------------------------------------------------------------------


@settings(max_examples=40)
@given(
    header=st.sampled_from(["time,close", "date,price", "timestamp,open,high,low,close", "a,b", ""]),
    rows=st.lists(
        st.tuples(
            st.sampled_from(["2020-01-02 09:30", "2020-01-02 09:31", "2020-13-40", "x", "", "1577957400"]),
            st.one_of(st.floats(-1e6, 1e6, width=32).map(repr), st.sampled_from(["", "nan", "-1", "0", "x"])),
        ),
        max_size=30,
    ),
    kwargs=st.dictionaries(
        st.sampled_from(["window", "fee_bps", "validation_per_month", "min_day_bars", "day_start", "format"]),
        HOSTILE,
        max_size=2,
    ),
)
def test_price_files_build_a_trading_env_or_give_one_line(tmp_path_factory, header, rows, kwargs):
    path = tmp_path_factory.mktemp("prices") / "p.csv"
    path.write_text("\n".join([header] + [",".join(r) for r in rows]) + "\n")
    assert_one_line_or_ok(lambda: envs.make(f"trading:{path}", **kwargs))


# --- --env-kwargs -------------------------------------------------------------------------------------

ENV_KWARGS = {
    "bandit": [],
    "garden": ["absorbing_termination"],
    "point-reacher": ["noise"],
    "trading-spy": ["window", "fee_bps", "fee", "validation_per_month", "split_seed", "session"],
    "hopper": ["noise", "horizon", "gamma"],
    "gym:CartPole-v1": ["max_episode_steps", "render_mode", "sutton_barto_reward"],
}


@settings(max_examples=80)
@given(
    env=st.sampled_from(sorted(ENV_KWARGS)),
    data=st.data(),
)
def test_env_kwargs_build_a_trainer_or_give_one_line(env, data):
    names = ENV_KWARGS[env] + ["nope"]
    kwargs = data.draw(st.dictionaries(st.sampled_from(names), HOSTILE, max_size=3))
    assert_one_line_or_ok(lambda: Trainer(paper_config(env, "rmad-ppo", env_kwargs=kwargs)))


@pytest.mark.parametrize("text", ['{"window": -5}', '{"window": "x"}', "[1, 2]", "{bad json", '{"fee": NaN}'])
def test_env_kwargs_from_the_cli_are_one_line_and_write_nothing(capsys, tmp_path, text):
    out = tmp_path / "o"
    args = ["train", "--env", "trading-spy", "--algo", "rmad-ppo", "--lam", "0.2", "--steps", "400"]
    code, _, err = run(capsys, *args, "--env-kwargs", text, "--out", str(out), "--no-progress")
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1, err
    assert not out.exists()
