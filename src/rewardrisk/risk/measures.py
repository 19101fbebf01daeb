"""Risk measures of per-step rewards and of episode returns (docs/math.md §2).

Every reward-based measure takes a weighted sample (r, w): r and w of shape
[..., n] (the last axis is the sample), w >= 0 and not necessarily normalised.
Risk parameters (lam, alpha, beta, theta) broadcast against the leading
dimensions, so every function jit-compiles and vmaps over samples and over risk
parameters alike.

Each measure is written once, as a sum over an unnormalised measure w
("expectations as sums"); the public function normalises w first. That raw form
is kept as `measure.raw`: its gradient with respect to w is the transformed
per-step reward of docs/math.md §3 (see `rewardrisk.risk.objectives`).

Return-based measures take episode returns G [..., N] with uniform weight over
episodes (population moments, not ddof=1: the docs/math.md §2.1 inequalities are exact
for those). Each `return_*` function is a reward-based measure of the sample (G, 1):
`returns` are the returns G [..., N], one per episode on the last axis; the value is the
measure over the episodes, [...]; a risk parameter broadcasts against the leading dimensions.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rewardrisk.errors import check_alpha, check_lam, check_nonnegative, check_positive, check_semi_beta
from rewardrisk.risk.occupancy import (  # re-exported: docs/math.md §1 lives beside the measures
    episode_sample,
    long_format_sample,
    normalise,
    occupancy_weights,
)

__all__ = [
    "occupancy_weights",
    "episode_sample",
    "long_format_sample",
    "normalise",
    "expected_reward",
    "rmad",
    "mean_rmad",
    "mean_sign_deviation",
    "volatility",
    "mean_volatility",
    "rvar",
    "rcvar",
    "semi_rmad",
    "semi_volatility",
    "mean_sqrt_volatility",
    "mean_sqrt_semi_volatility",
    "entropic",
    "discounted_returns",
    "return_mean",
    "return_mad",
    "return_mean_mad",
    "return_variance",
    "return_mean_variance",
    "return_var",
    "return_cvar",
    "return_semi_variance",
    "return_std",
]


def negative_part(x):
    """(x)_- = max(-x, 0), the negative part (>= 0)."""
    return jnp.maximum(-x, 0.0)


_neg = negative_part


def _as_float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def as_sample(r, w):
    """(r, w) as float arrays of one shape: w broadcast against r."""
    r = _as_float(r)
    return r, jnp.broadcast_to(jnp.asarray(w, r.dtype), r.shape)


def weighted_measure(raw):
    """Public measure from its raw sum form: normalise w along the last axis.

    The raw form stays reachable as `.raw` for autodiff with respect to w.
    """

    @functools.wraps(raw)
    def measure(r, w, *params):
        r, w = as_sample(r, w)
        return raw(r, normalise(w), *params)

    measure.raw = raw  # type: ignore[attr-defined]  # the unnormalised measure, for callers with weights summing to 1
    return measure


_PARAMS = {
    "alpha": "alpha: the risk level in (0, 1]",
    "lam": "lam: the RMAD weight, >= 0",
    "beta": "beta: the volatility weight, >= 0",
    "theta": "theta: the risk aversion, > 0",
}


def _doc(fn, text, param: str | None = None):
    """A reward measure's docstring: `text`, then the Args/Returns every one of them shares."""
    extra = f"\n  {_PARAMS[param]}; broadcasts against the leading dimensions." if param else ""
    fn.__doc__ = (
        f"{text}\n\nArgs:\n  r: per-step rewards [..., n]; the last axis is the sample.\n"
        f"  w: their occupancy weights [..., n] (or broadcastable), >= 0; normalised here.{extra}\n\n"
        "Returns:\n  The measure of each sample, [...] (jit-compiles and vmaps over samples and levels)."
    )
    return fn


# --- raw sum forms: expectations are sum_i w_i f(r_i) over the given w -----------------


def _sum(w, x):
    return jnp.sum(w * x, axis=-1)


def _expected_reward(r, w):
    return _sum(w, r)


def _rmad(r, w):
    return _sum(w, jnp.abs(r - _expected_reward(r, w)[..., None]))


def _mean_sign_deviation(r, w):
    return _sum(w, jnp.sign(r - _expected_reward(r, w)[..., None]))


def _volatility(r, w):
    return _sum(w, (r - _expected_reward(r, w)[..., None]) ** 2)


def _semi_rmad(r, w):
    return _sum(w, _neg(r - _expected_reward(r, w)[..., None]))


def _semi_volatility(r, w):
    return _sum(w, _neg(r - _expected_reward(r, w)[..., None]) ** 2)


