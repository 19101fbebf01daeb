"""Risk objectives and their transformed per-step reward R~ (docs/math.md §3).

An objective is a small frozen dataclass whose risk parameters are pytree
leaves, so `jax.vmap` over an objective built from an array of risk levels
trains (or evaluates) every level at once:

    obj = MeanRMAD(lam=jnp.array([0.0, 0.2, 0.5]))
    values = jax.vmap(lambda o: o.value(r, w))(obj)

Each objective gives
  - `stats(r, w)`: the batch statistics R~ depends on (J, psi, rho, ...);
  - `value(r, w)`: the measure itself;
  - `transform(r, stats)`: R~ in closed form (table of docs/math.md §3);
  - `transform_autodiff(r, w, at=None)`: R~ as d eta / d w_i at sum w = 1 of
    the measure's raw sum form (`measures.X.raw`), by autodiff. `at` evaluates
    R~ at other reward values, as the derivative along a zero-weight atom;
  - what a policy update needs, as advantage channels: `n_channels`,
    `channel_rewards(r, stats)` (one per channel), `direction_advantage`
    (the advantage whose surrogate gradient is the search direction) and
    `surrogate(ratio, advantages, stats)` (TRPO's line-search objective). One channel,
    R~, unless an objective says otherwise (Mean-RMAD with `two_channels`,
    docs/math.md §4.1).

Block-coordinate ascent (docs/math.md §3.2): recompute `stats` from every new
batch, then improve the policy on R~ with the statistics held fixed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from rewardrisk.errors import RewardRiskError, check_alpha, check_lam, check_nonnegative, check_semi_beta
from rewardrisk.risk import measures as m
from rewardrisk.risk.measures import as_sample, negative_part
from rewardrisk.risk.occupancy import normalise

LINE_SEARCHES = ("bound", "first-order")  # RMAD-TRPO's line-search objectives (docs/math.md §4.1)


def _last(x):
    """A statistic of shape [...] lined up against samples [..., n]."""
    return jnp.expand_dims(x, -1)


def _safe_inverse(x):
    """1/x, and 0 where x == 0 (there the term it scales is 0 as well)."""
    return jnp.where(x > 0, 1.0 / jnp.where(x > 0, x, 1.0), 0.0)


def _objective(cls):
    """Register a dataclass as a pytree: fields are leaves unless metadata static."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    data: list[str] = []
    meta: list[str] = []
    for f in dataclasses.fields(cls):
        (meta if f.metadata.get("static") else data).append(f.name)
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def _static(default=dataclasses.MISSING):
    return dataclasses.field(default=default, metadata={"static": True})


class Objective:
    """Shared behaviour; subclasses define `name`, `risk_param`, `stats`, `transform`, `_raw`."""

    name: ClassVar[str]
    risk_param: ClassVar[str | None] = None  # the field that carries the risk level, if any

    def _raw(self, r, w):
        """The measure as a sum over an unnormalised w (docs/math.md §3)."""
        raise NotImplementedError

    def value(self, r, w):
        r, w = as_sample(r, w)
        return self._raw(r, normalise(w))

    def transform_autodiff(self, r, w, at=None):
        """R~ = d eta / d w at the normalised sample, by autodiff (docs/math.md §3).

        Leading batch dimensions are independent samples; their raw values are
        summed before differentiating, which leaves each sample's gradient alone.
        """
        r, w = as_sample(r, w)
        w = normalise(w)
        if at is not None:
            at = jnp.asarray(at, r.dtype)
            n = r.shape[-1]
            r = jnp.concatenate([r, at], axis=-1)
            w = jnp.concatenate([w, jnp.zeros_like(at)], axis=-1)
        grad = jax.grad(lambda w_: jnp.sum(self._raw(r, w_)))(w)
        return grad if at is None else grad[..., n:]

    @property
    def params(self) -> dict[str, Any]:
        fields = dataclasses.fields(self)  # type: ignore[arg-type]  # every Objective is made a dataclass
        return {f.name: getattr(self, f.name) for f in fields if not f.metadata.get("static")}

    # --- advantage channels (docs/math.md §4) ---------------------------------------------
    n_channels: ClassVar[int] = 1

    def stats(self, r, w):
        """The batch statistics R~ depends on (J, and the objective's own)."""
        raise NotImplementedError

    def from_measures(self, measures):
        """The objective from a policy's measures, where they determine it: `measures` holds arrays
        "J", "rmad", "volatility" and "rcvar" ({alpha: values}); None when they do not."""
        return None

    def transform(self, r, stats):
        """R~ of every reward, given the batch's statistics (each objective's closed form)."""
        raise NotImplementedError

    def channel_rewards(self, r, stats):
        """The per-step rewards of each advantage channel: [..., n_channels]."""
        return self.transform(r, stats)[..., None]

    def direction_advantage(self, advantages, stats):
        """The advantage [...] whose surrogate gradient is the policy's search direction."""
        return advantages[..., 0]

    def surrogate(self, ratio, advantages, stats=None):
        """The line-search objective L(theta): mean(ratio A~); `stats` are the batch's statistics."""
        return jnp.mean(ratio * advantages[..., 0])


