"""The configuration of ``recipes/failure_modes.py``: who plays, which episodes, where the outcomes go."""

from dataclasses import dataclass, field
from pathlib import Path

from torchrl.envs import Transform

from hvla.configs import check_episode_selection, require
from hvla.envs import MAX_EPISODE_STEPS, NUM_TASKS, PAPER_WEAKNESS_LEVELS, EnvBackend
from hvla.envs.refine import PrivilegedState
from hvla.envs.tasks import EVAL_INIT_STATES
from hvla.evaluation.grid import Condition, paper_conditions
from hvla.evaluation.outcomes import OracleRelease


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
    # A diagnostic (> 0): open the gripper once the raised object is within this distance (m, xy) of its
    # support's centre and oracle_release_height (m) above it, whatever the agent commands (OracleRelease).
    oracle_release_radius: float = 0.0
    oracle_release_height: float = 0.05

    def __post_init__(self) -> None:
        require(self.agent == "expert" or (Path(self.agent) / "config.json").is_file(),
                f"--agent {self.agent}: neither 'expert' nor a checkpoint directory (no config.json there)")
        check_episode_selection(self.tasks, self.joints, self.levels, self.episodes, self.first_init_state,
                                self.max_episode_steps)
        require(self.oracle_release_radius >= 0, f"--oracle_release_radius must be >= 0, got {self.oracle_release_radius}")
        require(self.oracle_release_height > 0, f"--oracle_release_height must be > 0, got {self.oracle_release_height}")

    def observers(self) -> list[Transform]:
        """What each episode is played over: the privileged state, and the oracle release when asked for."""
        if self.oracle_release_radius == 0:
            return [PrivilegedState()]
        return [PrivilegedState(), OracleRelease(self.oracle_release_radius, self.oracle_release_height)]

    def conditions(self) -> list[Condition]:
        return paper_conditions(self.joints, self.levels) if self.joints else [Condition()]
