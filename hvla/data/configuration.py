"""Configuration of episode recording and of reading datasets hvla did not record, and the video decoder hvla asks LeRobot for."""

import functools
import importlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch

from hvla.data.features import CAMERA_FEATURES, POLICY_FEATURES
from hvla.keys import ACTION_DIM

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


@dataclass
class FeatureMap:
    """How a LeRobot dataset reads as the features a health-conditioned policy reads (``POLICY_FEATURES``).

    ``rename_map`` has the form and direction of LeRobot's own (``lerobot-train --rename_map``):
    dataset feature -> hvla feature; a feature it does not name keeps its name. The gripper action
    is mapped affinely from the dataset's open/close values to hvla's (-1 open, +1 close). A dataset
    without ``observation.health`` reads as healthy (ones). The defaults read hvla's own datasets;
    ``libero()`` (``recipes/configs/features/libero.yaml``) reads LeRobot's LIBERO datasets.
    """

    # Dataset feature -> hvla feature, e.g. {"observation.images.image": "observation.images.agentview"}.
    rename_map: dict[str, str] = field(default_factory=dict)
    # The dataset's gripper action that opens the gripper (hvla and LIBERO: -1).
    gripper_open: float = -1.0
    # The dataset's gripper action that closes the gripper (hvla and LIBERO: +1).
    gripper_close: float = 1.0
    # Resize both cameras to this square size, antialiased (null: as stored, which must be the size the model reads).
    image_size: int | None = None

    def __post_init__(self) -> None:
        self.rename_map = dict(self.rename_map)
        targets = list(self.rename_map.values())
        unknown = sorted({target for target in targets if target not in POLICY_FEATURES})
        if unknown:
            raise ValueError(
                f"--data.features.rename_map maps onto {unknown}, which the policy does not read; "
                f"it reads {list(POLICY_FEATURES)}"
            )
        repeated = sorted({target for target in targets if targets.count(target) > 1})
        if repeated:
            raise ValueError(f"--data.features.rename_map maps several dataset features onto {repeated}")
        if self.gripper_open == self.gripper_close:
            raise ValueError(
                f"--data.features.gripper_open and --data.features.gripper_close must differ, both are {self.gripper_open}"
            )
        if self.image_size is not None and self.image_size < 1:
            raise ValueError(f"--data.features.image_size must be >= 1 or null, got {self.image_size}")

    @classmethod
    def libero(cls) -> "FeatureMap":
        """LeRobot's LIBERO datasets: ``observation.images.image`` is the agentview camera and
        ``observation.images.wrist_image`` the wrist camera (256x256, rotated 180 degrees as hvla's
        LIBERO backend renders them); ``observation.state`` (eef position, axis-angle, finger qpos)
        and ``action`` (gripper -1 open, +1 close) already have hvla's layout and convention."""
        return cls(
            rename_map={
                "observation.images.image": CAMERA_FEATURES["agentview"],
                "observation.images.wrist_image": CAMERA_FEATURES["wrist"],
            }
        )

    def source(self, name: str) -> str:
        """The dataset feature that reads as hvla's feature ``name``."""
        return next((source for source, target in self.rename_map.items() if target == name), name)

    def gripper_to_hvla(self, action: torch.Tensor) -> torch.Tensor:
        """Actions [..., 7] with the gripper dim in hvla's convention (exactly unchanged under the defaults)."""
        scale = 2.0 / (self.gripper_close - self.gripper_open)
        action = action.clone()
        action[..., ACTION_DIM - 1] = action[..., ACTION_DIM - 1] * scale + (-1.0 - scale * self.gripper_open)
        return action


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
