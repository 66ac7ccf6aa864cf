"""The configuration of ``recipes/failure_modes.py``: who plays, which episodes, where the outcomes go."""

from dataclasses import dataclass, field
from pathlib import Path

from hvla.configs import require
from hvla.envs import MAX_EPISODE_STEPS, NUM_TASKS, PAPER_WEAKNESS_LEVELS, EnvBackend
from hvla.envs.tasks import EVAL_INIT_STATES, INIT_STATES_PER_TASK
from hvla.evaluation.grid import Condition, paper_conditions
from hvla.health import NUM_JOINTS


@dataclass
class FailureModesConfig:
    """Play a checkpoint (or the scripted expert) and name where each episode's target object ended."""

    # A checkpoint directory, or "expert" for the health-aware scripted expert.
    agent: str = "expert"
    tasks: list[int] = field(default_factory=lambda: list(range(NUM_TASKS)))
    # Degraded joints, each at every --levels (the paper's conditions); empty: healthy episodes only.
    joints: list[int] = field(default_factory=list)
    levels: list[float] = field(default_factory=lambda: list(PAPER_WEAKNESS_LEVELS))
    # Episodes per task and condition; episode k starts from init state first_init_state + k.
    episodes: int = 4
    first_init_state: int = EVAL_INIT_STATES[0]
    seed: int = 0
    max_episode_steps: int = MAX_EPISODE_STEPS
    # The CSV of one row per episode (written anew).
    out: Path = Path("outputs/failure_modes/outcomes.csv")
    env: EnvBackend = field(default_factory=EnvBackend)

    def __post_init__(self) -> None:
        require(self.agent == "expert" or (Path(self.agent) / "config.json").is_file(),
                f"--agent {self.agent}: neither 'expert' nor a checkpoint directory (no config.json there)")
        bad_tasks = [t for t in self.tasks if t not in range(NUM_TASKS)]
        require(bool(self.tasks) and not bad_tasks, f"--tasks must be task ids in 0..{NUM_TASKS - 1}, got {self.tasks}")
        bad_joints = [j for j in self.joints if j not in range(NUM_JOINTS)]
        require(not bad_joints, f"--joints must be joint ids in 0..{NUM_JOINTS - 1}, got {bad_joints}")
        require(all(0.0 <= w <= 1.0 for w in self.levels), f"--levels must lie in [0, 1], got {self.levels}")
        require(self.episodes >= 1, f"--episodes must be >= 1, got {self.episodes}")
        require(0 <= self.first_init_state < INIT_STATES_PER_TASK,
                f"--first_init_state must lie in 0..{INIT_STATES_PER_TASK - 1}, got {self.first_init_state}")
        require(self.max_episode_steps >= 1, f"--max_episode_steps must be >= 1, got {self.max_episode_steps}")

    def conditions(self) -> list[Condition]:
        return paper_conditions(self.joints, self.levels) if self.joints else [Condition()]
