"""Pictures of trained robots (docs/figures.md, Figures 9-10): one seeded episode of a trained
deterministic policy, filmed offscreen, as a filmstrip and an animation.

    film = record(env, trained, episode=0)      # a `Film`: the frames, the steps they show, the fall
    filmstrip(film, n_frames=8)                 # a matplotlib Figure: the frames side by side
    write_animation(film, "hopper.gif")         # real time; .mp4 with imageio-ffmpeg (the `render` extra)

The Brax robots are drawn by MuJoCo's renderer from the physics of each step
(`BraxRobot.render_frames`), the host envs by their own `rgb_array` renderer (PyBullet's
TinyRenderer, MuJoCo's); an env without pictures is refused, naming those that have them.
Episode `n` of seed `s` is the same episode every time: its reset and its noise come from
`fold_in(PRNGKey(s), n)` on a JAX env, from the seed sequence (s, n) on a host env.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import functools
import io
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk import envs
from rewardrisk.envs.base import FunctionalEnv
from rewardrisk.envs.host import USER_PREFIX, HostEnv
from rewardrisk.errors import RewardRiskError, missing_extra
from rewardrisk.evaluation import EvaluationSettings
from rewardrisk.experiments.figures.common import save, subplots
from rewardrisk.io import atomic_write_bytes, load_arrays
from rewardrisk.rl import get_algorithm
from rewardrisk.rl.host_rollout import env_action
from rewardrisk.rl.trained import actor
from rewardrisk.training import checkpoint
from rewardrisk.training.config import TrainConfig

EPISODE_SEED = EvaluationSettings.seed  # the evaluation's seed
SLOWEST_FRAME = 0.02  # seconds: GIF players clamp shorter delays (and count in 10 ms), so every k-th step is shown
PICTURED = (
    "hopper-brax, walker-brax, hopper, walker, hopper-mujoco, walker-mujoco, and gym:ID envs that render rgb_array"
)
FORMATS = ("gif", "mp4")


@dataclasses.dataclass
class Film:
    """One episode, filmed: `frames[i]` [H, W, 3] (uint8) shows the robot after `steps[i]` steps."""

    env_name: str
    frames: list[np.ndarray]
    steps: np.ndarray  # the step each frame shows, 0 (the start) to the episode's length
    frame_rate: float  # steps a second of simulated time
    terminated: bool  # the episode ended in a fall (before the horizon)
    torso_x: np.ndarray | None = None  # the torso's forward position at each frame, where the env says
    episode_return: float = 0.0  # the undiscounted sum of its rewards

    @property
    def seconds(self) -> np.ndarray:
        return self.steps / self.frame_rate


def check_renders(env) -> None:
    if not getattr(env, "renders", False):
        raise RewardRiskError(f"{env.name} has no pictures; the envs that have them: {PICTURED}")


def record(
    env,
    trained,
    *,
    episode: int = 0,
    seed: int = EPISODE_SEED,
    deterministic: bool = True,
    width: int = 320,
    height: int = 240,
    max_steps: int | None = None,
) -> Film:
    """Episode `episode` of the trained policy `trained` (an `rl.trained.TrainedPolicy`; its mean
    action unless `deterministic` is False) on `env`, filmed (module docstring); `width` x `height`
    frames where the env lets them be chosen; with `max_steps`, its first steps only."""
    check_renders(env)
    if episode < 0:
        raise RewardRiskError(f"episode must be >= 0, got {episode}")
    steps = env.horizon if max_steps is None else min(int(max_steps), env.horizon)
    if steps < 1:
        raise RewardRiskError(f"max_steps must be >= 1, got {max_steps}")
    key = jax.random.fold_in(jax.random.PRNGKey(seed), episode)
    return _film(env, trained, deterministic, key, (seed, episode), (width, height), steps)


@functools.singledispatch
def _film(env, trained, deterministic, key, seeds, size, steps) -> Film:
    raise RewardRiskError(f"{type(env).__name__} is not an env rewardrisk can film")


@_film.register
def _(env: FunctionalEnv, trained, deterministic, key, seeds, size, steps) -> Film:
    """In one compiled episode, its physics kept; drawn afterwards by the env's renderer."""
    play = _episode_program(env, trained.network, deterministic, steps)
    start, pictured, alive, terminated, rewards = jax.device_get(play(trained.params, key))
    n = int(np.sum(alive))  # the steps the episode took
    shown = np.concatenate([np.asarray(start)[None], np.asarray(pictured)[:n]])
    return Film(
        env.name,
        env.render_frames(shown, *size),
        np.arange(n + 1),
        env.frame_rate,
        bool(np.any(np.asarray(terminated)[:n])),
        np.array([env.torso_x(p) for p in shown]),
        float(np.sum(np.asarray(rewards)[:n])),
    )


