"""The results store of a sweep: every file under its output directory, and the index.

    sweep.json                  the resolved config and its fingerprint
    index.csv, index.parquet    one row per run: status, evaluation, optimum, gap
    optimum/family.json         measures of every fixed policy (the frontier)
    optimum/exact.json          closed-form curves where the env has them (family, optimal actions)
    optimum/<algo>.json         the best fixed policy per risk level
    groups/<algo>/training.npz  the group's checkpoint, saved after every chunk
    runs/<algo>/<param>=<level>/seed=<seed>/
        config.json metrics.parquet metrics.csv policy.npz evaluation.json
Every file is written atomically (temp file, then rename); a run is finished
when its evaluation.json exists (written last).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from rewardrisk import envs
from rewardrisk.errors import RewardRiskError
from rewardrisk.evaluation.columns import known
from rewardrisk.evaluation.optimum import exact_curves
from rewardrisk.experiments.config import AlgorithmRuns, ExperimentConfig
from rewardrisk.io import DamagedFile, DirectoryLock, atomic_write_text, load_arrays, read_json, write_parquet
from rewardrisk.rl import get_algorithm
from rewardrisk.training.tensorboard import write_curve

SWEEP_FILE = "sweep.json"
EXACT_CURVES = Path("optimum") / "exact.json"
FAILED = "failed.json"  # a run that stopped on an error: its message
INDEX_COLUMNS = [
    "run",
    "algo",
    "risk_param",
    "level",
    "seed",
    "status",
    "objective",
    "optimum",
    "gap",
    "J",
    "rmad",
    "volatility",
    "rcvar_alpha",
    "rcvar",
    "stochastic_objective",
    "return_mean",
    "node",  # where it trained: the host, or the Ray node's address/id
    "device",  # the kind of device it trained on
]
# ... then the columns the env's evaluations add (`evaluation_columns`, shown as `evaluation.columns` says)
STORE_ENTRIES = (SWEEP_FILE, "index.csv", "index.parquet", "optimum", "groups", "runs", "figures", "report.html")


@dataclasses.dataclass(frozen=True)
class Run:
    algo: str
    risk_param: str | None
    level: float | None
    seed: int

    @property
    def id(self) -> str:
        level = f"{self.risk_param}={self.level:g}/" if self.risk_param else ""
        return f"{self.algo}/{level}seed={self.seed}"


def group_runs(group: AlgorithmRuns, seeds) -> list[Run]:
    levels = group.levels or (None,)
    return [Run(group.algo, group.risk_param, lv, int(s)) for lv in levels for s in seeds]


class ResultsStore:
    """The files of one sweep under `root` (see the module docstring)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def run_dir(self, run: Run) -> Path:
        return self.root / "runs" / run.id

    def group_dir(self, algo: str) -> Path:
        return self.root / "groups" / algo

    def is_done(self, run: Run) -> bool:
        return (self.run_dir(run) / "evaluation.json").is_file()

    def mark_failed(self, run: Run, error: str) -> None:
        """The run stopped on an error of its env (or a non-finite number): kept as pending with the
        message, which the index shows; the next sweep trains it again."""
        self.write_json(Path("runs") / run.id / FAILED, {"error": error})

    def failure(self, run: Run) -> str | None:
        """Why the run last failed, None if it did not (or has finished since)."""
        if self.is_done(run):
            return None
        try:
            stored = self.read_json(Path("runs") / run.id / FAILED)
        except DamagedFile:
            return "failed (its failure record is damaged)"
        return str(stored.get("error", "failed")) if isinstance(stored, dict) else None

    def read_json(self, relative: str | Path):
        """The JSON file, None if absent; a damaged one is a `DamagedFile` naming it."""
        path = self.root / relative
        return read_json(path) if path.is_file() else None

    def write_json(self, relative: str | Path, data) -> None:
        atomic_write_text(self.root / relative, json.dumps(data, indent=2))

    def open(self, config: ExperimentConfig, force: bool = False) -> None:
        """Claim `root` for this sweep: refuse another sweep's directory unless `force`."""
        meta = None
        if not force:
            try:
                meta = self.read_json(SWEEP_FILE)
            except DamagedFile as err:
                raise RewardRiskError(f"{err}; restore it, or use --force to start this sweep afresh") from None
        fingerprint = config.fingerprint()
        recorded = None if meta is None else meta.get("fingerprint")
        if force:
            self.clear()
        elif meta is not None and recorded != fingerprint:
            profile = f", profile {meta['profile']!r}" if meta.get("profile") else ""
            raise RewardRiskError(
                f"{self.root} holds another sweep ({meta.get('name')!r}{profile}); use another --out, "
                "or --force to replace it"
            )
        elif meta is None and self.root.is_dir() and any(p.name != DirectoryLock.NAME for p in self.root.iterdir()):
            raise RewardRiskError(
                f"{self.root} is not empty and holds no sweep; use another --out, or --force to use it anyway"
            )
        stale_figures = meta is not None and meta["config"].get("comparison") != dict(config.comparison)
        # the same sweep may name other comparison levels (not in the fingerprint)
        if meta is None or force or stale_figures:
            self.write_json(
                SWEEP_FILE,
                {
                    "name": config.name,
                    "profile": config.profile,
                    "source": config.source,
                    "fingerprint": fingerprint,
                    "config": config.to_dict(),
                },
            )

    def clear(self) -> None:
        for name in STORE_ENTRIES:
            path = self.root / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()

    def config(self) -> dict:
        meta = self.read_json(SWEEP_FILE)
        if meta is None:
            raise RewardRiskError(f"{self.root}: no sweep here (no {SWEEP_FILE}); run `rewardrisk sweep` first")
        return meta

    def evaluation(self, run: Run) -> dict | None:
        """The run's evaluation.json, None until it has one (`result` for a finished run)."""
        try:
            return self.read_json(Path("runs") / run.id / "evaluation.json")
        except DamagedFile as err:
            raise RewardRiskError(f"{err}; run the same sweep command again to redo that run") from None

    def damaged_runs(self) -> dict[Run, str]:
        """Finished runs whose files cannot be read back whole -> what is wrong (a sweep redoes them)."""
        out = {}
        for run in self.runs():
            if not self.is_done(run):
                continue
            folder = self.run_dir(run)
            try:
                ev = read_json(folder / "evaluation.json")
                if not isinstance(ev, dict) or "objective" not in ev:
                    raise DamagedFile(f"{folder / 'evaluation.json'}: not an evaluation")
                load_arrays(folder / "policy.npz")
                read_json(folder / "config.json")
                try:
                    pq.read_metadata(folder / "metrics.parquet")
                except (OSError, pa.ArrowException) as err:
                    raise DamagedFile(f"{folder / 'metrics.parquet'}: damaged ({err})") from None
            except RewardRiskError as err:
                out[run] = str(err)
        return out

    def discard(self, run: Run) -> None:
        shutil.rmtree(self.run_dir(run), ignore_errors=True)

    def metrics(self, run: Run) -> pd.DataFrame:
        return pd.read_parquet(self.run_dir(run) / "metrics.parquet")

    def write_tensorboard(self, directory) -> int:
        """Every finished run's learning curve as TensorBoard event files under `directory`
        (`<algo>_<param>=<level>_seed=<seed>`) -> how many runs."""
        finished = [run for run in self.runs() if self.is_done(run)]
        for run in finished:
            record = self.read_json(Path("runs") / run.id / "config.json") or {}
            seconds = float(record.get("group_train_seconds", float("nan")))  # its group trained together
            write_curve(Path(directory) / run.id.replace("/", "_"), self.metrics(run), run.level, seconds)
        return len(finished)

    def optimum(self, algo: str) -> dict | None:
        return self.read_json(Path("optimum") / f"{algo}.json")

    def family(self) -> dict | None:
        return self.read_json(Path("optimum") / "family.json")

    def exact_curves(self) -> dict:
        """optimum/exact.json, for an env with a closed form: the family on a fine grid and each
        objective's exact optimal action against its risk level (`evaluation.optimum.exact_curves`).
        Written once, by the sweep or here for a store written before it had them."""
        stored = self.read_json(EXACT_CURVES)
        if stored is None:
            if not self.env.has_closed_form:
                raise RewardRiskError(f"{self.env.name} has no closed form to draw exact curves from")
            meta = self.config()["config"]
            stored = exact_curves(self.env, {a["algo"]: a["levels"] for a in meta["algorithms"]})
            self.write_json(EXACT_CURVES, stored)
        return stored

    def result(self, run: Run) -> dict:
        """A finished run's evaluation."""
        ev = self.evaluation(run)
        if ev is None:
            raise RewardRiskError(f"{self.root}: run {run.id} has no evaluation yet")
        return ev

    def runs(self) -> list[Run]:
        """Every run the stored sweep asks for, in config order."""
        meta = self.config()["config"]
        out: list[Run] = []
        for a in meta["algorithms"]:
            risk = get_algorithm(a["algo"]).risk_param
            for lv in a["levels"] or [None]:
                out.extend(Run(a["algo"], risk, lv, int(s)) for s in meta["seeds"])
        return out

    @functools.cached_property
    def env(self):
        """The sweep's environment, built once with its keyword arguments (a user's price file, ...)."""
        meta = self.config()["config"]
        kwargs = meta["algorithms"][0]["config"].get("env_kwargs", {}) if meta["algorithms"] else {}
        return envs.make(meta["env"], **kwargs)

    def columns(self) -> list[str]:
        return INDEX_COLUMNS + list(self.env.evaluation_columns)

    def index(self) -> pd.DataFrame:
        """One row per run, finished or pending (what index.csv holds)."""
        rows, optima, columns = [], {}, self.columns()
        failed = False
        for run in self.runs():
            ev = self.evaluation(run)
            if run.algo not in optima:
                optima[run.algo] = optimum_by_level(self.optimum(run.algo))
            best = optima[run.algo].get(run.level if run.level is not None else 0.0)
            row = {
                "run": run.id,
                "algo": run.algo,
                "risk_param": run.risk_param,
                "level": run.level,
                "seed": run.seed,
                "status": "done" if ev else "pending",
            }
            error = None if ev else self.failure(run)
            if error is not None:
                row |= {"status": "failed", "error": error}
                failed = True
            if ev:
                record = self.read_json(Path("runs") / run.id / "config.json") or {}
                row |= {k: record.get(k) for k in ("node", "device")}
                trained = ev.get("exact_objective", ev["objective"])
                row.update({k: ev.get(k) for k in columns if k in ev and k not in ("level", "seed")})
                row["objective"] = trained
                if best is not None:
                    row["optimum"] = best["value"]
                    row["gap"] = best["value"] - trained
                    if "optimal_action" in columns:
                        row["optimal_action"] = best.get("action")
            rows.append(row)
        return pd.DataFrame(rows, columns=columns + (["error"] if failed else []))

    def write_index(self) -> pd.DataFrame:
        frame = self.index()
        atomic_write_text(self.root / "index.csv", frame.to_csv(index=False))
        write_parquet(self.root / "index.parquet", frame)
        return frame


