"""The configuration of ``recipes/evaluate.py``: what to evaluate, the grid, where episodes run."""

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from hvla.configs import check_episode_selection, require
from hvla.devices import check_device_flags
from hvla.envs import MAX_EPISODE_STEPS, NUM_TASKS, PAPER_WEAKNESS_LEVELS, EnvBackend
from hvla.envs.tasks import EVAL_INIT_STATES
from hvla.evaluation import (
    BETWEEN_LEVELS,
    EXECUTORS,
    SUITES,
    TRUE_HEALTH,
    Agent,
    Condition,
    ExpertAgent,
    between_conditions,
    multi_joint_conditions,
    onset_conditions,
    paper_conditions,
    parse_checkpoint,
    with_health_sources,
)
from hvla.evaluation.grid import cell_init_states
from hvla.evaluation.paper import PAPER_EPISODES_PER_CELL
from hvla.health import NUM_JOINTS


@dataclass
class EvaluateConfig:
    """Evaluate checkpoints and the scripted expert on the task x joint x weakness grid."""

    # save_pretrained directories, each NAME=PATH or PATH (named after its directory).
    checkpoint: list[str] = field(default_factory=list)
    # Checkpoints run this many actions of each chunk before re-planning (null: the whole chunk, as the paper).
    execute_steps: int | None = None
    # Average the actions of the chunks that overlap each step, weighted exp(-m i) from the oldest (ACT's temporal
    # ensembling; with --execute_steps; null: run each chunk's own actions).
    ensemble_decay: float | None = None
    # Where the checkpoints run: auto (cuda, else mps, else cpu), cpu, cuda, cuda:<index> or mps (the simulation stays on the CPU).
    device: str = "auto"
    # fp32, or bf16 autocast of the checkpoints' forward pass.
    precision: str = "fp32"
    # What health-conditioned checkpoints read: truth (the true health) and/or NAME=ESTIMATOR_DIR (a HealthEstimator's
    # estimate; evaluated as <checkpoint>-NAME), e.g. "[truth, estimated=outputs/estimator/model]".
    health: list[str] = field(default_factory=lambda: [TRUE_HEALTH])
    # Estimating checkpoints hold each weakness their estimate shows for this many steps in a row for the rest of the
    # episode (hvla.modules.HealthLatch: a joint at rest shows nothing, and a motor does not recover; null: each step's estimate).
    health_latch: int | None = None
    # The scripted expert: aware (of health) and/or blind.
    expert: list[str] = field(default_factory=list)
    # The model the tables compare to (default: the first given).
    baseline: str | None = None
    # Suites of conditions: paper, between, multi, onset.
    suites: list[str] = field(default_factory=lambda: ["paper"])
    tasks: list[int] = field(default_factory=lambda: list(range(NUM_TASKS)))
    # Degraded joints (empty: healthy only).
    joints: list[int] = field(default_factory=lambda: list(range(NUM_JOINTS)))
    # Weakness levels of the tables (paper and onset suites).
    levels: list[float] = field(default_factory=lambda: list(PAPER_WEAKNESS_LEVELS))
    # Weakness levels of the between suite.
    between_levels: list[float] = field(default_factory=lambda: list(BETWEEN_LEVELS))
    # Weakness of both joints in the multi suite.
    multi_level: float = 0.5
    # Env steps at which onset failures strike.
    onset_steps: list[int] = field(default_factory=lambda: [60])
    # Episodes per (task, condition) cell.
    episodes: int = 10
    # Episode k starts from init state first + k (mod 50); null: the evaluation split's start, 30.
    first_init_state: int | None = None
    max_episode_steps: int = MAX_EPISODE_STEPS
    seed: int = 0
    # Records, tables, plots and videos go here; re-running plays only what is missing.
    out: Path = Path("outputs/eval")
    # Where episodes run: inline, process, submitit, ray.
    executor: str = "process"
    env: EnvBackend = field(default_factory=EnvBackend)
    # Jobs in parallel (default: one per core).
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    episodes_per_job: int = 8
    # submitit: slurm or local (default: slurm if there, else local).
    submitit_cluster: str | None = None
    # submitit: KEY=VALUE options, e.g. slurm_partition=cpu.
    submitit_option: list[str] = field(default_factory=list)
    # ray: a running Ray cluster (default: start a local one).
    ray_address: str | None = None
    # Film episode 0 of these TASK:CONDITION cells, e.g. 0:J1-w0.5.
    video_cells: list[str] = field(default_factory=list)
    # Only rebuild the tables and plots from the records.
    report_only: bool = False
    # MODEL=PAPER_MODEL: a model's tables beside the paper's published ones (hvla/evaluation/paper.py), PAPER_MODEL
    # baseline (its VLA-Adapter base) or ours (its health-conditioned model), e.g. "[base=baseline, ours=ours]".
    beside_paper: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.first_init_state is None:
            self.first_init_state = EVAL_INIT_STATES.start
        check_device_flags(self.device, self.precision)
        require(not set(self.expert) - {"aware", "blind"}, f"--expert takes aware and/or blind, got {self.expert}")
        require(bool(self.health), f"--health names no health source: give {TRUE_HEALTH} and/or NAME=ESTIMATOR_DIR")
        if self.health_latch is not None:
            require(self.health_latch >= 1, f"--health_latch must be >= 1 steps, got {self.health_latch}")
            require(self.health != [TRUE_HEALTH], "--health_latch holds an estimate: give --health NAME=ESTIMATOR_DIR too")
        require(not set(self.suites) - set(SUITES), f"--suites must be among {list(SUITES)}, got {self.suites}")
        require(self.executor in EXECUTORS, f"--executor must be one of {list(EXECUTORS)}, got {self.executor!r}")
        check_episode_selection(self.tasks, self.joints, self.levels, self.episodes, self.first_init_state,
                                self.max_episode_steps)
        require(all(0 < w <= 1 for w in self.between_levels), f"--between_levels must lie in (0, 1], got {self.between_levels}")
        require(0 < self.multi_level <= 1, f"--multi_level must lie in (0, 1], got {self.multi_level}")
        require(all(s >= 0 for s in self.onset_steps), f"--onset_steps must be >= 0, got {self.onset_steps}")
        for name in ("workers", "episodes_per_job"):
            require(getattr(self, name) >= 1, f"--{name} must be >= 1, got {getattr(self, name)}")
        require(self.report_only or self.checkpoint or self.expert,
                "nothing to evaluate: give --checkpoint and/or --expert (or --report_only true)")
        self.submitit_options()
        self.filmed_cells()
        self.agents()
        self.paper_pairs()
        on_train_split = sorted(set(cell_init_states(self.episodes, self.first_init_state)) - set(EVAL_INIT_STATES))
        if self.checkpoint and on_train_split:
            warnings.warn(
                f"--first_init_state {self.first_init_state} with --episodes {self.episodes} evaluates checkpoints on "
                f"init states {on_train_split}, outside the evaluation split {EVAL_INIT_STATES.start}.."
                f"{EVAL_INIT_STATES.stop - 1}: recipes train on those starts",
                stacklevel=2,
            )

    def agents(self) -> list[Agent]:
        """The checkpoints (checked to load) and experts, in the order given."""
        checkpoints = [
            agent
            for c in self.checkpoint
            for agent in with_health_sources(parse_checkpoint(c, self.execute_steps, self.device, self.precision, self.ensemble_decay), self.health, self.health_latch)
        ]
        return checkpoints + [ExpertAgent(kind == "aware") for kind in self.expert]

    def conditions(self) -> list[Condition]:
        suites = {
            "paper": lambda: paper_conditions(self.joints, self.levels),
            "between": lambda: between_conditions(self.joints, self.between_levels),
            "multi": lambda: multi_joint_conditions(self.joints, self.multi_level),
            "onset": lambda: onset_conditions(self.joints, self.levels, self.onset_steps),
        }
        return [condition for suite in self.suites for condition in suites[suite]()]

    def filmed_cells(self) -> set[tuple[int, str]]:
        """The (task, condition name) cells of ``video_cells``."""
        names = {condition.name for condition in self.conditions()}
        parsed = set()
        for cell in self.video_cells:
            task, sep, condition = cell.partition(":")
            require(sep and task.isdigit() and int(task) in self.tasks and condition in names,
                    f"--video_cells {cell!r}: expected TASK:CONDITION, task in {self.tasks}, one of {sorted(names)}")
            parsed.add((int(task), condition))
        return parsed

    def paper_pairs(self) -> dict[str, str]:
        """Our model -> the paper's model, from ``beside_paper``."""
        pairs = {}
        for pair in self.beside_paper:
            model, sep, paper_model = pair.partition("=")
            require(bool(sep and model) and paper_model in PAPER_EPISODES_PER_CELL,
                    f"--beside_paper {pair!r}: expected MODEL=PAPER_MODEL, PAPER_MODEL one of {sorted(PAPER_EPISODES_PER_CELL)}")
            pairs[model] = paper_model
        return pairs

    def submitit_options(self) -> dict:
        parsed = {}
        for option in self.submitit_option:
            key, sep, value = option.partition("=")
            require(bool(sep and key), f"--submitit_option {option!r}: expected KEY=VALUE")
            parsed[key] = int(value) if value.isdigit() else value
        return parsed