@functools.lru_cache(maxsize=16)
def _episode_program(env, network, deterministic: bool, steps: int):
    """(params, key) -> one episode's pictured physics: compiled once per env, network, mode and
    length, so that every run of a directory (and both of the gait figure) shares it."""

    @jax.jit
    def play(params, key):
        act = actor(network, params, deterministic)
        k_reset, k_run = jax.random.split(key)
        obs, state = env.reset(k_reset)

        def step(carry, key):
            obs, state, alive = carry
            k_act, k_env = jax.random.split(key)
            obs, state, reward, terminated, truncated, _ = env.step(k_env, state, act(k_act, obs))
            return (obs, state, alive & ~(terminated | truncated)), (env.picture(state), alive, terminated, reward)

        init = (obs, state, jnp.asarray(True))
        keys = jax.random.split(k_run, env.horizon)[:steps]  # the whole episode's keys: its first steps are its own
        _, (pictured, alive, terminated, rewards) = jax.lax.scan(step, init, keys)
        return env.picture(state), pictured, alive, terminated, rewards

    return play


@_film.register
def _(env: HostEnv, trained, deterministic, key, seeds, size, steps) -> Film:
    """Step by step on the host, each frame the env's own `rgb_array` (its size is the env's)."""
    act = trained.batch_actor(deterministic)
    drawn = env.render_env()
    frames, xs, total, terminated = [], [], 0.0, False
    try:
        obs, _ = drawn.reset(seed=int(np.random.SeedSequence(list(seeds)).generate_state(1)[0]))
        frames.append(_frame(drawn))
        xs.append(_torso_x(drawn))
        for k in range(steps):
            action = env_action(env.action_space, act(jax.random.fold_in(key, k), np.asarray(obs, np.float32)[None]))[0]
            obs, reward, terminated, truncated, _ = drawn.step(action)
            total += float(reward)
            frames.append(_frame(drawn))
            xs.append(_torso_x(drawn))
            if terminated or truncated:
                break
        rate = float(drawn.metadata.get("render_fps") or 30)
    finally:
        drawn.close()
    torso = None if any(x is None for x in xs) else np.asarray(xs, float)
    return Film(env.name, frames, np.arange(len(frames)), rate, bool(terminated), torso, total)


def _frame(env) -> np.ndarray:
    name = env.spec.id if env.spec else type(env.unwrapped).__name__
    try:
        frame = env.render()
    except Exception as err:  # the env's own renderer (a missing pygame, a GL context)
        raise RewardRiskError(f"{name}: its renderer failed: {type(err).__name__}: {err}") from None
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        raise RewardRiskError(f"{name}: render() gave no rgb_array frame")
    return np.ascontiguousarray(frame[..., :3], np.uint8)


def _torso_x(env) -> float | None:
    """The torso's forward position, where the simulator says: PyBullet's robots, MuJoCo's."""
    raw = env.unwrapped
    robot = getattr(raw, "robot", None)
    if robot is not None and hasattr(robot, "body_xyz"):
        return float(robot.body_xyz[0])
    data = getattr(raw, "data", None)
    if data is not None and hasattr(data, "qpos"):
        return float(data.qpos[0])
    return None


# --- filmstrips and animations -----------------------------------------------------------------


def frame_indices(film: Film, n_frames: int) -> np.ndarray:
    """`n_frames` evenly spaced frames from the first to the last (fewer if the episode is shorter)."""
    if n_frames < 1:
        raise RewardRiskError(f"--frames must be >= 1, got {n_frames}")
    return np.unique(np.round(np.linspace(0, len(film.frames) - 1, n_frames)).astype(int))


