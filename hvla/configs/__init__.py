"""The recipes' configurations: one draccus-parsed dataclass per recipe, nested over the library's own.

Each recipe's config (``hvla.configs.<recipe>``) is its command line: ``--help`` prints every field's
comment, ``--config_path recipes/configs/<recipe>/<preset>.yaml`` loads a preset, and nested flags
override single fields (``--train.steps 1000``, lists as YAML: ``--eval.joints "[1, 3]"``). Every
config checks itself in ``__post_init__`` with a message that names the flag, so a bad value stops
the recipe before it records, trains or writes anything.
"""

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import draccus
from draccus.utils import DecodingError, ParsingError

from hvla.devices import check_device_flags
from hvla.envs.health_transforms import HealthDistribution
from hvla.envs.tasks import INIT_STATES_PER_TASK, NUM_TASKS, check_init_states
from hvla.evaluation.agents import CheckpointAgent
from hvla.evaluation.grid import cell_init_states
from hvla.health import NUM_JOINTS
from hvla.keys import CHUNK_SIZE


def parse_config[Config](config_class: type[Config], args: Sequence[str] | None = None) -> Config:
    """``config_class`` from ``args`` (default: ``sys.argv[1:]``); an invalid value or a missing file exits with its message."""
    try:
        return draccus.parse(config_class, args=args)
    except (DecodingError, ParsingError, FileNotFoundError) as error:
        while isinstance(error.__cause__, (DecodingError, ParsingError, ValueError)):
            error = error.__cause__
        sys.exit(f"error: {error}")


def require(condition: bool, message: str) -> None:
    """Raise ValueError with ``message`` (which names the flag and its allowed values) unless ``condition``."""
    if not condition:
        raise ValueError(message)


def check_episode_selection(
    tasks: Sequence[int], joints: Sequence[int], levels: Sequence[float], episodes: int, first_init_state: int,
    max_episode_steps: int,
) -> None:
    """The tasks, degraded joints, weakness levels, episodes per cell and init states of a grid of episodes
    (``--tasks``, ``--joints``, ``--levels``, ``--episodes``, ``--first_init_state``, ``--max_episode_steps``)."""
    bad_tasks = [t for t in tasks if t not in range(NUM_TASKS)]
    require(bool(tasks) and not bad_tasks, f"--tasks must lie in 0..{NUM_TASKS - 1}, got {list(tasks)}")
    bad_joints = [j for j in joints if j not in range(NUM_JOINTS)]
    require(not bad_joints, f"--joints must lie in 0..{NUM_JOINTS - 1}, got {bad_joints}")
    require(all(0 < w <= 1 for w in levels), f"--levels must lie in (0, 1], got {list(levels)}")
    for name, value in (("episodes", episodes), ("max_episode_steps", max_episode_steps)):
        require(value >= 1, f"--{name} must be >= 1, got {value}")
    require(0 <= first_init_state < INIT_STATES_PER_TASK,
            f"--first_init_state must lie in 0..{INIT_STATES_PER_TASK - 1}, got {first_init_state}")


def dataset_paths(paths: Sequence[str | Path], flag: str) -> tuple[Path, ...]:
    """``paths`` as Paths, each checked to hold a LeRobot dataset (its meta/info.json), before any work starts."""
    paths = tuple(Path(path) for path in paths)
    for path in paths:
        require((path / "meta" / "info.json").is_file(), f"{flag}: no LeRobot dataset at {path} (no meta/info.json)")
    return paths


@dataclass(frozen=True)
class RandomPlanHealth(HealthDistribution):
    """The random plan's health draws (``hvla.envs.HealthDistribution``; every field is a flag, e.g.
    ``--health.num_degraded "[1, 2, 3]" --health.onset_probability 0.3``)."""

    # Share of fully healthy episodes.
    healthy_probability: float = 0.1
    # The possible numbers of degraded joints (drawn uniformly unless num_degraded_probabilities is set).
    num_degraded: int | tuple[int, ...] = 1
    # The weakness range (continuous) or levels w = 1 - h.
    weakness: tuple[float, ...] = (0.2, 0.95)
    # Draw each weakness uniformly in [weakness[0], weakness[1]].
    continuous: bool = True


@dataclass
class EvalConfig:
    """A recipe's closing evaluation: healthy plus every ``joints`` x the paper's weakness levels, every task,
    on the evaluation split of the init states."""

    # Degraded joints of the grid (0..6; empty: healthy only).
    joints: tuple[int, ...] = tuple(range(NUM_JOINTS))
    # Episodes per task and condition (0 skips the evaluation where a recipe allows it).
    episodes_per_cell: int = 1
    # Episode k of a cell starts from init state first_init_state + k (the evaluation split: 30..49).
    first_init_state: int = 30
    # Evaluation worker processes.
    workers: int = 2
    # Checkpoints run this many actions of each chunk before re-planning (null: the whole chunk, as the paper).
    execute_steps: int | None = None
    # Where the checkpoints run: auto (cuda, else mps, else cpu), cpu, cuda, cuda:<index> or mps (the simulation stays on the CPU).
    device: str = "auto"
    # fp32, or bf16 autocast of the checkpoints' forward pass.
    precision: str = "fp32"

    def __post_init__(self) -> None:
        self.joints = tuple(self.joints)
        bad = [j for j in self.joints if j not in range(NUM_JOINTS)]
        require(not bad, f"--eval.joints must lie in 0..{NUM_JOINTS - 1}, got {bad}")
        require(self.episodes_per_cell >= 0, f"--eval.episodes_per_cell must be >= 0, got {self.episodes_per_cell}")
        require(
            0 <= self.first_init_state < INIT_STATES_PER_TASK,
            f"--eval.first_init_state must lie in 0..{INIT_STATES_PER_TASK - 1}, got {self.first_init_state}",
        )
        require(self.workers >= 1, f"--eval.workers must be >= 1, got {self.workers}")
        require(
            self.execute_steps is None or 1 <= self.execute_steps <= CHUNK_SIZE,
            f"--eval.execute_steps must lie in 1..{CHUNK_SIZE} or be null, got {self.execute_steps}",
        )
        check_device_flags(self.device, self.precision, "eval.")
        check_init_states(
            cell_init_states(self.episodes_per_cell, self.first_init_state), "eval",
            "--eval.first_init_state with --eval.episodes_per_cell",
        )

    @property
    def enabled(self) -> bool:
        return self.episodes_per_cell > 0

    def agent(self, checkpoint: Path, name: str) -> CheckpointAgent:
        """``checkpoint`` under these execution settings (re-planning, device, precision)."""
        return CheckpointAgent(checkpoint, name, self.execute_steps, self.device, self.precision)
