"""The configuration of ``recipes/offline_loss.py``."""

from dataclasses import dataclass, field
from pathlib import Path

from hvla.configs import require
from hvla.devices import check_device_flags


@dataclass
class OfflineLossConfig:
    """How well checkpoints fit each condition of a dataset: the BC loss per (joint, weakness) and action group."""

    # A LeRobot dataset with observation.health and meta.* columns.
    data: Path
    # Checkpoints, each NAME=PATH or PATH.
    checkpoint: list[str] = field(default_factory=list)
    # Random frames per condition.
    frames: int = 96
    # Only these degraded joints (-1: healthy; null: all).
    joints: list[int] | None = None
    seed: int = 0
    # Where the checkpoints run: auto (cuda, else mps, else cpu), cpu, cuda, cuda:<index> or mps.
    device: str = "auto"
    # fp32, or bf16 autocast of the checkpoints' forward pass.
    precision: str = "fp32"

    def __post_init__(self) -> None:
        check_device_flags(self.device, self.precision)
        require(self.data.is_dir(), f"--data {self.data}: no dataset directory there")
        require(bool(self.checkpoint), "--checkpoint names no checkpoint: give e.g. --checkpoint \"[base=checkpoints/base]\"")
        require(self.frames >= 1, f"--frames must be >= 1, got {self.frames}")
