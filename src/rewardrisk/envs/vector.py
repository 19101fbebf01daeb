"""The vector of gymnasium envs a host run steps, guarded: whatever a user's env raises (a simulator
error, a bug), and a worker process of an asynchronous vector that dies or stops answering, comes
out as one `EnvError` naming the env and its own message, with every worker process gone.

A worker that stops answering is waited for `step_timeout()` seconds (REWARDRISK_ENV_TIMEOUT,
default 300) on each step: far longer than any simulator's step, so only a hung worker meets it.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os

import gymnasium
from gymnasium.vector import AsyncVectorEnv, VectorWrapper

from rewardrisk.errors import EnvError, RewardRiskError

TIMEOUT_VARIABLE = "REWARDRISK_ENV_TIMEOUT"


def step_timeout() -> float:
    text = os.environ.get(TIMEOUT_VARIABLE, "300")
    try:
        seconds = float(text)
    except ValueError:
        seconds = float("nan")
    if not seconds > 0:
        raise RewardRiskError(f"{TIMEOUT_VARIABLE} must be a number of seconds > 0, got {text!r}")
    return seconds


@contextlib.contextmanager
def _quiet_gymnasium():
    """gymnasium logs a failing worker's whole traceback before it raises; the one line is ours."""
    level = gymnasium.logger.min_level
    gymnasium.logger.min_level = gymnasium.logger.ERROR + 10  # above every level it logs at
    try:
        yield
    finally:
        gymnasium.logger.min_level = level


class GuardedVectorEnv(VectorWrapper):
    def __init__(self, env, name: str):
        super().__init__(env)
        self.name = name
        self._async: AsyncVectorEnv | None = env if isinstance(env, AsyncVectorEnv) else None

    def reset(self, **kwargs):
        with self._guard("reset"):
            return self.env.reset(**kwargs)

    def step(self, actions):
        with self._guard("step"):
            if self._async is None:
                return self.env.step(actions)
            self._async.step_async(actions)
            return self._async.step_wait(timeout=step_timeout())

    @contextlib.contextmanager
    def _guard(self, what: str):
        try:
            with _quiet_gymnasium():
                yield
        except (KeyboardInterrupt, RewardRiskError):
            raise
        except multiprocessing.TimeoutError:
            self._terminate()
            raise EnvError(
                f"environment {self.name!r}: a worker process did not answer within {step_timeout():g} s "
                f"({TIMEOUT_VARIABLE} sets the limit)"
            ) from None
        except (EOFError, BrokenPipeError, ConnectionResetError):
            self._terminate()
            raise EnvError(f"environment {self.name!r}: a worker process died during {what}") from None
        except Exception as err:  # the env's own error
            self._terminate()
            text = str(err).strip().splitlines()  # the message's first line: one line is shown
            message = f"{type(err).__name__}: {text[0]}" if text else type(err).__name__
            raise EnvError(f"environment {self.name!r} raised {message} during {what}") from None

    def _terminate(self) -> None:
        """Every worker process gone, whatever state the others are in: terminated, not asked to
        close (a dead one's pipe would raise, a hung one would not answer)."""
        if self._async is None:
            with contextlib.suppress(Exception):
                self.env.close()
            return
        vec = self._async
        for process in vec.processes:
            if process.is_alive():
                process.terminate()
        for process in vec.processes:
            process.join(2)
            if process.is_alive():  # a stopped one ignores SIGTERM until it runs again
                process.kill()
                process.join(2)
        for pipe in vec.parent_pipes:
            if pipe is not None:
                with contextlib.suppress(OSError):
                    pipe.close()
        vec.closed = True  # nothing left for close() or the garbage collector to wait for

    def close(self, **kwargs):
        if self.env.closed:
            return
        try:
            with _quiet_gymnasium():
                self.env.close(**kwargs)
        except Exception:  # a worker that died: terminate the rest
            self._terminate()
