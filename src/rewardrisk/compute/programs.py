"""Lowered programs kept on disk, so that a repeated command skips tracing and lowering as JAX's
persistent compilation cache lets it skip compiling.

JAX's cache keys a compiled program by the program itself, so it helps only once the program
exists; building it (tracing the Python, lowering to StableHLO) is about half of a short
command's time. `CachedProgram(fn, key)` is `jax.jit(fn)` that keeps each lowered program
(`jax.export`) in a directory beside JAX's cache, keyed by everything that determines it:

- `key`, the caller's description of what `fn` closes over, made with `describe`: plain data
  only (numbers, text, arrays by their bytes, and this package's dataclasses and env objects
  by their fields). Anything else (a user's env class, a function) cannot be described, and
  the program is then an ordinary jit;
- the arguments' tree, shapes and dtypes;
- a digest of this package's source, the versions of jax, jaxlib, optax and numpy, and the
  configuration flags that change tracing.

The programs are kept only where JAX's persistent cache is on (the CLI turns it on; tests,
`make mutate` and users may point it elsewhere) and never while a mutant is under test (its
code differs from the source on disk). A file that cannot be read is traced again and
replaced; a program that cannot be exported (a custom pytree node, a host callback) is jitted.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import json
import os
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rewardrisk import io
from rewardrisk.errors import RewardRiskError

SUFFIX = ".jaxexport"
SWITCH = "REWARDRISK_PROGRAM_CACHE"  # 0: no program kept or read (e.g. while patching the library)
_PACKAGE = Path(__file__).resolve().parents[1]  # the package: rewardrisk/
_TRACING_FLAGS = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_default_prng_impl",
    "jax_threefry_partitionable",
    "jax_numpy_rank_promotion",
    "jax_numpy_dtype_promotion",
)
_OWN_MODULES = ("rewardrisk.", "optax.")  # whose NamedTuples a kept program's trees may hold
# simulators whose state classes (pytree dataclasses without static fields) a kept program's trees may
# hold: an env of theirs keys its programs by their version (`program_identity`)
_SIMULATOR_MODULES = ("brax.", "gymnax.")


class Undescribable(TypeError):
    """Something a program closes over that is not plain data."""


def describe(value) -> str:
    """A stable text for plain data (see the module docstring); raises `Undescribable` otherwise."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return repr(value)
    if isinstance(value, (np.ndarray, np.generic, jax.Array)):
        array = np.asarray(value)
        return f"array({array.dtype},{array.shape},{hashlib.sha256(array.tobytes()).hexdigest()})"
    if isinstance(value, (tuple, list)) and not hasattr(value, "_fields"):
        return f"{type(value).__name__}({','.join(describe(v) for v in value)})"
    if isinstance(value, dict):
        items = sorted((str(k), describe(v)) for k, v in value.items())
        return "{" + ",".join(f"{k}:{v}" for k, v in items) + "}"
    kind = type(value)
    if not kind.__module__.startswith("rewardrisk."):
        raise Undescribable(f"{kind.__module__}.{kind.__qualname__}")
    identity = getattr(value, "program_identity", None)  # an object holding another library's (a suite's env)
    if callable(identity):
        fields = identity()
        if fields is None:
            raise Undescribable(f"{kind.__module__}.{kind.__qualname__}")
    elif dataclasses.is_dataclass(value):
        fields = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    elif hasattr(value, "_fields"):
        fields = value._asdict()
    elif hasattr(value, "__dict__"):
        fields = vars(value)
    else:
        raise Undescribable(f"{kind.__module__}.{kind.__qualname__}")
    return f"{kind.__module__}.{kind.__qualname__}{describe(fields)}"


def key_of(*parts) -> str | None:
    """`describe(parts)`, or None where some part is not plain data."""
    try:
        return describe(parts)
    except Undescribable:
        return None


@functools.lru_cache(maxsize=1)
def _environment_digest() -> str:
    """The package's source and what else shapes a traced program."""
    digest = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        digest.update(str(path.relative_to(_PACKAGE)).encode())
        digest.update(path.read_bytes())
    for package in ("jax", "jaxlib", "optax", "numpy"):
        digest.update(f"{package}={metadata.version(package)}".encode())
    return digest.hexdigest()


def _flags() -> str:
    return ",".join(f"{name}={getattr(jax.config, name, None)}" for name in _TRACING_FLAGS)


def programs_dir() -> Path | None:
    """Where lowered programs are kept: beside JAX's persistent cache, if it is on."""
    if "MUTANT_UNDER_TEST" in os.environ or os.environ.get(SWITCH, "1") == "0":
        return None
    cache = getattr(jax.config, "jax_compilation_cache_dir", None)
    return Path(str(cache) + "-programs") if cache else None


def _signature(args) -> str:
    """The arguments' tree, shapes and dtypes (not their devices: one lowered program serves
    every device, compiled for each as `jax.jit` compiles it)."""
    leaves, tree = jax.tree.flatten(args)
    avals = [jax.typeof(leaf) for leaf in leaves]
    return f"{tree}|" + ";".join(f"{a.str_short()}:{getattr(a, 'weak_type', False)}" for a in avals)