def optimum_by_level(stored: dict | None) -> dict:
    """level -> {"value", "action"?} from an optimum/<algo>.json (exact value where there is one)."""
    if not stored:
        return {}
    out = {}
    for row in stored["optimum"]:
        level = 0.0 if row["level"] is None else float(row["level"])
        if "exact_value" in row:
            out[level] = {"value": row["exact_value"], "action": row["exact_action"]}
        else:
            out[level] = {"value": row["value"], "action": row.get(stored["param"])}
    return out


TOLERANCE = 0.02  # a gap that counts as reaching an optimum (docs/acceptance.md)


def reaches(gap, stochastic_gap, tolerance: float = TOLERANCE) -> str | None:
    """ "yes": the trained deterministic policy is within `tolerance` of the optimum; "yes (mu*)": it
    is not, but the training policy is within `tolerance` of the optimum of its own kind (a fixed-noise
    policy's mu*, where the env computes it); "no" otherwise; None without an optimum."""
    if gap is None or not np.isfinite(gap):
        return None
    if gap <= tolerance:
        return "yes"
    if stochastic_gap is not None and np.isfinite(stochastic_gap) and stochastic_gap <= tolerance:
        return "yes (mu*)"
    return "no"


def summary(frame: pd.DataFrame, tolerance: float = TOLERANCE) -> pd.DataFrame:
    """Per algorithm and risk level: trained objective (mean, std over seeds), optimum, gap, and
    whether the level reaches its optimum within `tolerance` (`reaches`)."""
    done = frame[frame.status == "done"].copy()
    done["level"] = done["level"].fillna(0.0)
    grouped = done.groupby(["algo", "level"], sort=False)
    env_columns = [c for c in known(frame.columns) if c.summary is not None]  # the env's own
    extra = {c.name: (c.name, c.summary) for c in env_columns if c.summary in ("mean", "first")}
    out = grouped.agg(
        risk_param=("risk_param", "first"),
        seeds=("seed", "count"),
        trained=("objective", "mean"),
        trained_std=("objective", "std"),
        optimum=("optimum", "first"),
        **extra,
    ).reset_index()
    out["gap"] = out["optimum"] - out["trained"]
    stochastic = out["stochastic_gap"] if "stochastic_gap" in out else [None] * len(out)
    out["reaches"] = [reaches(g, s, tolerance) for g, s in zip(out["gap"], stochastic)]
    for c in env_columns:  # what the seeds learned, e.g. a grid's "short-bridge x3, stall x2"
        if c.summary == "counts" and done[c.name].notna().any():
            counts = grouped[c.name].agg(lambda b: ", ".join(f"{k} x{v}" for k, v in b.value_counts().items()))
            out[c.summarised_as] = counts.values
    return out
