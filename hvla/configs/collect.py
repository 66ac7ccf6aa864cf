"""The configuration of ``recipes/collect.py``: the plan, who plays it, where it is recorded, the simulator."""

from dataclasses import dataclass, field
from pathlib import Path

from hvla.configs import RandomPlanHealth, require
from hvla.data.collection import (
    EpisodeSpec,
    grid_plan,
    healthy_plan,
    paper_plan,
    random_plan,
    with_execution_noise,
)
from hvla.data.configuration import RecordingConfig
from hvla.devices import check_device_flags
from hvla.envs import EnvBackend
from hvla.envs.tasks import TRAIN_INIT_STATES, check_init_states


@dataclass
class CollectRecordingConfig(RecordingConfig):
    """Where and how the episodes are recorded (a LeRobot v3 dataset, resumed when it exists)."""

    # The dataset directory.
    root: Path = Path("outputs/data/expert_paper")


@dataclass
class CollectConfig:
    """Record episodes of the degraded arm into a local LeRobot v3 dataset, from the training init states."""

    # paper (joint x level x 2, plus 50 healthy), grid (task x joint x level), random (random health) or healthy.
    plan: str = "paper"
    # grid plan: episodes per task x joint x level.
    episodes_per_cell: int = 2
    # healthy plan: episodes per task.
    episodes_per_task: int = 5
    # random plan: number of episodes.
    episodes: int = 500
    # random plan: the health distribution its episodes are drawn from (onsets included).
    health: RandomPlanHealth = field(default_factory=RandomPlanHealth)
    # random plan: its seed.
    seed: int = 0
    # Record a checkpoint's rollouts instead of the expert's.
    policy: Path | None = None
    # --policy only: DAgger data: the checkpoint drives (the expert executes a chunk with probability
    # --expert_share) and the expert's action labels every frame; the executed one is kept beside it.
    expert_labels: bool = False
    expert_share: float = 0.5
    # --policy only: where it runs (auto, cpu, cuda, cuda:<i>, mps) and at which precision (fp32, bf16).
    device: str = "auto"
    precision: str = "fp32"
    # The expert ignores health when planning.
    health_blind: bool = False
    # Expert only: DART noise std on the executed actions (action units); the recorded actions stay the expert's.
    execution_noise: float = 0.0
    recording: CollectRecordingConfig = field(default_factory=CollectRecordingConfig)
    env: EnvBackend = field(default_factory=EnvBackend)
    # Processes playing episodes.
    workers: int = 1

    def __post_init__(self) -> None:
        plans = ("paper", "grid", "random", "healthy")
        require(self.plan in plans, f"--plan must be one of {plans}, got {self.plan!r}")
        for name in ("episodes_per_cell", "episodes_per_task", "episodes", "workers"):
            require(getattr(self, name) >= 1, f"--{name} must be >= 1, got {getattr(self, name)}")
        require(0.0 <= self.execution_noise <= 1.0, f"--execution_noise must lie in [0, 1], got {self.execution_noise}")
        require(self.policy is None or not self.execution_noise,
                "--execution_noise perturbs the scripted expert's execution; it does not apply to --policy")
        require(self.policy is None or (self.policy / "config.json").is_file(), f"--policy {self.policy}: no checkpoint there")
        require(self.policy is not None or not self.expert_labels, "--expert_labels labels a policy's rollouts: give --policy too")
        require(0.0 <= self.expert_share <= 1.0, f"--expert_share is a probability, got {self.expert_share}")
        check_device_flags(self.device, self.precision, "")
        height, width = self.recording.image_size
        require(height == width, f"--recording.image_size must be square, got {list(self.recording.image_size)}")
        flag = {"grid": "--episodes_per_cell", "healthy": "--episodes_per_task"}.get(self.plan, "--plan")
        check_init_states([spec.init_state_id for spec in self.build_plan()], "train", flag)

    def build_plan(self) -> list[EpisodeSpec]:
        if self.plan == "paper":
            plan = paper_plan()
        elif self.plan == "grid":
            plan = grid_plan(self.episodes_per_cell)
        elif self.plan == "random":
            plan = random_plan(self.episodes, self.health, TRAIN_INIT_STATES, seed=self.seed)
        else:
            plan = healthy_plan(self.episodes_per_task)
        return with_execution_noise(plan, self.execution_noise)


