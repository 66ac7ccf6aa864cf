"""RL heads on a frozen-shape ``HealthConditionedVLA``: a Gaussian over its chunk and an asymmetric critic.

- :class:`ChunkGaussian` / :func:`make_chunk_actor`: mean = the flattened normalised chunk
  ``NORMALIZED_CHUNK_KEY`` [.., C*A], a learned state-independent log-std per action dim,
  sampled at ``SAMPLED_CHUNK_KEY`` with its log-prob at ``SAMPLE_LOG_PROB_KEY``;
  :func:`make_exploration_policy` adds the env-unit chunk ``("vla_action", "chunk")``.
- :class:`ValueHead` / :func:`make_value_operator`: V(state, health, privileged state, task), an
  asymmetric critic that reads the simulator's object positions (``hvla.envs.refine.PrivilegedState``).
"""

import math

import torch
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from torch import nn
from torchrl.modules import IndependentNormal, ValueOperator

from hvla.envs.refine import PRIVILEGED_STATE_DIM, PRIVILEGED_STATE_KEY
from hvla.envs.tasks import NUM_TASKS
from hvla.health import NUM_JOINTS
from hvla.keys import ACTION_CHUNK_KEY, ACTION_DIM, CHUNK_SIZE, HEALTH_KEY, STATE_DIM, STATE_KEY
from hvla.modules.policy import NORMALIZED_CHUNK_KEY, HealthConditionedVLA

LOC_KEY = ("rl", "loc")
SCALE_KEY = ("rl", "scale")
#: The sampled chunk in normalised action space, flattened: [.., CHUNK_SIZE * ACTION_DIM].
SAMPLED_CHUNK_KEY = ("rl", "normalized_chunk")
SAMPLE_LOG_PROB_KEY = ("rl", "normalized_chunk_log_prob")
VALUE_KEY = "state_value"


class ChunkGaussian(nn.Module):
    """(normalised chunk [.., C, A]) -> (loc [.., C*A], scale [.., C*A]), scale = exp(log_std) per action dim.

    Both are float32 whatever the policy's autocast precision, so PPO's log-prob ratios stay exact.
    """

    def __init__(self, chunk_size: int = CHUNK_SIZE, action_dim: int = ACTION_DIM, init_std: float = 0.1) -> None:
        super().__init__()
        self.chunk_size = chunk_size
        self.log_std = nn.Parameter(torch.full((action_dim,), math.log(init_std)))

    def forward(self, normalized_chunk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = normalized_chunk.flatten(-2).float()
        return loc, self.log_std.exp().repeat(self.chunk_size).expand_as(loc)


def make_chunk_actor(policy: HealthConditionedVLA, gaussian: ChunkGaussian) -> ProbabilisticTensorDictSequential:
    """policy -> ChunkGaussian -> ``IndependentNormal`` over the flattened chunk (``ClipPPOLoss``'s actor).

    Its deterministic output (``ExplorationType.DETERMINISTIC``) is the policy's own chunk.
    """
    return ProbabilisticTensorDictSequential(
        policy,
        TensorDictModule(gaussian, in_keys=[NORMALIZED_CHUNK_KEY], out_keys=[LOC_KEY, SCALE_KEY]),
        ProbabilisticTensorDictModule(
            in_keys={"loc": LOC_KEY, "scale": SCALE_KEY},
            out_keys=[SAMPLED_CHUNK_KEY],
            distribution_class=IndependentNormal,
            return_log_prob=True,
            log_prob_key=SAMPLE_LOG_PROB_KEY,
        ),
    )


class _ToEnvChunk(nn.Module):
    """Flattened normalised chunk -> env-unit chunk [.., C, A] with the policy's own statistics."""

    def __init__(self, policy: HealthConditionedVLA) -> None:
        super().__init__()
        self.unnormalize = policy.stage("unnormalize_action")
        self.chunk_shape = (policy.config.head.chunk_size, policy.config.head.action_dim)

    def forward(self, sampled: torch.Tensor) -> torch.Tensor:
        return self.unnormalize(sampled.unflatten(-1, self.chunk_shape))


def make_exploration_policy(actor: ProbabilisticTensorDictSequential, policy: HealthConditionedVLA) -> TensorDictSequential:
    """The collector's policy: ``actor`` then the sampled chunk in env units at ``("vla_action", "chunk")``."""
    return TensorDictSequential(
        actor, TensorDictModule(_ToEnvChunk(policy), in_keys=[SAMPLED_CHUNK_KEY], out_keys=[ACTION_CHUNK_KEY])
    )


class ValueHead(nn.Module):
    """V(state, health, privileged state, task one-hot): a two-layer MLP (an asymmetric critic).

    It sees the simulator's object positions and the episode progress, which the policy does
    not; it is used in training only, so the refined policy needs neither.
    """

    def __init__(self, hidden_dim: int = 128) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(STATE_DIM + NUM_JOINTS + PRIVILEGED_STATE_DIM + NUM_TASKS, hidden_dim),
            nn.Tanh(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.Tanh(),
            nn.Linear(hidden_dim, 1),
        )

    def forward(self, state: torch.Tensor, health: torch.Tensor, privileged: torch.Tensor, task_id: torch.Tensor) -> torch.Tensor:
        task = nn.functional.one_hot(task_id.long(), NUM_TASKS).to(state.dtype)
        return self.mlp(torch.cat([state, health, privileged, task], dim=-1))


def make_value_operator(value_head: ValueHead) -> ValueOperator:
    """``value_head`` reading state, health, privileged state and task id, writing ``VALUE_KEY``."""
    return ValueOperator(value_head, in_keys=[STATE_KEY, HEALTH_KEY, PRIVILEGED_STATE_KEY, "task_id"], out_keys=[VALUE_KEY])
