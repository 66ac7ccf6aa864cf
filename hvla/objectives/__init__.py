"""Training objectives: L1 chunk behaviour cloning (:mod:`~hvla.objectives.bc`) and chunk-level PPO pieces (:mod:`~hvla.objectives.ppo`)."""

from hvla.objectives.bc import (
    ChunkBCLoss,
    add_bc_targets,
    bc_batch_from_slices,
    chunk_bc_loss,
    chunk_l1_by_condition,
    out_of_range_targets,
)

__all__ = [
    "ChunkBCLoss",
    "add_bc_targets",
    "bc_batch_from_slices",
    "chunk_bc_loss",
    "chunk_l1_by_condition",
    "out_of_range_targets",
]