@_objective
class Neutral(Objective):
    """Risk-neutral: eta = J, R~(r) = r."""

    name: ClassVar[str] = "neutral"

    def _raw(self, r, w):
        return m.expected_reward.raw(r, w)

    def from_measures(self, measures):
        return np.asarray(measures["J"], float)

    def stats(self, r, w):
        return {"J": m.expected_reward(r, w)}

    def transform(self, r, stats):
        return jnp.asarray(r)


@_objective
class MeanRMAD(Objective):
    """Mean-RMAD(lam) = J - lam omega; R~ = r - lam |r - J| + lam psi r."""

    lam: Any
    two_channels: bool = _static(False)
    line_search: str = _static("first-order")  # two channels: "first-order" (Mean-RMAD's) or "bound" (§4.1)
    name: ClassVar[str] = "mean_rmad"
    risk_param: ClassVar[str] = "lam"

    def __post_init__(self):
        check_lam(self.lam)
        if self.line_search not in LINE_SEARCHES:
            raise RewardRiskError(f"line_search must be one of {', '.join(LINE_SEARCHES)}, got {self.line_search!r}")

    @property
    def n_channels(self) -> int:  # type: ignore[override]  # an instance's choice over the class's one channel
        return 2 if self.two_channels else 1

    def channel_rewards(self, r, stats):
        """Two channels: r and r - lam |r - J| (RMAD-TRPO, docs/math.md §4.1); else R~."""
        if not self.two_channels:
            return super().channel_rewards(r, stats)
        r, lam = jnp.asarray(r), _last(jnp.asarray(self.lam))
        return jnp.stack([r, r - lam * jnp.abs(r - _last(stats["J"]))], axis=-1)

    def direction_advantage(self, advantages, stats):
        """A^{lam,psi} = A^lam + lam psi A: the advantage of R~, from the two channels."""
        if not self.two_channels:
            return super().direction_advantage(advantages, stats)
        return advantages[..., 1] + self.lam * stats["psi"] * advantages[..., 0]

    def surrogate(self, ratio, advantages, stats=None):
        """With two channels (docs/math.md §4.1), Delta J estimated by mean((ratio - 1) A), 0 at the old
        policy whatever the batch mean of A: "bound", the paper's L = mean(ratio A^lam) - lam |Delta J|;
        "first-order", mean(ratio A^lam) + lam psi Delta J."""
        if not self.two_channels:
            return super().surrogate(ratio, advantages, stats)
        delta_j = jnp.mean((ratio - 1.0) * advantages[..., 0])
        if self.line_search == "first-order":
            return jnp.mean(ratio * advantages[..., 1]) + self.lam * stats["psi"] * delta_j
        return jnp.mean(ratio * advantages[..., 1]) - self.lam * jnp.abs(delta_j)

    def _raw(self, r, w):
        return m.mean_rmad.raw(r, w, self.lam)

    def from_measures(self, measures):
        return np.asarray(measures["J"], float) - self.lam * np.asarray(measures["rmad"], float)

    def stats(self, r, w):
        return {"J": m.expected_reward(r, w), "psi": m.mean_sign_deviation(r, w), "omega": m.rmad(r, w)}

    def transform(self, r, stats):
        lam = _last(jnp.asarray(self.lam))
        return r - lam * jnp.abs(r - _last(stats["J"])) + lam * _last(stats["psi"]) * r


