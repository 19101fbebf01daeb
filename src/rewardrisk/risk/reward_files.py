"""Reading users' reward data: long-format CSV or Parquet (episode, step, reward).

Every problem is reported as a `RewardRiskError` that names the file and what
is wrong, so the CLI can print one line and exit 2.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from rewardrisk.errors import RewardRiskError
from rewardrisk.risk.occupancy import pad_episodes

COLUMNS = ("episode", "step", "reward")
SUFFIXES = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}


@dataclass(frozen=True)
class EpisodeBatch:
    """Episodes as a padded matrix: rewards [N, T_max] (0 past each length)."""

    rewards: np.ndarray
    lengths: np.ndarray
    episode_ids: np.ndarray

    @property
    def n_episodes(self) -> int:
        return len(self.lengths)

    @property
    def n_steps(self) -> int:
        return int(self.lengths.sum())


def read_reward_file(path, horizon: int | None = None) -> EpisodeBatch:
    """Read and validate a long-format reward file; see the module docstring."""
    path = Path(path)
    if not path.is_file():
        raise RewardRiskError(f"{path}: no such file")
    kind = SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise RewardRiskError(f"{path}: unknown file type {path.suffix!r}; expected one of {', '.join(SUFFIXES)}")
    frame = _load(path, kind)
    return episodes_from_frame(frame, source=str(path), horizon=horizon)


def _load(path: Path, kind: str) -> pd.DataFrame:
    try:
        if kind == "csv":
            return pd.read_csv(path, skipinitialspace=True)
        return pd.read_parquet(path)
    except pd.errors.EmptyDataError:
        raise RewardRiskError(f"{path}: the file is empty; expected columns {', '.join(COLUMNS)}") from None
    except pd.errors.ParserError as err:
        detail = str(err).strip().splitlines()[-1].removeprefix("Error tokenizing data. C error: ")
        raise RewardRiskError(f"{path}: malformed CSV: {detail}") from None
    except (OSError, ValueError) as err:  # pyarrow raises subclasses of these on corrupt files
        raise RewardRiskError(f"{path}: cannot read as {kind}: {err}") from None


def episodes_from_frame(frame: pd.DataFrame, source: str = "data", horizon: int | None = None) -> EpisodeBatch:
    """Validate a long-format frame and pad it into an `EpisodeBatch`."""
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        raise RewardRiskError(
            f"{source}: missing column(s) {', '.join(missing)}; expected columns {', '.join(COLUMNS)}"
            f" (found {', '.join(map(str, frame.columns)) or 'none'})"
        )
    if len(frame) == 0:
        raise RewardRiskError(f"{source}: no rows")
    step = _numeric(frame["step"], "step", source)
    reward = _numeric(frame["reward"], "reward", source)
    if frame["episode"].isna().any():
        raise RewardRiskError(f"{source}: column episode has an empty value at row {_first(frame['episode'].isna())}")
    if not np.all(np.isfinite(reward)):
        bad = ~np.isfinite(reward)
        raise RewardRiskError(
            f"{source}: column reward has {int(bad.sum())} NaN or infinite value(s), first at row {_first(bad)}"
        )
    if not np.all(np.isfinite(step)) or np.any(step < 0) or np.any(step != np.round(step)):
        bad = ~(np.isfinite(step) & (step >= 0) & (step == np.round(step)))
        raise RewardRiskError(f"{source}: column step must hold integers >= 0; bad value at row {_first(bad)}")
    step = step.astype(np.int64)
    keys = pd.DataFrame({"episode": frame["episode"].to_numpy(), "step": step})
    dup = keys.duplicated()
    if dup.any():
        row = _first(dup.to_numpy())
        raise RewardRiskError(
            f"{source}: episode {_plain(keys.episode.iloc[row - 2])} has step {int(step[row - 2])} twice (row {row})"
        )
    counts = keys.groupby("episode", sort=False)["step"].agg(["max", "size"])
    gappy = counts[counts["max"] != counts["size"] - 1]
    if len(gappy):
        ep = gappy.index[0]
        raise RewardRiskError(
            f"{source}: episode {_plain(ep)} has gaps: its steps must run 0..L-1 (found "
            f"{int(gappy.loc[ep, 'size'])} steps, last {int(gappy.loc[ep, 'max'])})"
        )
    if horizon is not None and int(step.max()) >= horizon:
        raise RewardRiskError(
            f"{source}: step {int(step.max())} is beyond --horizon {horizon} (steps run 0..{horizon - 1})"
        )
    rewards, lengths, ids = pad_episodes(keys["episode"].to_numpy(), step, reward)
    return EpisodeBatch(rewards=rewards, lengths=lengths, episode_ids=ids)


def _numeric(column: pd.Series, name: str, source: str) -> np.ndarray:
    values = pd.to_numeric(column, errors="coerce")
    bad = values.isna() & column.notna()
    if bad.any():
        row = _first(bad.to_numpy())
        raise RewardRiskError(
            f"{source}: column {name} must be numeric; got {_plain(column.iloc[row - 2])} at row {row}"
        )
    return values.to_numpy(dtype=float)


def _plain(value) -> str:
    """A value as a user wrote it: 3, not np.int64(3); 'a' for text."""
    value = value.item() if isinstance(value, np.generic) else value
    return repr(value) if isinstance(value, str) else str(value)


def read_reward_stream(stream, source: str = "<stdin>", horizon: int | None = None) -> EpisodeBatch:
    """A long-format CSV from an open text stream (`rewardrisk measure -` reads standard input)."""
    try:
        frame = pd.read_csv(stream, skipinitialspace=True)
    except pd.errors.EmptyDataError:
        raise RewardRiskError(f"{source}: no data; expected columns {', '.join(COLUMNS)}") from None
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as err:
        detail = str(err).strip().splitlines()[-1].removeprefix("Error tokenizing data. C error: ")
        raise RewardRiskError(f"{source}: malformed CSV: {detail}") from None
    return episodes_from_frame(frame, source=source, horizon=horizon)


def _first(mask) -> int:
    """1-based file row of the first True (row 1 is the header)."""
    return int(np.argmax(np.asarray(mask))) + 2
