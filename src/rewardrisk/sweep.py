"""Sweeps: every (algorithm, risk level, seed) of an experiment config, into a
results store that loses nothing.

Each algorithm's runs (its levels x seeds) are one *group*, trained as one
vmapped program (`train.train_runs`); groups can run in parallel processes
(`jobs`). The store under the output directory:

    sweep.json                  the resolved config and its fingerprint
    index.csv, index.parquet    one row per run: status, evaluation, optimum, gap
    optimum/family.json         measures of every fixed policy (the frontier)
    optimum/<algo>.json         the best fixed policy per risk level
    groups/<algo>/training.npz  the group's checkpoint, saved after every chunk
    runs/<algo>/<param>=<level>/seed=<seed>/
        config.json metrics.parquet policy.npz evaluation.json
Every file is written atomically (temp file, then rename); a run is finished
when its evaluation.json exists (written last). Started again, a sweep keeps
finished runs, resumes an unfinished group from its checkpoint, and refuses
a directory that holds another sweep unless `force` (which starts afresh).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd

from rewardrisk import checkpoint
from rewardrisk.config import AlgorithmRuns, ExperimentConfig
from rewardrisk.errors import RewardRiskError, quiet_coherence

SWEEP_FILE = "sweep.json"
INDEX_COLUMNS = ["run", "algo", "risk_param", "level", "seed", "status", "objective", "optimum", "gap", "J", "rmad",
                 "volatility", "rcvar_alpha", "rcvar", "stochastic_objective", "return_mean", "mean_action",
                 "optimal_action", "behaviour", "bad_rate", "goal_rate"]  # fmt: skip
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

    def read_json(self, relative: str | Path):
        path = self.root / relative
        return json.loads(path.read_text()) if path.is_file() else None

    def write_json(self, relative: str | Path, data) -> None:
        checkpoint.atomic_write_text(self.root / relative, json.dumps(data, indent=2))

    def open(self, config: ExperimentConfig, force: bool = False) -> None:
        """Claim `root` for this sweep: refuse another sweep's directory unless `force`."""
        meta = self.read_json(SWEEP_FILE) if (self.root / SWEEP_FILE).is_file() else None
        if force:
            self.clear()
        elif meta is not None and meta.get("fingerprint") != config.fingerprint():
            raise RewardRiskError(f"{self.root} holds another sweep ({meta.get('name')!r}, "
                                  f"profile {meta.get('profile')!r}); use another --out, or --force to replace it")  # fmt: skip
        elif meta is None and self.root.is_dir() and any(self.root.iterdir()):
            raise RewardRiskError(f"{self.root} is not empty and holds no sweep; use another --out, "
                                  "or --force to use it anyway")  # fmt: skip
        if meta is None or force:
            self.write_json(SWEEP_FILE, {"name": config.name, "profile": config.profile, "source": config.source,
                                         "fingerprint": config.fingerprint(), "config": config.to_dict()})  # fmt: skip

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
        return self.read_json(Path("runs") / run.id / "evaluation.json")

    def metrics(self, run: Run) -> pd.DataFrame:
        return pd.read_parquet(self.run_dir(run) / "metrics.parquet")

    def optimum(self, algo: str) -> dict | None:
        return self.read_json(Path("optimum") / f"{algo}.json")

    def family(self) -> dict | None:
        return self.read_json(Path("optimum") / "family.json")

    def runs(self) -> list[Run]:
        """Every run the stored sweep asks for, in config order."""
        from rewardrisk.algos import get_algorithm

        meta = self.config()["config"]
        out = []
        for a in meta["algorithms"]:
            risk = get_algorithm(a["algo"]).risk_param
            for lv in a["levels"] or [None]:
                out.extend(Run(a["algo"], risk, lv, int(s)) for s in meta["seeds"])
        return out

    def index(self) -> pd.DataFrame:
        """One row per run, finished or pending (what index.csv holds)."""
        rows, optima = [], {}
        for run in self.runs():
            ev = self.evaluation(run)
            if run.algo not in optima:
                optima[run.algo] = optimum_by_level(self.optimum(run.algo))
            best = optima[run.algo].get(run.level if run.level is not None else 0.0)
            row = {"run": run.id, "algo": run.algo, "risk_param": run.risk_param, "level": run.level,
                   "seed": run.seed, "status": "done" if ev else "pending"}  # fmt: skip
            if ev:
                trained = ev.get("exact_objective", ev["objective"])
                row.update({k: ev.get(k) for k in INDEX_COLUMNS if k in ev and k not in ("level", "seed")})
                row["objective"] = trained
                if best is not None:
                    row["optimum"] = best["value"]
                    row["gap"] = best["value"] - trained
                    row["optimal_action"] = best.get("action")
            rows.append(row)
        return pd.DataFrame(rows, columns=INDEX_COLUMNS)

    def write_index(self) -> pd.DataFrame:
        frame = self.index()
        checkpoint.atomic_write_text(self.root / "index.csv", frame.to_csv(index=False))
        from rewardrisk.experiment import write_parquet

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


