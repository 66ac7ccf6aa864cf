"""Random health as one configuration, and health samplers as TorchRL transforms that write the env's ``"health"``.

:class:`HealthDistribution` describes random per-episode health (healthy share, number of
degraded joints, weakness, joints, mid-episode onsets); collection plans, DAgger and RL draw
from it, and :class:`RandomHealth` puts it in an env. Every sampler draws once per episode and
per row of a batched env (only the rows being reset, see ``"_reset"``). Put samplers inside each
worker's env (``ParallelEnv(n, lambda: TransformedEnv(DegradedArmEnv(), RandomHealth(seed=i)))``)
so that every worker draws its own.
"""

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Transform

from hvla.envs.arm_env import HEALTH_COMMAND_KEY
from hvla.health import NUM_JOINTS, health_from_weakness, validate_health

#: The paper's weakness levels w (health h = 1 - w).
PAPER_WEAKNESS_LEVELS: tuple[float, ...] = (0.3, 0.5, 0.7, 0.9)
#: A health draw: the episode's health vector and the step its failure strikes (None: from the reset on).
HealthDraw = tuple[np.ndarray, int | None]


@dataclass(frozen=True)
class HealthDistribution:
    """Random per-episode health, drawn with :meth:`sample`.

    Args:
        healthy_probability: share of fully healthy episodes.
        num_degraded: the possible numbers of degraded joints (an int for one).
        num_degraded_probabilities: the probability of each entry of ``num_degraded`` (None: uniform).
        weakness: the weakness levels w (h = 1 - w) drawn uniformly, or ``(low, high)`` with ``continuous``.
        continuous: draw each joint's w uniformly in ``[weakness[0], weakness[1]]``.
        joints: the joints that may degrade (ids 0..6).
        onset_probability: share of degraded episodes whose failure strikes mid-episode: healthy
            for the first ``onset_step`` steps, then the drawn health (observed as such) from that step on.
        onset_steps: ``(low, high)``, the range the onset step is drawn from uniformly (inclusive).
    """

    healthy_probability: float = 0.0
    num_degraded: int | tuple[int, ...] = (1,)
    num_degraded_probabilities: tuple[float, ...] | None = None
    weakness: tuple[float, ...] = PAPER_WEAKNESS_LEVELS
    continuous: bool = False
    joints: tuple[int, ...] = tuple(range(NUM_JOINTS))
    onset_probability: float = 0.0
    onset_steps: tuple[int, int] = (40, 80)

    def __post_init__(self) -> None:
        counts = (self.num_degraded,) if isinstance(self.num_degraded, int) else self.num_degraded
        object.__setattr__(self, "num_degraded", tuple(int(k) for k in counts))
        for name in ("weakness", "joints", "onset_steps"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.num_degraded_probabilities is not None:
            object.__setattr__(self, "num_degraded_probabilities", tuple(float(p) for p in self.num_degraded_probabilities))
        self._validate()

    def _validate(self) -> None:
        for name in ("healthy_probability", "onset_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if not self.joints or len(set(self.joints)) != len(self.joints) or not all(0 <= j < NUM_JOINTS for j in self.joints):
            raise ValueError(f"joints must be distinct joint ids in 0..{NUM_JOINTS - 1}, got {self.joints}")
        if not self.num_degraded or not all(1 <= k <= len(self.joints) for k in self.num_degraded):
            raise ValueError(f"num_degraded must lie in 1..{len(self.joints)} (the number of joints), got {self.num_degraded}")
        probabilities = self.num_degraded_probabilities
        if probabilities is not None:
            if len(probabilities) != len(self.num_degraded) or not all(0.0 <= p <= 1.0 for p in probabilities):
                raise ValueError(
                    f"num_degraded_probabilities must give one probability in [0, 1] per entry of num_degraded "
                    f"{self.num_degraded}, got {probabilities}"
                )
            if not np.isclose(sum(probabilities), 1.0):
                raise ValueError(f"num_degraded_probabilities must sum to 1, got {probabilities} (sum {sum(probabilities)})")
        if not self.weakness or not all(0.0 <= w <= 1.0 for w in self.weakness):
            raise ValueError(f"weakness levels must lie in [0, 1], got {self.weakness}")
        if self.continuous and (len(self.weakness) != 2 or self.weakness[0] > self.weakness[1]):
            raise ValueError(f"continuous weakness takes (low, high) with low <= high, got {self.weakness}")
        if len(self.onset_steps) != 2 or not 1 <= self.onset_steps[0] <= self.onset_steps[1]:
            raise ValueError(f"onset_steps must be (low, high) with 1 <= low <= high, got {self.onset_steps}")

    def sample(self, rng: np.random.Generator) -> HealthDraw:
        """One episode's health and onset step (None: the health holds from the reset on)."""
        health = np.ones(NUM_JOINTS)
        if rng.random() < self.healthy_probability:
            return health, None
        count = rng.choice(self.num_degraded, p=self.num_degraded_probabilities)
        chosen = rng.choice(self.joints, size=count, replace=False)
        if self.continuous:
            levels = rng.uniform(*self.weakness, size=count)
        else:
            levels = rng.choice(self.weakness, size=count)
        health[chosen] = 1.0 - levels
        if self.onset_probability and rng.random() < self.onset_probability:
            return health, int(rng.integers(self.onset_steps[0], self.onset_steps[1] + 1))
        return health, None


class HealthSampler(Transform):
    """Base class: writes ``"health"`` from :meth:`draw`, one draw per episode and per row of a batched env.

    At reset, each row being reset (every row, or those ``"_reset"`` flags) gets a draw. A draw
    with onset step k runs its row's steps 0..k-1 healthy and step k on under the drawn health
    (the failure strikes while step k's action executes): the observed ``("observation",
    "health")`` is ones up to the frame step k acts from and the new health from its result on.
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self._health = np.ones((0, NUM_JOINTS))
        self._onset = np.zeros(0, dtype=np.int64)
        self._steps = np.zeros(0, dtype=np.int64)

    def draw(self) -> HealthDraw:
        """The health vector of the next episode and its onset step (None: from the reset on)."""
        raise NotImplementedError

    def _command(self) -> torch.Tensor:
        health = np.where((self._steps >= self._onset)[:, None], self._health, 1.0)
        return torch.as_tensor(health, dtype=torch.float32).reshape(*self.parent.batch_size, NUM_JOINTS)

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        batch = self.parent.batch_size
        rows = batch.numel()
        if tensordict is None:
            tensordict = TensorDict(batch_size=batch)
        reset = tensordict.get("_reset", None)
        if reset is None or len(self._steps) != rows:
            resetting = np.ones(rows, dtype=bool)
            self._health, self._onset = np.ones((rows, NUM_JOINTS)), np.zeros(rows, dtype=np.int64)
            self._steps = np.zeros(rows, dtype=np.int64)
        else:
            resetting = reset.reshape(rows).cpu().numpy()
        for row in np.flatnonzero(resetting):
            health, onset = self.draw()
            self._health[row], self._onset[row], self._steps[row] = health, onset or 0, 0
        return tensordict.set(HEALTH_COMMAND_KEY, self._command())

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # The env reads the command at every step from a copy of the input: write it every step.
        if len(self._steps):
            tensordict.set(HEALTH_COMMAND_KEY, self._command())
            self._steps += 1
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

    def draw(self) -> HealthDraw:
        return self.health, None


class RandomHealth(HealthSampler):
    """Health drawn from a :class:`HealthDistribution` (onsets included) every episode.

    ``RandomHealth(num_degraded=(1, 2))`` is shorthand for ``RandomHealth(HealthDistribution(num_degraded=(1, 2)))``:
    keyword arguments other than ``seed`` are the distribution's fields.
    """

    def __init__(self, distribution: HealthDistribution | None = None, *, seed: int | Sequence[int] | None = None, **fields) -> None:
        super().__init__()
        if distribution is not None and fields:
            raise TypeError(f"give RandomHealth a HealthDistribution or its fields, not both (got {sorted(fields)})")
        self.distribution = distribution if distribution is not None else HealthDistribution(**fields)
        self.rng = np.random.default_rng(seed)

    def draw(self) -> HealthDraw:
        return self.distribution.sample(self.rng)


class FailureOnset(HealthSampler):
    """Healthy at first, ``after`` from step ``onset_step`` on (a failure mid-task).

    ``onset_step`` is an int, or ``(low, high)`` to draw it uniformly per episode (inclusive).
    ``after`` is a health vector or another :class:`HealthSampler`, drawn at each reset.
    """

    def __init__(
        self, after: Sequence[float] | np.ndarray | HealthSampler, onset_step: int | tuple[int, int], seed: int | None = None
    ) -> None:
        super().__init__()
        self.after = after if isinstance(after, HealthSampler) else FixedHealth(after)
        low, high = (onset_step, onset_step) if isinstance(onset_step, int) else onset_step
        if not 0 <= low <= high:
            raise ValueError(f"onset_step must be >= 0 (or a range low <= high), got {onset_step}")
        self.onset_range = (low, high)
        self.rng = np.random.default_rng(seed)

    def draw(self) -> HealthDraw:
        health, _ = self.after.draw()
        return health, int(self.rng.integers(self.onset_range[0], self.onset_range[1] + 1))
