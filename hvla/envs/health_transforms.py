"""Health samplers as TorchRL transforms: they write the env's ``"health"`` command.

Each sampler draws a health vector at every reset (fixed, one joint at a weakness level, random
single- or multi-joint). :class:`FailureOnset` changes health mid-episode. Put them inside each
worker's env (``ParallelEnv(n, lambda: TransformedEnv(DegradedArmEnv(), RandomHealth(seed=i)))``)
so that every worker draws its own.
"""

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Transform

from hvla.envs.arm_env import HEALTH_COMMAND_KEY
from hvla.health import NUM_JOINTS, health_from_weakness, validate_health

#: The paper's weakness levels w (health h = 1 - w).
PAPER_WEAKNESS_LEVELS: tuple[float, ...] = (0.3, 0.5, 0.7, 0.9)


class HealthSampler(Transform):
    """Base class: sets ``"health"`` in the reset TensorDict from :meth:`sample`."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])

    def sample(self) -> np.ndarray:
        """The health vector of the next episode."""
        raise NotImplementedError

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        if tensordict is None:
            tensordict = TensorDict()
        tensordict.set(HEALTH_COMMAND_KEY, torch.as_tensor(self.sample(), dtype=torch.float32))
        return tensordict


class FixedHealth(HealthSampler):
    """The same health vector every episode."""

    def __init__(self, health: Sequence[float] | np.ndarray) -> None:
        super().__init__()
        self.health = validate_health(health)

    @classmethod
    def single_joint(cls, joint: int, weakness: float) -> "FixedHealth":
        """One joint at the paper's weakness level w (h = 1 - w), the others healthy."""
        return cls(health_from_weakness(joint, weakness))

    def sample(self) -> np.ndarray:
        return self.health


class RandomHealth(HealthSampler):
    """Random degradations: ``k`` distinct joints (k drawn from ``num_degraded``), each with a weakness level.

    Args:
        num_degraded: the possible numbers of degraded joints, drawn uniformly (``(1,)`` for the
            paper's single-joint setting, ``(1, 2, 3)`` for multi-joint).
        weakness: the levels w drawn uniformly, or ``(low, high)`` with ``continuous=True``.
        continuous: draw w uniformly in ``[weakness[0], weakness[1]]`` instead of from the list.
        healthy_probability: chance of a fully healthy episode.
        joints: the joints that may degrade (default: all seven).
        seed: seed of this sampler's generator.
    """

    def __init__(
        self,
        num_degraded: Sequence[int] = (1,),
        weakness: Sequence[float] = PAPER_WEAKNESS_LEVELS,
        *,
        continuous: bool = False,
        healthy_probability: float = 0.0,
        joints: Sequence[int] = tuple(range(NUM_JOINTS)),
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if not num_degraded or min(num_degraded) < 1 or max(num_degraded) > len(joints):
            raise ValueError(f"num_degraded must lie in 1..{len(joints)}, got {tuple(num_degraded)}")
        if continuous and len(weakness) != 2:
            raise ValueError(f"continuous weakness takes (low, high), got {tuple(weakness)}")
        if not all(0.0 <= w <= 1.0 for w in weakness):
            raise ValueError(f"weakness levels must lie in [0, 1], got {tuple(weakness)}")
        if not 0.0 <= healthy_probability <= 1.0:
            raise ValueError(f"healthy_probability must lie in [0, 1], got {healthy_probability}")
        self.num_degraded = tuple(num_degraded)
        self.weakness = tuple(weakness)
        self.continuous = continuous
        self.healthy_probability = healthy_probability
        self.joints = np.asarray(joints)
        self.rng = np.random.default_rng(seed)

    def sample(self) -> np.ndarray:
        health = np.ones(NUM_JOINTS)
        if self.rng.random() < self.healthy_probability:
            return health
        count = self.rng.choice(self.num_degraded)
        chosen = self.rng.choice(self.joints, size=count, replace=False)
        if self.continuous:
            levels = self.rng.uniform(*self.weakness, size=count)
        else:
            levels = self.rng.choice(self.weakness, size=count)
        health[chosen] = 1.0 - levels
        return health


class FailureOnset(HealthSampler):
    """Start each episode with ``before`` and switch to ``after`` at step ``onset_step`` (a failure mid-task).

    ``onset_step`` is an int, or ``(low, high)`` to draw it uniformly per episode (inclusive).
    ``after`` is a health vector or another :class:`HealthSampler` drawn at each onset.
    """

    def __init__(
        self,
        after: Sequence[float] | np.ndarray | HealthSampler,
        onset_step: int | tuple[int, int],
        before: Sequence[float] | np.ndarray | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        self.after = after if isinstance(after, HealthSampler) else FixedHealth(after)
        self.before = validate_health(np.ones(NUM_JOINTS) if before is None else before, "before")
        low, high = (onset_step, onset_step) if isinstance(onset_step, int) else onset_step
        if not 0 <= low <= high:
            raise ValueError(f"onset_step must be >= 0 (or a range low <= high), got {onset_step}")
        self.onset_range = (low, high)
        self.rng = np.random.default_rng(seed)
        self._steps = 0
        self._onset = low
        self._after_health: np.ndarray | None = None

    def sample(self) -> np.ndarray:
        return self.before

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        self._steps = 0
        self._onset = int(self.rng.integers(self.onset_range[0], self.onset_range[1] + 1))
        self._after_health = None
        return super()._reset_env_preprocess(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # The env reads the command at every step from a copy of the input, so it is written
        # at every step from the onset on.
        if self._steps >= self._onset:
            if self._after_health is None:
                self._after_health = self.after.sample()
            tensordict.set(HEALTH_COMMAND_KEY, torch.as_tensor(self._after_health, dtype=torch.float32))
        self._steps += 1
        return tensordict
