"""Training loops: behaviour cloning (:mod:`~hvla.trainers.bc`), DAgger (:mod:`~hvla.trainers.dagger`) and
on-policy refinement (:mod:`~hvla.trainers.rl`), sharing one checkpoint module (:mod:`~hvla.trainers.checkpointing`)."""

from hvla.trainers.bc import StepBatchSampler, TrainConfig, TrainResult, check_dataset_fits, train
from hvla.trainers.checkpointing import (
    TRAINER_STATE,
    CorruptCheckpointError,
    latest_checkpoint,
    load_policy_weights,
    publish_checkpoint,
)
from hvla.trainers.dagger import DaggerConfig, MethodConfig, dagger, fine_tune
from hvla.trainers.export import export_model
from hvla.trainers.rl import RefineConfig, RefineResult, refine

__all__ = [
    "TRAINER_STATE",
    "CorruptCheckpointError",
    "DaggerConfig",
    "MethodConfig",
    "RefineConfig",
    "RefineResult",
    "StepBatchSampler",
    "TrainConfig",
    "TrainResult",
    "check_dataset_fits",
    "dagger",
    "export_model",
    "fine_tune",
    "latest_checkpoint",
    "load_policy_weights",
    "publish_checkpoint",
    "refine",
    "train",
]
