"""Env pieces for on-policy refinement: random episode starts, privileged state, the chunk-level env.

- :class:`EpisodeStarts`: random task, init state and health (from a ``HealthSampler``) per episode,
  each start repeated ``repeats`` times in a row (the rollouts of one GRPO group).
- :class:`PrivilegedState`: the simulator's object positions and the episode progress at
  ``PRIVILEGED_STATE_KEY`` (for an asymmetric critic and reward shaping; never for the policy).
- :func:`make_refine_env`: one or several envs executing whole 8-step chunks with
  ``MultiAction``, rendering only where the policy looks.
- :func:`make_residual_env`: one batched env stepping single actions (a per-step residual acts at
  every step, the chunk policy looks only at chunk starts).
"""

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import Compose, EnvBase, ExcludeTransform, InitTracker, MultiAction, ParallelEnv, Transform, TransformedEnv

from hvla.envs.arm_env import DegradedArmEnv
from hvla.envs.health_transforms import HealthDistribution, HealthDraw, HealthSampler, RandomHealth
from hvla.envs.tasks import NUM_TASKS, TRAIN_INIT_STATES, check_init_states
from hvla.keys import CHUNK_SIZE, INSTRUCTION_KEY

#: [.., 7]: the target object's xyz, its support's (the plate) xyz (world, metres), episode progress (elapsed / limit).
PRIVILEGED_STATE_KEY = ("privileged", "state")
PRIVILEGED_STATE_DIM = 7


