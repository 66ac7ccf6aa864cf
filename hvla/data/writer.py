"""Record TorchRL rollouts as episodes of a LeRobot v3 dataset, in commits that survive ``kill -9``."""

import os
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from types import TracebackType
from typing import Self

from lerobot.datasets import LeRobotDataset
from lerobot.datasets.io_utils import load_info
from lerobot.datasets.utils import INFO_PATH
from lerobot.utils.constants import DEFAULT_FEATURES
from tensordict import TensorDictBase

from hvla.data.commits import append_log, check_finalized, is_committed, mark_dirty, recording_lock, recover, write_commit
from hvla.data.configuration import RecordingConfig, video_backend
from hvla.data.features import EpisodeMetadata, dataset_features, episode_frames, episode_success, stack_steps
from hvla.data.stats import write_exact_quantiles

#: Streaming encoding turns frames into video as they are added; an unbounded queue (0) because
#: a whole buffered episode is added at once and LeRobot drops frames when its queue is full.
_WRITE_OPTIONS = {"streaming_encoding": True, "encoder_queue_maxsize": 0}


class EpisodeWriter:
    """Appends whole episodes to the dataset at ``config.root``, creating it on first use.

    Episodes become durable in commits (every ``config.commit_every`` episodes, and on close):
    a commit finalizes the dataset, writes exact quantiles and records the dataset and the
    recording log as they are (``hvla.data.commits``). Opening the writer first rolls back what a
    killed recording left after its last commit, so every episode the log lists is readable.
    Use it as a context manager (or call ``close``): closing commits, also on an exception or a
    KeyboardInterrupt. An episode is validated whole before any of it is written, and is saved
    whole or not at all. One writer per dataset at a time (it holds a lock while open).
    """

    def __init__(self, config: RecordingConfig):
        os.environ.setdefault("SVT_LOG", "1")  # the AV1 encoder's per-video banner: errors only
        self.config = config
        self._features = dataset_features(config.image_size, config.use_videos)
        self.num_discarded = 0
        self._dataset: LeRobotDataset | None = None
        self._uncommitted = 0
        self._dirty = False
        self._open = ExitStack()
        root = config.root
        recover(root)
        if (root / INFO_PATH).is_file():
            _check_matches(root, self._features, config.fps)
            self._open.enter_context(recording_lock(root))
            if not is_committed(root):  # a dataset of an older hvla
                check_finalized(root)
                write_commit(root)
        else:
            self._dataset = LeRobotDataset.create(
                config.repo_id,
                fps=config.fps,
                features=self._features,
                root=root,
                use_videos=config.use_videos,
                video_backend=video_backend(),
                **_WRITE_OPTIONS,
            )
            self._open.enter_context(recording_lock(root))
            write_commit(root)
        self._open.callback(self.commit)

    @property
    def num_episodes(self) -> int:
        """Episodes in the dataset, including those of earlier sessions."""
        if self._dataset is not None:
            return self._dataset.meta.total_episodes
        return load_info(self.config.root).total_episodes

    def add_episode(
        self,
        steps: TensorDictBase | Sequence[TensorDictBase],
        metadata: EpisodeMetadata,
        log_entry: dict | None = None,
    ) -> int | None:
        """Save one episode (a [T] rollout or its T step TensorDicts); returns its index.

        Returns None when ``config.keep_only_successful`` discards it. ``log_entry`` (with
        ``"episode"``: the index or None added) goes to the recording log in the same commit as the
        episode. Raises ValueError, with nothing written, when a step lacks a feature or has the
        wrong dtype, shape or health.
        """
        rollout = stack_steps(steps)
        success = episode_success(rollout)
        frames = episode_frames(rollout, metadata, success, self._features)
        index = None
        if self.config.keep_only_successful and not success:
            self.num_discarded += 1
        else:
            dataset = self._writable_dataset()
            try:
                for frame in frames:
                    dataset.add_frame(frame)
                dataset.save_episode()
            except BaseException:
                dataset.clear_episode_buffer()
                raise
            index = self.num_episodes - 1
        if log_entry is not None:
            self._begin_change()
            append_log(self.config.root, {**log_entry, "episode": index})
        self._uncommitted += 1
        if self._uncommitted >= self.config.commit_every:
            self.commit()
        return index

    def commit(self) -> None:
        """Make every episode and log entry added so far durable (a no-op when nothing changed)."""
        if self._dataset is not None:
            self._dataset.finalize()
            self._dataset = None
        if not self._dirty:
            return
        if self.num_episodes > 0:
            write_exact_quantiles(self.config.root)
        write_commit(self.config.root)
        self._dirty, self._uncommitted = False, 0

    def close(self) -> None:
        """Commit and release the dataset; idempotent."""
        self._open.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    def _begin_change(self) -> None:
        if not self._dirty:
            mark_dirty(self.config.root)
            self._dirty = True

    def _writable_dataset(self) -> LeRobotDataset:
        self._begin_change()
        if self._dataset is None:
            self._dataset = LeRobotDataset.resume(
                self.config.repo_id, root=self.config.root, video_backend=video_backend(), **_WRITE_OPTIONS
            )
        return self._dataset


def _check_matches(root: Path, features: dict[str, dict], fps: int) -> None:
    """Raise ValueError when the dataset at ``root`` was recorded with other features or fps."""
    info = load_info(root)
    stored = {
        name: (feature["dtype"], tuple(feature["shape"]))
        for name, feature in info.features.items()
        if name not in DEFAULT_FEATURES
    }
    wanted = {name: (feature["dtype"], tuple(feature["shape"])) for name, feature in features.items()}
    differing = sorted(name for name in stored.keys() | wanted.keys() if stored.get(name) != wanted.get(name))
    problems = [f"features {differing} differ (recorded by another version of hvla?)"] if differing else []
    if info.fps != fps:
        problems.append(f"it holds {info.fps} fps data, this writer records {fps} fps")
    if problems:
        raise ValueError(f"cannot append to the dataset at {root}: {'; '.join(problems)}")
