"""Relabelling demonstrations' gripper: an earlier release.

A scripted expert opens the gripper only once the hand has reached its release point within a
few millimetres, and a policy that imitates it from camera frames stops a few centimetres short:
there, the frames look like the release but every label says "keep closed", so it hovers with
the object held over its target. :class:`EarlierRelease` labels the gripper open on the frames
just before each release where the hand is already close above the release point, so the
demonstrations release over a region a policy can recognise, as a dropped object from there
lands where the placed one would. Only the gripper dimension changes; the states and the arm's
actions stay as recorded.
"""

from dataclasses import dataclass

import torch

from hvla.keys import ACTION_DIM

#: The gripper dimension of hvla's action: > 0 closes, < 0 opens (``hvla.agents.planner.GRIPPER_CLOSE`` / ``GRIPPER_OPEN``).
GRIPPER_DIM = ACTION_DIM - 1


@dataclass(frozen=True)
class EarlierRelease:
    """Open the gripper on the frames before a release where the hand is within ``radius`` (m, in xy)
    of where it released and within ``height`` (m) of its height (``radius`` 0: the recorded labels)."""

    # How near the release point (m, in xy) a frame's hand must be to have its gripper relabelled open (0: as recorded).
    radius: float = 0.0
    # And how near its height (m).
    height: float = 0.03

    def __post_init__(self) -> None:
        if self.radius < 0 or self.height <= 0:
            raise ValueError(f"EarlierRelease needs radius >= 0 and height > 0 (m), got radius {self.radius}, height {self.height}")

    @property
    def enabled(self) -> bool:
        return self.radius > 0


def earlier_release_frames(
    action: torch.Tensor,
    eef_position: torch.Tensor,
    episode_index: torch.Tensor,
    rule: EarlierRelease,
    succeeded: torch.Tensor | None = None,
) -> torch.Tensor:
    """Which frames [N] bool of a dataset's columns (action [N, 7] in hvla's gripper convention, eef
    position [N, 3], episode index [N], frames of an episode in order) ``rule`` labels open.

    In each episode, the release is the first open command after the first close (the grasp); an
    episode that ``succeeded`` ([N] bool, per frame) still holding the object is released at its
    last frame (LIBERO's success fires as the object comes to rest on its target, before the hand
    opens). The frames relabelled are the unbroken run up to the release whose hand lies inside the
    region, so a grasp made near the release point is not undone as the hand lifts from it.
    """
    if len(action) != len(eef_position) or len(action) != len(episode_index):
        raise ValueError(
            f"earlier_release_frames: {len(action)} actions, {len(eef_position)} positions, {len(episode_index)} episode indices"
        )
    relabelled = torch.zeros(len(action), dtype=torch.bool)
    if not rule.enabled:
        return relabelled
    for episode in episode_index.unique():
        frames = (episode_index == episode).nonzero().flatten()
        gripper = action[frames, GRIPPER_DIM]
        closed = (gripper > 0).nonzero().flatten()
        if len(closed) == 0:
            continue
        grasp = int(closed[0])
        reopened = (gripper[grasp:] < 0).nonzero().flatten()
        if len(reopened):
            release, end = grasp + int(reopened[0]), grasp + int(reopened[0])
        elif succeeded is not None and bool(succeeded[frames[-1]]):
            release, end = len(frames) - 1, len(frames)
        else:
            continue
        offset = eef_position[frames[:end]] - eef_position[frames[release]]
        inside = (offset[:, :2].norm(dim=1) <= rule.radius) & (offset[:, 2].abs() <= rule.height)
        outside = (~inside).nonzero().flatten()
        first = int(outside[-1]) + 1 if len(outside) else 0
        relabelled[frames[max(first, grasp + 1):end]] = True
    return relabelled
