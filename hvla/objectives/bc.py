"""L1 behaviour cloning on the normalised 8-step action chunk, masking padded steps.

TorchRL's ``BCLoss`` does exactly this once its keys point at the normalised chunk: the policy
writes its prediction at ``NORMALIZED_CHUNK_KEY`` and the batch carries the dataset chunk,
normalised with the policy's own BOUNDS_Q99 statistics, at the same key (``add_bc_targets``).
"""

import pandas as pd
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from tensordict import TensorDictBase
from torchrl.objectives import BCLoss

from hvla.data.features import META_DEGRADED_JOINT
from hvla.keys import ACTION_IS_PAD_KEY, ACTION_KEY
from hvla.modules import NORMALIZED_CHUNK_KEY, HealthConditionedVLA


def chunk_bc_loss(policy: HealthConditionedVLA) -> BCLoss:
    """``BCLoss`` (L1, mean over unpadded chunk steps and action dims) on ``policy``'s normalised chunk."""
    loss = BCLoss(policy, loss_function="l1")
    loss.set_keys(action=NORMALIZED_CHUNK_KEY, pad_mask=ACTION_IS_PAD_KEY)
    return loss


def add_bc_targets(batch: TensorDictBase, policy: HealthConditionedVLA, clip: bool = True) -> TensorDictBase:
    """Write the normalised dataset chunk (from ``"action"`` [B, C, 7]) where the loss reads its target
    (``clip=False``: actions beyond the policy's statistics keep their size)."""
    batch.set(NORMALIZED_CHUNK_KEY, policy.normalize_action(batch.get(ACTION_KEY), clip))
    return batch


def out_of_range_targets(policy: HealthConditionedVLA, dataset: LeRobotDataset) -> pd.Series:
    """Share of frames whose action lies outside ``policy``'s q01/q99 (a target the clip would cut),
    by ``meta.degraded_joint`` (-1 healthy): how much of a fine-tuning set a frozen head's statistics lose."""
    frames = dataset.hf_dataset.select_columns([ACTION_KEY, META_DEGRADED_JOINT]).with_format("torch")[:]
    outside = (policy.normalize_action(frames[ACTION_KEY], clip=False).abs() > 1).any(-1)
    return pd.Series(outside.numpy()).groupby(frames[META_DEGRADED_JOINT].numpy()).mean().rename("outside q01/q99")
