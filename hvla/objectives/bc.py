"""L1 behaviour cloning on the normalised 8-step action chunk, masking padded steps.

TorchRL's ``BCLoss`` does exactly this once its keys point at the normalised chunk: the policy
writes its prediction at ``NORMALIZED_CHUNK_KEY`` and the batch carries the dataset chunk,
normalised with the policy's own BOUNDS_Q99 statistics, at the same key (``add_bc_targets``).
Batches come from a LeRobot dataset (chunks already built) or from a replay buffer sampled with
TorchRL's ``SliceSampler`` (``bc_batch_from_slices`` builds the chunks).
"""

import numpy as np
import pandas as pd
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch.utils.data import Subset
from torchrl.objectives import BCLoss

from hvla.data.features import META_DEGRADED_JOINT, META_WEAKNESS
from hvla.data.reading import TrainingDataset, batch_to_tensordict, make_dataloader
from hvla.keys import ACTION_IS_PAD_KEY, ACTION_KEY
from hvla.modules import NORMALIZED_CHUNK_KEY, HealthConditionedVLA


class ChunkBCLoss(BCLoss):
    """``BCLoss`` that names the missing target (and the helper that writes it) instead of failing inside torch."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key, helper in ((self.tensor_keys.action, "add_bc_targets"), (self.tensor_keys.pad_mask, "bc_batch_from_slices")):
            if key not in tensordict.keys(include_nested=True):
                raise KeyError(
                    f"the BC batch has no {key!r}: build it with hvla.objectives.{helper} "
                    "(add_bc_targets for chunked LeRobot batches, bc_batch_from_slices for SliceSampler replay-buffer samples)"
                )
        return super().forward(tensordict)


def chunk_bc_loss(policy: HealthConditionedVLA) -> BCLoss:
    """``BCLoss`` (L1, mean over unpadded chunk steps and action dims) on ``policy``'s normalised chunk."""
    loss = ChunkBCLoss(policy, loss_function="l1")
    loss.set_keys(action=NORMALIZED_CHUNK_KEY, pad_mask=ACTION_IS_PAD_KEY)
    return loss


def add_bc_targets(batch: TensorDictBase, policy: HealthConditionedVLA, clip: bool = True) -> TensorDictBase:
    """Write the normalised dataset chunk (from ``"action"`` [B, C, 7]) where the loss reads its target
    (``clip=False``: actions beyond the policy's statistics keep their size)."""
    batch.set(NORMALIZED_CHUNK_KEY, policy.normalize_action(batch.get(ACTION_KEY), clip))
    return batch


