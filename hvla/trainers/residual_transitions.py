"""Transitions of the residual for off-policy learning: the collected stream completed, and the expert's prior data.

A residual transition needs what the actor reads at the *next* step too (SAC's target draws
u' there): the frozen policy's next base action and step index. The env does not report them;
the collector's policy writes them at the next step. :class:`ResidualTransitions` holds back
each row's last step of a ``[num_envs, steps]`` batch until the next batch brings the step
after it, and writes ``("next", base action / chunk step)`` from there.

Episode ends are terminal for the critic (``("next", "terminated")`` = done): the critic reads
the episode progress (``PRIVILEGED_STATE_KEY``), so the step limit is part of its state, and
the step after an episode's end belongs to the next episode, which a bootstrap must not read.

Prior data (RLPD): :class:`ExpertResidualPolicy` lets the scripted expert drive a batched
training env while the frozen policy plans its chunks at chunk starts, as in collection; the
recorded residual is the expert's action relative to the base action,
``u = clip((expert - base) / scale, -1, 1)``, and the env executes ``base + scale * u`` (what
the residual can do), so every prior transition is one the residual could have made.
:func:`record_prior_transitions` collects them through the same ``Collector`` and
:class:`ResidualTransitions` as the online ones.
"""

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector

from hvla.agents.expert import ExpertConfig, ScriptedExpert
from hvla.envs.arm_env import DegradedArmEnv
from hvla.envs.refine import PRIVILEGED_STATE_KEY
from hvla.keys import ACTION_KEY, HEALTH_KEY, JOINT_POS_KEY, JOINT_VEL_KEY, STATE_KEY
from hvla.modules import ChunkedPolicy, HealthConditionedVLA
from hvla.modules.residual import (
    BASE_ACTION_KEY,
    CHUNK_STEP_KEY,
    RESIDUAL_SAMPLE_KEY,
    ApplyResidual,
    ResidualSpec,
    residual_chunk_policy,
)
from hvla.objectives.ppo import add_potential_shaping
from hvla.trainers.residual import ResidualConfig


def _next(key: NestedKey) -> tuple[str, ...]:
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


OBSERVED_KEYS = [STATE_KEY, JOINT_POS_KEY, JOINT_VEL_KEY, HEALTH_KEY, PRIVILEGED_STATE_KEY, "task_id"]
PLAN_KEYS = [BASE_ACTION_KEY, CHUNK_STEP_KEY]
#: What a collected batch gives a transition: the actor's and the critic's inputs, u, the next observation, reward and ends.
COLLECTED_KEYS = [*OBSERVED_KEYS, *PLAN_KEYS, RESIDUAL_SAMPLE_KEY, *map(_next, [*OBSERVED_KEYS, "reward", "done", "terminated"])]
#: What a stored transition holds (no images): the collected keys and the next step's plan.
TRANSITION_KEYS = [*COLLECTED_KEYS, *map(_next, PLAN_KEYS)]
#: The seed stream of the prior episodes' starts (the online ones use the iteration).
PRIOR_SEED_STREAM = 2**31 - 1


class ResidualTransitions:
    """``[num_envs, steps]`` collector batches -> flat, complete transitions (see the module docstring).

    Each call returns the previous batch's held-back last step and all but the last step of
    this one, with the next base action and step index filled in, episode ends terminal and
    the optional potential shaping added to the reward.
    """

    def __init__(self, shaping_coef: float = 0.0, gamma: float = 0.99) -> None:
        self.shaping_coef, self.gamma = shaping_coef, gamma
        self._held: TensorDictBase | None = None

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if batch.batch_dims != 2:
            raise ValueError(f"ResidualTransitions reads [num_envs, steps] batches, got batch size {tuple(batch.batch_size)}")
        stream = batch.select(*COLLECTED_KEYS)
        if self._held is not None:
            stream = torch.cat([self._held, stream], dim=1)
        self._held = stream[:, -1:].clone()
        complete = stream[:, :-1].clone()
        following = stream[:, 1:]
        for key in PLAN_KEYS:
            complete.set(_next(key), following.get(key))
        complete.set(("next", "terminated"), complete.get(("next", "done")).clone())
        add_potential_shaping(complete, self.shaping_coef, self.gamma)
        return complete.reshape(-1)


class ExpertResidualPolicy(TensorDictModuleBase):
    """The scripted expert driving a batched env through the residual: writes ``BASE_ACTION_KEY`` (the frozen policy's),
    ``RESIDUAL_SAMPLE_KEY`` (u, the expert's action relative to it) and ``"action"`` (``base + scale * u``).

    One :class:`~hvla.agents.ScriptedExpert` per row plans at that row's episode start (it reads the
    simulation, so it lives in the env's process).
    """

    def __init__(
        self, chunk_policy: ChunkedPolicy, env: DegradedArmEnv, spec: ResidualSpec, expert: ExpertConfig | None = None
    ) -> None:
        super().__init__()
        if not env.batch_size:
            raise ValueError("ExpertResidualPolicy drives a batched DegradedArmEnv (num_envs=N)")
        self.chunk_policy, self.scale = chunk_policy, spec.scale
        self.apply_residual = ApplyResidual(spec)
        self.experts = [ScriptedExpert(sim, expert) for sim in env.sims]
        self.in_keys = [*chunk_policy.in_keys, HEALTH_KEY]
        self.out_keys = [*chunk_policy.out_keys, RESIDUAL_SAMPLE_KEY, ACTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.chunk_policy(tensordict)
        starting = tensordict.get(self.chunk_policy.init_key).reshape(-1).tolist()
        actions = []
        for expert, start in zip(self.experts, starting, strict=True):
            if start:
                expert.reset()
            actions.append(expert.act())
        base = tensordict.get(BASE_ACTION_KEY)
        expert_action = torch.as_tensor(np.stack(actions), dtype=base.dtype)
        sample = ((expert_action - base) / self.scale).clamp(-1.0, 1.0)
        tensordict.set(RESIDUAL_SAMPLE_KEY, sample)
        return tensordict.set(ACTION_KEY, self.apply_residual(base, sample, tensordict.get(HEALTH_KEY)))


def record_prior_transitions(
    policy: HealthConditionedVLA, config: ResidualConfig, transitions: int, expert: ExpertConfig | None = None
) -> tuple[TensorDictBase, dict[str, float]]:
    """At least ``transitions`` expert transitions on ``config``'s training env, and their
    episodes' count and success rate (the episodes that ended while recording)."""
    env = config.make_env(policy, PRIOR_SEED_STREAM)
    chunk_policy = residual_chunk_policy(policy)
    driver = ExpertResidualPolicy(chunk_policy, env.base_env, config.spec, expert)
    frames = config.num_envs * config.steps_per_env
    collector = Collector(env, driver, frames_per_batch=frames, total_frames=-1)
    stream = ResidualTransitions(config.shaping_coef, config.gamma)
    recorded: list[TensorDictBase] = []
    episodes = successes = 0
    with torch.no_grad():
        for batch in collector:
            recorded.append(stream(batch))
            episodes += int(batch.get(("next", "done")).sum())
            successes += int(batch.get(("next", "success")).sum())
            if sum(part.numel() for part in recorded) >= transitions:
                break
    collector.shutdown()
    prior = torch.cat(recorded)[:transitions]
    return prior, {"episodes": episodes, "success_rate": successes / episodes if episodes else float("nan")}