def _order_key(r):
    """Unsigned integers in the order of the floats r (-0 just below +0, NaN last, as in jnp.sort).

    XLA:CPU sorts an unsigned integer array several times faster than floats or an argsort,
    whose comparators it calls per comparison.
    """
    unsigned = jnp.dtype(f"uint{8 * r.dtype.itemsize}").type
    sign = unsigned(1) << unsigned(8 * r.dtype.itemsize - 1)
    bits = jax.lax.bitcast_convert_type(r, unsigned)
    key = jnp.where(bits & sign, ~bits, bits | sign)  # negatives reversed below the positives
    return jnp.where(jnp.isnan(r), ~unsigned(0), key)


def _from_order_key(key, dtype):
    sign = key.dtype.type(1) << key.dtype.type(8 * key.dtype.itemsize - 1)
    return jax.lax.bitcast_convert_type(jnp.where(key & sign, key & ~sign, ~key), dtype)


def _rvar(r, w, alpha):
    """Lower alpha-quantile: smallest r_i with sum_{r_j <= r_i} w_j >= alpha.

    The sorted values come from one sort of integer keys; a bisection over them finds the
    first whose weight below reaches alpha (log2 n masked sums, each O(n)), the weights
    staying in their own order. Piecewise constant in w (zero gradient), so the statistic
    is held fixed under autodiff as the envelope theorem requires (docs/math.md §3); its
    gradient in r is 1 at the sample it returns.
    """
    # A few ulps of slack so that alpha = 0.3 on ten weights of 0.1 picks the
    # third value despite rounding in the sums of weights.
    target = jnp.asarray(alpha, r.dtype) - 16 * jnp.finfo(r.dtype).eps
    n = r.shape[-1]
    batch = jnp.broadcast_shapes(r.shape[:-1], target.shape)  # alpha broadcasts against the samples
    r, w = jnp.broadcast_to(r, batch + (n,)), jax.lax.stop_gradient(jnp.broadcast_to(w, batch + (n,)))
    r_sorted = _from_order_key(jnp.sort(_order_key(r), axis=-1), r.dtype)
    total = jnp.sum(w, axis=-1)
    lo, hi = jnp.zeros(batch, jnp.int32), jnp.full(batch, n - 1, jnp.int32)  # the answer's index in r_sorted
    for _ in range((n - 1).bit_length()):  # ceil(log2 n) halvings leave lo == hi
        mid = (lo + hi) // 2
        value = jnp.take_along_axis(r_sorted, mid[..., None], axis=-1)
        reached = jnp.sum(jnp.where(r <= value, w, 0), axis=-1) / total >= target
        lo, hi = jnp.where(reached, lo, mid + 1), jnp.where(reached, mid, hi)
    value = jnp.take_along_axis(r_sorted, lo[..., None], axis=-1)
    first = jnp.argmax(r == value, axis=-1)  # that value's sample in r, so that the gradient reaches it
    sample = jnp.take_along_axis(r, first[..., None], axis=-1)[..., 0]
    return jnp.where(jnp.isnan(value[..., 0]), value[..., 0], sample)  # a NaN sorts last and is its own sample


def _rcvar(r, w, alpha):
    """rho * sum w - (1/alpha) sum w (r - rho)_-, rho = RVaR_alpha (docs/math.md §2)."""
    rho = jax.lax.stop_gradient(_rvar(r, w, alpha))
    alpha = jnp.asarray(alpha, r.dtype)
    return rho * jnp.sum(w, axis=-1) - _sum(w, _neg(r - rho[..., None])) / alpha


def _mean_rmad(r, w, lam):
    return _expected_reward(r, w) - lam * _rmad(r, w)


def _mean_volatility(r, w, beta):
    return _expected_reward(r, w) - beta * _volatility(r, w)


def _mean_sqrt_volatility(r, w, beta):
    return _expected_reward(r, w) - beta * jnp.sqrt(_volatility(r, w))


def _mean_sqrt_semi_volatility(r, w, beta):
    return _expected_reward(r, w) - beta * jnp.sqrt(_semi_volatility(r, w))


def _entropic(r, w, theta):
    theta = jnp.asarray(theta, r.dtype)
    x = -theta[..., None] * r
    # Stable log sum w e^x by hand: logsumexp(b=w) masks zero weights, and with
    # them the gradient along a zero-weight atom that objectives.Custom needs.
    top = jax.lax.stop_gradient(jnp.max(x, axis=-1, keepdims=True))
    lse = jnp.log(jnp.sum(w * jnp.exp(x - top), axis=-1)) + top[..., 0]
    return -lse / theta


# --- public reward-based measures (docs/math.md §2 table) ---------------------------------------

