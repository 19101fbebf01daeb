"""Errors, warnings and parameter checks shared by the API and the CLI.

Checks run only on concrete values: inside `jit` or `vmap` a risk parameter is
a tracer and is passed through unchecked (validate at the boundary instead).
"""

from __future__ import annotations

import contextlib
import math
import numbers
import warnings

import jax
import numpy as np


class RewardRiskError(ValueError):
    """Invalid user input. The CLI prints its message on one line and exits 2."""


class EnvError(RewardRiskError):
    """A user's (gymnasium) env raised, or its worker process died: the env's own message, and,
    once the trainer knows it, the run and iteration (`iteration`: in the chunk that failed)."""

    def __init__(self, message: str, iteration: int | None = None):
        super().__init__(message)
        self.iteration = iteration


def missing_extra(what: str, extra: str, otherwise: str = "") -> RewardRiskError:
    """The error for a feature whose optional dependencies are not installed (one line, exit 2)."""
    return RewardRiskError(
        f"{what} needs: pip install 'rewardrisk[{extra}]'" + (f" ({otherwise})" if otherwise else "")
    )


class CoherenceWarning(UserWarning):
    """A risk parameter lies outside the range where its measure is coherent."""


def _concrete(x) -> np.ndarray | None:
    """`x` as a numpy array, or None when it is traced (no check possible)."""
    if isinstance(x, jax.core.Tracer):
        return None
    if not isinstance(x, (numbers.Number, np.ndarray, np.generic, jax.Array, list, tuple, str)):
        return None  # e.g. a placeholder leaf while JAX rebuilds a pytree
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise RewardRiskError(f"expected a number or array of numbers, got {x!r}") from None


def check_alpha(alpha, name: str = "alpha"):
    a = _concrete(alpha)
    if a is not None and not np.all((a > 0) & (a <= 1)):
        raise RewardRiskError(f"{name} must lie in (0, 1], got {_show(a)}")
    return alpha


def check_nonnegative(value, name: str):
    v = _concrete(value)
    if v is not None and not np.all(v >= 0):
        raise RewardRiskError(f"{name} must be >= 0, got {_show(v)}")
    return value


def check_positive(value, name: str):
    v = _concrete(value)
    if v is not None and not np.all(v > 0):
        raise RewardRiskError(f"{name} must be > 0, got {_show(v)}")
    return value


def check_gamma(gamma, name: str = "gamma"):
    g = _concrete(gamma)
    if g is not None and not np.all((g > 0) & (g < 1)):
        raise RewardRiskError(f"{name} must lie in (0, 1), got {_show(g)}")
    return gamma


def check_lam(lam, name: str = "lam"):
    """lam >= 0; warns above 1/2, where Mean-RMAD stops being coherent (docs/math.md §2)."""
    return _check_coherent_up_to(lam, name, 0.5, "1/2", "Mean-RMAD is no longer coherent (not monotone)")


def check_semi_beta(beta, name: str = "beta"):
    """beta >= 0; warns above 1, where Mean-sqrt-Semi-Volatility stops being coherent."""
    return _check_coherent_up_to(beta, name, 1, "1", "Mean-sqrt-Semi-Volatility is no longer coherent")


def _check_coherent_up_to(value, name: str, bound, shown_bound: str, consequence: str):
    """value >= 0; a CoherenceWarning (`consequence`) where it exceeds `bound`, written `shown_bound`."""
    check_nonnegative(value, name)
    v = _concrete(value)
    if v is not None and np.any(v > bound):
        # stacklevel: past this helper and the public check, to whoever passed the parameter
        warnings.warn(f"{name}={_show(v[v > bound])} > {shown_bound}: {consequence}", CoherenceWarning, stacklevel=4)
    return value


def check_finite(values, name: str):
    v = _concrete(values)
    if v is not None and not np.all(np.isfinite(v)):
        bad = int(np.size(v) - np.count_nonzero(np.isfinite(v)))
        raise RewardRiskError(f"{name} must be finite: found {bad} NaN or infinite value(s)")
    return values


def _show(v: np.ndarray) -> str:
    flat = np.ravel(v)
    if flat.size == 1:
        x = float(flat[0])
        return repr(x) if math.isfinite(x) else str(x)
    shown = ", ".join(_show(x) for x in flat[:8]) + (", ..." if flat.size > 8 else "")
    return f"[{shown}]"


@contextlib.contextmanager
def quiet_coherence():
    """Silence CoherenceWarning where the same levels were already warned about."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CoherenceWarning)
        yield
