"""Training objectives: L1 chunk behaviour cloning."""

from hvla.objectives.bc import add_bc_targets, chunk_bc_loss, chunk_l1_by_condition, out_of_range_targets

__all__ = ["add_bc_targets", "chunk_bc_loss", "chunk_l1_by_condition", "out_of_range_targets"]
