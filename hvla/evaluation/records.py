"""Per-episode records: an append-only CSV that survives interruption, and the run manifest.

``episodes.csv`` gets whole rows only: each finished job's rows go out in one write, flushed
and fsynced, after the header. A run killed mid-write can leave at most a trailing line without
its newline; readers ignore it and the next writer cuts it off before appending, so the file
always parses and a re-run replays exactly the missing episodes.

Every record carries its agent id: a digest of everything that changes its outcome (a
checkpoint's weights and config, its re-planning, an expert's config, the episode limit and the
simulator with its options). A retrained checkpoint under an old name gets another id, so its
episodes are played afresh and never mixed with the old ones; ``run.json`` says what each id
is. Every record keeps its seed too, so a resumed run cannot mix two protocols.
"""

import csv
import fcntl
import hashlib
import io
import json
import os
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import astuple, dataclass, field, fields
from pathlib import Path
from typing import Any

import pandas as pd

from hvla.evaluation.grid import EvalEpisode

RECORDS_FILE = "episodes.csv"
MANIFEST_FILE = "run.json"
LOCK_FILE = ".lock"
AGENT_ID_LENGTH = 12


@dataclass(frozen=True)
class EpisodeRecord:
    """One played episode (a row of ``episodes.csv``; columns in field order)."""

    model: str
    #: What played it (see :func:`agent_id`); the runner leaves it empty and ``evaluate`` sets it.
    agent_id: str = field(default="", kw_only=True)
    task: int
    condition: str
    #: The degraded joint of a single-joint condition (empty when healthy or several).
    joint: int | None
    num_degraded: int
    #: Largest weakness w of the condition (0 when healthy).
    weakness: float
    #: Env step at which the degradation strikes (empty: from the reset).
    onset_step: int | None
    #: Health in force after the onset, "h0 ... h6".
    health: str
    init_state: int
    episode: int
    seed: int
    success: bool
    steps: int
    wall_time_s: float
    #: CPU time of the worker process over the episode: wall time less what other processes took.
    cpu_time_s: float

    @classmethod
    def of(
        cls, model: str, episode: EvalEpisode, success: bool, steps: int, wall_time_s: float, cpu_time_s: float
    ) -> "EpisodeRecord":
        condition = episode.condition
        return cls(
            model=model,
            task=episode.task_id,
            condition=condition.name,
            joint=condition.joint,
            num_degraded=len(condition.degraded),
            weakness=condition.weakness,
            onset_step=condition.onset_step,
            health=" ".join(f"{h:.6g}" for h in condition.health),
            init_state=episode.init_state_id,
            episode=episode.episode,
            seed=episode.seed,
            success=bool(success),
            steps=int(steps),
            wall_time_s=round(float(wall_time_s), 4),
            cpu_time_s=round(float(cpu_time_s), 4),
        )


COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(EpisodeRecord))
#: Columns that identify an episode: a re-run skips records with the same key.
KEY_COLUMNS: tuple[str, ...] = ("model", "agent_id", "task", "condition", "episode")
_DTYPES = {"model": str, "agent_id": str, "condition": str, "health": str, "joint": "Int64", "onset_step": "Int64", "success": bool}


def _complete_lines(path: Path) -> tuple[str, int]:
    """The text of ``path`` up to its last newline, and how many bytes follow it (a torn row)."""
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    return data[:end].decode(), len(data) - end


def read_records(path: str | os.PathLike) -> pd.DataFrame:
    """The records at ``path`` as a DataFrame (empty, with the columns, if there is no file)."""
    path = Path(path)
    text = _complete_lines(path)[0] if path.is_file() else ""
    if not text:  # no file, or killed before its header was complete
        return pd.DataFrame({column: pd.Series(dtype=_DTYPES.get(column, "float")) for column in COLUMNS})
    header = next(csv.reader(io.StringIO(text)))
    if tuple(header) != COLUMNS:
        raise ValueError(
            f"{path}: columns {header} are not the records columns {list(COLUMNS)} (records made before they "
            "were keyed by agent id, or another file): use another output directory"
        )
    empty_is_missing = {"joint": [""], "onset_step": [""]}
    return pd.read_csv(io.StringIO(text), dtype=_DTYPES, keep_default_na=False, na_values=empty_is_missing)


class RecordsFile:
    """Append-only ``episodes.csv``: :meth:`append` writes whole rows; :meth:`done_keys` for resuming."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text, torn = _complete_lines(self.path) if self.path.is_file() else ("", 0)
        if torn:
            with open(self.path, "rb+") as handle:
                handle.truncate(self.path.stat().st_size - torn)
        if text:
            read_records(self.path)  # checks the header
        else:
            self._write(",".join(COLUMNS) + "\n")

    def done_keys(self) -> dict[tuple[str, str, int, str, int], tuple[int, int]]:
        """The (seed, init state) of every recorded episode, by (model, agent id, task, condition, episode)."""
        frame = read_records(self.path)
        keys = frame[list(KEY_COLUMNS)].itertuples(index=False, name=None)
        starts = zip(frame["seed"].astype(int), frame["init_state"].astype(int), strict=True)
        return dict(zip(keys, starts, strict=True))

    def append(self, records: list[EpisodeRecord]) -> None:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerows(tuple("" if value is None else value for value in astuple(record)) for record in records)
        self._write(buffer.getvalue())

    def _write(self, text: str) -> None:
        with open(self.path, "a") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())


def agent_id(identity: dict[str, Any]) -> str:
    """A short digest of ``identity`` (JSON values): equal exactly when the identities are."""
    canonical = json.dumps(identity, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()[:AGENT_ID_LENGTH]


def record_agents(directory: Path, agents: dict[str, dict[str, Any]]) -> None:
    """Add ``agents`` (agent id -> what it is) to ``run.json``, the legend of the records' agent ids."""
    path = directory / MANIFEST_FILE
    manifest = json.loads(path.read_text()) if path.is_file() else {}
    manifest.setdefault("agents", {}).update(agents)
    temp = path.with_name(f".{path.name}.tmp")
    temp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(temp, path)


def latest_agents(records: pd.DataFrame) -> pd.DataFrame:
    """The records of each model name's latest agent (the one recorded last), so that no table mixes
    two agents under one name; warns naming what it leaves out."""
    latest = records.groupby("model", sort=False)["agent_id"].last()
    kept = records["agent_id"] == records["model"].map(latest)
    if not kept.all():
        dropped = records.loc[~kept].groupby("model")["agent_id"].unique()
        details = "; ".join(f"{model}: {', '.join(ids)} (now {latest[model]})" for model, ids in dropped.items())
        warnings.warn(f"leaving out the records of earlier agents under the same name: {details}", stacklevel=2)
    return records[kept]


@contextmanager
def exclusive_run(directory: Path) -> Iterator[None]:
    """Hold ``directory``'s lock for a run: runs into the same directory take turns, since two at
    once would both play the missing episodes and record them twice. Released if the holder dies."""
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / LOCK_FILE, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"{directory}: another run is recording there; waiting for it to finish", file=sys.stderr)
            fcntl.flock(lock, fcntl.LOCK_EX)
        yield
