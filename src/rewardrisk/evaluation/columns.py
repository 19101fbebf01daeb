"""The columns an env's evaluations add to a sweep's index (`Env.evaluation_columns`), and how
the summary over seeds, the report and the terminal table show each one.

The store, the report and the CLI iterate over this table; none of them names an env's column.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Column:
    name: str
    summary: str | None = "mean"  # how the summary aggregates the seeds: "mean", "first", "counts", or None
    summary_name: str | None = None  # the summary's column, when not `name` ("behaviours")
    label: str | None = None  # its header in the terminal's sweep table (None: not shown there)
    report: bool = True  # in the report's table of trained objectives
    runs: bool = False  # in the report's table of every run

    @property
    def summarised_as(self) -> str:
        return self.summary_name or self.name


# in the order the tables show them
COLUMNS = {
    c.name: c
    for c in (
        Column("mean_action", "mean", label="action", runs=True),  # the bandit's action, a Point Reacher's speed
        Column("optimal_action", "first", label="optimal"),  # the best fixed action, speed or policy
        # a fixed-noise Gaussian policy's own optimum (the bandit's closed form): its best mean action mu*,
        # the objective there, and the trained policy's gap to it
        Column("stochastic_optimal_action", "first", label="mu*"),
        Column("stochastic_optimum", "first", label="at mu*"),
        Column("stochastic_gap", "mean", label="gap mu*", runs=True),
        Column("flat_share", "mean", label="flat"),  # trading: the share of flat decisions
        Column("long_share", None, report=False),
        Column("short_share", None, report=False),
        Column("trades_per_day", "mean"),
        Column("termination_rate", "mean", label="falls"),  # the robots' falls
        Column("episode_length", None, report=False),
        Column("forward_velocity", "mean", label="velocity"),
        Column("behaviour", "counts", summary_name="behaviours", runs=True),  # a grid's learned policy
        Column("bad_rate", "mean", runs=True),
        Column("goal_rate", None, report=False, runs=True),
    )
}


def known(names) -> list[Column]:
    """The table's entries for `names`, in the table's order (names it lacks are left out)."""
    return [c for c in COLUMNS.values() if c.name in names]