@_objective
class RCVaR(Objective):
    """RCVaR_alpha; R~ = rho - (1/alpha)(r - rho)_-, or without rho when offset=False.

    Both forms have the same policy gradient (they differ by the constant rho);
    the autodiff path always gives the offset form.
    """

    alpha: Any
    offset: bool = _static(True)
    name: ClassVar[str] = "rcvar"
    risk_param: ClassVar[str] = "alpha"

    def __post_init__(self):
        check_alpha(self.alpha)

    def _raw(self, r, w):
        return m.rcvar.raw(r, w, self.alpha)

    def from_measures(self, measures):
        at = [a for a in measures.get("rcvar", {}) if np.isclose(a, self.alpha)]
        return np.asarray(measures["rcvar"][at[0]], float) if at else None

    def stats(self, r, w):
        return {"rho": m.rvar(r, w, self.alpha)}

    def transform(self, r, stats):
        rho = _last(stats["rho"])
        shortfall = negative_part(r - rho) / _last(jnp.asarray(self.alpha))
        return rho - shortfall if self.offset else -shortfall


@_objective
class MeanVolatility(Objective):
    """Mean-Volatility(beta) = J - beta nu^2 (not coherent); R~ = r - beta (r - J)^2."""

    beta: Any
    name: ClassVar[str] = "mean_volatility"
    risk_param: ClassVar[str] = "beta"

    def __post_init__(self):
        check_nonnegative(self.beta, "beta")

    def _raw(self, r, w):
        return m.mean_volatility.raw(r, w, self.beta)

    def from_measures(self, measures):
        return np.asarray(measures["J"], float) - self.beta * np.asarray(measures["volatility"], float)

    def stats(self, r, w):
        return {"J": m.expected_reward(r, w), "nu2": m.volatility(r, w)}

    def transform(self, r, stats):
        return r - _last(jnp.asarray(self.beta)) * (r - _last(stats["J"])) ** 2


@_objective
class MeanSqrtVolatility(Objective):
    """J - beta nu; R~ = r - beta / (2 nu) (r - J)^2."""

    beta: Any
    name: ClassVar[str] = "mean_sqrt_volatility"
    risk_param: ClassVar[str] = "beta"

    def __post_init__(self):
        check_nonnegative(self.beta, "beta")

    def _raw(self, r, w):
        return m.mean_sqrt_volatility.raw(r, w, self.beta)

    def from_measures(self, measures):
        return np.asarray(measures["J"], float) - self.beta * np.sqrt(np.asarray(measures["volatility"], float))

    def stats(self, r, w):
        return {"J": m.expected_reward(r, w), "nu": jnp.sqrt(m.volatility(r, w))}

    def transform(self, r, stats):
        scale = _last(jnp.asarray(self.beta) * 0.5 * _safe_inverse(stats["nu"]))
        return r - scale * (r - _last(stats["J"])) ** 2


