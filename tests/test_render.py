"""Pictures of trained robots (`experiments.gait`, `rewardrisk render`, `Agent.record`): real
renderers (MuJoCo offscreen for the Brax robots, PyBullet's TinyRenderer, gymnasium's MuJoCo), tiny
episodes and small frames."""

import io
import json
import sys

import imageio_ffmpeg
import jax
import numpy as np
import pytest
from PIL import Image, ImageSequence

import rewardrisk
from rewardrisk.cli import main
from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments import gait
from rewardrisk.rl.trained import TrainedPolicy
from rewardrisk.training import Trainer, checkpoint, paper_config


def _untrained(env_name: str, algo: str = "ppo", seed: int = 0):
    config = paper_config(env_name, algo, total_steps=8000)
    trainer = Trainer(config)
    params = trainer.init(jax.random.PRNGKey(seed)).policy_params
    return config, trainer.env, TrainedPolicy.of(trainer.env, trainer.policy, params)


def _assert_a_film(film, n_steps):
    assert len(film.frames) == n_steps + 1 and film.steps.tolist() == list(range(n_steps + 1))
    first = film.frames[0]
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    assert all(f.std() > 5 for f in film.frames)  # not blank
    assert all(np.abs(a.astype(int) - b.astype(int)).mean() > 0 for a, b in zip(film.frames, film.frames[1:]))
    assert film.torso_x is not None and film.torso_x[-1] != film.torso_x[0]  # the torso moved, as its state says


@pytest.fixture(scope="module")
def brax_film():
    config, env, trained = _untrained("hopper-brax")
    return env, trained, gait.record(env, trained, episode=0, width=96, height=72, max_steps=12)


def test_the_brax_hopper_is_filmed_by_mujoco_from_its_own_physics(brax_film):
    env, trained, film = brax_film
    _assert_a_film(film, 12)
    assert film.frames[0].shape == (72, 96, 3) and film.frame_rate == pytest.approx(125.0) and not film.terminated
    again = gait.record(env, trained, episode=0, width=96, height=72, max_steps=12)  # same seed, same frames
    assert all(np.array_equal(a, b) for a, b in zip(film.frames, again.frames))
    other = gait.record(env, trained, episode=1, width=96, height=72, max_steps=12)
    assert not np.array_equal(film.torso_x, other.torso_x)  # another episode: another start and noise


def test_filmstrips_and_animations_hold_the_frames_asked_for(brax_film, tmp_path):
    _, _, film = brax_film
    fig = gait.filmstrip(film, 4, "a title")
    images = [ax for ax in fig.axes if ax.images]
    assert len(images) == 4 and [ax.get_title().split("\n")[0] for ax in images] == [
        "step 0",
        "step 4",
        "step 8",
        "step 12",
    ]
    assert images[-1].get_title().endswith("t = 0.10 s")  # 12 steps of 8 ms
    assert gait.frame_indices(film, 100).tolist() == list(range(13))  # never more frames than the episode has
    stride = gait.animation_stride(film)
    assert stride == 5  # 8 ms a step: every fifth, 40 ms a frame (GIF counts in 10 ms), in real time
    gif = gait.write_animation(film, tmp_path / "hopper.gif")
    with Image.open(gif) as image:
        frames = list(ImageSequence.Iterator(image))
        assert len(frames) == len(film.frames[::stride]) and image.info["duration"] == 40
    mp4 = gait.write_animation(film, tmp_path / "hopper.mp4")
    reader = imageio_ffmpeg.read_frames(str(mp4))
    meta = next(reader)
    assert meta["size"] == (96, 72) and meta["fps"] == pytest.approx(125.0)
    assert sum(1 for _ in reader) == len(film.frames)  # MP4: every step, at the env's own rate
    with pytest.raises(RewardRiskError, match="--format must be one of gif, mp4"):
        gait.animation_bytes(film, "avi")


def test_the_pybullet_hopper_is_filmed_by_its_tiny_renderer():
    _, env, trained = _untrained("hopper")
    film = gait.record(env, trained, episode=0, max_steps=6)
    _assert_a_film(film, 6)
    assert film.frames[0].shape == (240, 320, 3) and film.frame_rate == 60.0


def test_gymnasium_mujoco_robots_are_filmed_by_their_own_renderer():
    _, env, trained = _untrained("hopper-mujoco")
    film = gait.record(env, trained, episode=0, max_steps=3)
    _assert_a_film(film, 3)


def test_envs_without_pictures_are_refused_naming_those_with_them():
    _, env, trained = _untrained("bandit")
    with pytest.raises(RewardRiskError, match="^bandit has no pictures; the envs that have them: hopper-brax"):
        gait.record(env, trained)


@pytest.fixture
def robot_results(tmp_path):
    """A results directory of two untrained PyBullet Hopper policies (`rewardrisk train`'s layout)."""
    out = tmp_path / "results"
    for seed in (0, 1):
        config, env, trained = _untrained("hopper", "rmad-ppo", seed)
        checkpoint.save_policy(
            out / "policies" / f"rmad-ppo_level0.5_seed{seed}.npz", config, 0.5, seed, trained.params
        )
    return out


