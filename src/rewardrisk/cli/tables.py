"""What the commands print on the terminal: rich tables of measures, runs and sweeps."""

from __future__ import annotations

import sys


def experiment_title(name: str) -> str:
    from pathlib import Path

    return Path(name).stem if name.endswith(".toml") else name


def print_summary(index, title: str) -> None:
    from rich.table import Table

    from rewardrisk.evaluation.columns import known
    from rewardrisk.experiments.store import TOLERANCE, summary

    table = Table(title=title, title_justify="left")
    frame = summary(index)
    # the env's own columns that the terminal shows (trading's share of flat positions, a robot's falls)
    extra = [(c.label, c.summarised_as) for c in known(index.columns) if c.label and c.summarised_as in frame]
    for column in ("algo", "param", "level", "seeds", "trained", "std", "optimum", "gap") + tuple(
        label for label, _ in extra
    ):
        table.add_column(column, justify="left" if column in ("algo", "param") else "right")
    table.add_column(f"within {TOLERANCE:g}", justify="left")
    for _, row in frame.iterrows():
        table.add_row(
            row.algo,
            row.risk_param if isinstance(row.risk_param, str) else "-",
            f"{row.level:g}",
            str(row.seeds),
            number(row.trained),
            number(row.trained_std),
            number(row.optimum),
            number(row.gap),
            *(number(row[column]) for _, column in extra),
            row.reaches or "-",
        )
    terminal().print(table)
    if frame.reaches.notna().any():
        terminal().print(
            f"within {TOLERANCE:g}: yes, the trained deterministic policy's gap to the optimum is at most "
            f"{TOLERANCE:g}; yes (mu*), the training policy's gap to mu*'s objective is (mu*: the best mean "
            "action of a policy with its fixed noise, the optimum it trains for; docs/acceptance.md)"
        )


def terminal():
    """Rich output on stdout; not cut to 80 columns when stdout is a file or a pipe."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=250)


def number(v) -> str:
    """4 decimals, or 3 significant digits for values too small for them (prices' differences)."""
    if isinstance(v, str):
        return v
    if v is None or v != v:
        return "-"
    return f"{v:.4f}" if v == 0 or abs(v) >= 0.01 else f"{v:.3g}"


def print_rows(rows: list[dict], risk_param, title: str, hidden=()) -> None:
    """One row per dict, one column per number or string (`hidden`: columns left to the files)."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    columns = [k for k in rows[0] if not isinstance(rows[0][k], (dict, list)) and k not in hidden]
    for c in columns:
        table.add_column(risk_param if c == "level" and risk_param else c, justify="right")
    for row in rows:
        table.add_row(*[f"{row[c]:.4g}" if isinstance(row[c], float) else str(row[c]) for c in columns])
    terminal().print(table)


def print_table(out: dict, info: dict) -> None:
    from rich.table import Table

    from rewardrisk.risk.summary import RETURN_MEASURES, REWARD_MEASURES

    console = terminal()
    console.print(
        f"[bold]{info['file']}[/]: {info['episodes']} episodes, {info['steps']} steps, "
        f"gamma={info['gamma']:g}, horizon={info['horizon']}, lam={info['lam']:g}, "
        f"beta={info['beta']:g}, theta={info['theta']:g}"
    )
    for title, names in (
        ("reward-based, occupancy-weighted", REWARD_MEASURES),
        ("return-based, per episode", RETURN_MEASURES),
    ):
        table = Table(title=title, title_justify="left")
        table.add_column("measure")
        table.add_column("value", justify="right")
        for name in names:
            value = out[name]
            if isinstance(value, dict):
                for alpha, v in value.items():
                    table.add_row(f"{name}  alpha={alpha}", f"{v:.6g}")
            else:
                table.add_row(name, f"{value:.6g}")
        console.print(table)
