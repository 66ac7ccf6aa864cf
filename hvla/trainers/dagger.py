"""Health fine-tuning of a health-blind base, and DAgger rounds over it.

:func:`fine_tune` trains a fresh health-conditioned copy of the base (:meth:`HealthConditionedVLA.from_base`)
on a list of datasets with the BC trainer. :func:`dagger` repeats it: in each round the latest model
drives the same plan with the expert labelling every frame (successful episodes only: after a
failure the expert's waypoint schedule may have moved on while the bowl was never grasped), and a
fresh copy of the base trains on all the data so far, in ``<output>/dagger_round_<i>``.

Under ``torchrun`` rank 0 records each round's episodes while the other processes wait
(``hvla.distributed.main_process_first``); then all of them train.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from hvla.agents.episodes import ExpertLabelledEpisodes, PolicyFirstEpisodes
from hvla.data import TrainingDataset, concat_datasets, open_training_dataset
from hvla.data.caching import expert_labelled_data_root
from hvla.data.collection import EpisodeSpec, ensure_dataset
from hvla.data.relabel import EarlierRelease
from hvla.distributed import current_world, main_process_first
from hvla.envs import EnvBackend
from hvla.modules import HealthConditionedVLA
from hvla.objectives import out_of_range_targets
from hvla.trainers.bc import TrainConfig, TrainResult, train


@dataclass
class MethodConfig:
    """What fine-tuning adds to the base and trains (the default: the health-gated residual method)."""

    # Parameter groups to train (HealthConditionedVLA.parameter_groups()).
    trainable: tuple[str, ...] = ("health_projector", "health_residual")
    # Add the health-gated residual on the head's chunk (zero when healthy).
    health_residual: bool = True
    # Projector f(h) - f(1): the healthy input is exactly the base's.
    healthy_anchored: bool = True

    def __post_init__(self) -> None:
        self.trainable = tuple(self.trainable)
        if not self.trainable:
            raise ValueError("--method.trainable names no parameter group")
        if "health_residual" in self.trainable and not self.health_residual:
            raise ValueError("--method.trainable health_residual needs the residual: add --method.health_residual true")


@dataclass
class DaggerConfig:
    """DAgger rounds after the first fine-tuning."""

    # Rounds of recording the latest model's rollouts with expert labels and retraining on all data.
    rounds: int = 2
    # Probability that a chunk of a recorded rollout is executed from the expert instead of the model.
    expert_share: float = 0.5
    # Keep the model's own episode where it succeeds alone; expert labels only where it fails.
    policy_first: bool = False

    def __post_init__(self) -> None:
        if self.rounds < 0:
            raise ValueError(f"--dagger.rounds must be >= 0, got {self.rounds}")
        if not 0.0 <= self.expert_share <= 1.0:
            raise ValueError(f"--dagger.expert_share is a probability in [0, 1], got {self.expert_share}")
        if self.policy_first and self.rounds == 0:
            raise ValueError("--dagger.policy_first sets DAgger rounds: add --dagger.rounds N (N >= 1)")


def describe_action_range(base: HealthConditionedVLA, dataset, name: str) -> str:
    """The share of ``dataset``'s frames per degraded joint whose action the base's statistics would clip."""
    outside = out_of_range_targets(base, dataset)
    shares = ", ".join(f"{joint}: {share:.0%}" for joint, share in outside.items())
    return f"{name}: frames with actions outside the base's q01/q99, by degraded joint (-1: healthy): {shares}"


def fine_tune(
    base: Path, datasets: Sequence, method: MethodConfig, train_config: TrainConfig, output: Path, logger_type: str = "csv"
) -> TrainResult:
    """A fresh health-conditioned copy of ``base`` trained on ``datasets`` (resumes in ``output``).

    The frozen head keeps the normalisation statistics the base was trained with; the new modules'
    initial weights follow ``train_config.seed``, whatever state torch's RNG was left in.
    """
    torch.manual_seed(train_config.seed)
    policy = HealthConditionedVLA.from_base(
        base, healthy_anchored=method.healthy_anchored, health_residual=method.health_residual
    )
    dataset = concat_datasets(datasets)
    result = train(policy, dataset, train_config, output, trainable=method.trainable, logger_type=logger_type)
    if current_world().is_main:
        print(
            f"fine-tuned {result.steps} steps ({', '.join(method.trainable)}) on {len(dataset)} frames, "
            f"{result.losses()}"
        )
    return result


def dagger(
    base: Path,
    data: TrainingDataset,
    plan: list[EpisodeSpec],
    first: TrainResult,
    method: MethodConfig,
    config: DaggerConfig,
    train_config: TrainConfig,
    output: Path,
    workers: int = 1,
    logger_type: str = "csv",
    replay: Sequence[TrainingDataset] = (),
    backend: EnvBackend = EnvBackend(),
    release: EarlierRelease | None = None,
) -> TrainResult:
    """``config.rounds`` DAgger rounds after ``first`` (the model trained on ``data`` and ``replay``), the
    rollouts played on ``backend`` and read with ``release`` (``hvla.data.relabel``); returns the last.

    Every round trains on ``data``, the ``replay`` datasets (e.g. healthy demonstrations) and all rounds' rollouts.
    """
    base_model = HealthConditionedVLA.from_pretrained(base)
    datasets = [data, *replay]
    result = first
    for round_index in range(1, config.rounds + 1):
        # Where the driving model runs (its inference) and the simulator it drives.
        playing = {"device": train_config.device, "precision": train_config.precision, "backend": backend}
        labelled = ExpertLabelledEpisodes(result.model_dir, config.expert_share, **playing)
        episodes = PolicyFirstEpisodes(result.model_dir, fallback=labelled, **playing) if config.policy_first else labelled
        root = expert_labelled_data_root(data.root, result.model_dir, config.expert_share, config.policy_first)
        with main_process_first():
            datasets.append(open_training_dataset(ensure_dataset(root, plan, episodes, workers=workers), release=release))
        if current_world().is_main:
            print(describe_action_range(base_model, datasets[-1], str(root)))
        result = fine_tune(base, datasets, method, train_config, output / f"dagger_round_{round_index}", logger_type)
    return result
