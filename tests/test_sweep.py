"""Experiment configs, the results store (atomic writes, resume after kills),
figures, the report and the sweep/plot/report/reproduce CLI."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_learning import bandit_objective, bandit_optimum

from rewardrisk import io
from rewardrisk.cli import main
from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.config import bundled_names, load_config, parse_config
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.experiments.sweep import sweep
from rewardrisk.training import checkpoint

TINY = """
name = "tiny"
env = "bandit"
seeds = 2
total_steps = 4000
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
train = { curriculum_tau = 3.0 }
[comparison]
lam = 0.4
"""


def write_config(tmp_path, text=TINY, name="tiny.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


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
    assert by_algo["rmad-trpo"].config.update.max_kl == 0.01 and by_algo["rmad-ppo"].config.mean_bias == 0.8
    quick = load_config("bandit", "quick")
    assert quick.seeds == (0, 1) and quick.algorithms[0].config.total_steps == 100_000
    assert quick.fingerprint() != bandit.fingerprint()
    npr = load_config("noisy-point-reacher")
    npr_trpo = next(g.config for g in npr.algorithms if g.algo.endswith("trpo"))
    assert npr_trpo.gamma == 0.9 and npr_trpo.update.max_kl == 0.005
    for name in bundled_names():
        load_config(name, "quick")


def test_sweep_set_reaches_every_algorithm_that_takes_it(tmp_path, capsys):
    """--set on a sweep: a TrainConfig field for every algorithm, a policy update's field for the algorithms
    of that policy update; a name none takes, or a bad value, is one line before any work (exit 2)."""
    mixed = TINY.replace("[algorithms.rcvar-ppo]", "[algorithms.rcvar-trpo]")
    config = load_config(write_config(tmp_path, mixed)).with_settings({"clip": 0.1, "max_kl": 0.02, "gamma": 0.9})
    by_algo = {g.algo: g.config for g in config.algorithms}
    assert by_algo["rmad-ppo"].update.clip == 0.1 and by_algo["rcvar-trpo"].update.max_kl == 0.02
    assert by_algo["rmad-ppo"].gamma == by_algo["rcvar-trpo"].gamma == 0.9
    assert config.fingerprint() != load_config(write_config(tmp_path, mixed)).fingerprint()  # another sweep
    path, out = write_config(tmp_path), tmp_path / "out"
    for args, message in (
        (["--set", "max_kl=0.02"], "error: --set max_kl: no algorithm of this sweep takes it; valid: batch_size,"),
        (["--set", "clip=-0.1"], "error: ppo.clip must be > 0, got -0.1"),
        (["--gamma", "0"], "error: gamma must lie in (0, 1), got 0"),
    ):
        assert main(["sweep", str(path), "--out", str(out), "--no-progress", *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith(message) and len(err.strip().splitlines()) == 1, err
        assert not out.exists()


def test_overrides_merge_per_algorithm_and_profile():
    raw = {
        "env": "bandit",
        "seeds": [3, 7],
        "total_steps": 800,
        "train": {"batch_size": 400, "ppo": {"n_epochs": 3}},
        "algorithms": {"rcvar-ppo": {"alpha": 0.5, "train": {"curriculum_tau": 5.0, "ppo": {"clip": 0.1}}}, "ppo": {}},
        "profiles": {"short": {"total_steps": 400, "algorithms": {"rcvar-ppo": {"alpha": [0.25, 0.5]}}}},
    }
    base = parse_config(raw)
    rc = base.algorithms[0]
    assert base.seeds == (3, 7) and rc.levels == (0.5,) and rc.config.curriculum_tau == 5.0
    assert rc.config.update.n_epochs == 3 and rc.config.update.clip == 0.1 and rc.config.total_steps == 800
    assert base.algorithms[1].levels == () and base.algorithms[1].config.update.clip == 0.2
    short = parse_config(raw, "short")
    assert short.algorithms[0].levels == (0.25, 0.5) and short.algorithms[0].config.total_steps == 400
    assert short.algorithms[0].config.curriculum_tau == 5.0


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"colour": 1}, "unknown top-level key 'colour'; valid: name, description, env"),
        ({"env": "moon"}, "unknown environment 'moon'; valid:"),
        ({"algorithms": {"rmad-sac": {}}}, "unknown algorithm 'rmad-sac' in [algorithms]; valid: ppo, trpo"),
        (
            {"algorithms": {"rmad-ppo": {"alpha": [0.5]}}},
            "algorithms.rmad-ppo: algorithm rmad-ppo takes lam, not alpha",
        ),
        ({"algorithms": {"ppo": {"lam": [0.5]}}}, "ppo is risk-neutral and takes no risk level, not lam"),
        ({"algorithms": {"rcvar-ppo": {"alpha": [1.5]}}}, "alpha must lie in (0, 1]"),
        ({"algorithms": {"rmad-ppo": {"lam": [-1.0]}}}, "lam must be >= 0"),
        ({"algorithms": {"rmad-ppo": {}}}, "algorithms.rmad-ppo needs one or more levels, e.g. lam = [0.5]"),
        ({"algorithms": {"rmad-ppo": {"lam": 0.1, "speed": 2}}}, "unknown key in algorithms.rmad-ppo 'speed'"),
        ({"train": {"batchsize": 10}}, "unknown key in [train] 'batchsize'; valid: batch_size"),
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
    io.atomic_write_text(target, "old")

    def half_then_crash(f):
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        io.atomic_write_bytes(target, half_then_crash)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["index.csv"]


# --- the sweep and its store ------------------------------------------------------------------


def test_sweep_writes_every_run_and_an_index(tiny_sweep):
    out, index = tiny_sweep
    assert list(index.run) == [
        "rmad-ppo/lam=0/seed=0",
        "rmad-ppo/lam=0/seed=1",
        "rmad-ppo/lam=0.4/seed=0",
        "rmad-ppo/lam=0.4/seed=1",
        "rcvar-ppo/alpha=0.5/seed=0",
        "rcvar-ppo/alpha=0.5/seed=1",
    ]
    assert (index.status == "done").all()
    assert pd.read_csv(out / "index.csv").run.tolist() == index.run.tolist()
    pd.testing.assert_frame_equal(pd.read_parquet(out / "index.parquet"), index)
    store = ResultsStore(out)
    for run in store.runs():
        folder = store.run_dir(run)
        assert {p.name for p in folder.iterdir()} == {
            "config.json",
            "metrics.parquet",
            "metrics.csv",
            "policy.npz",
            "evaluation.json",
        }
        assert len(store.metrics(run)) == 10  # 4000 steps / batch 400
        _, level, seed, _ = checkpoint.load_policy(folder / "policy.npz")
        assert (level, seed) == ((run.level, run.seed))
    # the bandit is scored exactly: each run's objective is the closed form at its trained mean
    # action, the optimum the best fixed action's (both recomputed here from the reward law)
    for _, row in index.iterrows():
        algo = "rmad" if row.algo.startswith("rmad") else "rcvar"
        assert row.objective == pytest.approx(bandit_objective(row.mean_action, algo, row.level), abs=1e-6)
        assert row.optimum == pytest.approx(bandit_optimum(algo, row.level)[1], abs=1e-6)
        assert row.gap == pytest.approx(row.optimum - row.objective, abs=1e-12)
        assert row.optimal_action == pytest.approx(bandit_optimum(algo, row.level)[0], abs=1e-4)
    assert index.loc[index.level == 0.0, "optimum"].eq(1.0).all()


def test_another_sweeps_directory_is_refused_unless_force(tiny_sweep, tmp_path):
    out, _ = tiny_sweep
    other = load_config(write_config(tmp_path, TINY.replace("lam = [0.0, 0.4]", "lam = [0.0, 0.4, 0.8]")))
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
    return subprocess.Popen(
        [sys.executable, "-m", "rewardrisk.cli", "sweep", str(config), "--out", str(out), "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _kill_when(proc, condition, timeout=240):
    start = time.monotonic()
    while not condition():
        assert proc.poll() is None, f"sweep ended before the kill point: {proc.communicate()[1].decode()[-2000:]}"
        assert time.monotonic() - start < timeout, "kill point never reached"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


@pytest.mark.slow  # targeted kill points; seeded random ones run in the default suite (test_faults)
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


def test_sweep_tensorboard_and_csv_of_every_run(tiny_sweep, capsys, tmp_path):
    """--tensorboard on a finished sweep (nothing retrained): each run's curve as event files, equal
    to its metrics.parquet, which metrics.csv repeats."""
    from test_host import tensorboard_events

    out = tmp_path / "out"
    shutil.copytree(tiny_sweep[0], out)
    config = write_config(tmp_path)
    assert main(["sweep", str(config), "--out", str(out), "--no-progress", "--tensorboard", str(tmp_path / "tb")]) == 0
    assert "tensorboard: 6 runs -> " in capsys.readouterr().err
    store = ResultsStore(out)
    for run in store.runs():
        frame = store.metrics(run)
        pd.testing.assert_frame_equal(pd.read_csv(store.run_dir(run) / "metrics.csv"), frame, check_dtype=False)
        logged = [
            (e.step, v.simple_value)
            for e in tensorboard_events(tmp_path / "tb" / run.id.replace("/", "_"))
            for v in e.summary.value
            if v.tag == "train/J"
        ]
        assert logged == [(int(s), float(np.float32(j))) for s, j in zip(frame.env_steps, frame.J)]


def test_figures_are_drawn_from_a_sweep(tiny_sweep, capsys, tmp_path):
    out, _ = tiny_sweep
    assert main(["plot", "all", str(out)]) == 0
    written = capsys.readouterr().out.split()
    assert len(written) == 2 * len(BANDIT_FIGURES)
    for kind in BANDIT_FIGURES:
        for fmt in ("png", "pdf"):
            path = out / "figures" / f"{kind}.{fmt}"
            assert str(path) in written
        assert (out / "figures" / f"{kind}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / "figures" / f"{kind}.pdf").read_bytes()[:5] == b"%PDF-"
    # beside each figure its numbers; the drawing reads nothing else: drawn from the file, the same picture
    from rewardrisk.experiments.figures import FIGURES
    from rewardrisk.experiments.figures.common import save

    for kind in BANDIT_FIGURES:
        data = json.loads((out / "figures" / f"{kind}.json").read_text())
        again = tmp_path / "again"
        save(FIGURES[kind].drawing()(data), again, kind)
        assert (again / f"{kind}.png").read_bytes() == (out / "figures" / f"{kind}.png").read_bytes(), kind
    curves = json.loads((out / "figures" / "learning-curves.json").read_text())
    store = ResultsStore(out)
    run = next(r for r in store.runs() if r.algo == "rcvar-ppo" and r.seed == 0)
    (panel,) = [p for p in curves["panels"] if p["algo"] == "rcvar-ppo"]
    # under its curriculum the curve is at the target alpha 0.5, the curriculum's alpha_k dotted apart
    runs = [r for r in store.runs() if r.algo == "rcvar-ppo"]
    target = [store.metrics(r)["target_objective"].to_numpy() for r in runs]
    at_alpha_k = [store.metrics(r)["objective"].to_numpy() for r in runs]
    assert panel["curves"][0]["mean"] == pytest.approx(np.mean(target, 0).tolist(), abs=1e-12)
    assert panel["curves"][0]["curriculum"] == pytest.approx(np.mean(at_alpha_k, 0).tolist(), abs=1e-12)
    assert np.all(np.mean(target, 0) < np.mean(at_alpha_k, 0))  # alpha_k > 0.5: a larger RCVaR
    alpha = store.metrics(run)["alpha"].to_numpy()
    assert alpha[0] == 1.0 and alpha[1] == pytest.approx(0.5 + 0.5 * 0.5 ** (1 / 3), rel=1e-6)
    assert np.all(np.diff(alpha) < 0)
    assert all(c["curriculum"] is None for p in curves["panels"] if p["algo"] == "rmad-ppo" for c in p["curves"])
    assert panel["curves"][0]["steps"] == store.metrics(run)["env_steps"].tolist()


BANDIT_FIGURES = (
    "learning-curves",
    "comparison",
    "frontier",
    "rcvar-alpha",
    "histograms",
    "optimal-action",
    "criteria",
)


def _visible_axes(fig):
    return [ax for ax in fig.axes if ax.get_visible()]


def _labelled(ax):
    return bool(ax.get_xlabel()) and bool(ax.get_ylabel())


def _inside_canvas(fig) -> bool:
    """Every artist (titles, labels, legends outside the axes) lies within the figure."""
    fig.canvas.draw()
    box = fig.get_tightbbox(fig.canvas.get_renderer())  # inches
    return box.x0 >= 0 and box.y0 >= 0 and box.x1 <= fig.get_figwidth() and box.y1 <= fig.get_figheight()


def _lines(ax, style):
    return [ln for ln in ax.get_lines() if ln.get_linestyle() == style]


def test_figures_show_what_the_sweep_holds(tiny_sweep):
    """The tiny sweep: rmad-ppo at lam 0 and 0.4, rcvar-ppo at alpha 0.5, two seeds each."""
    from rewardrisk.experiments.figures import render

    store = ResultsStore(tiny_sweep[0])
    fig = render.figure("learning-curves", store)[1]
    axes = _visible_axes(fig)
    assert [ax.get_title() for ax in axes] == ["rmad-ppo", "rcvar-ppo"] and all(map(_labelled, axes))
    solid = [[ln for ln in ax.get_lines() if ln.get_linestyle() == "-"] for ax in axes]
    assert [len(s) for s in solid] == [2, 1]  # one mean curve per level
    assert [ln.get_label() for ln in solid[0]] == ["lam=0", "lam=0.4"]
    assert all(len(ln.get_xdata()) == 10 for s in solid for ln in s)  # 10 iterations of 400 steps
    dashed = [ln for ln in axes[0].get_lines() if ln.get_linestyle() == "--"]
    assert sorted(ln.get_ydata()[0] for ln in dashed) == pytest.approx(
        sorted(bandit_optimum("rmad", lam)[1] for lam in (0.0, 0.4)), abs=1e-6
    )  # the optima, dashed

    fig = render.figure("frontier", store)[1]
    axes = _visible_axes(fig)
    assert len(axes) == 2 and all(map(_labelled, axes)) and _inside_canvas(fig)
    points = {c.get_label(): c.get_offsets() for c in axes[0].collections}
    assert {k: len(v) for k, v in points.items()} == {"rmad-ppo": 4, "rcvar-ppo": 2}  # every trained run is a point
    family = axes[0].get_lines()[0]
    assert len(family.get_xdata()) == 401  # the fixed actions 0 ... 1, in closed form
    actions = sorted(store.evaluation(r)["mean_action"] for r in store.runs() if r.algo == "rmad-ppo")
    for (rmad, J), a in zip(sorted(points["rmad-ppo"].tolist(), key=lambda p: -p[1]), actions):
        sigma = np.sqrt(2) * ((1 - a) ** 2 + 1e-5)  # a deterministic bandit policy is a fixed action: on the curve
        assert J == pytest.approx(1 - a, abs=1e-6) and rmad == pytest.approx(sigma * np.sqrt(2 / np.pi), abs=1e-6)
    assert "exact values" in fig._suptitle.get_text()

    fig = render.figure("rcvar-alpha", store)[1]
    (ax,) = _visible_axes(fig)
    assert ax.get_title() == "rcvar-ppo" and _labelled(ax)
    assert [ln.get_label() for ln in ax.get_lines()] == ["alpha=0.5", "best fixed policy"]

    fig = render.figure("histograms", store)[1]
    axes = _visible_axes(fig)
    assert [ax.get_title() for ax in axes] == ["rmad-ppo lam=0", "rmad-ppo lam=0.4", "rcvar-ppo alpha=0.5"]
    assert all(ax.get_xlabel() == "reward" and ax.get_ylabel() == "density" for ax in axes) and _inside_canvas(fig)
    runs = [r for r in store.runs() if r.seed == 0]
    for ax, run in zip(axes, runs):
        ev = store.evaluation(run)
        marked = [ln.get_xdata()[0] for ln in ax.get_lines()]
        assert marked == pytest.approx([ev["rcvar_curve"]["0.1"], ev["rcvar_curve"]["0.5"], ev["J"]])  # two alphas, J
        assert ax.xaxis.get_offset_text().get_text() == ""  # no offset label detached at a corner
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["RCVaR at alpha 0.1", "RCVaR at alpha 0.5", "J (expected reward)", "occupancy-sampled rewards"]


def test_comparison_optimal_action_and_criteria_figures(tiny_sweep, tmp_path, monkeypatch):
    """The tiny sweep compares rmad-ppo at lam 0.4 (its [comparison]) with rcvar-ppo at its one level."""
    import shutil

    from rewardrisk.evaluation import optimum as optimum_module
    from rewardrisk.evaluation.optimum import exact_optimum
    from rewardrisk.experiments import figures
    from rewardrisk.experiments.figures import render, training  # noqa: F401

    store = ResultsStore(tiny_sweep[0])
    a_star = exact_optimum("bandit", "rmad-ppo", 0.4)["exact_action"]

    def computed_again(*args, **kwargs):
        raise AssertionError("a closed-form curve computed while drawing")

    # the closed-form curves were computed once, into the store, by the sweep: drawing computes none
    assert (tiny_sweep[0] / "optimum" / "exact.json").is_file()
    monkeypatch.setattr(optimum_module, "closed_form_optimum", computed_again)
    monkeypatch.setattr(optimum_module, "exact_family", computed_again)
    assert figures.training.comparison_levels(store) == ({"rmad-ppo": 0.4, "rcvar-ppo": 0.5}, True)
    fig = render.figure("comparison", store)[1]
    axes = _visible_axes(fig)
    assert [ax.get_ylabel() for ax in axes] == ["J: expected reward (training batch)", "RMAD (training batch)"]
    assert all(map(_labelled, axes)) and _inside_canvas(fig)
    for ax, column in zip(axes, ("J", "rmad")):
        solid, dashed = _lines(ax, "-"), _lines(ax, "--")
        assert len(solid) == 2 and len(dashed) == 2  # one curve per algorithm, and its optimal fixed policy
        run = next(r for r in store.runs() if r.algo == "rmad-ppo" and r.level == 0.4)
        steps = store.metrics(run)["env_steps"].to_numpy()
        assert solid[0].get_xdata() == pytest.approx(steps)
        sigma = np.sqrt(2) * ((1 - a_star) ** 2 + 1e-5)
        expected = {"J": 1 - a_star, "rmad": sigma * np.sqrt(2 / np.pi)}[column]
        assert dashed[0].get_ydata()[0] == pytest.approx(expected, abs=1e-9)
        finals = [c for c in ax.collections if c.get_offsets().shape[0] == 2 and c.get_label().startswith("_")]
        ends = sorted(np.asarray(finals[0].get_offsets())[:, 1])  # rmad-ppo's two seeds, at their exact values
        actions = [store.evaluation(r)["mean_action"] for r in store.runs() if r.algo == "rmad-ppo" and r.level == 0.4]
        sigmas = [np.sqrt(2) * ((1 - a) ** 2 + 1e-5) for a in actions]
        exact = {"J": [1 - a for a in actions], "rmad": [s * np.sqrt(2 / np.pi) for s in sigmas]}[column]
        assert ends == pytest.approx(sorted(exact), abs=1e-6)
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "rmad-ppo (lam=0.4)",
        "rcvar-ppo (alpha=0.5)",
        "the trained deterministic policy (each seed)",
        "its optimal fixed policy",
    ]
    copy = tmp_path / "copy"  # without a [comparison], each algorithm's middle level
    shutil.copytree(tiny_sweep[0], copy)
    meta = json.loads((copy / "sweep.json").read_text())
    meta["config"].pop("comparison")
    (copy / "sweep.json").write_text(json.dumps(meta))
    assert figures.training.comparison_levels(ResultsStore(copy)) == ({"rmad-ppo": 0.0, "rcvar-ppo": 0.5}, False)

    fig = render.figure("optimal-action", store)[1]
    axes = _visible_axes(fig)
    assert [ax.get_title() for ax in axes] == ["Mean-RMAD", "RCVaR"] and all(map(_labelled, axes))
    assert _inside_canvas(fig)
    brute, exact = axes[0].get_lines()
    assert brute.get_label() == "brute force (101 actions)" and exact.get_label() == "closed form"
    at = list(exact.get_xdata()).index(0.4)
    assert exact.get_ydata()[at] == pytest.approx(a_star, abs=1e-4)
    assert abs(brute.get_ydata()[list(brute.get_xdata()).index(0.4)] - exact.get_ydata()[at]) <= 0.03
    (trained,) = axes[0].collections
    assert len(trained.get_offsets()) == 4  # 2 levels x 2 seeds, at their levels and trained actions
    actions = sorted((r.level, store.evaluation(r)["mean_action"]) for r in store.runs() if r.algo == "rmad-ppo")
    assert np.array(sorted(map(tuple, trained.get_offsets().tolist()))) == pytest.approx(np.array(actions))

    fig = render.figure("criteria", store)[1]
    axes = _visible_axes(fig)
    assert len(axes) == 2 and all(map(_labelled, axes)) and _inside_canvas(fig)
    chosen = {c.get_label().split(" optimum")[0]: np.asarray(c.get_offsets()) for c in axes[0].collections}
    assert set(chosen) == {"Mean-RMAD", "RCVaR", "Mean-Volatility"}
    for points in chosen.values():  # each criterion's choices are fixed actions: on the exact J-RMAD curve
        J = points[:, 1]
        sigma = np.sqrt(2) * (J**2 + 1e-5)
        assert points[:, 0] == pytest.approx(sigma * np.sqrt(2 / np.pi), abs=1e-9)
    assert chosen["RCVaR"][:, 1].max() == pytest.approx(1.0) and chosen["Mean-RMAD"][:, 1].max() == pytest.approx(1.0)


@pytest.mark.parametrize(
    "env_name, policies",
    [("bridge", ["short-bridge", "long-bridge", "fall"]), ("garden", ["go-fast", "go-slow", "quit"])],
)
def test_grid_figures_show_every_fixed_policy(env_name, policies):

    from rewardrisk import envs
    from rewardrisk.experiments import figures
    from rewardrisk.experiments.figures import families, grids, render, robots, training  # noqa: F401
    from rewardrisk.experiments.figures import policies as _policies  # noqa: F401

    fig = figures.grids.fixed_policies(figures.grids.fixed_policies_data(envs.make(env_name)))
    axes = _visible_axes(fig)
    assert [ax.get_title() for ax in axes] == [
        "Mean-RMAD of the fixed policies",
        "RCVaR of the fixed policies",
        "Mean-Volatility of the fixed policies",
    ]
    assert all(map(_labelled, axes))
    for ax in axes:
        assert [ln.get_label() for ln in ax.get_lines()][:3] == policies
    assert _inside_canvas(fig)
    fig = figures.grids.layout(figures.grids.layout_data(envs.make(env_name)))
    (ax,) = _visible_axes(fig)
    env = envs.make(env_name)
    routes = ax.get_lines()
    assert [ln.get_label() for ln in routes] == [f"route: {p}" for p in policies]
    for line in routes:  # each route starts at the start cell and moves one cell or two at a time
        start = np.array([line.get_xdata()[0], line.get_ydata()[0]])
        offset = start - np.array(env.start_cell[::-1])
        assert np.allclose(offset, offset[0]) and abs(offset[0]) <= 0.12 + 1e-9
    key = [t.get_text() for t in fig.legends[0].get_texts()]
    cells = sorted(set(env.grid.flat))
    assert sorted(k.split()[0] for k in key[: len(cells)]) == cells  # every kind of cell has its entry in the key
    assert any("goal (absorbing" in k for k in key) and key[len(cells) :] == [f"route: {p}" for p in policies]
    assert _inside_canvas(fig)
    assert len(ax.texts) == env.n_states  # every cell is labelled with its character


def test_the_robots_figure_is_refused_where_no_episode_ends_early(tiny_sweep):
    from rewardrisk.experiments import figures
    from rewardrisk.experiments.figures import families, grids, render, robots, training  # noqa: F401
    from rewardrisk.experiments.figures import policies as _policies  # noqa: F401

    with pytest.raises(RewardRiskError, match="'fall-rates' is for an env whose episodes can end early"):
        figures.render.plot("fall-rates", tiny_sweep[0])


def test_the_cli_offers_every_figure_and_numbers_read_plainly():
    from rewardrisk.cli.training import plot
    from rewardrisk.experiments import figures
    from rewardrisk.experiments.report import _fmt

    choices = next(p for p in plot.params if p.name == "kind").type.choices
    assert list(choices) == ["all", *figures.NAMES]
    listed = [line.split()[0] for line in plot.help.split("\b\n")[1].splitlines()]
    assert listed == list(figures.NAMES)  # --help describes each, from the registry
    assert [_fmt(-0.00001), _fmt(-0.00006), _fmt(0.0), _fmt(float("nan")), _fmt(None)] == [
        "0.0000",
        "-0.0001",
        "0.0000",
        "&ndash;",
        "&ndash;",
    ]


def test_a_sweep_started_again_keeps_its_results_and_takes_new_comparison_levels(tiny_sweep, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(tiny_sweep[0], out)
    before = json.loads((out / "sweep.json").read_text())
    config = load_config(write_config(tmp_path, TINY.replace("lam = 0.4\n", "lam = 0.0\n")))
    index = sweep(config, out, progress=False, echo=lambda _: None)
    after = json.loads((out / "sweep.json").read_text())
    assert after["fingerprint"] == before["fingerprint"] and after["config"]["comparison"] == {"lam": 0.0}
    pd.testing.assert_frame_equal(index, tiny_sweep[1])


def test_report_is_self_contained(tiny_sweep, capsys):
    out, index = tiny_sweep
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == len(BANDIT_FIGURES)
    for kind in BANDIT_FIGURES:
        assert f"<h2>{kind.replace('-', ' ')}</h2><p>" in page  # each figure under its name, with a caption
    assert "-0.0000" not in page and "None" not in page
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
        (["reproduce", "bandit", "--quick", "--profile", "long"], "--quick is --profile quick"),
        (["reproduce", "bandit", "--profile", "long"], "unknown profile 'long'"),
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


@pytest.mark.slow  # the default suite runs --jobs 2 in the host sweep (tests/test_host.py) and the fault tests
def test_parallel_jobs_give_the_same_index(tiny_sweep, tmp_path):
    reference_out, _ = tiny_sweep
    index = sweep(load_config(write_config(tmp_path)), tmp_path / "par", jobs=2, progress=False, echo=lambda _: None)
    assert index.status.eq("done").all()
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "par" / "index.csv"), pd.read_csv(reference_out / "index.csv"))


ONE_RUN = """
name = "one"
env = "bandit"
seeds = [3]
total_steps = 4000
[train]
batch_size = 400
[evaluation]
episodes = 100
histogram_samples = 1000
optimum_episodes = 500
bootstrap = 10
[algorithms.rcvar-ppo]
alpha = [0.5]
[profiles.quick]
total_steps = 2000
"""


def test_force_replaces_another_sweep(tiny_sweep, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(tiny_sweep[0], out)
    (out / "notes.txt").write_text("the user's own file")
    config = load_config(write_config(tmp_path, ONE_RUN, "one.toml"))
    index = sweep(config, out, force=True, progress=False, echo=lambda _: None)
    assert index.run.tolist() == ["rcvar-ppo/alpha=0.5/seed=3"] and index.status.eq("done").all()
    assert not (out / "runs" / "rmad-ppo").exists() and not (out / "groups" / "rmad-ppo").exists()
    assert json.loads((out / "sweep.json").read_text())["fingerprint"] == config.fingerprint()
    assert (out / "notes.txt").read_text() == "the user's own file"  # only the store's own entries go
    assert len(ResultsStore(out).metrics(ResultsStore(out).runs()[0])) == 10  # 4000 / 400 iterations


def test_reproduce_a_users_toml_end_to_end(tmp_path, capsys):
    path = write_config(tmp_path, ONE_RUN, "one.toml")
    out = tmp_path / "rep"
    assert main(["reproduce", str(path), "--quick", "--out", str(out), "--no-progress"]) == 0
    stdout = capsys.readouterr().out
    assert f"report: {out / 'report.html'}" in stdout and "one (quick)" in stdout
    assert "rcvar-ppo" in stdout and "0.5" in stdout
    page = (out / "report.html").read_text()
    assert "rcvar-ppo/alpha=0.5/seed=3" in page and page.count("data:image/png;base64,") == len(BANDIT_FIGURES)
    assert len(ResultsStore(out).metrics(ResultsStore(out).runs()[0])) == 5  # the quick profile's 2000 steps
    assert {p.stem for p in (out / "figures").glob("*.png")} == set(BANDIT_FIGURES)


TINY_BRIDGE = """
name = "tiny-bridge"
env = "bridge"
seeds = 1
total_steps = 1000
[train]
batch_size = 1000
[evaluation]
episodes = 100
histogram_samples = 1000
bootstrap = 10
[algorithms.ppo]
[algorithms.rcvar-ppo]
alpha = [0.6]
[comparison]
alpha = 0.6
"""


@pytest.mark.slow  # a second sweep (Bridge) end to end; the grid envs are checked exactly in test_grid
def test_a_grid_sweep_scores_and_classifies_each_run_exactly(tmp_path):
    """Bridge: each run's objective is the exact value of its greedy policy, its behaviour is
    classified, the optimum is the best named fixed policy, and the report and the grid figures
    are drawn."""
    from rewardrisk import envs
    from rewardrisk.evaluation.optimum import exact_policy_values
    from rewardrisk.experiments.report import write_report

    out = tmp_path / "out"
    index = sweep(
        load_config(write_config(tmp_path, TINY_BRIDGE, "bridge.toml")), out, progress=False, echo=lambda _: None
    )
    assert index.status.eq("done").all() and len(index) == 2
    assert set(index.columns) >= {"behaviour", "bad_rate", "goal_rate", "optimal_action"}
    assert "mean_action" not in index.columns  # the bandit's column is the bandit's
    fixed = set(envs.make("bridge").fixed_policies())
    assert set(index.behaviour) <= fixed | {"stall", "other"}
    names, values = exact_policy_values("bridge", "rcvar-ppo", [0.6])
    row = index[index.algo == "rcvar-ppo"].iloc[0]
    assert row.optimal_action == names[int(values[0].argmax())] == "long-bridge"
    assert row.optimum == pytest.approx(float(values[0].max()), abs=1e-9)
    assert row.gap == pytest.approx(row.optimum - row.objective, abs=1e-12)
    assert 0.0 <= row.bad_rate <= 1.0 and 0.0 <= row.goal_rate <= 1.0
    page = write_report(out).read_text()
    grid_figures = (
        "learning-curves",
        "comparison",
        "frontier",
        "rcvar-alpha",
        "histograms",
        "criteria",
        "fixed-policies",
        "layout",
    )
    assert "behaviours" in page and page.count("data:image/png;base64,") == len(grid_figures)
    assert {p.stem for p in (out / "figures").glob("*.png")} == set(grid_figures)

    from rewardrisk.experiments import figures
    from rewardrisk.experiments.figures import families, grids, render, robots, training  # noqa: F401
    from rewardrisk.experiments.figures import policies as _policies  # noqa: F401

    store = ResultsStore(out)
    fig = render.figure("frontier", store)[1]  # the trained policies at their exact values, from dynamic programming
    points = {c.get_label(): np.asarray(c.get_offsets()) for c in _visible_axes(fig)[0].collections[1:]}
    for run in store.runs():
        ev = store.evaluation(run)
        assert points[run.algo].tolist() == [[ev["exact_rmad"], ev["exact_J"]]]
    fig = render.figure("criteria", store)[1]
    axes = _visible_axes(fig)
    chosen = {c.get_label().split(" optimum")[0]: np.asarray(c.get_offsets()) for c in axes[0].collections[1:]}
    family = store.family()
    where = {name: [family["rmad"][i], family["J"][i]] for i, name in enumerate(family["grid"])}
    assert where["fall"] in chosen["Mean-RMAD"].tolist() and where["fall"] in chosen["Mean-Volatility"].tolist()
    assert where["fall"] not in chosen["RCVaR"].tolist()  # RCVaR never chooses to fall (docs/math.md §5)
    assert _inside_canvas(fig) and all(map(_labelled, axes))
    with pytest.raises(RewardRiskError, match="'optimal-action' is for an env with a one-parameter family"):
        figures.render.plot("optimal-action", out)  # Bridge's fixed policies are named, not a parameter
    fig = render.figure("comparison", store)[1]
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "ppo (risk-neutral)",
        "rcvar-ppo (alpha=0.6)",
        "the trained deterministic policy (each seed)",
        "its optimal fixed policy",
    ]


TINY_NPR = """
name = "tiny-npr"
env = "noisy-point-reacher"
seeds = 1
total_steps = 400
[train]
batch_size = 200
[evaluation]
episodes = 20
histogram_samples = 500
optimum_episodes = 50
bootstrap = 10
[algorithms.rmad-ppo]
lam = [0.0, 0.26]
[comparison]
lam = 0.26
"""


@pytest.mark.slow  # a third sweep end to end, for its figures
def test_a_point_reacher_sweep_draws_its_speed_and_monte_carlo_figures(tmp_path):
    """No closed form: the frontier shows Monte Carlo estimates with bootstrap intervals, the
    optimal-action figure the brute-force speed, and each run its speed at the start."""
    import jax

    from rewardrisk import envs
    from rewardrisk.experiments.figures import families, grids, render, robots, training  # noqa: F401
    from rewardrisk.experiments.figures import policies as _policies  # noqa: F401

    out = tmp_path / "out"
    index = sweep(load_config(write_config(tmp_path, TINY_NPR, "npr.toml")), out, progress=False, echo=lambda _: None)
    store = ResultsStore(out)
    optimum = {row["level"]: row["speed"] for row in store.optimum("rmad-ppo")["optimum"]}
    assert index.optimal_action.tolist() == [optimum[0.0], optimum[0.26]]
    env = envs.make("noisy-point-reacher")
    obs, _ = env.evaluation_starts(jax.random.PRNGKey(12345), 256)
    for run, speed in zip(store.runs(), index.mean_action):  # the deterministic policy's mean |action| at the start
        *_, trained = checkpoint.load_policy(store.run_dir(run) / "policy.npz")
        policy, params = trained.network, trained.params
        actions = np.array([np.asarray(policy.mode(policy.distribution(params, x)))[0] for x in np.asarray(obs)])
        assert speed == pytest.approx(np.abs(np.clip(actions, -2, 2)).mean(), rel=1e-5)
    fig = render.figure("frontier", store)[1]
    axes = _visible_axes(fig)
    assert "Monte Carlo" in fig._suptitle.get_text() and _inside_canvas(fig)
    bars = [c for c in axes[0].containers if c.get_label() == "rmad-ppo"]
    assert len(bars) == 1 and len(bars[0].lines[0].get_xdata()) == 2  # two runs, each with its intervals
    fig = render.figure("optimal-action", store)[1]
    (ax,) = _visible_axes(fig)
    assert [ln.get_label() for ln in ax.get_lines()] == ["brute force (201 speeds)"]  # no closed form here
    assert ax.get_ylabel() == "optimal speed" and _inside_canvas(fig)
    assert np.asarray(ax.collections[0].get_offsets()).tolist() == [
        [0.0, index.mean_action[0]],
        [0.26, index.mean_action[1]],
    ]


def test_the_store_builds_its_env_once_with_the_configs_keyword_arguments(tmp_path, monkeypatch):
    """The optimum, the family and the figures all read the env as the config builds it (here Bridge
    with absorbing termination), not a default one rebuilt from its name."""
    from rewardrisk import envs
    from rewardrisk.envs import registry
    from rewardrisk.evaluation.optimum import family_measures
    from rewardrisk.experiments.sweep import write_family
    from rewardrisk.experiments.units import write_optimum

    text = TINY_BRIDGE.replace("[train]\n", "[train]\nenv_kwargs = { absorbing_termination = true }\n")
    config = load_config(write_config(tmp_path, text, "bridge.toml"))
    store = ResultsStore(tmp_path / "out")
    store.open(config)
    assert store.env is store.env and store.env.absorbing_termination
    built, make = [], envs.make  # every env built from here on (by name, or by name inside as_env)

    def recording_make(name, **kwargs):
        built.append(kwargs)
        return make(name, **kwargs)

    monkeypatch.setattr(envs, "make", recording_make)
    monkeypatch.setattr(registry, "make", recording_make)
    write_family(store, config)
    write_optimum(store, config, config.algorithms[1])
    assert built and all(kwargs == {"absorbing_termination": True} for kwargs in built)
    assert store.family() == json.loads(json.dumps(family_measures(store.env, config.evaluation.alphas)))
    assert store.optimum("rcvar-ppo")["optimum"][0]["policy"] == "long-bridge"  # alpha 0.6: the safe route