def _nodes(trees) -> dict[type, set]:
    """Each node type of the trees, with the auxiliary data its nodes carry."""
    found: dict[type, set] = {}

    def walk(treedef) -> None:
        node = treedef.node_data()
        if node is not None:
            found.setdefault(node[0], set()).add(_hashable(node[1]))
        for child in treedef.children():
            walk(child)

    for tree in trees:
        walk(tree)
    return found


def _hashable(aux):
    try:
        hash(aux)
    except TypeError:
        return repr(aux)
    return aux


def _own(kind: type) -> bool:
    return kind.__module__ == "builtins" or kind.__module__.startswith(_OWN_MODULES)


def _keepable(nodes: dict[type, set], serialised: bool) -> bool:
    """Whether a kept program may take (`serialised` False) or give (True) trees of these nodes: builtins,
    and classes of this package, optax and the simulators. A tree it gives is serialised by jax.export,
    which can write NamedTuples and classes whose nodes carry no auxiliary data (by their names); a tree
    it takes only needs its classes' code covered by the key (this package's: the source digest)."""
    for kind, aux in nodes.items():
        if kind.__module__ == "builtins":
            continue
        if not kind.__module__.startswith(_OWN_MODULES + _SIMULATOR_MODULES):
            return False
        if hasattr(kind, "_fields") or aux <= {(), None} or (_own(kind) and not serialised):
            continue
        return False
    return True


_registered: set[type] = set()


def _register(kinds) -> None:
    """jax.export serialises a class's nodes by a registered name, module:qualname: a NamedTuple's as
    such, a simulator's state dataclass's with its (empty) auxiliary data."""
    for kind in kinds:
        if kind in _registered:
            continue
        name = f"{kind.__module__}:{kind.__qualname__}"
        if hasattr(kind, "_fields"):
            jax.export.register_namedtuple_serialization(kind, serialized_name=name)
        else:
            jax.export.register_pytree_node_serialization(
                kind, serialized_name=name, serialize_auxdata=lambda aux: b"", deserialize_auxdata=lambda data: ()
            )
        _registered.add(kind)


def _import_types(names) -> list[type]:
    kinds = []
    for name in names:
        module, _, qualname = name.partition(":")
        if not module.startswith(_OWN_MODULES + _SIMULATOR_MODULES):
            raise ValueError(f"a kept program names {name!r}")
        value: Any = importlib.import_module(module)
        for part in qualname.split("."):
            value = getattr(value, part)
        kinds.append(value)
    return kinds


class CachedProgram:
    """`jax.jit(fn)`, its lowered programs kept on disk under `key` (None: an ordinary jit).

    A kept program takes its arguments' leaves (their tree is part of its key, and may hold
    this package's pytree classes, whose code the source digest covers); its results keep
    their tree (NamedTuples of this package and optax, the simulators' state dataclasses without
    static fields, as Brax's and gymnax's are, dicts, lists, tuples)."""

    def __init__(self, fn: Callable, key: str | None, name: str):
        self._fn, self._jit = fn, jax.jit(fn)
        self.key, self.name = key, name
        self._calls: dict[str, Callable] = {}

    def __call__(self, *args):
        directory = programs_dir() if self.key is not None else None
        if directory is None:
            return self._jit(*args)
        signature = _signature(args)
        call = self._calls.get(signature)
        if call is None:
            call = self._calls[signature] = self._program(directory, signature, args)
        return call(*args)

    def _program(self, directory: Path, signature: str, args) -> Callable:
        leaves, in_tree = jax.tree.flatten(args)
        if " at 0x" in signature or not _keepable(_nodes([in_tree]), serialised=False):
            return self._jit  # a tree of a user's classes (or one naming an object): their code is not keyed
        text = "\n".join((self.name, str(self.key), signature, _flags(), _environment_digest()))
        path = directory / f"{self.name}-{hashlib.sha256(text.encode()).hexdigest()[:32]}{SUFFIX}"
        exported = _read(path)
        if exported is None:
            try:
                flat = jax.jit(lambda *xs: self._fn(*jax.tree.unflatten(in_tree, xs)))
                exported = jax.export.export(flat)(*leaves)
                nodes = _nodes([exported.out_tree])
                if not _keepable(nodes, serialised=True):
                    return self._jit
                kinds = {k for k in nodes if k.__module__ != "builtins"}
                _register(kinds)
                blob = exported.serialize()
            except Exception:  # not exportable (or a bug, which the jit then raises as it would): jitted
                return self._jit
            header = json.dumps({"types": sorted(f"{k.__module__}:{k.__qualname__}" for k in kinds)})
            data = header.encode() + b"\n" + bytes(blob)
            try:
                io.atomic_write_bytes(path, lambda f: f.write(data))
            except (OSError, RewardRiskError):
                pass  # not kept: it only saves time
        call = jax.jit(exported.call)
        return lambda *args: call(*jax.tree.leaves(args))


def _read(path: Path):
    """The exported program kept at `path`, or None (absent, or unreadable: it is traced again)."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    try:
        header, _, blob = data.partition(b"\n")
        _register(_import_types(json.loads(header)["types"]))
        return jax.export.deserialize(bytearray(blob))
    except Exception:  # a damaged or foreign file: traced again and replaced
        return None
