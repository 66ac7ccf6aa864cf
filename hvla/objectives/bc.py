"""L1 behaviour cloning on the normalised 8-step action chunk, masking padded steps.

TorchRL's ``BCLoss`` does exactly this once its keys point at the normalised chunk: the policy
writes its prediction at ``NORMALIZED_CHUNK_KEY`` and the batch carries the dataset chunk,
normalised with the policy's own BOUNDS_Q99 statistics, at the same key (``add_bc_targets``).
"""

from tensordict import TensorDictBase
from torchrl.objectives import BCLoss

from hvla.keys import ACTION_IS_PAD_KEY, ACTION_KEY
from hvla.modules import NORMALIZED_CHUNK_KEY, HealthConditionedVLA


def chunk_bc_loss(policy: HealthConditionedVLA) -> BCLoss:
    """``BCLoss`` (L1, mean over unpadded chunk steps and action dims) on ``policy``'s normalised chunk."""
    loss = BCLoss(policy, loss_function="l1")
    loss.set_keys(action=NORMALIZED_CHUNK_KEY, pad_mask=ACTION_IS_PAD_KEY)
    return loss


def add_bc_targets(batch: TensorDictBase, policy: HealthConditionedVLA) -> TensorDictBase:
    """Write the normalised dataset chunk (from ``"action"`` [B, C, 7]) where the loss reads its target."""
    batch.set(NORMALIZED_CHUNK_KEY, policy.normalize_action(batch.get(ACTION_KEY)))
    return batch