def summary(frame: pd.DataFrame) -> pd.DataFrame:
    """Per algorithm and risk level: trained objective (mean, std over seeds), optimum, gap."""
    done = frame[frame.status == "done"].copy()
    done["level"] = done["level"].fillna(0.0)
    grouped = done.groupby(["algo", "level"], sort=False)
    out = grouped.agg(risk_param=("risk_param", "first"), seeds=("seed", "count"), trained=("objective", "mean"),
                      trained_std=("objective", "std"), optimum=("optimum", "first"),
                      mean_action=("mean_action", "mean"), optimal_action=("optimal_action", "first")).reset_index()  # fmt: skip
    out["gap"] = out["optimum"] - out["trained"]
    if done["behaviour"].notna().any():  # grid-worlds: what the seeds learned
        out["behaviours"] = grouped["behaviour"].agg(lambda b: ", ".join(f"{k} x{v}" for k, v in b.value_counts().items())).values
        out["bad_rate"] = grouped["bad_rate"].mean().values
    return out


# --- running ------------------------------------------------------------------------


def write_family(store: ResultsStore, config: ExperimentConfig) -> None:
    from rewardrisk.optimum import family_measures, has_optimum

    if has_optimum(config.env) and store.family() is None:
        ev = config.evaluation
        store.write_json("optimum/family.json", family_measures(config.env, ev.alphas, n_episodes=ev.optimum_episodes))


def write_optimum(store: ResultsStore, config: ExperimentConfig, group: AlgorithmRuns) -> None:
    from rewardrisk.optimum import has_optimum, optimum

    if not has_optimum(config.env) or store.optimum(group.algo) is not None:
        return
    levels = list(group.levels) or [0.0]
    with quiet_coherence():
        result = optimum(config.env, group.algo, levels, n_episodes=config.evaluation.optimum_episodes)
    result.pop("values")
    store.write_json(Path("optimum") / f"{group.algo}.json", result)


def run_group(root, config: ExperimentConfig, algo: str, report=None, progress: bool = False) -> dict:
    """Train, evaluate and store every unfinished run of one algorithm (resuming its checkpoint)."""
    import jax

    from rewardrisk.experiment import evaluate_runs, runs_frame, write_parquet
    from rewardrisk.train import train_runs

    store = ResultsStore(root)
    group = next(g for g in config.algorithms if g.algo == algo)
    runs = group_runs(group, config.seeds)
    pending = [i for i, r in enumerate(runs) if not store.is_done(r)]
    started = time.perf_counter()
    if pending:
        levels = np.array([r.level if r.level is not None else 0.0 for r in runs])
        seeds = np.array([r.seed for r in runs])
        on_chunk = (lambda done, total: report(algo, done, total, len(runs))) if report else None
        with quiet_coherence():  # the config's levels were checked (and warned about) on loading
            result = train_runs(group.config, levels if group.levels else [], seeds, progress=progress,
                                checkpoint_dir=store.group_dir(algo), on_chunk=on_chunk)  # fmt: skip
        if report:
            report(algo, 1, 1, len(runs), phase="evaluating")
        ev = config.evaluation
        params = result.state.policy_params
        with quiet_coherence():
            rows = evaluate_runs(group.config, params, levels, seeds, episodes=ev.episodes, alphas=ev.alphas,
                                 histogram_samples=ev.histogram_samples, n_bootstrap=ev.bootstrap)  # fmt: skip
        for i in pending:
            run, folder = runs[i], store.run_dir(runs[i])
            store.write_json(folder.relative_to(store.root) / "config.json",
                             {"run": run.id, "algo": run.algo, "risk_param": run.risk_param, "level": run.level,
                              "seed": run.seed, "train": group.config.to_dict(),
                              "group_train_seconds": result.wall_time, "group_runs": len(runs)})  # fmt: skip
            one = {k: v[i : i + 1] for k, v in result.metrics.items()}
            write_parquet(folder / "metrics.parquet", runs_frame(one, levels[i : i + 1], seeds[i : i + 1]))
            checkpoint.save_policy(folder / "policy.npz", group.config, float(levels[i]), run.seed,
                                   jax.tree.map(lambda x: x[i], params))  # fmt: skip
            store.write_json(folder.relative_to(store.root) / "evaluation.json", rows[i])
    if report:
        report(algo, 1, 1, len(runs), phase="optimum")
    write_optimum(store, config, group)
    if report:
        report(algo, 1, 1, len(runs), phase="done")
    return {"algo": algo, "trained": len(pending), "kept": len(runs) - len(pending),
            "seconds": time.perf_counter() - started}  # fmt: skip


