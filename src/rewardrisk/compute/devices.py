"""Every core in one process: the CPU split into JAX devices, and runs spread over them.

XLA:CPU runs one program on one core. Split into several CPU devices (one per
core, `use_cpu_devices`), a process runs one program per device at once:
`training.train` cuts its vmapped runs into one equal block per device and
dispatches the same compiled program on each. A run computes exactly what it
computes in the one-device program, since every run of a vmapped program is
independent and the per-device program is that program at a smaller batch.

    from rewardrisk.compute import use_cpu_devices
    use_cpu_devices()          # before JAX computes anything: one device per available core

Each device's copy of a program is compiled once: `share_cpu_executables`.
"""

from __future__ import annotations

import inspect
import os
import threading
import warnings

import jax
import numpy as np

from rewardrisk.errors import RewardRiskError

DEVICES_VARIABLE = "REWARDRISK_DEVICES"  # how many devices training.train uses by default (else all)
# The fewest runs a vmapped block computes: XLA compiles a batch of one run otherwise (its size-1 axis
# folded away), and its numbers then differ from the same run's in any wider block (1e-7); blocks of
# 2 or more runs compute every run bit for bit alike, whatever their width, as users compile.
MIN_WIDTH = 2


def available_cores() -> int:
    """The cores this process may run on (its affinity mask, which `taskset` and containers narrow)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _backends_started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def use_cpu_devices(n: int | None = None) -> int:
    """Split the CPU into `n` JAX devices (default: one per available core) and return the number in
    effect. Only before JAX's first computation in this process; later it warns and keeps what is."""
    if n is not None and n < 1:
        raise RewardRiskError(f"devices must be >= 1, got {n}")
    n = available_cores() if n is None else n
    share_cpu_executables()
    if _backends_started():
        have = jax.local_device_count()
        if have != n:
            warnings.warn(
                f"JAX already started with {have} device(s); keeping them (use_cpu_devices({n}) "
                "must come before JAX's first computation)",
                stacklevel=2,
            )
        return have
    jax.config.update("jax_num_cpu_devices", n)  # the CPU platform's; an accelerator keeps its own
    return n


_keying = threading.local()  # set while JAX keys a single-device CPU program


def share_cpu_executables() -> bool:
    """One compile of a program for every CPU device. JAX's persistent compilation cache keys a
    program by the devices it was compiled for, except on GPU, so each device's copy of one
    training program compiled again (about half of a first sweep's compiling). A single-device
    CPU executable is the same machine code whichever device runs it, and JAX loads a cached one
    for the device asking, so the key of such a program here leaves the device out: the first
    device's compile serves the others from the cache, with bitwise the same numbers (tested).
    Installed once; returns whether it is in effect (False where JAX's internals differ from
    those of the pinned version: then every device compiles its own copy, as before)."""
    try:
        from jax._src import cache_key
    except ImportError:
        return False
    key, hash_options = getattr(cache_key, "get", None), getattr(cache_key, "_hash_serialized_compile_options", None)
    if key is None or hash_options is None:
        return False
    if getattr(key, "_rewardrisk_shared", False):
        return True
    try:
        key_takes, hash_takes = inspect.signature(key).parameters, inspect.signature(hash_options).parameters
    except (TypeError, ValueError):
        return False
    if (
        not {"module", "devices", "compile_options", "backend"} <= set(key_takes)
        or "strip_device_assignment" not in hash_takes
    ):
        return False

    def shared_key(module, devices, compile_options, backend, *args, **kwargs):
        _keying.single_cpu = getattr(backend, "platform", None) == "cpu" and np.size(devices) == 1
        try:
            return key(module, devices, compile_options, backend, *args, **kwargs)
        finally:
            _keying.single_cpu = False

    def hash_without_the_device(hash_obj, compile_options, strip_device_assignment=False):
        strip = strip_device_assignment or getattr(_keying, "single_cpu", False)
        return hash_options(hash_obj, compile_options, strip_device_assignment=strip)

    shared_key._rewardrisk_shared = True  # type: ignore[attr-defined]
    cache_key._hash_serialized_compile_options = hash_without_the_device
    cache_key.get = shared_key
    return True


def device_count(devices: int | None = None) -> int:
    """How many blocks runs are cut into: `devices`, else the REWARDRISK_DEVICES environment variable,
    else one per local device."""
    if devices is None and os.environ.get(DEVICES_VARIABLE):
        try:
            devices = int(os.environ[DEVICES_VARIABLE])
        except ValueError:
            raise RewardRiskError(
                f"{DEVICES_VARIABLE} must be a whole number >= 1, got {os.environ[DEVICES_VARIABLE]!r}"
            ) from None
    if devices is not None and devices < 1:
        raise RewardRiskError(f"devices must be >= 1, got {devices}")
    return jax.local_device_count() if devices is None else devices


def training_devices(n_runs: int, devices: int | None = None) -> list:
    """The device of each block `n_runs` vmapped runs are cut into: `device_count(devices)` blocks,
    never so many that a block holds fewer than `MIN_WIDTH` runs. Asked for more blocks than there
    are local devices, the blocks take turns on them: each block is the same program, so every run
    computes what it computes with one device a block (a Ray task's runs, on a worker with fewer
    devices, equal the driver's)."""
    local = jax.local_devices()
    count = max(1, min(device_count(devices), -(-n_runs // MIN_WIDTH)))  # blocks of at least 2 runs
    return [local[i % len(local)] for i in range(count)]


def split_runs(tree, n_blocks: int, min_width: int = 1):
    """Cut the leading (runs) axis of every leaf into `n_blocks` equal blocks of at least `min_width`
    runs, the last padded with copies of the last run so that every block has one shape (one
    compiled program)."""
    n = jax.tree.leaves(tree)[0].shape[0]
    size = max(-(-n // n_blocks), min_width)
    pad = size * n_blocks - n

    def blocks(x):
        x = np.asarray(x)
        if pad:
            x = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])
        return [x[i * size : (i + 1) * size] for i in range(n_blocks)]

    leaves, treedef = jax.tree.flatten(tree)
    per_leaf = [blocks(x) for x in leaves]
    return [jax.tree.unflatten(treedef, [b[i] for b in per_leaf]) for i in range(n_blocks)]


def join_runs(blocks, n: int):
    """The blocks of `split_runs` back as one tree of host arrays, padding dropped."""
    return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n], *blocks)
