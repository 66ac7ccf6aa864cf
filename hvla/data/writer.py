"""Record TorchRL rollouts as episodes of a LeRobot v3 dataset."""

from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from types import TracebackType
from typing import Self

from lerobot.datasets import LeRobotDataset, VideoEncodingManager
from lerobot.datasets.io_utils import load_info
from lerobot.datasets.utils import INFO_PATH
from lerobot.utils.constants import DEFAULT_FEATURES
from tensordict import TensorDictBase

from hvla.data.configuration import RecordingConfig
from hvla.data.features import EpisodeMetadata, dataset_features, episode_frames, episode_success, stack_steps
from hvla.data.stats import write_exact_quantiles

#: Streaming encoding turns frames into video as they are added; an unbounded queue (0) because
#: a whole buffered episode is added at once and LeRobot drops frames when its queue is full.
_WRITE_OPTIONS = {"streaming_encoding": True, "encoder_queue_maxsize": 0}


class EpisodeWriter:
    """Appends whole episodes to the dataset at ``config.root``, creating it on first use.

    Use it as a context manager (or call ``close``): closing, also on an exception or a
    KeyboardInterrupt, finalizes the dataset and writes exact quantiles, so every episode saved so
    far stays readable. An episode is validated whole before any of it is written, and is saved
    whole or not at all.
    """

    def __init__(self, config: RecordingConfig):
        self.config = config
        self._features = dataset_features(config.image_size, config.use_videos)
        self.num_discarded = 0
        self._dataset = _open_dataset(config, self._features)
        self._open = ExitStack()
        self._open.callback(self._write_quantiles)
        self._open.enter_context(VideoEncodingManager(self._dataset))

    @property
    def num_episodes(self) -> int:
        """Episodes in the dataset, including those of earlier sessions."""
        return self._dataset.meta.total_episodes

    def add_episode(
        self, steps: TensorDictBase | Sequence[TensorDictBase], metadata: EpisodeMetadata
    ) -> int | None:
        """Save one episode (a [T] rollout or its T step TensorDicts); returns its index.

        Returns None when ``config.keep_only_successful`` discards it. Raises ValueError, with
        nothing written, when a step lacks a feature or has the wrong dtype, shape or health.
        """
        rollout = stack_steps(steps)
        success = episode_success(rollout)
        frames = episode_frames(rollout, metadata, success, self._features)
        if self.config.keep_only_successful and not success:
            self.num_discarded += 1
            return None
        try:
            for frame in frames:
                self._dataset.add_frame(frame)
            self._dataset.save_episode()
        except BaseException:
            self._dataset.clear_episode_buffer()
            raise
        return self.num_episodes - 1

    def close(self) -> None:
        """Finalize the dataset and write exact quantiles; idempotent."""
        self._open.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self._open.__exit__(exc_type, exc, traceback)

    def _write_quantiles(self) -> None:
        if self.num_episodes > 0:
            write_exact_quantiles(self.config.root)


def _open_dataset(config: RecordingConfig, features: dict[str, dict]) -> LeRobotDataset:
    """Resume the dataset at ``config.root`` (checking that it matches) or create it."""
    if not (config.root / INFO_PATH).is_file():
        return LeRobotDataset.create(
            config.repo_id,
            fps=config.fps,
            features=features,
            root=config.root,
            use_videos=config.use_videos,
            **_WRITE_OPTIONS,
        )
    _check_matches(config.root, features, config.fps)
    return LeRobotDataset.resume(config.repo_id, root=config.root, **_WRITE_OPTIONS)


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
