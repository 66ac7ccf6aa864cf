"""Synthetic rollouts in the recorded schema, for exercising the data pipeline without a simulation.

Smoothly moving images (so video encoding keeps them), random state, proprioception and actions,
a constant health vector, and the episode ending at its last step: what an env rollout hands the
:class:`~hvla.data.EpisodeWriter`. Used by the tests and the data benchmarks.
"""

from collections.abc import Sequence

import torch
from tensordict import NonTensorData, TensorDict

from hvla.health import NUM_JOINTS, validate_health
from hvla.keys import (
    ACTION_DIM,
    ACTION_KEY,
    HEALTH_KEY,
    INSTRUCTION_KEY,
    JOINT_POS_KEY,
    JOINT_VEL_KEY,
    STATE_DIM,
    STATE_KEY,
    image_key,
)

INSTRUCTION = "put the bowl on the plate"


def synthetic_rollout(
    length: int,
    image_size: int,
    seed: int,
    *,
    health: Sequence[float] | None = None,
    success: bool = True,
    state_offset: float = 0.0,
) -> TensorDict:
    """A [length] rollout: two uint8 cameras of ``image_size``, state shifted by ``state_offset``,
    ``health`` in every frame (healthy by default), ``("next", "success")`` at the last step only."""
    if length < 1 or image_size < 1:
        raise ValueError(f"a synthetic rollout needs length >= 1 and image_size >= 1, got {length} and {image_size}")
    health = torch.ones(NUM_JOINTS) if health is None else torch.as_tensor(validate_health(health), dtype=torch.float32)
    generator = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(image_size), torch.arange(image_size), indexing="ij")
    steps = torch.arange(length).view(-1, 1, 1, 1)
    channels = torch.arange(3).view(1, 3, 1, 1)
    images = (128 + 100 * torch.sin((x + y) / 6 + steps / 3 + channels + seed)).to(torch.uint8)
    last_step = torch.zeros(length, 1, dtype=torch.bool)
    last_step[-1] = True
    rollout = TensorDict(
        {
            image_key("agentview"): images,
            image_key("wrist"): images.flip(-1).contiguous(),
            STATE_KEY: torch.randn(length, STATE_DIM, generator=generator) + state_offset,
            HEALTH_KEY: health.expand(length, NUM_JOINTS).clone(),
            JOINT_POS_KEY: torch.randn(length, NUM_JOINTS, generator=generator),
            JOINT_VEL_KEY: torch.randn(length, NUM_JOINTS, generator=generator),
            ACTION_KEY: torch.rand(length, ACTION_DIM, generator=generator) * 2 - 1,
            ("next", "success"): last_step & success,
            ("next", "done"): last_step.clone(),
        },
        batch_size=[length],
    )
    rollout[INSTRUCTION_KEY] = NonTensorData(INSTRUCTION, batch_size=[length])
    return rollout