def sweep(config: ExperimentConfig, out_dir, *, jobs: int = 1, force: bool = False, progress: bool = True,
          echo=print) -> pd.DataFrame:  # fmt: skip
    """Run (or resume) every run of `config` into `out_dir`; returns the index."""
    if jobs < 1:
        raise RewardRiskError(f"--jobs must be >= 1, got {jobs}")
    store = ResultsStore(out_dir)
    store.open(config, force=force)
    all_runs = [r for g in config.algorithms for r in group_runs(g, config.seeds)]
    finished = sum(store.is_done(r) for r in all_runs)
    if finished:
        echo(f"resuming {out_dir}: {finished} of {len(all_runs)} runs finished and kept")
    write_family(store, config)
    store.write_index()
    algos = [g.algo for g in config.algorithms]
    with _GroupProgress(progress, config, algos) as bar:
        if jobs == 1 or len(algos) == 1:
            for algo in algos:
                run_group(store.root, config, algo, report=bar.update)
                store.write_index()
        else:
            _run_parallel(store, config, algos, jobs, bar)
    return store.write_index()


def _run_parallel(store, config, algos, jobs, bar) -> None:
    import multiprocessing as mp
    import queue as queue_
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")  # JAX does not survive fork
    with ctx.Manager() as manager:
        messages = manager.Queue()
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            pending = {pool.submit(_worker, str(store.root), config, algo, messages) for algo in algos}
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                while True:
                    try:
                        bar.update(*messages.get_nowait())
                    except queue_.Empty:
                        break
                for future in done:
                    future.result()  # re-raise a worker's error here
                    store.write_index()


def _worker(root, config, algo, messages):
    def report(algo, done, total, n_runs, phase="training"):
        messages.put((algo, done, total, n_runs, phase))

    return run_group(root, config, algo, report=report)


class _GroupProgress:
    """A rich display with one bar per group: steps per run, env-steps/s over its runs, ETA."""

    def __init__(self, enabled: bool, config: ExperimentConfig, algos):
        self.enabled, self.algos = enabled, algos
        self.total = {g.algo: g.config.total_steps for g in config.algorithms}

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self._bar = Progress(TextColumn("[bold]{task.description:12s}"), BarColumn(),
                                 TextColumn("{task.fields[phase]:10s}"), TextColumn("{task.fields[rate]}"),
                                 TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn())  # fmt: skip
            self._bar.start()
            self._tasks = {a: self._bar.add_task(a, total=self.total[a], phase="waiting", rate="") for a in self.algos}
            self._start: dict[str, tuple[float, int]] = {}
        return self

    def update(self, algo, done, total, n_runs, phase="training"):
        if not self.enabled:
            return
        now = time.perf_counter()
        t0, done0 = self._start.setdefault(algo, (now, done))
        fields = {"phase": phase}
        if phase == "training" and now > t0 and done > done0:
            fields["rate"] = f"{(done - done0) * n_runs / (now - t0):,.0f} env-steps/s"
        self._bar.update(self._tasks[algo], total=total, completed=done, **fields)

    def __exit__(self, *exc):
        if self.enabled:
            self._bar.stop()
        return False
