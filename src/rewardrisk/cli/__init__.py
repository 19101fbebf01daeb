"""The `rewardrisk` command line.

Every user error (bad parameter, bad file) prints one line `error: ...` on
stderr and exits with status 2; nothing is written.
"""

from __future__ import annotations

import atexit
import os
import sys
import threading
import warnings
from typing import NoReturn

import click

from rewardrisk.cli import measure, training  # noqa: F401  (register their commands)
from rewardrisk.cli.app import EXIT_USAGE, cli
from rewardrisk.errors import CoherenceWarning, RewardRiskError

__all__ = ["cli", "main", "run"]


def main(argv=None) -> int:
    """Entry point: one clear line and exit 2 on bad input or a failed write, no traceback;
    SIGINT / SIGTERM stop at the next safe point with every file complete (exit 130 / 143)."""
    from rewardrisk import interrupts

    warnings.simplefilter("default", CoherenceWarning)
    warnings.showwarning = _show_warning
    _shown.clear()
    try:
        with interrupts.graceful_signals():
            cli.main(args=argv, prog_name="rewardrisk", standalone_mode=False)
    except RewardRiskError as err:
        click.echo(f"error: {err}", err=True)
        return EXIT_USAGE
    except click.exceptions.Exit as exit_:
        return exit_.exit_code
    except click.ClickException as err:
        click.echo(f"error: {err.format_message()}", err=True)
        return EXIT_USAGE
    except (interrupts.Interrupted, click.exceptions.Abort, KeyboardInterrupt) as stop:
        click.echo("interrupted; the same command resumes", err=True)
        return stop.exit_status if isinstance(stop, interrupts.Interrupted) else 130
    except OSError as err:  # a file we read or write, outside the paths that report their own
        where = f"{err.filename}: " if err.filename else ""
        click.echo(f"error: {where}{err.strerror or err}", err=True)
        return EXIT_USAGE
    return 0


def run() -> NoReturn:
    """The `rewardrisk` script and `python -m rewardrisk`: `main`, then the process ends at once.
    Once a command has written and flushed everything, the interpreter's own teardown (freeing
    JAX's and XLA's objects one by one) takes 0.5-0.7 s here, as long as a short command's
    training; it is skipped when no other thread is running. What registered itself to run at
    exit still runs first (Ray's shutdown, multiprocessing's and logging's cleanups)."""
    code = main()
    if threading.active_count() == 1:
        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a reader that has gone (`| head`), a closed stream
                pass
        os._exit(code)
    sys.exit(code)


_shown: set[str] = set()


def _show_warning(message, category, filename, lineno, file=None, line=None):
    text = str(message)
    if text not in _shown:  # the same warning once per command
        _shown.add(text)
        click.echo(f"warning: {text}", err=True)
