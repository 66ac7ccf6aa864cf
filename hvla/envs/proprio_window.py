"""The window of the arm's recent motion that a health estimator reads, kept by env transforms.

:func:`proprio_window` is ``Compose(ProprioFrame(), CatFrames(window, ...))``: each step,
:class:`ProprioFrame` writes one frame ``PROPRIO_FRAME_KEY`` [1, 36] (joint_pos, joint_vel,
joint_torque, state, and the action that led to them) and torchrl's ``CatFrames`` stacks the last ``window``
frames into ``PROPRIO_WINDOW_KEY`` [window, 36] (the reset frame repeated at an episode's start,
reset per row of a batched env). Being transforms, the window lives in the env: it works in
``env.rollout``, collectors and the evaluator, and every frame of a rollout carries its window.
"""

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import CatFrames, Compose, Transform

from hvla.keys import (
    ACTION_DIM,
    ACTION_KEY,
    JOINT_POS_KEY,
    JOINT_TORQUE_KEY,
    JOINT_VEL_KEY,
    PROPRIO_FRAME_DIM,
    PROPRIO_FRAME_KEY,
    PROPRIO_WINDOW_KEY,
    STATE_KEY,
)

#: The observed parts of a frame, in order (the action that led to them comes last).
FRAME_OBSERVATIONS = (JOINT_POS_KEY, JOINT_VEL_KEY, JOINT_TORQUE_KEY, STATE_KEY)


class ProprioFrame(Transform):
    """Writes ``PROPRIO_FRAME_KEY`` [1, 36]: joint_pos, joint_vel, joint_torque, state and the action executed to reach them.

    Ours because ``CatFrames`` stacks observations only, and the action that produced an
    observation is an input of the step, not part of its output. The action is taken on its way
    to the env (its inverse pass), clipped to [-1, 1] as the env does: next to the base env (first
    in the ``Compose``) that is the action the arm executed, after any ``ExecutionNoise`` further
    out. At a reset the action part is zero.
    """

    def __init__(self) -> None:
        super().__init__(in_keys=list(FRAME_OBSERVATIONS), out_keys=[PROPRIO_FRAME_KEY])
        self._executed: torch.Tensor | None = None

    def _frame(self, tensordict: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        parts = [tensordict.get(key) for key in FRAME_OBSERVATIONS]
        return torch.cat([*parts, action.to(parts[0].dtype)], dim=-1).unsqueeze(-2)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._executed = tensordict.get(ACTION_KEY).detach().clamp(-1.0, 1.0)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        action = self._executed if self._executed is not None else tensordict.get(ACTION_KEY)
        self._executed = None
        return next_tensordict.set(PROPRIO_FRAME_KEY, self._frame(next_tensordict, action))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        action = torch.zeros(*tensordict_reset.batch_size, ACTION_DIM)
        return tensordict_reset.set(PROPRIO_FRAME_KEY, self._frame(tensordict_reset, action))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = tuple(observation_spec.shape)
        observation_spec[PROPRIO_FRAME_KEY] = Unbounded((*batch, 1, PROPRIO_FRAME_DIM), dtype=torch.float32)
        return observation_spec


def proprio_window(window: int) -> Compose:
    """The transforms that keep ``PROPRIO_WINDOW_KEY`` [window, 36]; put them first (next to the base env)."""
    if window < 1:
        raise ValueError(f"the proprioception window must be >= 1 steps, got {window}")
    return Compose(
        ProprioFrame(),
        CatFrames(N=window, dim=-2, in_keys=[PROPRIO_FRAME_KEY], out_keys=[PROPRIO_WINDOW_KEY], done_key="done"),
    )
