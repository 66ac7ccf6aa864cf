"""The configuration of ``recipes/pretrain.py``: healthy data, base model, optimiser, evaluation."""

from dataclasses import dataclass, field
from pathlib import Path

from hvla.configs import EvalConfig, dataset_paths, require
from hvla.data import FeatureMap
from hvla.data.collection import EpisodeSpec, healthy_plan, with_execution_noise
from hvla.data.relabel import EarlierRelease
from hvla.envs import EnvBackend
from hvla.envs.tasks import check_init_states
from hvla.trainers.bc import TrainConfig


@dataclass
class HealthyDataConfig:
    """The pretraining data: a healthy dataset, or healthy expert episodes recorded (and cached under outputs/data)."""

    # A healthy LeRobot dataset (null: record one).
    path: Path | None = None
    # More LeRobot datasets trained on beside it (read with --data.features), e.g. DART demonstrations at another
    # noise level recorded by recipes/collect.py; a fresh model's normalisation comes from the first dataset alone.
    extra_paths: tuple[Path, ...] = ()
    # How the dataset at --data.path reads if hvla did not record it (preset: recipes/configs/features/libero.yaml).
    features: FeatureMap = field(default_factory=FeatureMap)
    # Train only on the episodes that succeeded (meta.success), in every dataset: recipes/collect.py keeps failures
    # unless told otherwise, and cloning a failed demonstration teaches its failure.
    successful_only: bool = True
    # Relabel the gripper open on the frames just before each release where the hand is already within release.radius
    # (m, xy) and release.height (m) of its release point, in every dataset (hvla/data/relabel.py; radius 0: as recorded).
    release: EarlierRelease = field(default_factory=EarlierRelease)
    # When recording: clean demonstrations per task (init states 0..).
    episodes_per_task: int = 30
    # When recording: also this many per task with DART noise on the executed actions (labels stay the expert's).
    noisy_episodes_per_task: int = 0
    # Std of that noise, in action units.
    execution_noise: float = 0.3

    def __post_init__(self) -> None:
        require(self.path is not None or self.features == FeatureMap(),
                "--data.features maps a dataset given with --data.path; the data recorded without it is hvla's own")
        self.extra_paths = dataset_paths(self.extra_paths, "--data.extra_paths")
        require(self.episodes_per_task >= 1, f"--data.episodes_per_task must be >= 1, got {self.episodes_per_task}")
        require(self.noisy_episodes_per_task >= 0,
                f"--data.noisy_episodes_per_task must be >= 0, got {self.noisy_episodes_per_task}")
        require(0.0 <= self.execution_noise <= 1.0, f"--data.execution_noise must lie in [0, 1], got {self.execution_noise}")
        check_init_states([s.init_state_id for s in healthy_plan(self.episodes_per_task)], "train", "--data.episodes_per_task")
        check_init_states(
            [s.init_state_id for s in healthy_plan(self.noisy_episodes_per_task)], "train", "--data.noisy_episodes_per_task"
        )

    def plan(self) -> list[EpisodeSpec]:
        """Clean demonstrations, plus DART episodes of the same init states."""
        noisy = with_execution_noise(healthy_plan(self.noisy_episodes_per_task), self.execution_noise)
        return healthy_plan(self.episodes_per_task) + noisy


@dataclass
class PretrainTrainConfig(TrainConfig):
    """The CPU pretraining run (all parameters)."""

    # Optimiser steps.
    steps: int = 3000


@dataclass
class PretrainEvalConfig(EvalConfig):
    """The base's healthy success on evaluation init states."""

    # Degraded joints of the grid (empty: healthy only).
    joints: tuple[int, ...] = ()
    # Episodes per task (0 skips the evaluation).
    episodes_per_cell: int = 5
    # Episode k starts from init state first_init_state + k (the evaluation split: 30..49).
    first_init_state: int = 40


@dataclass
class PretrainConfig:
    """Pretrain the health-blind base policy on healthy expert demonstrations."""

    data: HealthyDataConfig = field(default_factory=HealthyDataConfig)
    # Start from this base model (weights and normalisation; null: a fresh compact model).
    init: Path | None = None
    train: PretrainTrainConfig = field(default_factory=PretrainTrainConfig)
    # The simulator that records the demonstrations and plays the evaluation (--env.name libero: LIBERO-Spatial).
    env: EnvBackend = field(default_factory=EnvBackend)
    eval: PretrainEvalConfig = field(default_factory=PretrainEvalConfig)
    # Where the run goes (the model: <output>/model).
    output: Path = Path("outputs/pretrain")
    # Also copy the trained model here, replacing what the directory held (e.g. checkpoints/base).
    export: Path | None = None
    # Processes recording episodes.
    workers: int = 2
    # Torch threads for training.
    threads: int = 2
    # TorchRL logger: csv, tensorboard, wandb, ...
    logger: str = "csv"

    def __post_init__(self) -> None:
        require(self.workers >= 1, f"--workers must be >= 1, got {self.workers}")
        require(self.threads >= 1, f"--threads must be >= 1, got {self.threads}")
        require(self.init is None or (self.init / "config.json").is_file(),
                f"--init {self.init}: no checkpoint there (missing config.json)")
