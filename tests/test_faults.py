"""Faults lose nothing and print one line: SIGKILL, SIGINT and SIGTERM at seeded random
moments (each time resumed, the result equals an uninterrupted run's bit for bit), a
read-only or file out path, a full disk, damaged files, two commands on one directory,
and malformed input from hypothesis."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_sweep import TINY as TINY_SWEEP

from rewardrisk import io
from rewardrisk.cli import main
from rewardrisk.errors import RewardRiskError
from rewardrisk.experiments.config import load_config
from rewardrisk.experiments.sweep import sweep
from rewardrisk.io import DamagedFile, DirectoryLock

TINY = TINY_SWEEP  # 10 iterations of 400 steps: room for moments
TRAIN = [
    "train",
    "--env",
    "bandit",
    "--algo",
    "rmad-ppo",
    "--lam",
    "0.3",
    "--seeds",
    "2",
    "--steps",
    "16000",
    "--eval-episodes",
    "200",
    "--no-progress",
]
INTERRUPTED = "interrupted; the same command resumes"


@pytest.fixture
def reference(tiny_sweep):
    """An uninterrupted sweep of the tiny config, run in-process (shared with test_sweep: conftest.py)."""
    return tiny_sweep[0]


def start(*args):
    return subprocess.Popen(
        [sys.executable, "-m", "rewardrisk", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def started(proc) -> str:
    """Wait for the command's first line on stderr (its work has begun); returns it."""
    line = proc.stderr.readline()
    assert line, f"no output; exit {proc.wait()}"
    return line


def interrupt_at(args, moment, sig):
    """Start the command, send `sig` when it has worked for `moment` seconds, or (a glob pattern under
    the output directory, the last argument but one) once a file matching it exists -> (exit status, stderr)."""
    proc = start(*args)
    first = started(proc)
    try:
        if isinstance(moment, str):
            out = Path(args[args.index("--out") + 1])
            while proc.poll() is None and not list(out.glob(moment)):
                time.sleep(0.005)
        else:
            proc.wait(timeout=moment)
    except subprocess.TimeoutExpired:
        pass
    if proc.poll() is None:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, first + err


def finished_runs(out: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in out.glob("runs/**/evaluation.json")}


def assert_same_sweep(out: Path, reference: Path):
    """The index (but where each run trained: another backend's nodes) and every run's metrics bit for
    bit, nothing temporary left, the lock released."""
    where = ["node", "device"]
    pd.testing.assert_frame_equal(
        pd.read_csv(out / "index.csv").drop(columns=where),
        pd.read_csv(reference / "index.csv").drop(columns=where),
        check_exact=True,
    )
    ref_metrics = sorted(reference.glob("runs/**/metrics.parquet"))
    assert len(ref_metrics) == 6
    for path in ref_metrics:
        pd.testing.assert_frame_equal(
            pd.read_parquet(out / path.relative_to(reference)), pd.read_parquet(path), check_exact=True
        )
    assert not list(out.rglob(f"*{io.TEMP_SUFFIX}")) and not (out / DirectoryLock.NAME).exists()


def chained_faults(tmp_path, reference, moments, signals, expected):
    """Interrupt a sweep at each moment in turn (resuming each time), then let it finish."""
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "out"
    args = ["sweep", str(config), "--out", str(out), "--no-progress"]
    kept: dict[str, int] = {}
    outcomes = []
    for moment, sig in zip(moments, signals):
        code, err = interrupt_at(args, moment, sig)
        outcomes.append(code)
        assert code in expected[sig], f"{signal.Signals(sig).name} at {moment}: exit {code}\n{err[-3000:]}"
        if code in (130, 143):
            assert err.strip().splitlines()[-1] == INTERRUPTED and "Traceback" not in err
        for path, mtime in finished_runs(out).items():
            assert kept.setdefault(path, mtime) == mtime, f"{path} was redone"
    proc = start(*args)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    for path, mtime in kept.items():  # finished runs were never redone
        assert Path(path).stat().st_mtime_ns == mtime
    assert_same_sweep(out, reference)
    return outcomes


def sweep_seconds(tmp_path) -> float:
    """How long the tiny sweep works in a subprocess, from its first line to its end."""
    config = tmp_path / "timing.toml"
    config.write_text(TINY)
    proc = start("sweep", str(config), "--out", str(tmp_path / "timing"), "--no-progress")
    started(proc)
    t0 = time.monotonic()
    proc.communicate(timeout=300)
    return time.monotonic() - t0