class EpisodeStarts(HealthSampler):
    """Picks each episode at reset: a random task and init state, health (and its onset) drawn from ``health``.

    Each start is used ``repeats`` times in a row (the rollouts of one GRPO group); it is written
    as ``task_id``, ``init_state_id`` and ``health`` into the reset TensorDict, and a drawn onset
    applies as in any :class:`~hvla.envs.HealthSampler`. Init states must come from the training
    split (``hvla.envs.tasks.TRAIN_INIT_STATES``). On a batched env (``num_envs=N``) each row
    being reset draws the next start.
    """

    def __init__(
        self,
        health: HealthSampler,
        repeats: int = 1,
        tasks: Sequence[int] = tuple(range(NUM_TASKS)),
        init_states: Sequence[int] = tuple(TRAIN_INIT_STATES),
        seed: int | Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {repeats}")
        if not tasks or not init_states:
            raise ValueError("tasks and init states must be non-empty")
        check_init_states(init_states, "train", "EpisodeStarts")
        self.health, self.repeats = health, repeats
        self.tasks, self.init_states = tuple(tasks), tuple(init_states)
        self.rng = np.random.default_rng(seed)
        self._start: tuple[int, int, HealthDraw] | None = None
        self._uses_left = 0
        self._episodes = np.zeros((0, 2), dtype=np.int64)  # task_id, init_state_id per row
        self._drawn: list[tuple[int, int]] = []

    def draw(self) -> HealthDraw:
        if self._uses_left == 0:
            self._start = (int(self.rng.choice(self.tasks)), int(self.rng.choice(self.init_states)), self.health.draw())
            self._uses_left = self.repeats
        self._uses_left -= 1
        self._drawn.append(self._start[:2])
        return self._start[2]

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        batch = self.parent.batch_size
        rows = batch.numel()
        reset = None if tensordict is None else tensordict.get("_reset", None)
        resetting = (
            np.ones(rows, dtype=bool) if reset is None or len(self._episodes) != rows else reset.reshape(rows).cpu().numpy()
        )
        if len(self._episodes) != rows:
            self._episodes = np.zeros((rows, 2), dtype=np.int64)
        self._drawn.clear()
        tensordict = super()._reset_env_preprocess(tensordict)  # one draw per row being reset, in row order
        self._episodes[resetting] = self._drawn
        episodes = torch.from_numpy(self._episodes.copy()).reshape(*batch, 2)
        return tensordict.update({"task_id": episodes[..., 0], "init_state_id": episodes[..., 1]})


class PrivilegedState(Transform):
    """Writes ``PRIVILEGED_STATE_KEY`` from the base env's simulation, its ``target_body`` and ``plate_body`` (on
    either backend), for the critic, the shaping and :mod:`hvla.evaluation.outcomes`."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[PRIVILEGED_STATE_KEY])

    def _read(self) -> torch.Tensor:
        env: DegradedArmEnv = self.parent.base_env
        progress = np.atleast_1d(env.elapsed_steps) / env.max_episode_steps
        rows = [
            [*sim.data.xpos[sim.target_body], *sim.data.xpos[sim.plate_body], p] for sim, p in zip(env.sims, progress, strict=True)
        ]
        return torch.tensor(rows, dtype=torch.float32).reshape(*env.batch_size, PRIVILEGED_STATE_DIM)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        for sim in self.parent.base_env.sims:
            if sim.target_body is None or sim.plate_body is None:
                raise ValueError(f"PrivilegedState needs a pick-and-place task (a target and a support body); "
                                 f"task {sim.task_id} of this backend has none")
        return tensordict_reset.set(PRIVILEGED_STATE_KEY, self._read())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(PRIVILEGED_STATE_KEY, self._read())

    def transform_observation_spec(self, observation_spec):
        shape = (*observation_spec.shape, PRIVILEGED_STATE_DIM)
        observation_spec[PRIVILEGED_STATE_KEY] = Unbounded(shape, dtype=torch.float32)
        return observation_spec


@dataclass(frozen=True, eq=False)
class RefineEnvFactory:
    """Builds one chunk-level refinement env (picklable, for ``ParallelEnv`` workers)."""

    health: HealthDistribution
    image_size: int
    seed: tuple[int, ...]
    #: Episodes per start in a row (the GRPO group size; 1 for GAE).
    repeats: int = 1
    max_episode_steps: int = 220
    #: The policy's chunk size: cameras render only at the steps where the policy looks.
    chunk_size: int = CHUNK_SIZE

    def __call__(self) -> TransformedEnv:
        env = DegradedArmEnv(image_size=self.image_size, max_episode_steps=self.max_episode_steps, render_every=self.chunk_size)
        starts = EpisodeStarts(RandomHealth(self.health, seed=[*self.seed, 0]), self.repeats, seed=[*self.seed, 1])
        # PrivilegedState goes before MultiAction: transforms after it skip the chunk an episode ends in.
        return TransformedEnv(env, Compose(starts, PrivilegedState(), MultiAction.from_vla(stack_rewards=False)))


def make_refine_env(
    num_envs: int,
    health: HealthDistribution,
    image_size: int,
    seed: Sequence[int],
    repeats: int = 1,
    max_episode_steps: int = 220,
    chunk_size: int = CHUNK_SIZE,
) -> EnvBase:
    """``num_envs`` chunk-level envs (a ``ParallelEnv`` when more than one), each with its own starts.

    The chunk is executed open-loop, so the policy only sees the frames after a chunk's last
    step: the cameras render there (``render_every=chunk_size``) and nowhere else.
    """
    factories = [
        RefineEnvFactory(health, image_size, (*seed, worker), repeats, max_episode_steps, chunk_size)
        for worker in range(num_envs)
    ]
    return factories[0]() if num_envs == 1 else ParallelEnv(num_envs, factories)


def make_residual_env(
    num_envs: int,
    health: HealthDistribution,
    image_size: int,
    seed: Sequence[int],
    max_episode_steps: int = 220,
    chunk_size: int = CHUNK_SIZE,
) -> TransformedEnv:
    """A batched env (``num_envs`` arms in this process) stepping one action at a time, with random starts.

    Each row's cameras render at its episode's chunk starts (``render_every=chunk_size``), where
    the frozen chunk policy looks; ``InitTracker`` marks the resets it re-plans at. The language
    instruction is left out of the steps: TorchRL's work to carry one string per row through every
    step outweighs the batched physics. The chunk policy reads it back from ``task_id`` where it
    plans (:func:`hvla.modules.residual.residual_chunk_policy`).
    """
    env = DegradedArmEnv(num_envs=num_envs, image_size=image_size, max_episode_steps=max_episode_steps, render_every=chunk_size)
    starts = EpisodeStarts(RandomHealth(health, seed=[*seed, 0]), seed=[*seed, 1])
    return TransformedEnv(env, Compose(starts, PrivilegedState(), ExcludeTransform(INSTRUCTION_KEY), InitTracker()))
