"""The evaluation grid: health conditions, suites of them, and the episodes of each cell.

A *cell* is (task, condition); its episode k starts from init state first + k (mod 50) with a seed
derived from (run seed, task, condition, k) alone, so any subset of the grid, run in any order
by any worker, plays the same episodes. Condition names are short, stable and file-name safe
(``healthy``, ``J1-w0.3``, ``J1-w0.5+J3-w0.5``, ``J3-w0.7-at60``): they key the records.
"""

import hashlib
import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from hvla.envs.health_transforms import PAPER_WEAKNESS_LEVELS
from hvla.envs.tasks import INIT_STATES_PER_TASK, NUM_TASKS
from hvla.health import NUM_JOINTS

#: Weakness levels between the paper's (its levels are 0.3, 0.5, 0.7, 0.9).
BETWEEN_LEVELS: tuple[float, ...] = (0.4, 0.6, 0.8)
SUITES: tuple[str, ...] = ("paper", "between", "multi", "onset")


@dataclass(frozen=True)
class Condition:
    """Which joints are weak and how much (``(joint, weakness)`` pairs), and from which step.

    ``onset_step=None``: from the reset on. Otherwise the episode starts healthy and the
    degradation strikes at env step ``onset_step`` (:class:`~hvla.envs.FailureOnset`).
    """

    degraded: tuple[tuple[int, float], ...] = ()
    onset_step: int | None = None

    def __post_init__(self) -> None:
        for joint, weakness in self.degraded:
            if joint not in range(NUM_JOINTS):
                raise ValueError(f"joint must be one of 0..{NUM_JOINTS - 1}, got {joint!r}")
            if not 0.0 < weakness <= 1.0:
                raise ValueError(f"weakness of J{joint} must lie in (0, 1] (0 is healthy), got {weakness}")
        joints = [int(joint) for joint, _ in self.degraded]
        if len(set(joints)) != len(joints):
            raise ValueError(f"a condition names each joint at most once, got joints {joints}")
        if self.onset_step is not None and (not self.degraded or self.onset_step < 0):
            raise ValueError(f"onset_step needs a degradation and must be >= 0, got {self.onset_step}")
        object.__setattr__(self, "degraded", tuple(sorted((int(j), float(w)) for j, w in self.degraded)))

    @classmethod
    def single(cls, joint: int, weakness: float, onset_step: int | None = None) -> "Condition":
        return cls(((joint, weakness),), onset_step)

    @property
    def name(self) -> str:
        if not self.degraded:
            return "healthy"
        name = "+".join(f"J{joint}-w{weakness:g}" for joint, weakness in self.degraded)
        return name if self.onset_step is None else f"{name}-at{self.onset_step}"

    @property
    def health(self) -> tuple[float, ...]:
        """The health vector once the degradation is in force (h = 1 - w)."""
        health = np.ones(NUM_JOINTS)
        for joint, weakness in self.degraded:
            health[joint] = 1.0 - weakness
        return tuple(float(h) for h in health)

    @property
    def joint(self) -> int | None:
        """The degraded joint of a single-joint condition, else None."""
        return self.degraded[0][0] if len(self.degraded) == 1 else None

    @property
    def weakness(self) -> float:
        """The largest weakness (0 when healthy)."""
        return max((weakness for _, weakness in self.degraded), default=0.0)


@dataclass(frozen=True)
class EvalEpisode:
    """Episode ``episode`` of cell (task, condition): its init state and seed are fixed by the grid."""

    task_id: int
    condition: Condition
    episode: int
    init_state_id: int
    seed: int

    @property
    def health(self) -> tuple[float, ...]:
        """Health at the reset (healthy until the onset of a mid-episode failure)."""
        return self.condition.health if self.condition.onset_step is None else (1.0,) * NUM_JOINTS

    @property
    def key(self) -> tuple[int, str, int]:
        """(task, condition name, episode): what identifies the episode in the records."""
        return (self.task_id, self.condition.name, self.episode)


def episode_seed(run_seed: int, task_id: int, condition: str, episode: int) -> int:
    """A 31-bit seed from (run seed, task, condition name, episode), stable across processes and runs."""
    digest = hashlib.sha256(f"{run_seed}/{task_id}/{condition}/{episode}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def paper_conditions(
    joints: Iterable[int] = range(NUM_JOINTS), levels: Iterable[float] = PAPER_WEAKNESS_LEVELS
) -> list[Condition]:
    """Healthy, then every single joint at every level (the paper: 1 + 7 x 4 = 29 conditions)."""
    return [Condition(), *(Condition.single(j, w) for j in joints for w in levels)]


def between_conditions(
    joints: Iterable[int] = range(NUM_JOINTS), levels: Iterable[float] = BETWEEN_LEVELS
) -> list[Condition]:
    """Single joints at levels between the paper's."""
    return [Condition.single(j, w) for j in joints for w in levels]


def multi_joint_conditions(joints: Iterable[int] = range(NUM_JOINTS), level: float = 0.5) -> list[Condition]:
    """Every pair of joints, both at ``level``."""
    return [Condition(((a, level), (b, level))) for a, b in itertools.combinations(sorted(joints), 2)]


def onset_conditions(
    joints: Iterable[int] = range(NUM_JOINTS),
    levels: Iterable[float] = PAPER_WEAKNESS_LEVELS,
    onset_steps: Iterable[int] = (60,),
) -> list[Condition]:
    """Single joints failing mid-episode: healthy until each onset step, then at each level."""
    return [Condition.single(j, w, s) for s in onset_steps for j in joints for w in levels]


def cell_init_states(episodes_per_cell: int, first_init_state: int = 0) -> list[int]:
    """The init states of a cell's episodes: ``first_init_state + k`` (mod 50) for episode k."""
    if not 0 <= first_init_state < INIT_STATES_PER_TASK:
        raise ValueError(f"first_init_state must lie in 0..{INIT_STATES_PER_TASK - 1}, got {first_init_state}")
    return [(first_init_state + k) % INIT_STATES_PER_TASK for k in range(episodes_per_cell)]


def grid_episodes(
    conditions: Sequence[Condition],
    tasks: Iterable[int] = range(NUM_TASKS),
    episodes_per_cell: int = 10,
    run_seed: int = 0,
    first_init_state: int = 0,
) -> list[EvalEpisode]:
    """Every task x condition x episode, task-major; duplicate conditions are played once.

    Episode k starts from init state ``first_init_state + k`` (mod 50, :func:`cell_init_states`):
    recipes evaluate on ``hvla.envs.tasks.EVAL_INIT_STATES``, never on the starts they train on.
    """
    tasks = list(tasks)
    bad = [t for t in tasks if not 0 <= t < NUM_TASKS]
    if bad:
        raise ValueError(f"tasks must lie in 0..{NUM_TASKS - 1}, got {bad}")
    if episodes_per_cell < 1:
        raise ValueError(f"episodes_per_cell must be >= 1, got {episodes_per_cell}")
    unique = list(dict.fromkeys(conditions))
    init_states = cell_init_states(episodes_per_cell, first_init_state)
    return [
        EvalEpisode(task, condition, k, init_state, episode_seed(run_seed, task, condition.name, k))
        for task in tasks
        for condition in unique
        for k, init_state in enumerate(init_states)
    ]