def filmstrip(film: Film, n_frames: int = 8, title: str | None = None, axes=None):
    """The frames side by side, each titled with its step and time (the layout of Figures 9-10); on
    `axes` (a row of them) if given, else a new Figure, which is returned."""
    chosen = frame_indices(film, n_frames)
    fig = None
    if axes is None:
        fig, grid = subplots(1, len(chosen), figsize=(1.9 * len(chosen), 2.1), squeeze=False)
        axes = grid[0]
    for ax, i in zip(axes, chosen):
        ax.imshow(film.frames[i])
        ax.set_title(f"step {int(film.steps[i])}\nt = {film.seconds[i]:.2f} s", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in list(axes)[len(chosen) :]:
        ax.axis("off")
    if fig is not None and title:
        fig.suptitle(title, fontsize=9)
    return fig


def animation_stride(film: Film) -> int:
    """Every k-th step is shown: the fewest steps that last `SLOWEST_FRAME` and a whole number of
    GIF ticks (10 ms) to within 5 %, so that the animation plays in real time (8 ms steps: every
    5th, 40 ms a frame; 60 frames a second: every 3rd, 50 ms)."""
    least = max(1, math.ceil(SLOWEST_FRAME * film.frame_rate - 1e-9))
    for k in range(least, least + 10):
        seconds = k / film.frame_rate
        if abs(round(seconds, 2) - seconds) <= 0.05 * seconds:
            return k
    return least


def animation_bytes(film: Film, fmt: str = "gif") -> bytes:
    """The animation in real time: an MP4 of every frame at the env's own frame rate (H.264 by
    imageio-ffmpeg's bundled binary), or a GIF (Pillow) of every `animation_stride`-th frame."""
    if fmt not in FORMATS:
        raise RewardRiskError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "mp4":
        return _mp4(film.frames, film.frame_rate)
    from PIL import Image

    stride = animation_stride(film)
    images = [Image.fromarray(frame) for frame in film.frames[::stride]]
    out = io.BytesIO()
    milliseconds = round(1000 * stride / film.frame_rate)
    images[0].save(out, format="GIF", save_all=True, append_images=images[1:], duration=milliseconds, loop=0)
    return out.getvalue()


def _mp4(frames: list[np.ndarray], fps: float) -> bytes:
    try:
        import imageio_ffmpeg
    except ImportError:
        raise missing_extra("--format mp4", "render") from None
    import tempfile

    height, width = frames[0].shape[:2]
    with tempfile.TemporaryDirectory() as scratch:
        path = os.path.join(scratch, "film.mp4")
        # even sizes for H.264's 4:2:0 (a frame of odd size is padded by one pixel)
        writer = imageio_ffmpeg.write_frames(
            path, (width, height), fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=2
        )
        writer.send(None)
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
        return Path(path).read_bytes()


def write_animation(film: Film, path, fmt: str | None = None) -> Path:
    """The animation into `path`, atomically; the format is `fmt` or the path's suffix."""
    path = Path(path)
    fmt = fmt or path.suffix.lstrip(".").lower() or "gif"
    data = animation_bytes(film, fmt)
    atomic_write_bytes(path, lambda f: f.write(data))
    return path


def png_base64(frame: np.ndarray) -> str:
    """One frame as a base64 PNG (the gait figure's data, the report's images)."""
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(frame).save(out, format="PNG")
    return base64.b64encode(out.getvalue()).decode()


def decode_png(text: str) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(base64.b64decode(text))).convert("RGB"))


def join(films: list[Film]) -> Film:
    """Episodes one after another, as one film (its steps count on across them)."""
    first = films[0]
    offsets = np.cumsum([0] + [int(f.steps[-1]) + 1 for f in films[:-1]])
    xs = [f.torso_x for f in films]
    return Film(
        first.env_name,
        [frame for f in films for frame in f.frames],
        np.concatenate([f.steps + o for f, o in zip(films, offsets)]),
        first.frame_rate,
        any(f.terminated for f in films),
        None if any(x is None for x in xs) else np.concatenate(xs),  # type: ignore[arg-type]
        float(sum(f.episode_return for f in films)),
    )


# --- `rewardrisk render` --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StoredRun:
    path: Path  # its policy file
    algo: str
    level: float | None
    seed: int

    @property
    def stem(self) -> str:
        level = "" if self.level is None else f"_level{self.level:g}"
        return f"{self.algo}{level}_seed{self.seed}"


