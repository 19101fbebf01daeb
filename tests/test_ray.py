"""The Ray backend: the same store as the local backend, a killed worker's task retried, a
killed driver resumed without redoing a finished run, and Ray missing or unreachable."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_faults import assert_same_sweep, finished_runs, started
from test_sweep import TINY

from rewardrisk import io
from rewardrisk.cli import main
from rewardrisk.experiments.config import load_config
from rewardrisk.experiments.sweep import sweep

ray = pytest.importorskip("ray")  # a pinned dependency: installed by `make test`


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("ray")
    (root / "tiny.toml").write_text(TINY)
    return root / "tiny.toml"


@pytest.fixture(scope="module")
def local(tiny):
    """The tiny sweep on the local backend: the reference."""
    out = tiny.parent / "local"
    sweep(load_config(tiny), out, progress=False, echo=lambda _: None)
    return out


@pytest.mark.slow  # Ray starts its own workers, which compile the sweep again; `make test-slow` and CI run it
def test_ray_backend_writes_the_same_store_as_the_local_one(tiny, local, tmp_path):
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        lines = []
        index = sweep(load_config(tiny), tmp_path / "ray", progress=False, echo=lines.append, backend="ray")
        assert ray.is_initialized()  # a running Ray is used, not shut down
    finally:
        ray.shutdown()
    assert index.status.eq("done").all()
    assert_same_sweep(tmp_path / "ray", local)
    for path in local.glob("runs/**/policy.npz"):
        ours, _ = io.load_arrays(tmp_path / "ray" / path.relative_to(local))
        theirs, _ = io.load_arrays(path)
        assert all(np.array_equal(a, b) for a, b in zip(ours, theirs))
    for file in ("sweep.json", "optimum/rmad-ppo.json", "optimum/family.json"):
        assert (tmp_path / "ray" / file).read_text() == (local / file).read_text()
    # 6 pending runs over the 2 CPUs: blocks of 3 (rmad-ppo's 4 runs as 3 + 1, rcvar-ppo's 2 as one)
    assert any(line.startswith("ray: rmad-ppo/runs-0-1-2 done on ") and ", 3 runs in " in line for line in lines)
    assert any(line.startswith("ray: rmad-ppo/runs-3 done on ") for line in lines)
    assert any(line.startswith("ray: rcvar-ppo/runs-0-1 done on ") and "env-steps/s" in line for line in lines)
    assert len(set(index.node)) == 1 and index.node.iloc[0] != local_index_node(local)  # a Ray node's address/id
    assert lines[-1].startswith("ray: 24,000 env steps in ")  # 6 runs x 10 iterations of 400


def local_index_node(out):
    import pandas as pd

    return pd.read_csv(out / "index.csv").node.iloc[0]


SPLIT = TINY.replace("total_steps = 4000", "total_steps = 8000").replace(
    "[algorithms.rcvar-ppo]", "[algorithms.rcvar-trpo]"
)


@pytest.mark.slow  # two sweeps and a Ray of its own
def test_ray_equals_the_local_backend_bit_for_bit_when_it_splits_runs_over_two_devices(tmp_path, monkeypatch):
    """The local backend cuts each group's runs into one block per device; Ray tasks take blocks of
    the group's runs on one device each: every number is the same bit for bit (as users compile)."""
    monkeypatch.setenv("REWARDRISK_DEVICES", "2")  # the driver's split: rmad-ppo's 4 runs in 2 blocks of 2
    (tmp_path / "split.toml").write_text(SPLIT)
    config = load_config(tmp_path / "split.toml")
    assert [g.algo for g in config.algorithms] == ["rmad-ppo", "rcvar-trpo"] and list(config.seeds) == [0, 1]
    sweep(config, tmp_path / "local", progress=False, echo=lambda _: None)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        sweep(config, tmp_path / "ray", progress=False, echo=lambda _: None, backend="ray")
    finally:
        ray.shutdown()
    assert_same_sweep(tmp_path / "ray", tmp_path / "local")
    for path in (tmp_path / "local").glob("runs/**/evaluation.json"):
        assert (tmp_path / "ray" / path.relative_to(tmp_path / "local")).read_text() == path.read_text()


