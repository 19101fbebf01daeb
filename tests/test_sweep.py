"""Experiment configs, the results store (atomic writes, resume after kills),
figures, the report and the sweep/plot/report/reproduce CLI."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from rewardrisk import checkpoint
from rewardrisk.cli import main
from rewardrisk.config import bundled_names, load_config, parse_config
from rewardrisk.errors import RewardRiskError
from rewardrisk.sweep import ResultsStore, sweep

TINY = """
name = "tiny"
env = "bandit"
seeds = 2
total_steps = 2000
[train]
batch_size = 400
[evaluation]
episodes = 100
histogram_samples = 1000
optimum_episodes = 500
bootstrap = 10
[algorithms.rmad-ppo]
lam = [0.0, 0.4]
[algorithms.rcvar-ppo]
alpha = [0.5]
"""


def write_config(tmp_path, text=TINY, name="tiny.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """An uninterrupted sweep of the tiny config (the reference for resume tests)."""
    root = tmp_path_factory.mktemp("tiny")
    config = load_config(write_config(root))
    index = sweep(config, root / "out", progress=False, echo=lambda _: None)
    return root / "out", index


# --- configs ---------------------------------------------------------------------------


def test_bundled_configs_load_with_the_papers_levels():
    assert {"bandit", "point-reacher", "noisy-point-reacher"} <= set(bundled_names())
    bandit = load_config("bandit")
    assert bandit.seeds == (0, 1, 2, 3, 4)
    by_algo = {g.algo: g for g in bandit.algorithms}
    assert by_algo["rmad-ppo"].levels == (0.0, 0.58, 0.73, 1.2, 10.0)
    assert by_algo["rcvar-trpo"].levels == (0.9999, 0.75, 0.62, 0.44, 0.1)
    assert by_algo["trvo"].levels == (0.0, 0.25, 0.6, 2.0, 10.0)
    assert all(g.config.total_steps == 500_000 and g.config.batch_size == 400 for g in bandit.algorithms)
    assert by_algo["rmad-trpo"].config.trpo.max_kl == 0.01 and by_algo["rmad-ppo"].config.mean_bias == 0.8
    quick = load_config("bandit", "quick")
    assert quick.seeds == (0, 1) and quick.algorithms[0].config.total_steps == 100_000
    assert quick.fingerprint() != bandit.fingerprint()
    npr = load_config("noisy-point-reacher")
    assert npr.algorithms[0].config.gamma == 0.9 and npr.algorithms[0].config.trpo.max_kl == 0.005
    for name in bundled_names():
        load_config(name, "quick")


def test_overrides_merge_per_algorithm_and_profile():
    raw = {"env": "bandit", "seeds": [3, 7], "total_steps": 800, "train": {"batch_size": 400, "ppo": {"n_epochs": 3}},
           "algorithms": {"rcvar-ppo": {"alpha": 0.5, "train": {"curriculum_tau": 5.0, "ppo": {"clip": 0.1}}},
                          "ppo": {}},
           "profiles": {"short": {"total_steps": 400, "algorithms": {"rcvar-ppo": {"alpha": [0.25, 0.5]}}}}}  # fmt: skip
    base = parse_config(raw)
    rc = base.algorithms[0]
    assert base.seeds == (3, 7) and rc.levels == (0.5,) and rc.config.curriculum_tau == 5.0
    assert rc.config.ppo.n_epochs == 3 and rc.config.ppo.clip == 0.1 and rc.config.total_steps == 800
    assert base.algorithms[1].levels == () and base.algorithms[1].config.ppo.clip == 0.2
    short = parse_config(raw, "short")
    assert short.algorithms[0].levels == (0.25, 0.5) and short.algorithms[0].config.total_steps == 400
    assert short.algorithms[0].config.curriculum_tau == 5.0


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"colour": 1}, "unknown top-level key 'colour'; valid: name, description, env"),
        ({"env": "moon"}, "unknown environment 'moon'; valid:"),
        ({"algorithms": {"rmad-sac": {}}}, "unknown algorithm 'rmad-sac' in [algorithms]; valid: ppo, trpo"),
        ({"algorithms": {"rmad-ppo": {"alpha": [0.5]}}}, "algorithms.rmad-ppo: rmad-ppo takes lam, not alpha"),
        ({"algorithms": {"ppo": {"lam": [0.5]}}}, "ppo is risk-neutral and takes no risk level, not lam"),
        ({"algorithms": {"rcvar-ppo": {"alpha": [1.5]}}}, "alpha must lie in (0, 1]"),
        ({"algorithms": {"rmad-ppo": {"lam": [-1.0]}}}, "lam must be >= 0"),
        ({"algorithms": {"rmad-ppo": {}}}, "rmad-ppo needs --lam"),
        ({"algorithms": {"rmad-ppo": {"lam": 0.1, "speed": 2}}}, "unknown key in algorithms.rmad-ppo 'speed'"),
        ({"train": {"batchsize": 10}}, "unknown key in train (algorithms.rmad-ppo) 'batchsize'; valid: batch_size"),
        ({"train": {"ppo": {"epochs": 3}}}, "unknown key in train.ppo 'epochs'; valid: learning_rate, n_epochs"),
        ({"train": {"batch_size": "big"}}, "train.batch_size must be an integer, got 'big'"),
        ({"train": {"trainable_std": 1}}, "train.trainable_std must be true or false"),
        ({"seeds": 0}, "seeds must be >= 1"),
        ({"seeds": [1, 1]}, "seeds must not repeat"),
        ({"evaluation": {"alphas": [0.0]}}, "evaluation.alphas must be values in (0, 1]"),
        ({"evaluation": {"episodes": 0}}, "evaluation.episodes must be an integer >= 1"),
        ({"evaluation": {"episode": 10}}, "unknown key in [evaluation] 'episode'; valid: episodes"),
    ],
)
def test_bad_configs_name_the_problem_and_the_choices(edit, message):
    raw = {"env": "bandit", "algorithms": {"rmad-ppo": {"lam": [0.1]}}} | edit
    with pytest.raises(RewardRiskError) as err:
        parse_config(raw)
    assert message in str(err.value)


def test_unknown_profile_lists_the_profiles(tmp_path):
    with pytest.raises(RewardRiskError, match=r"unknown profile 'slow'; valid: quick"):
        load_config("bandit", "slow")


def test_malformed_toml_names_file_and_line(tmp_path):
    path = write_config(tmp_path, 'env = "bandit"\n[algorithms.rmad-ppo]\nlam = [0.1,\nseeds = 3\n', "broken.toml")
    with pytest.raises(RewardRiskError) as err:
        load_config(path)
    assert str(path) in str(err.value) and "malformed TOML" in str(err.value) and "line 4" in str(err.value)


# --- atomic writes -------------------------------------------------------------------------


def test_an_interrupted_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    target = tmp_path / "index.csv"
    checkpoint.atomic_write_text(target, "old")

    def half_then_crash(f):
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        checkpoint.atomic_write_bytes(target, half_then_crash)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["index.csv"]


# --- the sweep and its store ------------------------------------------------------------------


def test_sweep_writes_every_run_and_an_index(tiny_sweep):
    out, index = tiny_sweep
    assert list(index.run) == ["rmad-ppo/lam=0/seed=0", "rmad-ppo/lam=0/seed=1", "rmad-ppo/lam=0.4/seed=0",
                               "rmad-ppo/lam=0.4/seed=1", "rcvar-ppo/alpha=0.5/seed=0", "rcvar-ppo/alpha=0.5/seed=1"]
    assert (index.status == "done").all()
    assert pd.read_csv(out / "index.csv").run.tolist() == index.run.tolist()
    pd.testing.assert_frame_equal(pd.read_parquet(out / "index.parquet"), index)
    store = ResultsStore(out)
    for run in store.runs():
        folder = store.run_dir(run)
        assert {p.name for p in folder.iterdir()} == {"config.json", "metrics.parquet", "policy.npz", "evaluation.json"}
        assert len(store.metrics(run)) == 5  # 2000 steps / batch 400
        _, level, seed, _, _ = checkpoint.load_policy(folder / "policy.npz")
        assert (level, seed) == ((run.level, run.seed))
    # the bandit is scored exactly against its closed-form optimum
    assert index.optimum.notna().all() and (index.gap > -1e-9).all()
    assert index.loc[index.level == 0.0, "optimum"].eq(1.0).all()


def test_another_sweeps_directory_is_refused_unless_force(tiny_sweep, tmp_path):
    out, _ = tiny_sweep
    other = load_config(write_config(tmp_path, TINY.replace("lam = [0.0, 0.4]", "lam = [0.0]")))
    with pytest.raises(RewardRiskError, match="holds another sweep"):
        sweep(other, out, progress=False)
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "notes.txt").write_text("mine")
    with pytest.raises(RewardRiskError, match="not empty and holds no sweep"):
        sweep(other, stray, progress=False)
    assert (stray / "notes.txt").read_text() == "mine"


def test_finished_sweep_started_again_redoes_nothing(tiny_sweep):
    out, index = tiny_sweep
    store = ResultsStore(out)
    before = {r.id: (store.run_dir(r) / "evaluation.json").stat().st_mtime_ns for r in store.runs()}
    lines = []
    again = sweep(load_config(out.parent / "tiny.toml"), out, progress=False, echo=lines.append)
    assert lines == [f"resuming {out}: 6 of 6 runs finished and kept"]
    assert before == {r.id: (store.run_dir(r) / "evaluation.json").stat().st_mtime_ns for r in store.runs()}
    pd.testing.assert_frame_equal(again, index)


def _start(config, out):
    return subprocess.Popen([sys.executable, "-m", "rewardrisk.cli", "sweep", str(config), "--out", str(out),
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip


def _kill_when(proc, condition, timeout=240):
    start = time.monotonic()
    while not condition():
        assert proc.poll() is None, f"sweep ended before the kill point: {proc.communicate()[1].decode()[-2000:]}"
        assert time.monotonic() - start < timeout, "kill point never reached"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def test_resume_after_kills_at_several_points_equals_an_uninterrupted_sweep(tiny_sweep, tmp_path):
    reference_out, reference = tiny_sweep
    config = write_config(tmp_path)
    out = tmp_path / "out"
    store = ResultsStore(out)
    finished_at: dict[str, int] = {}

    def done_runs():
        return [p for p in (out / "runs").glob("**/evaluation.json")] if (out / "runs").exists() else []

    kill_points = [
        lambda: (out / "groups" / "rmad-ppo" / "training.npz").exists(),  # mid-training, first group
        lambda: len(done_runs()) >= 1,  # while writing the first group's runs
        lambda: (out / "groups" / "rcvar-ppo" / "training.npz").exists(),  # second group mid-training
    ]
    for point in kill_points:
        proc = _start(config, out)
        _kill_when(proc, point)
        for path in done_runs():
            finished_at.setdefault(str(path), path.stat().st_mtime_ns)
    proc = _start(config, out)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-2000:]
    assert finished_at, "no run had finished before the last kill"
    for path, mtime in finished_at.items():  # finished runs were not redone
        assert Path(path).stat().st_mtime_ns == mtime
    final = pd.read_csv(out / "index.csv")
    pd.testing.assert_frame_equal(final, pd.read_csv(reference_out / "index.csv"))
    assert store.index().status.eq("done").all()


# --- figures, report, CLI --------------------------------------------------------------------------


def test_figures_are_drawn_from_a_sweep(tiny_sweep, capsys):
    out, _ = tiny_sweep
    assert main(["plot", "all", str(out)]) == 0
    written = capsys.readouterr().out.split()
    for kind in ("learning-curves", "frontier", "rcvar-alpha", "histograms"):
        for fmt in ("png", "pdf"):
            path = out / "figures" / f"{kind}.{fmt}"
            assert str(path) in written and path.stat().st_size > 5000
    assert (out / "figures" / "frontier.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_is_self_contained(tiny_sweep, capsys):
    out, index = tiny_sweep
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 4
    assert "http://" not in page and "https://" not in page and "<script" not in page
    assert "Trained objective next to the optimum" in page
    for run in index.run:
        assert run in page


def test_cli_errors_exit_2_with_one_line(tmp_path, capsys):
    bad = write_config(tmp_path, TINY.replace("[algorithms.rcvar-ppo]", "[algorithms.rcvar-ddpg]"), "bad.toml")
    cases = [
        (["sweep", str(bad), "--out", str(tmp_path / "o")], "unknown algorithm 'rcvar-ddpg'"),
        (["sweep", str(tmp_path / "missing.toml")], "no such config file"),
        (["sweep", "nonesuch"], "unknown experiment 'nonesuch'; bundled: bandit"),
        (["sweep", "bandit", "--profile", "slow"], "unknown profile 'slow'"),
        (["sweep", "bandit", "--jobs", "0", "--out", str(tmp_path / "j")], "--jobs must be >= 1"),
        (["reproduce", "moon"], "unknown experiment 'moon'; bundled:"),
        (["plot", "all", str(tmp_path)], "no sweep here"),
        (["plot", "pie", str(tmp_path)], "'pie' is not one of"),
        (["report", str(tmp_path / "none")], "no sweep here"),
    ]
    for args, message in cases:
        code = main(args)
        err = capsys.readouterr().err
        assert code == 2, args
        assert message in err, (args, err)
        lines = [line for line in err.strip().splitlines() if not line.startswith("warning: ")]
        assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith("error: "), err
    assert not (tmp_path / "o").exists() and not (tmp_path / "j").exists()


def test_sweep_cli_refuses_another_sweeps_directory(tiny_sweep, tmp_path, capsys):
    out, _ = tiny_sweep
    other = write_config(tmp_path, TINY.replace("seeds = 2", "seeds = 3"), "other.toml")
    assert main(["sweep", str(other), "--out", str(out), "--no-progress"]) == 2
    assert "holds another sweep ('tiny'" in capsys.readouterr().err
    assert json.loads((out / "sweep.json").read_text())["config"]["seeds"] == [0, 1]


def test_parallel_jobs_give_the_same_index(tiny_sweep, tmp_path):
    reference_out, _ = tiny_sweep
    index = sweep(load_config(write_config(tmp_path)), tmp_path / "par", jobs=2, progress=False, echo=lambda _: None)
    assert index.status.eq("done").all()
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "par" / "index.csv"), pd.read_csv(reference_out / "index.csv"))