expected_reward = _doc(weighted_measure(_expected_reward), "Normalised expected reward J = sum w r.")
rmad = _doc(weighted_measure(_rmad), "Reward mean absolute deviation omega = sum w |r - J|.")
mean_sign_deviation = _doc(weighted_measure(_mean_sign_deviation), "Mean sign deviation psi = sum w sign(r - J).")
volatility = _doc(weighted_measure(_volatility), "Reward volatility nu^2 = sum w (r - J)^2.")
semi_rmad = _doc(weighted_measure(_semi_rmad), "Semi-RMAD omega_- = sum w (r - J)_- (identically omega / 2).")
semi_volatility = _doc(weighted_measure(_semi_volatility), "Semi-volatility nu_-^2 = sum w ((r - J)_-)^2.")


def _checked(public, check):
    """Wrap a parametrised measure with a check of its (concrete) parameter."""

    @functools.wraps(public)
    def measure(r, w, param):
        check(param)
        return public(r, w, param)

    measure.raw = public.raw  # type: ignore[attr-defined]  # set by the decorator above
    return measure


rvar = _checked(weighted_measure(_rvar), check_alpha)
_doc(rvar, "RVaR_alpha rho: lower alpha-quantile of the weighted rewards, alpha in (0, 1].", "alpha")
rcvar = _checked(weighted_measure(_rcvar), check_alpha)
_doc(rcvar, "RCVaR_alpha = rho - (1/alpha) sum w (r - rho)_-, rho = RVaR_alpha; alpha in (0, 1].", "alpha")
mean_rmad = _checked(weighted_measure(_mean_rmad), check_lam)
_doc(mean_rmad, "Mean-RMAD(lam) = J - lam * omega; coherent iff 0 <= lam <= 1/2 (warns above).", "lam")
mean_volatility = _checked(weighted_measure(_mean_volatility), lambda b: check_nonnegative(b, "beta"))
_doc(mean_volatility, "Mean-Volatility(beta) = J - beta nu^2 (not coherent).", "beta")
mean_sqrt_volatility = _checked(weighted_measure(_mean_sqrt_volatility), lambda b: check_nonnegative(b, "beta"))
_doc(mean_sqrt_volatility, "Mean-sqrt-Volatility(beta) = J - beta nu.", "beta")
mean_sqrt_semi_volatility = _checked(weighted_measure(_mean_sqrt_semi_volatility), check_semi_beta)
_doc(mean_sqrt_semi_volatility, "Mean-sqrt-Semi-Volatility(beta) = J - beta nu_-; coherent for beta in [0, 1].", "beta")
entropic = _checked(weighted_measure(_entropic), lambda t: check_positive(t, "theta"))
_doc(entropic, "Entropic risk -(1/theta) log sum w exp(-theta r), theta > 0.", "theta")


# --- return-based measures (docs/math.md §2, last paragraph) ------------------------------------


def discounted_returns(rewards, gamma):
    """G = sum_k gamma^k r_k over the last (time) axis: [..., T] -> [...]."""
    rewards = _as_float(rewards)
    gamma = jnp.asarray(gamma, rewards.dtype)
    k = jnp.arange(rewards.shape[-1])
    return jnp.sum(rewards * gamma[..., None] ** k, axis=-1)


def _uniform(returns):
    returns = _as_float(returns)
    return returns, jnp.ones_like(returns)


def return_mean(returns):
    """Expected return J_G = mean G: returns G [..., N] -> [...]."""
    return expected_reward(*_uniform(returns))


def return_mad(returns):
    """Mean absolute deviation of returns, MAD(G) = mean |G - J_G|: [..., N] -> [...]."""
    return rmad(*_uniform(returns))


def return_mean_mad(returns, lam):
    """Mean-MAD of returns, J_G - lam MAD(G), with lam >= 0 the MAD weight: [..., N] -> [...]."""
    return mean_rmad(*_uniform(returns), lam)


def return_variance(returns):
    """Population variance of returns, Var(G) = mean (G - J_G)^2: [..., N] -> [...]."""
    return volatility(*_uniform(returns))


def return_mean_variance(returns, beta):
    """Mean-variance of returns, J_G - beta Var(G), with beta >= 0 the variance weight: [..., N] -> [...]."""
    return mean_volatility(*_uniform(returns), beta)


def return_var(returns, alpha):
    """Value at risk of returns, the lower alpha-quantile of G, alpha in (0, 1]: [..., N] -> [...]."""
    return rvar(*_uniform(returns), alpha)


def return_cvar(returns, alpha):
    """Conditional value at risk of returns, CVaR_alpha(G), alpha in (0, 1]: [..., N] -> [...]."""
    return rcvar(*_uniform(returns), alpha)


def return_semi_variance(returns):
    """Semi-variance of returns, mean ((G - J_G)_-)^2: [..., N] -> [...]."""
    return semi_volatility(*_uniform(returns))


def return_std(returns):
    """Standard deviation of returns (population), sqrt Var(G): [..., N] -> [...]."""
    return jnp.sqrt(return_variance(returns))
