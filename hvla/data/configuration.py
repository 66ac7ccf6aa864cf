"""Configuration of episode recording, and the video decoder hvla asks LeRobot for."""

import functools
import importlib
import logging
from dataclasses import dataclass
from pathlib import Path

#: LeRobot wants a repo id even for a local dataset; nothing here ever talks to the hub.
DEFAULT_REPO_ID = "hvla/local"


@dataclass
class RecordingConfig:
    """Where and how episodes are recorded as a LeRobot v3 dataset.

    ``root`` is created on first use and resumed (appended to) afterwards. ``use_videos`` stores
    the cameras as AV1 videos encoded while frames are added (fast to write and to read back with
    action chunks); ``False`` stores PNG images in the parquet files instead.
    """

    root: Path
    repo_id: str = DEFAULT_REPO_ID
    fps: int = 20
    #: Camera (height, width).
    image_size: tuple[int, int] = (128, 128)
    use_videos: bool = True
    #: Discard episodes whose steps never report ``("next", "success")``.
    keep_only_successful: bool = False
    #: Episodes per commit: a killed recording loses at most the episodes since the last one
    #: (its log forgets them too, so a re-run plays them again). Each commit finalizes the dataset
    #: and starts new data and video files (see ``hvla.data.commits``).
    commit_every: int = 10

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        self.image_size = tuple(self.image_size)
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            raise ValueError(f"image_size must be (height, width) > 0, got {self.image_size}")
        if self.commit_every < 1:
            raise ValueError(f"commit_every must be >= 1 episode, got {self.commit_every}")


@functools.cache
def video_backend() -> str:
    """LeRobot's video decoder: torchcodec when it loads, else PyAV, said in one line instead of a traceback."""
    try:
        importlib.import_module("torchcodec")
        return "torchcodec"
    except (ImportError, OSError, RuntimeError):
        logging.getLogger(__name__).warning(
            "torchcodec cannot load FFmpeg's shared libraries (Debian: apt-get install ffmpeg); decoding videos with PyAV"
        )
        return "pyav"