def bc_batch_from_slices(
    slices: TensorDictBase,
    policy: HealthConditionedVLA,
    clip: bool = True,
    truncated_key: NestedKey = ("next", "truncated"),
) -> TensorDictBase:
    """The ``[B]`` BC batch of a replay-buffer sample drawn with ``SliceSampler(slice_len=chunk_size, ...)``.

    ``slices`` is the sampler's flat ``[B*C]`` layout: B slices of consecutive frames, each ending
    where ``truncated_key`` is set (the sampler writes it; pass the sampler's own key if it is not
    the default). Each slice gives one row: its first frame, with ``"action"`` the slice's actions
    as a ``[C, 7]`` chunk and ``"action_is_pad"`` set past the slice's end (a slice cut short by its
    episode's end with ``strict_length=False``; padded steps repeat the last action, as LeRobot
    does), then the loss target of :func:`add_bc_targets`. Frames padded by ``pad_output=True``
    (``("collector", "mask")`` False) are dropped first.
    """
    chunk_size = policy.config.head.chunk_size
    mask = slices.get(("collector", "mask"), None)
    if mask is not None:
        slices = slices[mask.reshape(-1)]
    ends = slices.get(truncated_key, None)
    if slices.ndim != 1 or ends is None:
        raise ValueError(
            f"bc_batch_from_slices takes a flat [B*C] SliceSampler sample with {truncated_key!r} marking each slice's "
            f"end, got batch_size {tuple(slices.batch_size)}{'' if ends is not None else f' without {truncated_key!r}'}"
        )
    ends = ends.reshape(-1).nonzero().squeeze(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    lengths = ends - starts + 1
    if lengths.max() > chunk_size:
        raise ValueError(
            f"a slice has {int(lengths.max())} frames but the policy's chunk has {chunk_size}: sample with SliceSampler(slice_len={chunk_size})"
        )
    steps = torch.arange(chunk_size)
    is_pad = steps >= lengths[:, None]
    frames = torch.where(is_pad, ends[:, None], starts[:, None] + steps)  # [B, C]: padded steps repeat the last frame
    batch = slices[starts]
    batch.set(ACTION_KEY, slices.get(ACTION_KEY)[frames])
    batch.set(ACTION_IS_PAD_KEY, is_pad)
    return add_bc_targets(batch, policy, clip)


def out_of_range_targets(policy: HealthConditionedVLA, dataset: TrainingDataset) -> pd.Series:
    """Share of frames whose action lies outside ``policy``'s q01/q99 (a target the clip would cut),
    by ``meta.degraded_joint`` (-1 healthy): how much of a fine-tuning set a frozen head's statistics lose."""
    outside = (policy.normalize_action(dataset.column(ACTION_KEY), clip=False).abs() > 1).any(-1)
    joints = dataset.column(META_DEGRADED_JOINT).reshape(-1)
    return pd.Series(outside.numpy()).groupby(joints.numpy()).mean().rename("outside q01/q99")


#: Action dims per group in ``chunk_l1_by_condition``'s table.
ACTION_GROUPS = {"position": slice(0, 3), "rotation": slice(3, 6), "gripper": slice(6, 7)}


@torch.no_grad()
def chunk_l1_by_condition(
    policy: HealthConditionedVLA, dataset: LeRobotDataset, frames_per_condition: int = 96, seed: int = 0, batch_size: int = 32
) -> pd.DataFrame:
    """The BC loss of ``policy`` (unpadded L1 on unclipped normalised targets) per recorded condition and action group.

    Up to ``frames_per_condition`` random frames (``seed``) of each (``meta.degraded_joint``,
    ``meta.weakness``); one row per condition with the mean L1 of each of ``ACTION_GROUPS``. How well
    a model fits each cell of its fine-tuning data, as opposed to how it does in closed loop.
    """
    missing = [name for name in (META_DEGRADED_JOINT, META_WEAKNESS) if name not in dataset.hf_dataset.column_names]
    if missing:
        raise ValueError(f"dataset {dataset.root} lacks {missing}: record it with hvla.data (EpisodeWriter) to get per-condition losses")
    columns = dataset.hf_dataset.select_columns([META_DEGRADED_JOINT, META_WEAKNESS]).with_format("numpy")[:]
    conditions = pd.DataFrame({
        "joint": columns[META_DEGRADED_JOINT].reshape(-1), "weakness": columns[META_WEAKNESS].reshape(-1).round(3)
    })
    rng = np.random.default_rng(seed)
    picked = np.concatenate([
        rng.choice(group.index.to_numpy(), size=min(frames_per_condition, len(group)), replace=False)
        for _, group in conditions.groupby(["joint", "weakness"])
    ])
    policy.eval()
    device = next(policy.parameters()).device
    errors = []
    for batch in make_dataloader(Subset(dataset, picked.tolist()), batch_size=batch_size, shuffle=False):
        batch = batch_to_tensordict(batch).to(device, non_blocking=True)
        target = policy.normalize_action(batch.get(ACTION_KEY), clip=False)
        prediction = policy(batch.clone())[NORMALIZED_CHUNK_KEY]
        unpadded = (~batch[ACTION_IS_PAD_KEY]).unsqueeze(-1).to(target.dtype)
        errors.append(((prediction - target).abs() * unpadded).sum(-2) / unpadded.sum(-2))  # [B, 7]
    error = torch.cat(errors).cpu().numpy()
    table = conditions.loc[picked].reset_index(drop=True)
    for name, dims in ACTION_GROUPS.items():
        table[name] = error[:, dims].mean(-1)
    return table.groupby(["joint", "weakness"]).mean()