@_objective
class MeanSqrtSemiVolatility(Objective):
    """J - beta nu_-, coherent for beta in [0, 1];
    R~ = r - beta / (2 nu_-) [((r - J)_-)^2 + 2 omega_- r]."""

    beta: Any
    name: ClassVar[str] = "mean_sqrt_semi_volatility"
    risk_param: ClassVar[str] = "beta"

    def __post_init__(self):
        check_semi_beta(self.beta)

    def _raw(self, r, w):
        return m.mean_sqrt_semi_volatility.raw(r, w, self.beta)

    def stats(self, r, w):
        return {
            "J": m.expected_reward(r, w),
            "nu_minus": jnp.sqrt(m.semi_volatility(r, w)),
            "omega_minus": m.semi_rmad(r, w),
        }

    def transform(self, r, stats):
        scale = _last(jnp.asarray(self.beta) * 0.5 * _safe_inverse(stats["nu_minus"]))
        below = negative_part(r - _last(stats["J"])) ** 2
        return r - scale * (below + 2.0 * _last(stats["omega_minus"]) * r)


@_objective
class Custom(Objective):
    """Any user measure `measure_fn(r, w, *args)`, a JAX function of a weighted sample.

    R~ comes from autodiff. Write the measure with expectations as sums over w
    (or pass one of `rewardrisk.risk.measures`, whose raw sum form is used) to get
    the constants of docs/math.md §3 exactly; a measure that normalises w itself gives R~
    up to an additive constant, which leaves the policy gradient unchanged.
    Leading batch dimensions must be independent samples.
    """

    measure_fn: Callable = _static()
    args: tuple = ()
    name: ClassVar[str] = "custom"

    def _raw(self, r, w):
        fn = getattr(self.measure_fn, "raw", self.measure_fn)
        return fn(r, w, *self.args)

    def value(self, r, w):
        r, w = as_sample(r, w)
        return self.measure_fn(r, normalise(w), *self.args)  # weights normalised, as for every objective

    def stats(self, r, w):
        # A general measure depends on the whole sample: keep it.
        r, w = as_sample(r, w)
        return {"r": r, "w": normalise(w)}

    def transform(self, r, stats):
        """R~ at rewards `r` of any shape beyond the sample's batch dimensions (e.g. a rollout's [T, E])."""
        r = jnp.asarray(r)
        batch = stats["r"].shape[:-1]
        flat = r.reshape(batch + (-1,))
        return self.transform_autodiff(stats["r"], stats["w"], at=flat).reshape(r.shape)


OBJECTIVES = {
    cls.name: cls for cls in (Neutral, MeanRMAD, RCVaR, MeanVolatility, MeanSqrtVolatility, MeanSqrtSemiVolatility)
}


def alpha_curriculum(iteration, alpha_bar, tau):
    """alpha_k = 0.5^{k / tau} (1 - alpha_bar) + alpha_bar (docs/math.md §3.3): from 1 down to alpha_bar.

    tau = 0 (a target of alpha_bar = 1 under a scaled schedule) means no curriculum.
    """
    check_alpha(alpha_bar, "alpha_bar")
    iteration = jnp.asarray(iteration, jnp.result_type(float))
    tau = jnp.asarray(tau, iteration.dtype)
    decay = jnp.where(tau > 0, 0.5 ** (iteration / jnp.where(tau > 0, tau, 1.0)), 0.0)
    return decay * (1.0 - alpha_bar) + alpha_bar


def batch_measures(objective: Objective, r, w, *, target: Objective | None = None, metric_alpha=0.1) -> dict:
    """What a training batch reports of its weighted sample (r, w): J, RMAD, volatility, RCVaR at
    the objective's alpha (else `metric_alpha`) and that alpha, the objective, and the objective at
    the run's target level, `target` where a curriculum moves the level (docs/math.md §3.3; else
    the objective itself). The trainer's metrics and the SB3 adapter's log."""
    alpha = getattr(objective, "alpha", metric_alpha)
    value = objective.value(r, w)
    return {
        "J": m.expected_reward(r, w),
        "rmad": m.rmad(r, w),
        "volatility": m.volatility(r, w),
        "rcvar": m.rcvar(r, w, alpha),
        "alpha": jnp.asarray(alpha, jnp.float32),
        "objective": value,
        "target_objective": value if target is None else target.value(r, w),
    }
