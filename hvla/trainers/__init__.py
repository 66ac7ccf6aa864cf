"""Training loops: behaviour cloning (:mod:`~hvla.trainers.bc`), DAgger (:mod:`~hvla.trainers.dagger`) and
on-policy refinement (:mod:`~hvla.trainers.rl`), sharing one checkpoint module (:mod:`~hvla.trainers.checkpointing`)."""

from hvla.trainers.bc import StepBatchSampler, TrainConfig, TrainResult, train
from hvla.trainers.checkpointing import TRAINER_STATE, latest_checkpoint, load_policy_weights, publish_checkpoint
from hvla.trainers.rl import RefineConfig, RefineResult, refine

__all__ = [
    "TRAINER_STATE",
    "RefineConfig",
    "RefineResult",
    "StepBatchSampler",
    "TrainConfig",
    "TrainResult",
    "latest_checkpoint",
    "load_policy_weights",
    "publish_checkpoint",
    "refine",
    "train",
]
