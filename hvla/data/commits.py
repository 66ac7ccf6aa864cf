"""Commits of a recording: a dataset and its log that survive ``kill -9``.

LeRobot v3 writes parquet footers and the episode table only at ``finalize()``, and rewrites
``meta/info.json``, ``meta/stats.json`` and ``meta/tasks.parquet`` in place after every episode,
so a killed recorder leaves a dataset that nothing opens. A recording therefore advances in
commits: the writer finalizes, then :func:`write_commit` atomically replaces ``hvla_commit.json``
with the list of data, video and episode-table files that make up the finalized dataset, the
bytes of the three rewritten metadata files and the length of the recording log. A resumed
LeRobot writer only ever adds new files, so the files of a commit are never touched again.

Between a writer's first change and its next commit a marker file (``.hvla_recording``) exists;
:func:`recover` finds it after a kill and rolls the dataset and its log back to the last commit:
files not listed are deleted, the metadata files restored, the log truncated. The writer holds
an ``flock`` on ``.hvla.lock`` while it is open: the kernel releases it when the process dies,
so a recovery can tell a dead recorder from a live one.
"""

import base64
import contextlib
import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.utils import INFO_PATH

from hvla.io import sync_directory, write_atomically

#: The recording log: one JSON line per finished (saved or discarded) episode.
LOG_NAME = "collection_log.jsonl"
COMMIT_NAME = "hvla_commit.json"
DIRTY_NAME = ".hvla_recording"
LOCK_NAME = ".hvla.lock"
#: Files LeRobot rewrites in place while recording: a commit keeps their bytes.
_REWRITTEN_FILES = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")
#: Folders LeRobot only adds files to (and ``images``, its staging area).
_APPENDED_FOLDERS = ("data", "videos", "meta/episodes", "images")


#: Roots whose lock this process holds: its own recording is alive, there is nothing to recover.
_HELD: set[Path] = set()


class RecordingLocked(RuntimeError):
    """Another live process is recording into the dataset."""


@contextlib.contextmanager
def recording_lock(root: Path) -> Iterator[None]:
    """Hold the dataset's writer lock; RecordingLocked at once when a live process holds it."""
    root.mkdir(parents=True, exist_ok=True)
    handle = open(root / LOCK_NAME, "a")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RecordingLocked(
                f"another process is recording into {root} (it holds {root / LOCK_NAME}); "
                "wait for it to finish, or stop it and open the dataset again"
            ) from None
        _HELD.add(root.resolve())
        try:
            yield
        finally:
            _HELD.discard(root.resolve())
    finally:
        handle.close()


def mark_dirty(root: Path) -> None:
    """Say that the dataset is about to change past its last commit."""
    write_atomically(root / DIRTY_NAME, b"")


def write_commit(root: Path) -> None:
    """Record the (finalized) dataset at ``root`` and its log as they are now, atomically."""
    commit = {
        "files": sorted(str(path.relative_to(root)) for path in _appended_files(root)),
        "rewritten": {
            name: base64.b64encode((root / name).read_bytes()).decode() if (root / name).is_file() else None
            for name in _REWRITTEN_FILES
        },
        "log_bytes": (root / LOG_NAME).stat().st_size if (root / LOG_NAME).is_file() else 0,
    }
    write_atomically(root / COMMIT_NAME, json.dumps(commit).encode())
    (root / DIRTY_NAME).unlink(missing_ok=True)
    sync_directory(root)


def is_committed(root: Path) -> bool:
    """Whether ``root`` holds a commit record (datasets of an older hvla have none)."""
    return (root / COMMIT_NAME).is_file()


def needs_recovery(root: Path) -> bool:
    """Whether a recording into ``root`` stopped between commits."""
    return (root / DIRTY_NAME).is_file()


def recover(root: Path) -> None:
    """Roll the dataset at ``root`` and its log back to the last commit, if a recording died after it.

    Raises RecordingLocked while the recorder is still alive.
    """
    if not needs_recovery(root) or root.resolve() in _HELD:
        return
    with recording_lock(root):
        if not needs_recovery(root):  # recovered by another process meanwhile
            return
        if not is_committed(root):
            raise FileNotFoundError(f"{root / DIRTY_NAME} says a recording died, but {root} has no {COMMIT_NAME} to return to")
        commit = json.loads((root / COMMIT_NAME).read_text())
        kept = set(commit["files"])
        missing = sorted(name for name in kept if not (root / name).is_file())
        if missing:
            raise FileNotFoundError(f"the dataset at {root} lost files of its last commit: {missing[:5]}")
        for path in _appended_files(root):
            if str(path.relative_to(root)) not in kept:
                path.unlink()
        for name, content in commit["rewritten"].items():
            if content is None:
                (root / name).unlink(missing_ok=True)
            else:
                write_atomically(root / name, base64.b64decode(content))
        shutil.rmtree(root / "images", ignore_errors=True)
        if (root / LOG_NAME).is_file():
            os.truncate(root / LOG_NAME, commit["log_bytes"])
        (root / DIRTY_NAME).unlink()
        sync_directory(root)


def committed_log(root: Path) -> list[dict]:
    """The log entries of the last commit (all of them for a dataset of an older hvla)."""
    log = Path(root) / LOG_NAME
    if not log.is_file():
        return []
    content = log.read_bytes()
    if is_committed(root):
        content = content[: json.loads((root / COMMIT_NAME).read_text())["log_bytes"]]
    return [json.loads(line) for line in content.decode().splitlines() if line.strip()]


def append_log(root: Path, entry: dict) -> None:
    """Append one entry to the log (kept only once the next commit covers it)."""
    with open(root / LOG_NAME, "a") as handle:
        handle.write(json.dumps(entry) + "\n")


def check_finalized(root: Path) -> None:
    """Raise ValueError, naming ``root`` and what to do, unless it holds a complete LeRobot dataset."""
    if not (root / INFO_PATH).is_file():
        raise FileNotFoundError(f"no LeRobot dataset at {root} (missing {INFO_PATH}): record one there first")
    expected = json.loads((root / INFO_PATH).read_text())["total_episodes"]
    problem = None
    try:
        tables = [pq.read_metadata(path) for path in sorted((root / "meta/episodes").rglob("*.parquet"))]
        for path in sorted((root / "data").rglob("*.parquet")):
            pq.read_metadata(path)
        if sum(table.num_rows for table in tables) != expected:
            problem = f"{INFO_PATH} counts {expected} episodes, meta/episodes lists {sum(t.num_rows for t in tables)}"
    except (OSError, pa.ArrowException) as err:
        problem = str(err)
    if problem is not None:
        raise ValueError(
            f"the dataset at {root} was never finalized ({problem}): a recording of an older hvla was killed there "
            "and its episodes cannot be recovered; move the folder away and record again"
        )


def _appended_files(root: Path) -> list[Path]:
    return [path for folder in _APPENDED_FOLDERS for path in (root / folder).rglob("*") if path.is_file()]