# --- signals and kills --------------------------------------------------------------------------


@pytest.mark.slow  # 4 subprocess sweeps; the default suite stops a sweep (SIGINT) and a train (SIGTERM)
def test_sigint_sigterm_and_sigkill_in_turn_then_resume_equals_an_uninterrupted_sweep(tmp_path, reference):
    """One of each signal at a known point (random moments: the slow suite's 10 SIGINT/SIGTERM and 20
    SIGKILL): in the first group's training, in the second's, and while the second writes its runs."""
    moments = ["groups/rmad-ppo/training.npz", "groups/rcvar-ppo/training.npz", "runs/rcvar-ppo/**/metrics.parquet"]
    expected = {signal.SIGINT: (130,), signal.SIGTERM: (130, 143), signal.SIGKILL: (-signal.SIGKILL,)}
    chained_faults(tmp_path, reference, moments, [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], expected)


@pytest.mark.slow  # 10 subprocess sweeps: a minute and a half
def test_sigint_and_sigterm_at_random_moments_exit_130_143_and_resume_exactly(tmp_path, reference):
    per_signal = 5
    n = 2 * per_signal
    work = sweep_seconds(tmp_path)  # each run resumes the last: its moment falls in its share of the work
    moments = np.random.default_rng(13).uniform(0.1, 1.0, n) * work / n
    signals = [signal.SIGINT, signal.SIGTERM] * per_signal
    outcomes = chained_faults(
        tmp_path, reference, moments, signals, {signal.SIGINT: (0, 130), signal.SIGTERM: (0, 143)}
    )
    assert sum(1 for c in outcomes if c) >= n // 2  # most moments fell inside the work


@pytest.mark.slow  # 20 subprocess sweeps: three minutes
def test_sigkill_at_random_moments_then_resume_equals_an_uninterrupted_sweep(tmp_path, reference):
    n_moments = 20
    work = sweep_seconds(tmp_path)
    moments = np.random.default_rng(n_moments).uniform(0.1, 1.0, n_moments) * work / n_moments
    outcomes = chained_faults(
        tmp_path, reference, moments, [signal.SIGKILL] * n_moments, {signal.SIGKILL: (0, -signal.SIGKILL)}
    )
    assert -signal.SIGKILL in outcomes


def test_a_second_ctrl_c_exits_at_once_and_leaves_only_complete_files(tmp_path, reference):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "out"
    proc = start("sweep", str(config), "--out", str(out), "--no-progress")
    started(proc)
    while not (out / "groups" / "rmad-ppo" / "training.npz").exists():
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    proc.communicate(timeout=60)
    assert proc.returncode == 130 and time.monotonic() - t0 < 5
    for path in out.rglob("*.json"):
        json.loads(path.read_text())
    for path in out.rglob("*.npz"):
        io.load_arrays(path)
    assert main(["sweep", str(config), "--out", str(out), "--no-progress"]) == 0
    assert_same_sweep(out, reference)


