"""The configuration of ``recipes/teleop.py``: where the session records, which task and init state, what health."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hvla.agents.teleop import MOUSE_SENSITIVITY, TeleopConfig
from hvla.configs import require
from hvla.envs.tasks import INIT_STATES_PER_TASK, NUM_TASKS
from hvla.health import NUM_JOINTS, health_from_weakness, validate_health


@dataclass
class TeleopRecipeConfig:
    """Teleoperate the degraded arm with mouse and keyboard and record the episodes (the paper's interface)."""

    # The dataset directory (created, or appended to).
    root: Path | None = None
    # The task of the episodes (0..9).
    task: int = 0
    # The init state of the first episode (each save moves on by one).
    init_state: int = 0
    # The health vector, J0 first, e.g. "[1, 0.5, 1, 1, 1, 1, 1]" (null: healthy, or --joint with --weakness).
    health: tuple[float, ...] | None = None
    # The one degraded joint 0..6 (with --weakness).
    joint: int | None = None
    # The paper's w = 1 - h of --joint.
    weakness: float | None = None
    # Camera resolution (the paper: 256).
    image_size: int = 128
    # Action units per pixel of mouse motion per tick.
    mouse_sensitivity: float = MOUSE_SENSITIVITY

    def __post_init__(self) -> None:
        require(self.root is not None, "--root is required: the dataset directory the episodes go to")
        require(0 <= self.task < NUM_TASKS, f"--task must lie in 0..{NUM_TASKS - 1}, got {self.task}")
        require(0 <= self.init_state < INIT_STATES_PER_TASK,
                f"--init_state must lie in 0..{INIT_STATES_PER_TASK - 1}, got {self.init_state}")
        require(self.health is None or (self.joint is None and self.weakness is None),
                "give either --health or --joint with --weakness, not both")
        require((self.joint is None) == (self.weakness is None), "--joint and --weakness go together")
        require(self.image_size >= 16, f"--image_size must be >= 16, got {self.image_size}")
        require(self.mouse_sensitivity > 0, f"--mouse_sensitivity must be > 0, got {self.mouse_sensitivity}")
        self.health_vector()  # a bad --health or --joint/--weakness fails here, naming the flag

    def health_vector(self) -> np.ndarray:
        if self.joint is not None:
            return health_from_weakness(self.joint, self.weakness)
        return np.ones(NUM_JOINTS) if self.health is None else validate_health(self.health, "--health")

    def session(self) -> TeleopConfig:
        """The library's session settings."""
        return TeleopConfig(
            root=self.root, task_id=self.task, init_state_id=self.init_state, health=self.health_vector(),
            image_size=self.image_size, mouse_sensitivity=self.mouse_sensitivity,
        )
