"""Files that are never half-written: atomic writes (temp file, then rename), Parquet
tables, and arrays-plus-JSON files (npz, no pickle); output directories checked
before work starts, and locked while a command writes them.

An arrays file holds the flattened leaves of a pytree (`leaf_0`, `leaf_1`, ...)
and a `meta` entry with a JSON string, including a SHA-256 checksum of the arrays,
checked on loading; the structure comes back from a template, so nothing is
unpickled (`allow_pickle=False`).

A failed write (no permission, a full disk) raises a `RewardRiskError` naming the
path; the file it would have replaced is left as it was.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import os
import socket
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd

from rewardrisk.errors import RewardRiskError

FORMAT = 1


TEMP_SUFFIX = ".tmp"
MIN_FREE_BYTES = 1 << 20  # an output location with less free space is refused before work starts


def write_error(path, err: OSError, replaced: bool = True) -> RewardRiskError:
    """One line for a failed write: the path and why (and, for a file it would have replaced,
    that the old one is unchanged)."""
    reason = {
        errno.ENOSPC: "no space left on the device",
        errno.EDQUOT: "disk quota exceeded",
        errno.EACCES: "permission denied",
        errno.EPERM: "permission denied",
        errno.EROFS: "read-only file system",
    }.get(err.errno or 0, err.strerror or str(err))
    kept = "; the files already there are unchanged" if replaced else ""
    return RewardRiskError(f"{path}: cannot write: {reason}{kept}")


def atomic_write_bytes(path: str | Path, write) -> None:
    """Call write(file_object) on a temp file beside `path`, then rename it over `path`."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are ordinary files
        os.replace(tmp, path)
    except OSError as err:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise write_error(path, err) from None
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise


def remove_stale_temporaries(directory: str | Path) -> int:
    """Delete the temporary files an interrupted write left under `directory` (call it holding
    the directory's lock); returns how many."""
    n = 0
    for tmp in Path(directory).rglob(f".*{TEMP_SUFFIX}"):
        if tmp.is_file():
            tmp.unlink(missing_ok=True)
            n += 1
    return n


def ensure_writable(directory: str | Path, what: str = "--out") -> Path:
    """Create `directory` if needed and check that files can be written there, before any work."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise RewardRiskError(f"{what} {directory}: exists and is not a directory")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".write-check.", suffix=TEMP_SUFFIX)
        try:
            os.write(fd, b"rewardrisk")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
        stat = os.statvfs(directory)
    except OSError as err:
        raise write_error(directory, err, replaced=False) from None
    free = stat.f_bavail * stat.f_frsize
    if free < MIN_FREE_BYTES:
        raise RewardRiskError(
            f"{directory}: cannot write: only {free // 1024} KiB free on the device "
            f"(at least {MIN_FREE_BYTES >> 20} MiB needed)"
        )
    return directory


class DirectoryLock:
    """An exclusive lock on an output directory while one command writes it (`.lock`, flock:
    released by the system when its process dies, so a dead process's lock is taken over)."""

    NAME = ".lock"

    def __init__(self, directory: str | Path):
        self.path = Path(directory) / self.NAME
        self._fd: int | None = None

    def acquire(self) -> DirectoryLock:
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise write_error(self.path, err) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
                os.close(fd)
                raise RewardRiskError(
                    f"{self.path.parent}: in use by {holder}; wait for it to finish or stop it, "
                    "or use another directory"
                ) from None
            try:  # the file may have been released and removed between open and flock: lock the current one
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"process {os.getpid()} on {socket.gethostname()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            self.path.unlink(missing_ok=True)
            os.close(self._fd)  # closing releases the flock
            self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def checksum(leaves) -> str:
    """SHA-256 over every array's dtype, shape and bytes, in order."""
    digest = hashlib.sha256()
    for x in leaves:
        x = np.ascontiguousarray(x)
        digest.update(f"{x.dtype.str}{x.shape}".encode())
        digest.update(x.tobytes())
    return digest.hexdigest()


def save_arrays(path: str | Path, tree: Any, meta: dict) -> None:
    leaves = [np.asarray(x) for x in jax.tree.leaves(tree)]
    arrays = {f"leaf_{i}": x for i, x in enumerate(leaves)}
    meta = {**meta, "format": FORMAT, "n_leaves": len(leaves), "sha256": checksum(leaves)}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    atomic_write_bytes(path, lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]  # numpy's stub types **kwds


class DamagedFile(RewardRiskError):
    """A file of ours that cannot be read back whole (truncated, garbled, or a checksum mismatch)."""


def load_arrays(path: str | Path) -> tuple[list[np.ndarray], dict]:
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(data["meta"].tobytes().decode())
            leaves = [data[f"leaf_{i}"] for i in range(meta["n_leaves"])]
    except FileNotFoundError:
        raise RewardRiskError(f"{path}: no such file") from None
    except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as err:
        raise DamagedFile(
            f"{path}: damaged or not a rewardrisk checkpoint ({type(err).__name__}); delete it to start afresh"
        ) from None
    if "sha256" in meta and checksum(leaves) != meta["sha256"]:
        raise DamagedFile(f"{path}: damaged (its checksum does not match its arrays); delete it to start afresh")
    return leaves, meta


def read_json(path: str | Path):
    """A JSON file of ours; a truncated or garbled one is a `DamagedFile` naming it."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RewardRiskError(f"{path}: no such file") from None
    except (ValueError, UnicodeDecodeError) as err:
        raise DamagedFile(f"{path}: damaged (not valid JSON: {err})") from None


def restore_tree(template: Any, leaves: list[np.ndarray], source: str = "checkpoint") -> Any:
    treedef = jax.tree.structure(template)
    expected = jax.tree.leaves(template)
    if len(leaves) != len(expected) or any(np.shape(a) != np.shape(b) for a, b in zip(leaves, expected)):
        raise RewardRiskError(f"{source}: its arrays do not match this configuration")
    return jax.tree.unflatten(treedef, [np.asarray(a, np.asarray(b).dtype) for a, b in zip(leaves, expected)])


def write_parquet(path: str | Path, frame: pd.DataFrame) -> None:
    buffer = io.BytesIO()
    frame.to_parquet(buffer, index=False)
    atomic_write_bytes(path, lambda f: f.write(buffer.getvalue()))


def write_metrics(folder: str | Path, frame: pd.DataFrame) -> None:
    """A learning curve as metrics.parquet and, for spreadsheets and shells, metrics.csv."""
    write_parquet(Path(folder) / "metrics.parquet", frame)
    atomic_write_text(Path(folder) / "metrics.csv", frame.to_csv(index=False))