def _running(pid: str) -> bool:
    """The process exists and is not a zombie (an exited child nobody has reaped yet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


@pytest.mark.slow  # spawns two workers that each start JAX: half a minute
def test_sigterm_stops_a_parallel_sweep_and_its_workers(tmp_path, reference):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "out"
    proc = start("sweep", str(config), "--out", str(out), "--no-progress", "--jobs", "2")
    started(proc)
    while not list(out.glob("groups/*/training.npz")):
        time.sleep(0.01)
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == INTERRUPTED, err[-3000:]
    deadline = time.monotonic() + 5
    while (alive := [pid for pid in children if _running(pid)]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive, f"workers left running: {alive}"
    assert main(["sweep", str(config), "--out", str(out), "--no-progress", "--jobs", "2"]) == 0
    assert_same_sweep(out, reference)


def test_train_interrupted_then_resumed_says_so_and_equals_an_uninterrupted_train(tmp_path, capsys):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main([*TRAIN, "--out", str(whole)]) == 0
    proc = start(*TRAIN, "--out", str(cut))
    started(proc)
    while not (cut / "training.npz").exists():
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)  # as a scheduler stops a job (Ctrl-C: the test above)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == INTERRUPTED, err  # 128 + SIGTERM
    capsys.readouterr()
    assert main([*TRAIN, "--out", str(cut)]) == 0
    said = capsys.readouterr().err  # stopped mid-training, or after it, before the evaluation
    assert (
        "resuming from iteration" in said and " of 40" in said
    ) or "training already finished (40 iterations)" in said
    runs = lambda d: json.loads((d / "evaluation.json").read_text())["runs"]  # noqa: E731
    assert runs(cut) == runs(whole)
    pd.testing.assert_frame_equal(pd.read_parquet(cut / "metrics.parquet"), pd.read_parquet(whole / "metrics.parquet"))
    assert main([*TRAIN, "--out", str(cut)]) == 0  # a finished training is read back, not redone
    assert "already finished" in capsys.readouterr().err
    mtime = (cut / "evaluation.json").stat().st_mtime_ns
    assert main([*TRAIN, "--out", str(cut), "--force"]) == 0  # --force trains afresh
    assert "resuming" not in capsys.readouterr().err and (cut / "evaluation.json").stat().st_mtime_ns != mtime
    assert runs(cut) == runs(whole)


# --- writing ---------------------------------------------------------------------------------------


def _without_permission_override():
    """Root writes anywhere: drop its capabilities to override file permissions (from the
    bounding set, so the command exec'd next has them not), so that permissions apply."""
    if os.geteuid() == 0:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        for capability in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
            if libc.prctl(24, capability, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
                raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP) failed")


def test_read_only_out_fails_fast_before_compiling(tmp_path):
    import tempfile

    out = Path(tempfile.mkdtemp(prefix="rewardrisk-read-only-"))  # outside pytest's private 0700 tree
    (out / "keep.txt").write_text("old")
    out.chmod(0o555)
    proc = subprocess.run(
        [sys.executable, "-m", "rewardrisk", *TRAIN, "--out", str(out)],
        capture_output=True,
        text=True,
        preexec_fn=_without_permission_override,
        env={**os.environ, "REWARDRISK_CACHE_DIR": str(out)},
    )
    # before compiling: the compilation cache (pointed into the directory) holds nothing
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == f"error: {out}: cannot write: permission denied"
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_out_that_is_a_file(capsys, tmp_path):
    path = tmp_path / "results"
    path.write_text("not a directory")
    assert main([*TRAIN, "--out", str(path)]) == 2
    assert capsys.readouterr().err.strip() == f"error: Invalid value for '--out': Directory '{path}' is a file."
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    assert main(["sweep", str(config), "--out", str(path), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == f"error: Invalid value for '--out': Directory '{path}' is a file."
    with pytest.raises(RewardRiskError, match=f"--out {path}: exists and is not a directory"):
        io.ensure_writable(path)  # the API's own check
    assert path.read_text() == "not a directory"


def test_a_full_disk_mid_training_fails_in_one_line_and_keeps_the_last_checkpoint(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    real_fsync, calls = os.fsync, []

    def fsync_then_full(fd):
        calls.append(fd)
        if len(calls) > 3:  # the write check, then two chunk checkpoints; then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(io.os, "fsync", fsync_then_full)
    assert main([*TRAIN, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == (
        f"error: {out / 'training.npz'}: cannot write: no space left on the device; "
        "the files already there are unchanged"
    )
    leaves, meta = io.load_arrays(out / "training.npz")  # the last complete checkpoint, intact
    assert meta["iterations_done"] == 4
    assert not list(out.rglob(f"*{io.TEMP_SUFFIX}")) and not (out / DirectoryLock.NAME).exists()
    monkeypatch.setattr(io.os, "fsync", real_fsync)
    assert main([*TRAIN, "--out", str(out)]) == 0  # and the same command resumes from it
    assert "resuming from iteration 4 of 40" in capsys.readouterr().err


def test_no_space_for_a_first_write_is_refused_before_work(tmp_path, capsys, monkeypatch):
    class Full:
        f_bavail, f_frsize = 16, 4096  # 64 KiB free

    monkeypatch.setattr(io.os, "statvfs", lambda path: Full())
    assert main([*TRAIN, "--out", str(tmp_path / "out")]) == 2
    assert "cannot write: only 64 KiB free on the device" in capsys.readouterr().err


# --- damaged files -----------------------------------------------------------------------------------


def _copy(src: Path, dst: Path) -> Path:
    subprocess.run(["cp", "-a", str(src), str(dst)], check=True)
    return dst


@pytest.mark.parametrize(
    "damage",
    [
        "truncate-evaluation",
        "truncate-policy",
        pytest.param("garble-evaluation", marks=pytest.mark.slow),
        pytest.param("empty-metrics", marks=pytest.mark.slow),
    ],
)
def test_a_damaged_run_is_redone(tmp_path, reference, damage):
    out = _copy(reference, tmp_path / "out")
    run = out / "runs" / "rmad-ppo" / "lam=0.4" / "seed=1"
    target = run / (
        "evaluation.json" if "evaluation" in damage else "policy.npz" if "policy" in damage else "metrics.parquet"
    )
    data = target.read_bytes()
    target.write_bytes(
        data[: len(data) // 2]
        if "truncate" in damage
        else b""
        if "empty" in damage
        else data.replace(b'"objective"', b'"obj\xff\xfective"')
    )
    kept = {p: p.stat().st_mtime_ns for p in out.glob("runs/rcvar-ppo/**/evaluation.json")}
    lines = []
    sweep(load_config(_tiny(tmp_path)), out, progress=False, echo=lines.append)
    assert any(line.startswith("redoing rmad-ppo/lam=0.4/seed=1: ") and str(target) in line for line in lines), lines
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # the other group was not touched
    assert_same_sweep(out, reference)


def _tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


def test_a_damaged_group_checkpoint_is_trained_afresh(tmp_path, reference):
    out = _copy(reference, tmp_path / "out")
    checkpoint = out / "groups" / "rcvar-ppo" / "training.npz"
    checkpoint.write_bytes(checkpoint.read_bytes()[:1000])
    for folder in out.glob("runs/rcvar-ppo/*/*"):  # the group's runs unfinished: its checkpoint is needed
        (folder / "evaluation.json").unlink()
    lines = []
    sweep(load_config(_tiny(tmp_path)), out, progress=False, echo=lines.append)
    assert any(line.startswith("training rcvar-ppo afresh: ") and str(checkpoint) in line for line in lines), lines
    assert_same_sweep(out, reference)


def test_damaged_sweep_json_index_and_train_checkpoint(tmp_path, reference, capsys):
    out = _copy(reference, tmp_path / "out")
    (out / "index.csv").write_text("garbage\x00,,,\n")
    sweep(load_config(_tiny(tmp_path)), out, progress=False, echo=lambda _: None)  # the index is rebuilt
    assert_same_sweep(out, reference)
    (out / "sweep.json").write_text('{"name": "tiny", "fing')
    assert main(["sweep", str(_tiny(tmp_path)), "--out", str(out), "--no-progress"]) == 2
    assert (
        capsys.readouterr()
        .err.strip()
        .splitlines()[-1]
        .startswith(f"error: {out / 'sweep.json'}: damaged (not valid JSON")
    )
    assert main(["report", str(out)]) == 2
    assert "sweep.json: damaged" in capsys.readouterr().err
    train_out = tmp_path / "train"
    train_out.mkdir()
    (train_out / "training.npz").write_bytes(b"PK\x03\x04 not really a zip")
    assert main([*TRAIN, "--out", str(train_out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (
        f"error: {train_out / 'training.npz'}: damaged or not a rewardrisk checkpoint (BadZipFile); "
        "delete it to start afresh (or run with --force)"
    )


def test_checkpoints_carry_a_checksum(tmp_path):
    path = tmp_path / "state.npz"
    io.save_arrays(path, {"w": np.arange(6.0)}, {"what": "test"})
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["leaf_0"] = arrays["leaf_0"] + 1.0  # consistent zip, different numbers than were saved
    np.savez(path, **arrays)
    with pytest.raises(DamagedFile, match="its checksum does not match its arrays"):
        io.load_arrays(path)


# --- two commands on one directory -------------------------------------------------------------------


def test_a_second_command_on_a_locked_directory_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from rewardrisk.io import DirectoryLock; "
            f"DirectoryLock({str(out)!r}).acquire(); print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main([*TRAIN, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err == (
            f"error: {out}: in use by process {holder.pid} on {os.uname().nodename}; wait for it to finish "
            "or stop it, or use another directory"
        )
        assert main(["sweep", str(_tiny(tmp_path)), "--out", str(out), "--no-progress"]) == 2
        assert f"in use by process {holder.pid}" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    # the holder died: its lock is taken over
    with DirectoryLock(out) as lock:
        assert lock.path.read_text().startswith(f"process {os.getpid()} ")
    assert not (out / DirectoryLock.NAME).exists()


# --- malformed input from hypothesis -------------------------------------------------------------------

CSV_CELLS = st.one_of(
    st.integers(-3, 5).map(str),
    st.floats(allow_nan=True).map(str),
    st.sampled_from(["", "x", "nan", "inf", "1e400", " 2", '"']),
)


@settings(max_examples=40)
@given(
    header=st.lists(st.sampled_from(["episode", "step", "reward", "other", ""]), min_size=0, max_size=4),
    rows=st.lists(st.lists(CSV_CELLS, min_size=0, max_size=4), max_size=6),
)
def test_malformed_reward_files_never_raise(tmp_path_factory, header, rows):
    path = tmp_path_factory.mktemp("rewards") / "r.csv"
    path.write_text("\n".join([",".join(header), *(",".join(r) for r in rows)]))
    try:
        code = main(["measure", str(path), "--gamma", "0.9", "--json"])
    except SystemExit as exit_:  # pragma: no cover - main never exits itself
        pytest.fail(f"exited with {exit_.code}")
    assert code in (0, 2)


TOML_VALUES = st.one_of(
    st.integers(-2, 10**7),
    st.floats(allow_nan=False, allow_infinity=False),
    st.booleans(),
    st.sampled_from(['"bandit"', '"moon"', '"rmad-ppo"', "[]", "[0.5]", "[-1]", '"x"', "{}"]),
)
TOML_KEYS = st.sampled_from(
    [
        "name",
        "env",
        "seeds",
        "total_steps",
        "train.batch_size",
        "train.gamma",
        "train.colour",
        "evaluation.episodes",
        "evaluation.alphas",
        "algorithms.rmad-ppo.lam",
        "algorithms.rcvar-ppo.alpha",
        "algorithms.moon",
        "profiles.quick.seeds",
        "profiles.quick.train.n_envs",
    ]
)


@settings(max_examples=60)
@given(entries=st.dictionaries(TOML_KEYS, TOML_VALUES, max_size=8), junk=st.sampled_from(["", "[", "= 1", "x ="]))
def test_malformed_configs_raise_only_clear_errors(tmp_path_factory, entries, junk):
    base = {"env": '"bandit"', "total_steps": 800, "algorithms.rmad-ppo.lam": "[0.5]"}  # valid unless changed
    lines = [
        f"{key} = {value if isinstance(value, str) else json.dumps(value)}" for key, value in (base | entries).items()
    ]
    path = tmp_path_factory.mktemp("configs") / "c.toml"
    path.write_text("\n".join(lines + [junk]))
    try:
        load_config(path)
    except RewardRiskError as err:
        assert "\n" not in str(err) and str(path) in str(err)


SET_KEYS = st.sampled_from(
    [
        "gamma",
        "batch_size",
        "n_envs",
        "learning_rate",
        "n_epochs",
        "clip",
        "max_kl",
        "env_kwargs",
        "offset",
        "vectorization",
        "metric_alpha",
        "curriculum_tau",
        "colour",
        "gae-lambda",
        "",
    ]
)
SET_VALUES = st.one_of(
    st.sampled_from(
        [
            "0",
            "-1",
            "0.5",
            "1e-4",
            "2",
            "NaN",
            "Infinity",
            "true",
            "null",
            "[1]",
            "{}",
            '{"x": 1}',
            "sync",
            "async",
            "fast",
            '"0.5"',
            "",
        ]
    ),
    st.text(max_size=8),
)


@settings(max_examples=80)
@given(
    pairs=st.lists(st.tuples(SET_KEYS, SET_VALUES), max_size=4),
    algo=st.sampled_from(["rmad-ppo", "rcvar-trpo", "ppo"]),
    sweep_too=st.booleans(),
)
def test_set_values_never_raise_anything_but_one_line(pairs, algo, sweep_too):
    """What `--set KEY=VALUE` turns into a config (train's routing, a sweep's): a valid config or one
    clear line; never a traceback (the config is checked before any work, so nothing trains here)."""
    from rewardrisk.cli.app import routed_settings
    from rewardrisk.cli.app import settings as parse_settings
    from rewardrisk.experiments.config import parse_config
    from rewardrisk.training import paper_config, validate_config

    texts = [f"{k}={v}" for k, v in pairs]
    try:
        given = parse_settings(texts)
        if sweep_too:
            raw = {"env": "bandit", "total_steps": 800, "algorithms": {algo: {"lam": [0.5]} if "rmad" in algo else {}}}
            if algo == "rcvar-trpo":
                raw["algorithms"][algo] = {"alpha": [0.5]}
            parse_config(raw).with_settings(given)
        else:
            validate_config(paper_config("bandit", algo, **routed_settings(algo, given, {})))
    except RewardRiskError as err:
        assert "\n" not in str(err) and str(err)


# --- the small things ---------------------------------------------------------------------------------


def test_measure_reports_a_missing_file_before_a_missing_gamma_and_reads_stdin(capsys, tmp_path):
    assert main(["measure", str(tmp_path / "missing.csv")]) == 2
    assert capsys.readouterr().err.strip() == f"error: {tmp_path / 'missing.csv'}: no such file"
    path = tmp_path / "r.csv"
    path.write_text("episode,step,reward\n0,0,1\n0,1,2\n")
    assert main(["measure", str(path)]) == 2
    assert capsys.readouterr().err.strip() == "error: missing option --gamma: the discount, in (0, 1)"
    proc = subprocess.run(
        [sys.executable, "-m", "rewardrisk", "measure", "-", "--gamma", "0.5", "--json"],
        input=path.read_text(),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["expected_reward"] == pytest.approx((1 + 0.5 * 2) / 1.5)


def test_messages_show_values_as_written(capsys, tmp_path):
    path = tmp_path / "gaps.csv"
    path.write_text("episode,step,reward\n0,0,1\n0,2,2\n")
    assert main(["measure", str(path), "--gamma", "0.9"]) == 2
    assert "episode 0 has gaps" in capsys.readouterr().err
    from rewardrisk.risk.summary import measure_episodes

    with pytest.raises(RewardRiskError, match=r"rectangular \[episodes, steps\] array.*lengths="):
        measure_episodes([[1.0, 2.0], [3.0]], 0.9)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[train]\ncolour = 1\n[algorithms.rcvar-ppo]\nalpha = [0.5]", "unknown key in [train] 'colour'"),
        ("[algorithms.rcvar-ppo]\nalpha = []", "algorithms.rcvar-ppo needs one or more levels, e.g. alpha = [0.5]"),
        (
            "[algorithms.ppo]\n[profiles.quick]\nseeds = 2\n[profiles.other]\ncolour = 3",
            "profile 'other': unknown key in profiles.other 'colour'",
        ),
        (
            "[algorithms.rmad-ppo]\nlam = [0.2, 0.5]\n[comparison]\nlam = 0.3",
            "comparison.lam = 0.3 is not a level of algorithms.rmad-ppo (0.2, 0.5)",
        ),
        (
            "[algorithms.rmad-ppo]\nlam = [0.2]\n[comparison]\nalpha = 0.3",
            "comparison.alpha: no algorithm in [algorithms] takes alpha",
        ),
        (
            "[algorithms.rmad-ppo]\nlam = [0.2]\n[comparison]\ntheta = 0.3",
            "unknown key in [comparison] 'theta'; valid: lam",
        ),
        ('[algorithms.rmad-ppo]\nlam = [0.2]\n[comparison]\nlam = "high"', "comparison.lam must be a number"),
    ],
)
def test_config_mistakes_are_reported_where_they_are(tmp_path, text, message):
    path = tmp_path / "c.toml"
    path.write_text('env = "bandit"\n' + text)
    with pytest.raises(RewardRiskError) as err:
        load_config(path, "quick" if "profiles.quick" in text else None)
    assert message in str(err.value)


def test_train_warns_once_says_how_it_rounded_and_tables_are_not_cut(capsys, tmp_path):
    assert (
        main(
            [
                "train",
                "--env",
                "bandit",
                "--algo",
                "rmad-ppo",
                "--lam",
                "0.7",
                "--steps",
                "100",
                "--eval-episodes",
                "50",
                "--no-progress",
                "--out",
                str(tmp_path / "out"),
            ]
        )
        == 0
    )
    out, err = capsys.readouterr()
    assert err.count("no longer coherent") == 1
    assert "note: 100 steps a run rounded to 400 (1 iteration of 400 steps: 400 envs x 1)" in err
    assert "exact_objective" in out and "…" not in out  # every column whole on a non-terminal stdout


def test_no_profile_is_not_shown_as_none(tmp_path, reference, capsys):
    out = _copy(reference, tmp_path / "out")
    other = tmp_path / "other.toml"
    other.write_text(TINY.replace('name = "tiny"', 'name = "other"').replace("seeds = 2", "seeds = 3"))
    assert main(["sweep", str(other), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "holds another sweep ('tiny'); use another --out" in err and "None" not in err
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert "profile None" not in page and "full config (no profile)" in page
    assert "-0.0000" not in page and ">None<" not in page


def test_python_dash_m_rewardrisk():
    proc = subprocess.run([sys.executable, "-m", "rewardrisk", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "Usage: rewardrisk" in proc.stdout