def test_render_writes_a_filmstrip_and_an_animation_per_run(robot_results, capsys):
    assert main(["render", str(robot_results), "--seed", "1", "--frames", "3", "--no-progress"]) == 0
    written = capsys.readouterr().out.split()
    render = robot_results / "render"
    assert written == [
        str(render / "rmad-ppo_level0.5_seed1_episode0.png"),
        str(render / "rmad-ppo_level0.5_seed1_episode0.gif"),
    ]
    with Image.open(render / "rmad-ppo_level0.5_seed1_episode0.png") as strip:
        assert strip.width > 2.5 * strip.height  # three frames side by side, under the title
    with Image.open(render / "rmad-ppo_level0.5_seed1_episode0.gif") as gif:
        n = sum(1 for _ in ImageSequence.Iterator(gif))
    assert n >= 2 and sorted(p.name for p in render.iterdir()) == sorted(p.rsplit("/", 1)[1] for p in written)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seed", "7"], "no run matches --seed 7; the runs: rmad-ppo_level0.5_seed0, rmad-ppo_level0.5_seed1"),
        (["--level", "0.2"], "no run matches --level 0.2"),
        (["--episode", "-1"], "--episode must be >= 0"),
        (["--frames", "0"], "--frames must be >= 1"),
    ],
)
def test_bad_render_input_is_one_line_exit_2_and_nothing_written(robot_results, capsys, args, message):
    assert main(["render", str(robot_results), *args, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (robot_results / "render").exists()


def test_a_results_directory_without_pictures_or_runs_is_refused(tmp_path, capsys):
    config, env, trained = _untrained("bandit", "rmad-ppo")
    checkpoint.save_policy(tmp_path / "b" / "policies" / "rmad-ppo_level0.5_seed0.npz", config, 0.5, 0, trained.params)
    assert main(["render", str(tmp_path / "b"), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: bandit has no pictures; the envs that have them: " + gait.PICTURED
    )
    assert not (tmp_path / "b" / "render").exists()
    (tmp_path / "empty").mkdir()
    assert main(["render", str(tmp_path / "empty"), "--no-progress"]) == 2
    assert "no trained runs" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "missing"), "--no-progress"]) == 2
    assert "no such results directory" in capsys.readouterr().err


def test_mp4_without_the_render_extra_says_which_extra(robot_results, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if not installed
    with pytest.raises(RewardRiskError, match=r"^--format mp4 needs: pip install 'rewardrisk\[render\]'$"):
        gait.render_runs(robot_results, fmt="mp4", progress=False)
    assert not (robot_results / "render").exists()


def test_an_agent_records_its_episodes(tmp_path):
    agent = rewardrisk.Agent("ppo", "hopper", seed=0, batch_size=64, n_envs=1)
    path = agent.record(tmp_path / "hopper.gif", episodes=2)
    with Image.open(path) as gif:
        n = sum(1 for _ in ImageSequence.Iterator(gif))
    one = gait.record(agent.env, agent.trained_policy, episode=0)
    two = gait.record(agent.env, agent.trained_policy, episode=1)
    assert n == len(gait.join([one, two]).frames[:: gait.animation_stride(one)])
    with pytest.raises(RewardRiskError, match=r"path must end in .gif or .mp4, got 'x.avi'"):
        agent.record(tmp_path / "x.avi")
    with pytest.raises(RewardRiskError, match="bandit has no pictures"):
        rewardrisk.Agent("ppo", "bandit").record(tmp_path / "b.gif")
    assert not (tmp_path / "b.gif").exists() and not (tmp_path / "x.avi").exists()
    assert json.loads(json.dumps(gait.png_base64(one.frames[0]) != ""))
    assert np.array_equal(gait.decode_png(gait.png_base64(one.frames[0])), one.frames[0])
    assert isinstance(io.BytesIO(gait.animation_bytes(one)).getvalue(), bytes)


TINY_HOPPER = """
name = "tiny-hopper"
env = "hopper"
seeds = 1
total_steps = 200
[train]
batch_size = 200
[evaluation]
episodes = 2
histogram_samples = 200
bootstrap = 0
[algorithms.rmad-ppo]
lam = [0.0, 0.5]
[comparison]
lam = 0.5
"""


@pytest.mark.slow  # a robot sweep, then both levels filmed
def test_a_robot_sweep_gets_the_gait_figure_and_its_report_plays_both_episodes(tmp_path):
    from rewardrisk.experiments.config import load_config
    from rewardrisk.experiments.figures.render import plot
    from rewardrisk.experiments.report import write_report
    from rewardrisk.experiments.sweep import sweep

    (tmp_path / "tiny.toml").write_text(TINY_HOPPER)
    sweep(load_config(tmp_path / "tiny.toml"), tmp_path / "out", progress=False, echo=lambda _: None)
    paths = plot("gait", tmp_path / "out")
    assert [p.name for p in paths] == ["gait.png", "gait.pdf"]
    data = json.loads((tmp_path / "out" / "figures" / "gait.json").read_text())
    assert [(row["algo"], row["level"]) for row in data["rows"]] == [("rmad-ppo", 0.0), ("rmad-ppo", 0.5)]
    assert all(len(row["frames"]) == min(8, row["steps"][-1] + 1) and row["steps"][0] == 0 for row in data["rows"])
    assert "lam=0.5" in data["rows"][1]["title"] and "fall rate" in data["rows"][1]["title"]
    page = write_report(tmp_path / "out").read_text()
    assert page.count("data:image/gif;base64,") == 2


def test_a_policy_file_of_another_version_is_one_clear_line(robot_results, capsys):
    from rewardrisk.io import load_arrays, save_arrays

    path = robot_results / "policies" / "rmad-ppo_level0.5_seed0.npz"
    leaves, meta = load_arrays(path)
    meta["config"]["optimiser"] = meta["config"].pop("update")  # the key before this version's
    save_arrays(path, leaves, {k: v for k, v in meta.items() if k not in ("format", "n_leaves", "sha256")})
    assert main(["render", str(robot_results), "--seed", "0", "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {path}: a config with unknown key(s) optimiser: written by another version of rewardrisk"
    )