def stored_runs(results_dir) -> list[StoredRun]:
    """The trained runs of a `rewardrisk train --out` directory (policies/*.npz) or of a sweep
    (runs/.../policy.npz), in the order of their files."""
    root = Path(results_dir)
    if not root.is_dir():
        raise RewardRiskError(f"{root}: no such results directory")
    paths = sorted(root.glob("policies/*.npz")) + sorted(root.glob("runs/**/policy.npz"))
    if not paths:
        raise RewardRiskError(
            f"{root}: no trained runs (a `rewardrisk train --out` directory holds policies/*.npz, a sweep "
            "runs/.../policy.npz)"
        )
    out = []
    for path in paths:
        _, meta = load_arrays(path)
        algo = meta["config"]["algo"]
        risk = get_algorithm(algo).risk_param
        out.append(StoredRun(path, algo, float(meta["level"]) if risk else None, int(meta["seed"])))
    return out


def select_runs(runs: list[StoredRun], level: float | None, seed: int | None) -> list[StoredRun]:
    chosen = [
        r
        for r in runs
        if (level is None or (r.level is not None and math.isclose(r.level, level, rel_tol=1e-9, abs_tol=1e-12)))
        and (seed is None or r.seed == seed)
    ]
    if not chosen:
        have = ", ".join(sorted({r.stem for r in runs}))
        asked = " ".join(f"--{k} {v:g}" for k, v in (("level", level), ("seed", seed)) if v is not None)
        raise RewardRiskError(f"no run matches {asked}; the runs: {have}")
    return chosen


def render_runs(
    results_dir,
    *,
    level: float | None = None,
    seed: int | None = None,
    episode: int = 0,
    n_frames: int = 8,
    fmt: str = "gif",
    out_dir=None,
    progress: bool = True,
) -> list[Path]:
    """`rewardrisk render`: for each selected run, its filmstrip (<run>_episode<N>.png) and its
    animation (.gif or .mp4) in `out_dir` (default RESULTS_DIR/render); returns the files written.
    Everything is checked before anything is rendered or written."""
    if fmt not in FORMATS:
        raise RewardRiskError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise missing_extra("--format mp4", "render") from None
    if episode < 0:
        raise RewardRiskError(f"--episode must be >= 0, got {episode}")
    if n_frames < 1:
        raise RewardRiskError(f"--frames must be >= 1, got {n_frames}")
    chosen = select_runs(stored_runs(results_dir), level, seed)
    try:
        config = TrainConfig.from_dict(load_arrays(chosen[0].path)[1]["config"])
    except RewardRiskError as err:
        raise RewardRiskError(f"{chosen[0].path}: {err}") from None
    if config.env.startswith(USER_PREFIX):
        raise RewardRiskError(f"{config.env} is a user's env, which a results directory cannot rebuild")
    env = envs.make(config.env, **config.env_kwargs)
    check_renders(env)
    out = Path(out_dir) if out_dir is not None else Path(results_dir) / "render"
    written: list[Path] = []
    with _progress(progress) as bar:
        task = bar.add_task(f"rendering {env.name}", total=len(chosen)) if bar else None
        for run in chosen:
            _, _, run_seed, trained = checkpoint.load_policy(run.path, env)
            film = record(env, trained, episode=episode)
            name = f"{run.stem}_episode{episode}"
            title = film_title(run.algo, run.level, run_seed, episode, film)
            written += save(filmstrip(film, n_frames, title), out, name, formats=("png",))
            written.append(write_animation(film, out / f"{name}.{fmt}", fmt))
            if bar:
                bar.advance(task, 1)
    return written


@contextlib.contextmanager
def _progress(enabled: bool):
    """A rich bar of runs rendered (stderr), or None."""
    if not enabled:
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=Console(stderr=True)) as bar:
        yield bar


def film_title(algo: str, level: float | None, seed: int, episode: int, film: Film) -> str:
    risk = get_algorithm(algo).risk_param
    at = "" if level is None else f" {risk}={level:g}"
    fell = f", fell at step {int(film.steps[-1])}" if film.terminated else ", no fall"
    steps = int(film.steps[-1])
    return f"{algo}{at}, seed {seed}, episode {episode}: {steps} steps, return {film.episode_return:.1f}{fell}"
