"""Configuration of episode recording."""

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

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        self.image_size = tuple(self.image_size)
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            raise ValueError(f"image_size must be (height, width) > 0, got {self.image_size}")
