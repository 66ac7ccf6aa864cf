"""An earlier gripper release relabelled onto demonstrations (hvla.data.relabel)."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported: nothing may reach the hub

import pytest
import torch

from hvla.agents.planner import GRIPPER_CLOSE, GRIPPER_OPEN
from hvla.data import EpisodeMetadata, EpisodeWriter, RecordingConfig, Source, open_training_dataset
from hvla.data.relabel import EarlierRelease, earlier_release_frames
from hvla.data.synthetic import synthetic_rollout
from hvla.keys import ACTION_KEY, CHUNK_SIZE, STATE_KEY

RULE = EarlierRelease(radius=0.02, height=0.025)
PLATE = torch.tensor([0.5, 0.0, 0.1])


def demonstration(grasp_at: torch.Tensor, released: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Hand positions [T, 3] and gripper commands [T]: down to ``grasp_at``, close, lift 10 cm, carry over
    the plate, descend in 1 cm steps to 1 cm above it, then (``released``) open there and rise."""
    path = [grasp_at + torch.tensor([0, 0, 0.05]), grasp_at, grasp_at, grasp_at + torch.tensor([0, 0, 0.1])]
    gripper = [GRIPPER_OPEN, GRIPPER_CLOSE, GRIPPER_CLOSE, GRIPPER_CLOSE]
    path += [PLATE + torch.tensor([0, 0, 0.01 * height]) for height in range(10, 0, -1)]
    gripper += [GRIPPER_CLOSE] * 10
    if released:
        path += [PLATE + torch.tensor([0, 0, 0.01]), PLATE + torch.tensor([0, 0, 0.05])]
        gripper += [GRIPPER_OPEN, GRIPPER_OPEN]
    return torch.stack(path), torch.tensor(gripper)


def columns(*episodes: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    positions = torch.cat([path for path, _ in episodes])
    action = torch.zeros(len(positions), 7)
    action[:, 6] = torch.cat([gripper for _, gripper in episodes])
    index = torch.cat([torch.full((len(path),), number) for number, (path, _) in enumerate(episodes)])
    return action, positions, index


def test_the_descent_into_the_region_above_the_release_point_is_relabelled_open():
    action, positions, index = columns(demonstration(torch.tensor([0.3, 0.2, 0.1])))
    relabelled = earlier_release_frames(action, positions, index, RULE)
    # Frames 4-13 descend from 10 cm to 1 cm above the plate; the release (frame 14) is at 1 cm:
    # the frames at 3 and 2 cm and the last one at 1 cm (11, 12, 13) lie within 2.5 cm of it.
    assert relabelled.nonzero().flatten().tolist() == [11, 12, 13]
    assert not earlier_release_frames(action, positions, index, EarlierRelease(radius=0.0)).any()


def test_a_grasp_next_to_the_release_point_is_not_undone_as_the_hand_lifts():
    action, positions, index = columns(demonstration(PLATE + torch.tensor([0.005, 0.0, 0.01])))
    relabelled = earlier_release_frames(action, positions, index, RULE)
    # The grasp (frames 1-2) lies inside the region too, but the lift leaves it before the descent.
    assert relabelled.nonzero().flatten().tolist() == [11, 12, 13]


def test_an_episode_that_ends_holding_is_released_at_its_end_only_if_it_succeeded():
    held = demonstration(torch.tensor([0.3, 0.2, 0.1]), released=False)
    action, positions, index = columns(held)
    succeeded = torch.ones(len(action), dtype=torch.bool)
    # The last frame (1 cm) is the release point: it and the frames at 2 and 3 cm are relabelled.
    assert earlier_release_frames(action, positions, index, RULE, succeeded).nonzero().flatten().tolist() == [11, 12, 13]
    assert not earlier_release_frames(action, positions, index, RULE, ~succeeded).any()
    assert not earlier_release_frames(action, positions, index, RULE).any()


def test_each_episode_is_relabelled_on_its_own():
    first, second = demonstration(torch.tensor([0.3, 0.2, 0.1])), demonstration(torch.tensor([0.6, -0.2, 0.1]))
    action, positions, index = columns(first, second)
    relabelled = earlier_release_frames(action, positions, index, RULE)
    assert relabelled.nonzero().flatten().tolist() == [11, 12, 13, 27, 28, 29]


@pytest.mark.parametrize("radius, height", [(-0.01, 0.03), (0.02, 0.0)])
def test_a_region_without_size_is_an_error(radius, height):
    with pytest.raises(ValueError, match="radius >= 0 and height > 0"):
        EarlierRelease(radius, height)


def test_a_dataset_read_with_an_earlier_release_opens_those_frames_in_every_chunk(tmp_path):
    path, gripper = demonstration(torch.tensor([0.3, 0.2, 0.1]))
    rollout = synthetic_rollout(len(path), 16, seed=0)
    rollout[STATE_KEY][:, :3] = path
    rollout[ACTION_KEY][:, 6] = gripper
    with EpisodeWriter(RecordingConfig(tmp_path / "dataset", image_size=(16, 16), use_videos=False)) as writer:
        for _ in range(2):
            writer.add_episode(rollout, EpisodeMetadata(task_id=0, init_state_id=0, source=Source.SCRIPTED))
    plain = open_training_dataset(tmp_path / "dataset")
    relabelled = open_training_dataset(tmp_path / "dataset", release=RULE)
    expected = gripper.clone()
    expected[[11, 12, 13]] = GRIPPER_OPEN
    length = len(path)
    for frame in range(2 * length):
        step = frame % length
        rows = [min(step + k, length - 1) for k in range(CHUNK_SIZE)]  # padded past the episode's end
        item, recorded = relabelled[frame], plain[frame]
        torch.testing.assert_close(item["action"][:, 6], expected[rows])
        torch.testing.assert_close(item["action"][:, :6], recorded["action"][:, :6])
        assert item["action_is_pad"].tolist() == recorded["action_is_pad"].tolist()
