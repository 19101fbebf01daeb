"""Sweeps on a Ray cluster (`rewardrisk sweep CONFIG --backend ray`), docs/cluster.md.

Each unit of work is a Ray task: a block of a JAX env's group (`runs_per_task` of its runs,
one vmapped program on `devices_per_task` devices: CPU cores as JAX devices, or GPUs), or one
run of a host env. A run computes the same numbers whatever block it is in (`training.train`'s
`block`). The driver owns the results store: a task trains and evaluates, touches no file of
it, and returns its runs with the node that trained them; the driver writes them atomically,
so the store's layout, index, fingerprint and resume are those of the local backend, whether
or not the cluster's machines share a file system.

Checkpoints travel: every `checkpoint_every` iterations a task sends its block's checkpoint to
a keeper on the driver's node (or writes it under `storage`, a directory every node shares).
A task whose worker or node dies is retried by Ray (`max_retries`) and resumes from the last
checkpoint, so a lost node costs at most one checkpoint interval of its blocks, and, being
seeded, the retry computes the same numbers. A driver stopped or killed mid-sweep keeps every
run it had written; the same command resumes the rest (a block then restarts from its
beginning, or from `storage`'s checkpoint).

Without an address a local Ray is started on this machine and shut down afterwards;
`address="auto"` joins a running cluster (`ray start --head`), as does HOST:PORT.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import socket
import tempfile
import time
import warnings
from pathlib import Path

from rewardrisk import interrupts
from rewardrisk.compute.devices import DEVICES_VARIABLE, MIN_WIDTH, available_cores, use_cpu_devices
from rewardrisk.errors import RewardRiskError, missing_extra
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.experiments.units import (
    RUN_FAILURES,
    mark_unit_failed,
    pending_runs,
    store_unit,
    train_unit,
)

MAX_RETRIES = 3  # a task whose worker dies is run again up to this many times
CHECKPOINT_EVERY = 5  # iterations between a block's checkpoints, by default


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """How a sweep runs on Ray (`rewardrisk sweep --backend ray`, docs/cluster.md).

    address: the cluster to join (auto, or HOST:PORT); None starts a local Ray.
    max_parallel: tasks running at once (default: as many as the cluster's CPUs or GPUs hold).
    runs_per_task: runs of a JAX env's group in one task (default: the pending runs spread so that
      every task slot of the cluster has work).
    devices_per_task: JAX devices a task holds: CPU cores, or GPUs where the cluster has them.
    storage: a directory every node can write, where tasks keep their checkpoints (default: sent to
      the driver's node).
    checkpoint_every: iterations between a block's checkpoints.
    """

    address: str | None = None
    max_parallel: int | None = None
    runs_per_task: int | None = None
    devices_per_task: int = 1
    storage: str | None = None
    checkpoint_every: int = CHECKPOINT_EVERY

    def check(self) -> None:
        """Each setting in its range (one line naming it); before any work."""
        for name in ("max_parallel", "runs_per_task"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or value < 1):
                raise RewardRiskError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
        for name in ("devices_per_task", "checkpoint_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or value < 1:
                raise RewardRiskError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
        if self.storage is not None:
            if "://" in self.storage:
                raise RewardRiskError(f"--storage must be a directory every node shares, got the URI {self.storage!r}")
            try:
                Path(self.storage).mkdir(parents=True, exist_ok=True)
                probe = Path(self.storage) / f".rewardrisk-probe-{os.getpid()}"
                probe.write_bytes(b"")
                probe.unlink()
            except OSError as err:
                raise RewardRiskError(f"--storage {self.storage}: cannot write there ({err.strerror or err})") from None


class CheckpointKeeper:
    """The blocks' latest checkpoints, kept on the driver's node (a Ray actor): a task sends its
    block's checkpoint files after each interval, and a retried task starts from them."""

    def __init__(self):
        self.kept: dict[str, tuple[dict[str, bytes], int]] = {}
        self.resumed: dict[str, list[int]] = {}  # per block: the iterations each retry resumed from
        self.nodes: dict[str, str] = {}  # per block: the Ray node id of the task that sent its last checkpoint

    def put(self, key: str, files: dict[str, bytes], done: int, node: str = "") -> None:
        self.kept[key] = (files, done)
        self.nodes[key] = node

    def get(self, key: str) -> dict[str, bytes] | None:
        kept = self.kept.get(key)
        return None if kept is None else kept[0]

    def resume(self, key: str, done: int) -> None:
        self.resumed.setdefault(key, []).append(done)

    def report(self) -> dict:
        """Per block: the iterations of its last checkpoint and those its retries resumed from."""
        return {
            key: {"kept": done, "resumed": self.resumed.get(key, []), "node": self.nodes.get(key, "")}
            for key, (_, done) in self.kept.items()
        }


def keeper_name(root) -> str:
    """The checkpoint keeper's actor name: one per results directory."""
    return f"rewardrisk-checkpoints:{Path(root).resolve()}"


def node_resources(ray) -> list[dict]:
    """The resources of each node alive."""
    return [n["Resources"] for n in ray.nodes() if n.get("Alive")]


def task_resources(ray, devices_per_task: int) -> tuple[float, float]:
    """(CPUs, GPUs) a task asks for: `devices_per_task` GPUs where the cluster has GPUs (and a CPU),
    else that many CPUs; refused when no node holds that many."""
    nodes = node_resources(ray)
    gpus = max((n.get("GPU", 0) for n in nodes), default=0)
    kind, largest = ("GPU", gpus) if gpus else ("CPU", max((n.get("CPU", 0) for n in nodes), default=0))
    if devices_per_task > largest:
        raise RewardRiskError(
            f"--devices-per-task {devices_per_task}: no node of the cluster has {devices_per_task} {kind}s "
            f"(the largest has {largest:g})"
        )
    return (1.0, float(devices_per_task)) if gpus else (float(devices_per_task), 0.0)


def task_slots(ray, cpus: float, gpus: float) -> int:
    """How many such tasks the cluster runs at once."""
    total = ray.cluster_resources()
    if gpus:
        return max(1, int(total.get("GPU", 0) // gpus))
    return max(1, int(total.get("CPU", 1) // cpus))


def blocks_of(pending: list[int], runs_per_task: int) -> list[list[int]]:
    """The pending runs of a group cut into blocks of `runs_per_task` (the last one shorter)."""
    return [pending[i : i + runs_per_task] for i in range(0, len(pending), runs_per_task)]


def default_runs_per_task(n_pending_runs: int, slots: int) -> int:
    """Runs a task so that every slot has work: the pending runs over the slots, rounded up, and at
    least `MIN_WIDTH` (a block of one run is computed beside a copy of itself, `compute.devices`)."""
    return max(MIN_WIDTH, math.ceil(n_pending_runs / max(slots, 1)))


def import_ray():
    try:
        import ray
        import ray.util.queue
    except ImportError:
        raise missing_extra("--backend ray", "ray") from None
    return ray


@contextlib.contextmanager
def session(address: str | None):
    """Connected to Ray within (a local one started, and shut down after, without an address)."""
    ray = import_ray()
    started_here = connect(ray, address)
    try:
        yield ray
    finally:
        if started_here:
            ray.shutdown()


def connect(ray, address: str | None, num_cpus: int | None = None) -> bool:
    """Join the cluster at `address`, or start a local one; returns whether we started it."""
    if ray.is_initialized():
        return False
    kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR, configure_logging=False)
    if address and address != "auto":
        _reachable(address)
    try:
        with interrupts.kept_handlers(), warnings.catch_warnings():  # ray.init installs its own SIGTERM handler
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")  # it forks to exec its daemons
            if address:
                ray.init(address=address, **kwargs)
            else:
                ray.init(num_cpus=num_cpus or os.cpu_count(), **kwargs)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as err:
        where = f"the Ray cluster at {address!r}" if address else "a local Ray"
        detail = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise RewardRiskError(f"cannot connect to {where}: {detail}") from None
    return not address


def _reachable(address: str, timeout: float = 3.0) -> None:
    """HOST:PORT answers a TCP connection (Ray itself would retry a wrong address for minutes)."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise RewardRiskError(f"--address must be auto or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise RewardRiskError(f"cannot connect to the Ray cluster at {address!r}: {err.strerror or err}") from None


def block_key(algo: str, block: list[int] | None, run_index: int | None) -> str:
    """The name of a unit's checkpoints: its algorithm and runs."""
    if block is not None:
        return f"{algo}/runs-{'-'.join(str(i) for i in block)}"
    return f"{algo}/{'group' if run_index is None else f'run-{run_index}'}"


def _task(config, algo, run_index, block, pending, queue, cache_dir, devices, keeper, storage, checkpoint_every):
    """One unit on a Ray worker: train and evaluate, report progress, return the runs. With the
    driver's compile cache directory, the worker caches there too (where it can write it). Its runs
    train on `devices` JAX devices, checkpointed every `checkpoint_every` iterations into the keeper
    (or `storage`), and resumed from there when this is a retry."""
    os.environ[DEVICES_VARIABLE] = str(devices)
    with warnings.catch_warnings():  # a reused worker keeps the devices it started with
        warnings.simplefilter("ignore")
        use_cpu_devices(min(devices, available_cores()))
    if cache_dir:
        import jax

        try:
            Path(cache_dir).mkdir(parents=True, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", cache_dir)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
            jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        except OSError:
            pass  # no cache on this node: it only saves time

    key = block_key(algo, block, run_index)
    if storage:
        folder = Path(storage) / config.fingerprint()[:16] / key
        folder.mkdir(parents=True, exist_ok=True)
    else:
        folder = Path(tempfile.mkdtemp(prefix="rewardrisk-block-"))
        for name, data in (import_ray().get(keeper.get.remote(key)) or {}).items():
            (folder / name).write_bytes(data)

    def report(algo, done, total, n_runs, phase="training"):
        queue.put_nowait((algo, done, total, n_runs, phase, os.getpid()))

    def send_checkpoint(done, total):
        if keeper is not None and not storage:
            files = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")}
            keeper.put.remote(key, files, done, import_ray().get_runtime_context().get_node_id())

    def resumed(done, total):
        if keeper is not None:
            keeper.resume.remote(key, done)

    try:
        return train_unit(
            config,
            algo,
            run_index,
            pending,
            report=report,
            echo=lambda line: None,
            block=block,
            checkpoint_dir=folder,
            checkpoint_every=checkpoint_every,
            on_chunk=send_checkpoint,
            on_resume=resumed,
        )
    except RUN_FAILURES as err:  # the run's env failed: the driver marks it, the sweep goes on
        return UnitFailure(algo, run_index, pending, str(err), block)


@dataclasses.dataclass
class UnitFailure:
    algo: str
    run_index: int | None
    pending: list[int]
    error: str
    block: list[int] | None = None


def run_on_ray(
    store: ResultsStore,
    config,
    units,
    *,
    options: RayOptions | None = None,
    bar=None,
    echo=print,
    fail_fast: bool = False,
) -> dict:
    """Run the units' pending runs as Ray tasks (a JAX env's group cut into blocks), storing each
    task's runs as it returns (a unit whose env failed: marked failed, or with `fail_fast` raised).
    Returns throughput figures: env steps, wall seconds, tasks, and per block the iterations of its
    last checkpoint and those its retries resumed from."""
    options = options or RayOptions()
    options.check()
    ray = import_ray()
    started_here = connect(ray, options.address)  # within `session` already connected: nothing to do
    t0 = time.perf_counter()
    steps = 0
    try:
        cpus, gpus = task_resources(ray, options.devices_per_task)
        slots = task_slots(ray, cpus, gpus)
        work = _plan(store, config, units, options.runs_per_task, slots)
        here = ray.get_runtime_context().get_node_id()
        affinity = ray.util.scheduling_strategies.NodeAffinitySchedulingStrategy(node_id=here, soft=False)
        # the progress queue is an actor the driver polls: on a worker node, that node's loss ended the sweep
        queue = ray.util.queue.Queue(actor_options={"num_cpus": 0, "scheduling_strategy": affinity})
        keeper = (
            ray.remote(num_cpus=0)(CheckpointKeeper)
            .options(name=keeper_name(store.root), scheduling_strategy=affinity)
            .remote()
        )
        import jax

        cache_dir = jax.config.jax_compilation_cache_dir  # type: ignore[attr-defined]  # the driver's, if any
        remote = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=MAX_RETRIES)(_task)
        limit = options.max_parallel or slots
        in_flight: dict = {}
        n_tasks = len(work)
        while work or in_flight:
            while work and len(in_flight) < limit:
                algo, run_index, block, pending = work.pop(0)
                ref = remote.remote(
                    config,
                    algo,
                    run_index,
                    block,
                    pending,
                    queue,
                    cache_dir,
                    options.devices_per_task,
                    keeper,
                    options.storage,
                    options.checkpoint_every,
                )
                in_flight[ref] = (algo, run_index, block, time.perf_counter())
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.2)
            while not queue.empty():
                message = queue.get_nowait()
                if bar is not None:
                    bar.update(*message[:5])
            for ref in ready:
                algo, run_index, block, started = in_flight.pop(ref)
                result = ray.get(ref)
                if isinstance(result, UnitFailure):
                    if fail_fast:
                        raise RewardRiskError(result.error)
                    mark_unit_failed(store, config, algo, run_index, result.pending, result.error, result.block)
                    store.write_index()
                    echo(f"failed: {result.error}")
                    continue
                store_unit(store, config, result)
                store.write_index()
                seconds = time.perf_counter() - started
                steps += result.env_steps
                if bar is not None:
                    bar.update(algo, 1, 1, result.n_runs, phase="done")
                node = result.runs[0]["record"].get("node") if result.runs else "?"
                echo(
                    f"ray: {block_key(algo, block, run_index)} done on {node}, {len(result.runs)} runs in "
                    f"{seconds:.1f} s ({result.env_steps / max(seconds, 1e-9):,.0f} env-steps/s)"
                )
            if interrupts.requested():
                for ref in in_flight:
                    ray.cancel(ref, force=True)
                interrupts.check()
        checkpoints = ray.get(keeper.report.remote())
        for key, kept in checkpoints.items():
            for done in kept["resumed"]:
                echo(
                    f"ray: {key} resumed from its checkpoint at iteration {done} "
                    f"(checkpoints every {options.checkpoint_every} iterations)"
                )
    except ray.exceptions.RayError as err:
        raise RewardRiskError(f"a Ray task failed: {str(err).strip().splitlines()[-1]}") from None
    finally:
        if started_here:
            ray.shutdown()
    wall = time.perf_counter() - t0
    if steps:
        echo(f"ray: {steps:,} env steps in {wall:.1f} s ({steps / wall:,.0f} env-steps/s over the sweep)")
    return {"env_steps": steps, "seconds": wall, "tasks": n_tasks, "checkpoints": checkpoints}


def _plan(store, config, units, runs_per_task: int | None, slots: int) -> list[tuple]:
    """The tasks: (algo, run_index, block, pending) with a JAX env's group cut into blocks of its pending
    runs (`runs_per_task`, else spread over the slots) and a host env's runs one a task."""
    work = []
    for algo, run_index in units:
        pending = pending_runs(store, config, algo, run_index)
        if pending:
            work.append((algo, run_index, pending))
    grouped = sum(len(p) for _, i, p in work if i is None)
    size = runs_per_task or default_runs_per_task(grouped, slots)
    tasks: list[tuple[str, int | None, list[int] | None, list[int]]] = []
    for algo, run_index, pending in work:
        if run_index is not None:
            tasks.append((algo, run_index, None, pending))
            continue
        for block in blocks_of(pending, size):
            tasks.append((algo, None, block, list(range(len(block)))))
    return tasks