def _ray_sweep(config, out):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rewardrisk",
            "sweep",
            str(config),
            "--out",
            str(out),
            "--backend",
            "ray",
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _task_workers() -> list[int]:
    """Ray worker processes running one of our tasks (Ray titles them by the task's function)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if (proc / "cmdline").read_bytes().startswith(b"ray::_task"):
                    pids.append(int(proc.name))
            except OSError:
                pass
    return pids


def _orphans() -> list[int]:
    """Ray processes whose parent is gone (reparented to init)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
                if ppid == 1 and (proc / "cmdline").read_bytes().startswith(b"ray::"):
                    pids.append(int(proc.name))
            except (OSError, ValueError, IndexError):
                pass
    return pids


@pytest.mark.slow  # a whole sweep in a subprocess with its own Ray
def test_a_killed_worker_is_retried_and_the_result_is_unchanged(tiny, local, tmp_path):
    proc = _ray_sweep(tiny, tmp_path / "out")
    started(proc)
    deadline = time.monotonic() + 180
    while not (workers := _task_workers()):
        assert proc.poll() is None and time.monotonic() < deadline, "no task started"
        time.sleep(0.05)
    os.kill(workers[0], signal.SIGKILL)  # mid-task: the worker had started our function
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    assert_same_sweep(tmp_path / "out", local)


@pytest.mark.slow  # the store's resume after a kill is in the default suite (test_faults); this is Ray's driver
def test_a_killed_driver_resumes_without_redoing_a_finished_run(tiny, local, tmp_path):
    out = tmp_path / "out"
    proc = _ray_sweep(tiny, out)
    started(proc)
    deadline = time.monotonic() + 180
    while not finished_runs(out):
        assert proc.poll() is None and time.monotonic() < deadline, "no run finished"
        time.sleep(0.05)
    before = _orphans()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(1)
    for pid in set(_orphans()) - set(before):  # the killed driver's Ray agents (its daemons died with it)
        os.kill(pid, signal.SIGKILL)
    kept = finished_runs(out)
    again = _ray_sweep(tiny, out)
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err[-3000:]
    assert f"resuming {out}: {len(kept)} of 6 runs finished and kept" in err
    assert {path: Path(path).stat().st_mtime_ns for path in kept} == kept  # not redone
    assert_same_sweep(out, local)


def test_ray_missing_or_unreachable_one_line_exit_2(tiny, tmp_path, capsys, monkeypatch):
    t0 = time.monotonic()
    assert (
        main(
            [
                "sweep",
                str(tiny),
                "--out",
                str(tmp_path / "a"),
                "--backend",
                "ray",
                "--address",
                "127.0.0.1:9",
                "--no-progress",
            ]
        )
        == 2
    )
    assert time.monotonic() - t0 < 10
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "error: cannot connect to the Ray cluster at '127.0.0.1:9': Connection refused"
    assert (
        main(
            [
                "sweep",
                str(tiny),
                "--out",
                str(tmp_path / "b"),
                "--backend",
                "ray",
                "--address",
                "nowhere",
                "--no-progress",
            ]
        )
        == 2
    )
    assert capsys.readouterr().err.strip().endswith("--address must be auto or HOST:PORT, got 'nowhere'")
    assert main(["sweep", str(tiny), "--out", str(tmp_path / "c"), "--address", "auto", "--no-progress"]) == 2
    assert "--address, --max-parallel and the other Ray options apply to --backend ray" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)  # an environment without Ray: its import fails
    assert main(["sweep", str(tiny), "--out", str(tmp_path / "d"), "--backend", "ray", "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().endswith("error: --backend ray needs: pip install 'rewardrisk[ray]'")
    assert not any((tmp_path / name).exists() for name in "abcd")  # nothing written
