"""BC batches from replay-buffer slices (torchrl's SliceSampler) and the loss's error for a batch without targets."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler

from hvla.keys import ACTION_IS_PAD_KEY
from hvla.modules import NORMALIZED_CHUNK_KEY, HealthConditionedVLA
from hvla.objectives import bc_batch_from_slices, chunk_bc_loss

CHUNK = 8
EPISODE_LENGTHS = (5, 11)


@pytest.fixture(scope="module")
def policy() -> HealthConditionedVLA:
    return HealthConditionedVLA.from_base("checkpoints/base")


def _episodes() -> TensorDict:
    """Two episodes; frame t of episode e carries the value 100 e + t in its action and in ``"frame"``."""
    values = torch.cat([100.0 * e + torch.arange(length) for e, length in enumerate(EPISODE_LENGTHS)])
    return TensorDict(
        episode=torch.cat([torch.full((length,), e) for e, length in enumerate(EPISODE_LENGTHS)]),
        frame=values,
        action=(values[:, None] / 1000).expand(-1, 7).clone(),
        batch_size=[len(values)],
    )


def _sample(**sampler_options) -> TensorDict:
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(32), sampler=SliceSampler(traj_key="episode", **sampler_options), batch_size=CHUNK * 6
    )
    buffer.extend(_episodes())
    torch.manual_seed(0)
    return buffer.sample()


@pytest.mark.parametrize("options", [dict(slice_len=CHUNK, strict_length=False), dict(slice_len=CHUNK, strict_length=False, pad_output=True)])
def test_each_slice_becomes_one_chunk_start_padded_past_its_episode_end(policy, options):
    batch = bc_batch_from_slices(_sample(**options), policy)
    assert batch.batch_size == (6,) and batch["action"].shape == (6, CHUNK, 7)
    for frame, chunk, is_pad in zip(batch["frame"].tolist(), batch["action"][..., 0] * 1000, batch[ACTION_IS_PAD_KEY], strict=True):
        episode, step = divmod(int(frame), 100)
        real = min(CHUNK, EPISODE_LENGTHS[episode] - step)
        assert is_pad.tolist() == [False] * real + [True] * (CHUNK - real)
        expected = frame + torch.arange(CHUNK).clamp(max=real - 1)  # padded steps repeat the last action
        torch.testing.assert_close(chunk, expected.float())
    assert batch[ACTION_IS_PAD_KEY].any()  # the 5-frame episode can only give short slices
    torch.testing.assert_close(batch[NORMALIZED_CHUNK_KEY], policy.normalize_action(batch["action"]))


def test_slices_longer_than_the_chunk_are_refused(policy):
    with pytest.raises(ValueError, match=f"SliceSampler\\(slice_len={CHUNK}\\)"):
        bc_batch_from_slices(_sample(slice_len=CHUNK * 2, strict_length=False), policy)


def test_the_loss_names_the_missing_target_and_the_helper(policy):
    frames = _sample(slice_len=CHUNK, strict_length=False)
    with pytest.raises(KeyError, match="no .*normalized.*bc_batch_from_slices"):
        chunk_bc_loss(policy)(frames)
