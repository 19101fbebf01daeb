"""A self-contained static HTML report of a sweep: no external resources (the
figures are inlined as base64 PNG), so the file can be mailed or archived.

Per algorithm and risk level it shows the trained objective (mean and std over
seeds) next to the optimum and the gap, then the figures, then every run.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path

from rewardrisk.evaluation.columns import known
from rewardrisk.experiments.figures import CAPTIONS
from rewardrisk.experiments.figures.render import plot
from rewardrisk.experiments.store import INDEX_COLUMNS, ResultsStore, summary
from rewardrisk.io import atomic_write_text

RUN_KEY_COLUMNS = ("algo", "risk_param", "level", "seed", "return_mean")  # not in the table of every run

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f0f0f0; } td.text { text-align: left; }
.good { background: #e3f4e3; } .miss { background: #fbe9e7; }
img { max-width: 100%; border: 1px solid #eee; margin: 0.5em 0; }
.meta { color: #666; font-size: 0.9em; }
"""


def _fmt(value, digits=4) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "&ndash;"
    if isinstance(value, float):
        text = f"{value:.{digits}f}"
        return text[1:] if text.startswith("-") and float(text) == 0 else text  # no "-0.0000"
    return html.escape(str(value))


def _table(frame, columns, classes=None) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    rows = []
    for i, (_, row) in enumerate(frame.iterrows()):
        cls = f' class="{classes[i]}"' if classes and classes[i] else ""
        cells = "".join(f"<td{' class=text' if isinstance(row[c], str) else ''}>{_fmt(row[c])}</td>" for c in columns)
        rows.append(f"<tr{cls}>{cells}</tr>")
    return f"<table><tr>{head}</tr>{''.join(rows)}</table>"


def _animations(data_file: Path) -> str:
    """The gait figure's episodes as GIFs (base64, from its data), side by side."""
    rows = json.loads(data_file.read_text())["rows"]
    cells = "".join(
        f"<figure style='display:inline-block;margin:0 1em 0 0'><img alt='{html.escape(row['title'])}' "
        f"src='data:image/gif;base64,{row['animation']}'><figcaption class=meta>{html.escape(row['title'])}"
        "</figcaption></figure>"
        for row in rows
    )
    return f"<div>{cells}</div>"


def write_report(results_dir, tolerance: float = 0.02) -> Path:
    """Draw every figure, then write RESULTS/report.html; returns its path."""
    store = ResultsStore(results_dir)
    meta = store.config()
    index = store.index()
    figures = [p for p in plot("all", store.root) if p.suffix == ".png"]
    table = summary(index, tolerance)
    parts = [
        f"<h1>rewardrisk sweep: {html.escape(meta['name'])}</h1>",
        f"<p class=meta>environment <b>{html.escape(meta['config']['env'])}</b>, "
        + (f"profile {html.escape(str(meta['profile']))}, " if meta.get("profile") else "full config (no profile), ")
        + f"seeds {meta['config']['seeds']}, "
        f"{(index.status == 'done').sum()} of {len(index)} runs finished, fingerprint {meta['fingerprint']}; "
        f"config {html.escape(meta['source'])}</p>",
    ]
    if len(table):
        classes = ["" if r is None else "good" if r.startswith("yes") else "miss" for r in table["reaches"]]
        columns = ["algo", "risk_param", "level", "seeds", "trained", "trained_std", "optimum", "gap", "reaches"]
        columns += [  # the env's own, as evaluation.columns shows them
            c.summarised_as
            for c in known(index.columns)
            if c.report and c.summarised_as in table and table[c.summarised_as].notna().any()
        ]
        parts += [
            "<h2>Trained objective next to the optimum</h2>",
            f"<p>trained: the deterministic policy's objective (exact where the environment has a closed "
            f"form), mean over seeds; gap = optimum &minus; trained; reaches, and green: gap &le; {tolerance:g} "
            f"(yes), or the training policy's gap to the optimum of its own fixed noise, mu*'s, &le; "
            f"{tolerance:g} (yes (mu*)).</p>",
            _table(table, columns, classes),
        ]
    for path in figures:
        data = base64.b64encode(path.read_bytes()).decode()
        title = path.stem.replace("-", " ")
        caption = f"<p>{html.escape(CAPTIONS[path.stem])}</p>" if path.stem in CAPTIONS else ""
        parts.append(
            f"<h2>{html.escape(title)}</h2>{caption}<img alt='{html.escape(title)}' src='data:image/png;base64,{data}'>"
        )
        if path.stem == "gait":  # beside the filmstrips, both episodes playing
            parts.append(_animations(path.with_suffix(".json")))
    run_cols = [
        c
        for c in (
            *(c for c in INDEX_COLUMNS if c not in RUN_KEY_COLUMNS),  # the run's id says its algo, level, seed
            *(c.name for c in known(index.columns) if c.runs),
        )
        if c in index and index[c].notna().any()
    ]
    parts += ["<h2>Every run</h2>", _table(index, run_cols)]
    page = (
        f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>rewardrisk: {html.escape(meta['name'])}"
        f"</title><style>{STYLE}</style></head><body>{''.join(parts)}</body></html>"
    )
    path = store.root / "report.html"
    atomic_write_text(path, page)
    return path


__all__ = ["write_report"]
