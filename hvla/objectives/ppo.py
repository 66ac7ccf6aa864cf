"""Chunk-level PPO pieces: the chunk's reward, optional shaping, GRPO-style group advantages, the loss.

One RL decision is one 8-step action chunk executed open-loop by torchrl's ``MultiAction``, so
the likelihood ratio is that of the chunk the policy chose and the chunk's reward is its success
(:func:`set_chunk_reward`).
"""

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential
from torchrl.envs import SuccessReward
from torchrl.modules import ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.llm import MCAdvantage

from hvla.envs.refine import PRIVILEGED_STATE_KEY
from hvla.modules.rl_heads import SAMPLE_LOG_PROB_KEY, SAMPLED_CHUNK_KEY, VALUE_KEY

#: GRPO group identifier: (task_id, init_state_id, health...) of the episode's first decision.
GROUP_KEY = ("rl", "episode_start")


def set_chunk_reward(batch: TensorDictBase) -> TensorDictBase:
    """The chunk's reward is its success (the env's sparse reward, 1.0 on the success step).

    Needed because ``MultiAction(stack_rewards=False)`` in torchrl 0.14.1 reports reward 0 for a
    chunk whose episode ends before its last action, while ``success`` and ``done`` are right.
    """
    return SuccessReward(("next", "success"), ("next", "reward"))(batch)


def add_potential_shaping(batch: TensorDictBase, coef: float, gamma: float) -> TensorDictBase:
    """reward += coef * (gamma * phi(s') - phi(s)), phi = -distance(target bowl, plate); phi = 0 after success.

    Potential-based (Ng et al., 1999), so it leaves the optimal policy unchanged; a no-op for coef 0.
    """
    if coef == 0:
        return batch

    def potential(privileged: torch.Tensor) -> torch.Tensor:
        return -(privileged[..., 0:3] - privileged[..., 3:6]).norm(dim=-1, keepdim=True)

    terminated = batch.get(("next", "terminated")).to(torch.float32)
    shaping = gamma * (1 - terminated) * potential(batch.get(("next", *PRIVILEGED_STATE_KEY))) - potential(
        batch.get(PRIVILEGED_STATE_KEY)
    )
    batch.set(("next", "reward"), batch.get(("next", "reward")) + coef * shaping)
    return batch


def add_group_key(batch: TensorDictBase) -> TensorDictBase:
    """``GROUP_KEY`` = (task_id, init_state_id, health): rollouts of one start share it."""
    start = torch.cat(
        [batch.get("task_id").unsqueeze(-1).float(), batch.get("init_state_id").unsqueeze(-1).float(), batch.get("health")], -1
    )
    return batch.set(GROUP_KEY, start)


def group_advantage(group_size: int, drop_uniform_groups: bool = False) -> MCAdvantage:
    """``MCAdvantage`` over episode returns, grouped by ``GROUP_KEY``: (R_i - mean) / std within each group.

    ``inv(batch)`` takes whole episodes and returns those of completed groups (others wait in its
    queues). ``drop_uniform_groups`` drops groups whose 0/1 successes are all equal (DAPO's dynamic
    sampling): their advantages are all zero, so training on them only costs time.
    """
    bounds = (0.0, 1.0) if drop_uniform_groups else None
    return MCAdvantage(group_size, prompt_key=GROUP_KEY, trajectory_return="sum", keep_return_bounds=bounds)


def make_ppo_loss(
    actor: ProbabilisticTensorDictSequential, critic: ValueOperator | None, clip_epsilon: float, entropy_coeff: float
) -> ClipPPOLoss:
    """``ClipPPOLoss`` on the flattened chunk; the critic term only with a critic (GAE)."""
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=clip_epsilon,
        entropy_bonus=True,
        entropy_coeff=entropy_coeff,
        critic_coeff=1.0 if critic is not None else None,
        normalize_advantage=critic is not None,
        functional=False,
    )
    loss.set_keys(action=SAMPLED_CHUNK_KEY, sample_log_prob=SAMPLE_LOG_PROB_KEY, value=VALUE_KEY)
    return loss
