"""The configuration of ``recipes/bc_finetune.py``: data plan, method, optimiser, DAgger, evaluation."""

from dataclasses import dataclass, field
from pathlib import Path

from hvla.configs import EvalConfig, RandomPlanHealth, dataset_paths, require
from hvla.data import FeatureMap
from hvla.data.collection import (
    EpisodeSpec,
    grid_plan,
    healthy_plan,
    random_plan,
    with_execution_noise,
)
from hvla.data.relabel import EarlierRelease
from hvla.envs import EnvBackend
from hvla.envs.tasks import TRAIN_INIT_STATES, check_init_states
from hvla.trainers.bc import TrainConfig
from hvla.trainers.dagger import DaggerConfig, MethodConfig

#: The health-blind base shipped in the repository.
SHIPPED_BASE = Path(__file__).resolve().parents[2] / "checkpoints" / "base"


@dataclass
class FinetuneDataConfig:
    """The fine-tuning data: a dataset, or a plan recorded (and cached under outputs/data) with the expert."""

    # A LeRobot fine-tuning dataset (null: record the plan below).
    path: Path | None = None
    # More LeRobot datasets trained on beside it, in the first training and in every DAgger round (read with
    # --data.features), e.g. the random plan recorded once more with another seed by recipes/collect.py.
    extra_paths: tuple[Path, ...] = ()
    # How the dataset at --data.path reads if hvla did not record it (preset: recipes/configs/features/libero.yaml).
    features: FeatureMap = field(default_factory=FeatureMap)
    # When recording: episodes per task x joint x paper weakness level (init states 0..).
    episodes_per_cell: int = 1
    # When recording: healthy episodes per task (init states 20..).
    healthy_per_task: int = 5
    # When recording: every episode once more with this DART noise std on the executed actions (labels stay the expert's).
    execution_noise: float = 0.0
    # When recording: the base plays each episode and the expert demonstrates only those it fails.
    policy_first: bool = False
    # When recording: also this many episodes with health drawn from --data.health (DAgger replays them too).
    random_episodes: int = 0
    # The random episodes' health: multi-joint, continuous weakness, onsets (hvla.envs.HealthDistribution).
    health: RandomPlanHealth = field(default_factory=RandomPlanHealth)
    # The random episodes' seed (tasks, init states and health draws).
    random_seed: int = 0
    # Healthy demonstrations per task (init states 0..: the base's pretraining plan, cached as pretrain.py caches it)
    # replayed in every training run and DAgger round, so a trained head keeps the healthy arm the base had (0: none).
    healthy_replay_per_task: int = 0
    # Relabel the gripper open just before each release in every dataset, DAgger rounds' too (hvla/data/relabel.py):
    # give the base's pretraining value, so the fine-tune does not teach back the release the base unlearned.
    release: EarlierRelease = field(default_factory=EarlierRelease)

    def __post_init__(self) -> None:
        require(self.path is not None or self.features == FeatureMap(),
                "--data.features maps a dataset given with --data.path; the data recorded without it is hvla's own")
        self.extra_paths = dataset_paths(self.extra_paths, "--data.extra_paths")
        require(self.episodes_per_cell >= 1, f"--data.episodes_per_cell must be >= 1, got {self.episodes_per_cell}")
        require(self.healthy_per_task >= 0, f"--data.healthy_per_task must be >= 0, got {self.healthy_per_task}")
        require(0.0 <= self.execution_noise <= 1.0, f"--data.execution_noise must lie in [0, 1], got {self.execution_noise}")
        require(
            not (self.policy_first and self.execution_noise),
            "--data.execution_noise perturbs the scripted expert; --data.policy_first records the base's own episodes",
        )
        check_init_states([s.init_state_id for s in grid_plan(self.episodes_per_cell)], "train", "--data.episodes_per_cell")
        check_init_states([s.init_state_id for s in self._healthy_plan()], "train", "--data.healthy_per_task")
        require(self.random_episodes >= 0, f"--data.random_episodes must be >= 0, got {self.random_episodes}")
        require(self.healthy_replay_per_task >= 0,
                f"--data.healthy_replay_per_task must be >= 0, got {self.healthy_replay_per_task}")
        check_init_states([s.init_state_id for s in self.replay_plan()], "train", "--data.healthy_replay_per_task")

    def _healthy_plan(self) -> list[EpisodeSpec]:
        return healthy_plan(self.healthy_per_task, first_init_state=20)

    def replay_plan(self) -> list[EpisodeSpec]:
        """The healthy demonstrations replayed beside the fine-tuning data."""
        return healthy_plan(self.healthy_replay_per_task)

    def random_specs(self) -> list[EpisodeSpec]:
        """The random episodes, from the training split."""
        return random_plan(self.random_episodes, self.health, TRAIN_INIT_STATES, seed=self.random_seed) if self.random_episodes else []

    def clean_plan(self) -> list[EpisodeSpec]:
        """Every task x joint x paper level, the healthy episodes and the random ones (what DAgger rounds replay)."""
        return grid_plan(self.episodes_per_cell) + self._healthy_plan() + self.random_specs()

    def plan(self) -> list[EpisodeSpec]:
        """The clean plan, and with ``execution_noise`` each of its episodes once more with that DART noise."""
        clean = self.clean_plan()
        return clean + with_execution_noise(clean, self.execution_noise) if self.execution_noise else clean


@dataclass
class FinetuneTrainConfig(TrainConfig):
    """The CPU fine-tuning run; targets beyond the base's q01/q99 stay unclipped (a weak joint needs larger commands)."""

    # Optimiser steps.
    steps: int = 600
    # Peak learning rate (AdamW).
    lr: float = 1e-3
    # Linear warm-up steps.
    warmup_steps: int = 50
    # Clip normalised action targets to [-1, 1] (the paper's method does).
    clip_action_targets: bool = False


@dataclass
class BCFinetuneConfig:
    """Fine-tune a health-conditioned policy from a health-blind base, then evaluate both."""

    # The health-blind base checkpoint (default: the one shipped in checkpoints/base).
    base: Path = SHIPPED_BASE
    data: FinetuneDataConfig = field(default_factory=FinetuneDataConfig)
    method: MethodConfig = field(default_factory=MethodConfig)
    train: FinetuneTrainConfig = field(default_factory=FinetuneTrainConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    # The simulator that records, drives DAgger and plays the evaluation (--env.name libero: LIBERO-Spatial,
    # with a LIBERO base).
    env: EnvBackend = field(default_factory=EnvBackend)
    eval: EvalConfig = field(default_factory=EvalConfig)
    # Where the model, its DAgger rounds and the evaluation go.
    output: Path = Path("outputs/finetune")
    # Processes recording episodes.
    workers: int = 2
    # Torch threads for training.
    threads: int = 2
    # TorchRL logger: csv, tensorboard, wandb, ...
    logger: str = "csv"

    def __post_init__(self) -> None:
        require(self.workers >= 1, f"--workers must be >= 1, got {self.workers}")
        require(self.threads >= 1, f"--threads must be >= 1, got {self.threads}")
