"""Sweeps on a Ray cluster (`rewardrisk sweep CONFIG --backend ray`), docs/cluster.md.

Each unit of work (a JAX env's vmapped group, or one run of a host env) is a Ray task
with declared resources (`cpus_per_task`, `gpus_per_task`). The driver owns the results
store: a task trains and evaluates, touches no file, and returns its runs; the driver
writes them atomically, so the store's layout, index, fingerprint and resume are those
of the local backend, whether or not the cluster's machines share a file system. A task
whose worker dies is retried by Ray (`max_retries`); being seeded, a retry returns the
same result. A driver stopped or killed mid-sweep keeps every run it had written; the
same command resumes the rest (a unit restarts from its beginning: tasks keep no
checkpoint on the driver's disk).

Without an address a local Ray is started on this machine and shut down afterwards;
`address="auto"` joins a running cluster (`ray start --head`), as does HOST:PORT.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import socket
import time
import warnings
from pathlib import Path

from rewardrisk import interrupts
from rewardrisk.compute.devices import DEVICES_VARIABLE, available_cores, device_count, use_cpu_devices
from rewardrisk.errors import RewardRiskError, missing_extra
from rewardrisk.experiments.store import ResultsStore
from rewardrisk.experiments.units import (
    RUN_FAILURES,
    mark_unit_failed,
    pending_runs,
    store_unit,
    train_unit,
    write_optimum,
)

MAX_RETRIES = 3  # a task whose worker dies is run again up to this many times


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


def _task(config, algo, run_index, pending, queue, cache_dir=None, devices=1):
    """One unit on a Ray worker: train and evaluate, report progress, return the runs. With the
    driver's compile cache directory, the worker caches there too (where it can write it). The runs
    are cut into the driver's `devices` blocks, so that they compute what the local backend's do,
    bit for bit (`compute.devices.training_devices`), on however many devices the worker has."""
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

    def report(algo, done, total, n_runs, phase="training"):
        queue.put_nowait((algo, done, total, n_runs, phase, os.getpid()))

    try:
        return train_unit(config, algo, run_index, pending, report=report, echo=lambda line: None)
    except RUN_FAILURES as err:  # the run's env failed: the driver marks it, the sweep goes on
        return UnitFailure(algo, run_index, pending, str(err))


@dataclasses.dataclass
class UnitFailure:
    algo: str
    run_index: int | None
    pending: list[int]
    error: str


def run_on_ray(
    store: ResultsStore,
    config,
    units,
    *,
    address: str | None = None,
    max_parallel: int | None = None,
    cpus_per_task: float = 1,
    gpus_per_task: float = 0,
    bar=None,
    echo=print,
    fail_fast: bool = False,
) -> dict:
    """Run the units' pending runs as Ray tasks, storing each unit's runs as it returns (a unit whose
    env failed: marked failed, or with `fail_fast` raised).
    Returns throughput figures: units, env steps, wall seconds."""
    ray = import_ray()
    work = [(algo, run_index, pending_runs(store, config, algo, run_index)) for algo, run_index in units]
    work = [w for w in work if w[2]]
    started_here = connect(ray, address)  # within `session` already connected: nothing to do
    t0 = time.perf_counter()
    steps = 0
    try:
        queue = ray.util.queue.Queue(actor_options={"num_cpus": 0})
        import jax

        cache_dir = jax.config.jax_compilation_cache_dir  # type: ignore[attr-defined]  # the driver's, if any
        blocks = device_count()  # the local backend's split of a unit's runs
        remote = ray.remote(num_cpus=cpus_per_task, num_gpus=gpus_per_task, max_retries=MAX_RETRIES)(_task)
        limit = max_parallel or max(1, int(ray.cluster_resources().get("CPU", 1) // max(cpus_per_task, 1e-9)))
        in_flight: dict = {}
        while work or in_flight:
            while work and len(in_flight) < limit:
                algo, run_index, pending = work.pop(0)
                in_flight[remote.remote(config, algo, run_index, pending, queue, cache_dir, blocks)] = (
                    algo,
                    run_index,
                    time.perf_counter(),
                )
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.2)
            while not queue.empty():
                message = queue.get_nowait()
                if bar is not None:
                    bar.update(*message[:5])
            for ref in ready:
                algo, run_index, started = in_flight.pop(ref)
                result = ray.get(ref)
                if isinstance(result, UnitFailure):
                    if fail_fast:
                        raise RewardRiskError(result.error)
                    mark_unit_failed(store, config, algo, run_index, result.pending, result.error)
                    store.write_index()
                    echo(f"failed: {result.error}")
                    continue
                store_unit(store, config, result)
                write_optimum(store, config, next(g for g in config.algorithms if g.algo == algo))
                store.write_index()
                seconds = time.perf_counter() - started
                steps += result.env_steps
                if bar is not None:
                    bar.update(algo, 1, 1, result.n_runs, phase="done")
                echo(
                    f"ray: {algo}{'' if run_index is None else f' run {run_index}'} done, {len(result.runs)} runs in "
                    f"{seconds:.1f} s ({result.env_steps / max(seconds, 1e-9):,.0f} env-steps/s)"
                )
            if interrupts.requested():
                for ref in in_flight:
                    ray.cancel(ref, force=True)
                interrupts.check()
    except ray.exceptions.RayError as err:
        raise RewardRiskError(f"a Ray task failed: {str(err).strip().splitlines()[-1]}") from None
    finally:
        if started_here:
            ray.shutdown()
    wall = time.perf_counter() - t0
    if steps:
        echo(f"ray: {steps:,} env steps in {wall:.1f} s ({steps / wall:,.0f} env-steps/s over the sweep)")
    return {"env_steps": steps, "seconds": wall}
