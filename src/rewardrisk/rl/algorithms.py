"""Algorithms as objective x policy update (docs/math.md §4).

An `Algorithm` names an objective (built at each risk level, which may be a
traced array) and a policy update. The policy update sees only the objective's
advantage channels, direction and surrogate (`risk.objectives.Objective`), so
every objective trains with either policy update:

    ALGORITHMS["rmad-trpo"]                      # the paper's names ...
    ALGORITHMS["mean-sqrt-semi-volatility-ppo"]  # ... and every other objective x policy update
    custom_algorithm("ppo", lambda level: Custom(my_measure, (level,)))   # a user's own
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from rewardrisk.errors import RewardRiskError
from rewardrisk.risk import objectives as o
from rewardrisk.rl.ppo import PPO, PPOConfig
from rewardrisk.rl.trpo import TRPO, TRPOConfig

UPDATES = {"ppo": PPO, "trpo": TRPO}
SETTINGS = {"ppo": PPOConfig, "trpo": TRPOConfig}  # each policy update's settings type


@dataclasses.dataclass(frozen=True)
class Algorithm:
    name: str
    update: str  # key of UPDATES
    objective: Callable[..., o.Objective]  # an Objective class, or level -> Objective
    risk_param: str | None  # the objective's field that takes the risk level (None: risk-neutral)
    options: tuple[tuple[str, Any], ...] = ()  # static objective fields, e.g. two channels

    @property
    def settings_type(self) -> type[PPOConfig] | type[TRPOConfig]:
        """The dataclass of this algorithm's policy update settings (`PPOConfig` or `TRPOConfig`)."""
        return SETTINGS[self.update]

    @property
    def objective_name(self) -> str:
        return getattr(self.objective, "name", "custom")

    def make_objective(
        self, level=None, *, iteration=0, curriculum_tau=None, offset: bool = True, line_search: str = "first-order"
    ) -> o.Objective:
        """The objective at risk level `level` (traced or not) in iteration `iteration`.

        RCVaR: the curriculum (docs/math.md §3.3) when `curriculum_tau` is given,
        and the offset form unless `offset` is False. Two-channel Mean-RMAD: its
        line search (docs/math.md §4.1).
        """
        if not isinstance(self.objective, type):  # a user's level -> Objective
            return self.objective(level)
        kwargs = dict(self.options)
        if kwargs.get("two_channels"):
            kwargs["line_search"] = line_search
        if self.risk_param == "alpha":
            kwargs["offset"] = offset
            if curriculum_tau is not None:
                level = o.alpha_curriculum(iteration, level, curriculum_tau)
        if self.risk_param:
            kwargs[self.risk_param] = level
        return self.objective(**kwargs)

    @property
    def n_channels(self) -> int:
        return self.make_objective(TEMPLATE_LEVEL.get(self.risk_param or "", 0.5)).n_channels

    def check_levels(self, levels) -> np.ndarray:
        """The risk levels this algorithm is run at, checked; refuses what it does not take."""
        if self.risk_param is None:
            if levels is not None and len(levels) > 0:
                raise RewardRiskError(f"algorithm {self.name} is risk-neutral and takes no risk parameter")
            return np.zeros(1)
        if levels is None or len(levels) == 0:
            raise RewardRiskError(f"algorithm {self.name} needs --{self.risk_param} (one or more values)")
        levels = np.asarray(levels, float)
        if isinstance(self.objective, type):
            self.make_objective(levels)  # the objective's own checks: range errors, coherence warnings
        return levels

    def levels(self, lam=None, alpha=None, beta=None, *, spelling: str = "{}") -> tuple[float, ...] | None:
        """The risk levels a user gave this algorithm, checked: None for a risk-neutral one.

        Args:
          lam, alpha, beta: each None (not given), a number, or a sequence of numbers; only the
            algorithm's own risk parameter may be given, and it must be.
          spelling: how the caller's user writes a parameter, for the errors: "--{}" (the CLI),
            "{}=" (Python keywords), "algorithms.rmad-ppo.{}" (a TOML config).

        Returns:
          The levels as floats, in the order given (range errors and coherence warnings from the
          objective itself), or None when the algorithm takes no risk level.
        """
        given = {k: v for k, v in (("lam", lam), ("alpha", alpha), ("beta", beta)) if v is not None}
        given = {k: v for k, v in given.items() if not (isinstance(v, (list, tuple)) and len(v) == 0)}
        param = self.risk_param
        wrong = [spelling.format(k) for k in given if k != param]
        if wrong:
            takes = f"takes {spelling.format(param)}" if param else "is risk-neutral and takes no risk level"
            raise RewardRiskError(f"algorithm {self.name} {takes}, not {', '.join(wrong)}")
        if param is None:
            return None
        if param not in given:
            raise RewardRiskError(f"algorithm {self.name} needs its risk level: {spelling.format(param)} (one or more)")
        values = given[param]
        values = [values] if isinstance(values, (int, float)) else values
        if (
            isinstance(values, (str, bytes))
            or not hasattr(values, "__len__")
            or not all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in values)
        ):
            raise RewardRiskError(f"{spelling.format(param)} must be a number or a list of numbers, got {values!r}")
        return tuple(float(v) for v in self.check_levels(list(values)))


TEMPLATE_LEVEL = {"lam": 0.5, "alpha": 0.5, "beta": 0.5}

# The paper's names for objective x policy update; every other pair is named "<objective>-<policy update>".
PAPER_NAMES = {
    ("neutral", "ppo"): "ppo",
    ("neutral", "trpo"): "trpo",
    ("mean_rmad", "ppo"): "rmad-ppo",
    ("mean_rmad", "trpo"): "rmad-trpo",
    ("rcvar", "ppo"): "rcvar-ppo",
    ("rcvar", "trpo"): "rcvar-trpo",
    ("mean_volatility", "trpo"): "trvo",
    ("mean_volatility", "ppo"): "mvpi-ppo",
}
TWO_CHANNELS = {"rmad-trpo"}  # docs/math.md §4.1


def _table() -> dict[str, Algorithm]:
    table = {}
    for objective_name, cls in o.OBJECTIVES.items():
        for update in UPDATES:
            name = PAPER_NAMES.get((objective_name, update), f"{objective_name.replace('_', '-')}-{update}")
            options = (("two_channels", True),) if name in TWO_CHANNELS else ()
            table[name] = Algorithm(name, update, cls, cls.risk_param, options)
    paper_first = [n for n in PAPER_NAMES.values()] + [n for n in table if n not in PAPER_NAMES.values()]
    return {n: table[n] for n in paper_first}


ALGORITHMS = _table()


def get_algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise RewardRiskError(f"unknown algorithm {name!r}; valid: {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]


def custom_algorithm(update: str, objective: Callable[[Any], o.Objective], name: str = "custom") -> Algorithm:
    """An algorithm for a user's objective: `objective(level)` builds it at each risk level
    (levels are then any numbers; the objective checks its own)."""
    if update not in UPDATES:
        raise RewardRiskError(f"unknown policy update {update!r}; valid: {', '.join(UPDATES)}")
    return Algorithm(f"{name}-{update}", update, objective, "level")
