"""DART-style noise injection for recording demonstrations (Laskey et al., 2017).

:class:`ExecutionNoise` perturbs the action the simulation executes while the rollout keeps the
action the policy wrote: with a closed-loop expert as the policy, the recorded episode visits
states off the expert's nominal path and labels them with the expert's correction, which is
what a cloned policy needs to recover from its own drift. The noise is temporally correlated
(AR(1)), since independent per-step noise is mostly absorbed by the controller within a step.
"""

import math

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from hvla.keys import ACTION_KEY

#: Action dims the noise perturbs: the end-effector deltas, never the gripper command.
ARM_ACTION_DIMS = 6


class ExecutionNoise(Transform):
    """Executes ``clip(action + n_t, -1, 1)`` on the arm dims, with n_t = rho n_(t-1) + sqrt(1 - rho^2) std eps_t.

    The stationary std of n_t is ``std`` (in action units). Call :meth:`start_episode` before a
    reset to set the next episode's std and seed, so that a recorded episode is a pure function
    of its spec; ``std = 0`` executes the actions unchanged.
    """

    def __init__(self, correlation: float = 0.8) -> None:
        if not 0.0 <= correlation < 1.0:
            raise ValueError(f"correlation must lie in [0, 1), got {correlation}")
        super().__init__(in_keys_inv=[ACTION_KEY], out_keys_inv=[ACTION_KEY])
        self.correlation = correlation
        self.std = 0.0
        self._generator = torch.Generator()
        self._noise: torch.Tensor | None = None

    def start_episode(self, std: float, seed: int) -> None:
        if not 0.0 <= std <= 1.0:  # also refuses NaN
            raise ValueError(f"execution noise std must lie in [0, 1] action units, got {std}")
        self.std = std
        self._generator.manual_seed(seed)
        self._noise = None

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._noise = None
        return tensordict_reset

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        if self.std == 0.0:
            return action
        shape = (*action.shape[:-1], ARM_ACTION_DIMS)
        draw = torch.randn(shape, generator=self._generator) * self.std
        if self._noise is None:
            self._noise = draw
        else:
            self._noise = self.correlation * self._noise + math.sqrt(1 - self.correlation**2) * draw
        noisy = action.clone()
        noisy[..., :ARM_ACTION_DIMS] = (action[..., :ARM_ACTION_DIMS] + self._noise.to(action)).clamp(-1.0, 1.0)
        return noisy
