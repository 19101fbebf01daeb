"""A sweep's compiled groups split into blocks of runs over a real multi-node Ray cluster on this
machine (`ray.cluster_utils.Cluster`: a head and worker nodes, each its own raylet and object
store): bitwise the local backend's numbers, each run's node in the index, a node lost mid-sweep
costing at most one checkpoint interval (docs/cluster.md)."""

import threading
import time

import numpy as np
import pandas as pd
import pytest
import ray
from ray.cluster_utils import Cluster

from rewardrisk.cli import main
from rewardrisk.experiments.config import load_config
from rewardrisk.experiments.ray_backend import RayOptions, blocks_of, default_runs_per_task, keeper_name
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.experiments.sweep import sweep
from rewardrisk.io import load_arrays

EIGHT_RUNS = """
name = "eight"
env = "bandit"
seeds = 4
total_steps = {steps}
[train]
batch_size = 400
[evaluation]
episodes = 50
histogram_samples = 500
optimum_episodes = 200
bootstrap = 10
[algorithms.rmad-ppo]
lam = [0.0, 0.4]
"""
PROVENANCE = ["node", "device"]


def config(tmp_path, steps=4000):
    path = tmp_path / "eight.toml"
    path.write_text(EIGHT_RUNS.format(steps=steps))
    return load_config(path)


@pytest.fixture
def cluster():
    """A head without CPUs (the driver's node) and two worker nodes of one CPU each."""
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    workers = [cluster.add_node(num_cpus=1) for _ in range(2)]
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
    try:
        yield cluster, workers
    finally:
        ray.shutdown()
        cluster.shutdown()


def same_runs(local_dir, ray_dir):
    """Every run's policy and metrics bitwise equal, and the index but for where each run trained."""
    local, remote = ResultsStore(local_dir), ResultsStore(ray_dir)
    for run in local.runs():
        a, _ = load_arrays(local.run_dir(run) / "policy.npz")
        b, _ = load_arrays(remote.run_dir(run) / "policy.npz")
        assert all(np.array_equal(x, y) for x, y in zip(a, b)), run.id
        pd.testing.assert_frame_equal(
            local.metrics(run).drop(columns="seconds", errors="ignore"),
            remote.metrics(run).drop(columns="seconds", errors="ignore"),
        )
    left, right = (pd.read_csv(d / "index.csv") for d in (local_dir, ray_dir))
    pd.testing.assert_frame_equal(left.drop(columns=PROVENANCE), right.drop(columns=PROVENANCE))
    return right


def test_blocks_spread_the_pending_runs_over_the_slots():
    assert blocks_of([0, 1, 2, 3, 4], 2) == [[0, 1], [2, 3], [4]]
    assert default_runs_per_task(125, 128) == 2  # at least 2: a block of one is computed beside a copy
    assert default_runs_per_task(25, 8) == 4 and default_runs_per_task(8, 2) == 4


@pytest.mark.slow
def test_a_group_split_over_two_nodes_is_bitwise_local_and_names_each_runs_node(cluster, tmp_path):
    cluster, workers = cluster
    eight = config(tmp_path)
    sweep(eight, tmp_path / "local", progress=False, echo=lambda line: None)
    lines = []
    sweep(
        eight,
        tmp_path / "ray",
        progress=False,
        echo=lines.append,
        backend="ray",
        ray=RayOptions(address=cluster.address, runs_per_task=2, checkpoint_every=3),
    )
    index = same_runs(tmp_path / "local", tmp_path / "ray")
    assert sum(line.startswith("ray: rmad-ppo/runs-") for line in lines) == 4  # four tasks of two runs
    ids = {w.node_id[:8] for w in workers}
    assert {node.split("/")[1] for node in index.node} == ids  # both worker nodes trained
    assert (index.device == "cpu").all()


@pytest.mark.slow
def test_a_node_lost_mid_sweep_costs_at_most_one_checkpoint_interval(cluster, tmp_path):
    """One worker node is killed (not gracefully) once a block has sent a checkpoint, and another
    joins: the killed node's tasks are retried, resume from their last checkpoint, and the sweep
    ends bitwise equal to the local one."""
    cluster, workers = cluster
    eight = config(tmp_path, steps=48_000)  # 120 iterations a run, checkpoints every 4
    sweep(eight, tmp_path / "local", progress=False, echo=lambda line: None)
    lines, failures = [], []

    def run():
        try:
            sweep(
                eight,
                tmp_path / "ray",
                progress=False,
                echo=lines.append,
                backend="ray",
                ray=RayOptions(address=cluster.address, runs_per_task=4, checkpoint_every=4),
            )
        except Exception as err:  # noqa: BLE001  (the test asserts there is none)
            failures.append(err)

    driver = threading.Thread(target=run)
    driver.start()
    keeper, victim = None, None
    deadline = time.monotonic() + 300
    while victim is None and time.monotonic() < deadline and driver.is_alive():
        time.sleep(0.1)
        try:
            keeper = keeper or ray.get_actor(keeper_name(tmp_path / "ray"))
            kept = ray.get(keeper.report.remote())
        except (ValueError, ray.exceptions.RayActorError):  # not created yet, or the sweep is over
            continue
        started = [k for k in kept.values() if 8 <= k["kept"] < 100]
        if started:
            victim = next(w for w in workers if w.node_id == started[0]["node"])
    assert victim is not None, "no block sent a checkpoint"
    cluster.remove_node(victim, allow_graceful=False)
    cluster.add_node(num_cpus=1)
    driver.join(timeout=600)
    assert not driver.is_alive() and not failures, failures
    resumed = [line for line in lines if "resumed from its checkpoint at iteration" in line]
    assert resumed and all(int(line.split("iteration ")[1].split(" ")[0]) >= 4 for line in resumed), lines
    same_runs(tmp_path / "local", tmp_path / "ray")


@pytest.mark.parametrize(
    "args, message",
    [
        (["--runs-per-task", "0"], "--runs-per-task must be >= 1, got 0"),
        (["--devices-per-task", "0"], "--devices-per-task must be >= 1, got 0"),
        (["--checkpoint-every", "0"], "--checkpoint-every must be >= 1, got 0"),
        (["--storage", "/proc/rewardrisk"], "--storage /proc/rewardrisk: cannot write there"),
        (["--storage", "s3://bucket/x"], "--storage must be a directory every node shares"),
        (["--address", "127.0.0.1:1"], "cannot connect to the Ray cluster at '127.0.0.1:1'"),
    ],
)
def test_bad_ray_options_are_one_line_before_any_work(capsys, tmp_path, args, message):
    out = tmp_path / "out"
    code = main(["sweep", "bandit", "--profile", "quick", "--backend", "ray", "--out", str(out), *args])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert not out.exists()


def test_ray_options_need_the_ray_backend(capsys, tmp_path):
    code = main(["sweep", "bandit", "--runs-per-task", "2", "--out", str(tmp_path / "out")])
    assert code == 2 and "apply to --backend ray" in capsys.readouterr().err


@pytest.mark.slow
def test_more_devices_per_task_than_a_node_has_is_refused(capsys, tmp_path):
    code = main(
        [
            "sweep",
            "bandit",
            "--profile",
            "quick",
            "--backend",
            "ray",
            "--devices-per-task",
            "64",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "--devices-per-task 64: no node of the cluster has 64 CPUs" in err
