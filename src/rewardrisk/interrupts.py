"""Stopping cleanly on SIGINT (Ctrl-C) and SIGTERM.

Inside `graceful_signals()` (the CLI's commands run there), the first signal only
sets a flag; long work calls `check()` at its safe points (after a chunk's
checkpoint is written, between runs), which raises `Interrupted` there, so the
command stops with every file complete and the same command resumes. A second
signal exits at once (status 128 + signal); files are still only ever complete,
being written atomically, and a later run clears the temporary files it left.

Outside `graceful_signals()` (library use) nothing changes: `check()` never raises.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_received: list[int] = []
_installed = False


class Interrupted(Exception):
    """Work stopped at a safe point after SIGINT or SIGTERM; `exit_status` is 128 + the signal."""

    def __init__(self, signum: int):
        super().__init__(signum)  # (signum,) as args: the exception crosses process boundaries pickled
        self.signum = signum

    def __str__(self) -> str:
        return f"interrupted by {signal.Signals(self.signum).name}"

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


def requested() -> int | None:
    """The signal received, if any."""
    return _received[0] if _received else None


def check() -> None:
    """Raise `Interrupted` if a signal arrived (a safe point)."""
    if _received:
        raise Interrupted(_received[0])


_kill_at_once: set[int] = set()  # worker processes that go with us on a second signal


def kill_at_once(pids) -> None:
    """A second signal also kills these processes (a parallel sweep's workers)."""
    _kill_at_once.update(int(p) for p in pids)


def _handler(signum, frame):
    if _received:  # the second signal: at once
        for pid in _kill_at_once:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        os._exit(128 + signum)
    _received.append(signum)


@contextlib.contextmanager
def graceful_signals():
    """Within: SIGINT / SIGTERM set the flag `check()` reads (main thread only; elsewhere a no-op)."""
    global _installed
    if threading.current_thread() is not threading.main_thread() or _installed:
        yield
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    _received.clear()
    for s in SIGNALS:
        signal.signal(s, _handler)
    _installed = True
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _installed = False
        _received.clear()
        _kill_at_once.clear()


def install_in_worker() -> None:
    """A worker process of a parallel sweep: Ctrl-C is its parent's to handle, which passes on
    SIGTERM; that stops the worker at its next safe point (a second one, at once)."""
    global _installed
    _received.clear()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _handler)
    _installed = True


@contextlib.contextmanager
def kept_handlers():
    """Within, a library may install its own SIGINT / SIGTERM handlers; ours are back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextlib.contextmanager
def children_ignore_sigint():
    """Processes started within ignore Ctrl-C (an env's subprocesses: the parent stops them)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
