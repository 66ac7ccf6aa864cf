"""Collection plans (which episodes to record) and a resumable, parallel collector.

A plan is a list of :class:`EpisodeSpec`: task, init state and health of each episode, fixed
when the plan is built, so that a run is reproducible and can resume: every finished episode
(saved or discarded) is logged in ``<root>/collection_log.jsonl`` in the same commit as the
episode itself (``hvla.data.commits``), and a re-run skips the specs the last commit logged.
Episodes come from the scripted expert (health-aware by default) or from a policy checkpoint
(source = policy), played through an executor (``hvla.evaluation.executors``: in-process, a
local process pool, submitit or Ray) whose workers each build their env once.
"""

import dataclasses
import json
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hvla.agents.episodes import EpisodeJob, EpisodeRunnerFactory, forget_built_runner, play_job
from hvla.data.commits import committed_log
from hvla.data.configuration import RecordingConfig
from hvla.data.features import HEALTHY, SEVERAL_JOINTS, SOURCE_KEY, EpisodeMetadata, Source
from hvla.data.writer import EpisodeWriter
from hvla.envs.health_transforms import PAPER_WEAKNESS_LEVELS, HealthDistribution
from hvla.envs.tasks import INIT_STATES_PER_TASK, NUM_TASKS, TRAIN_INIT_STATES
from hvla.evaluation.executors import Executor, make_executor, run_jobs
from hvla.health import NUM_JOINTS, health_from_weakness, validate_health


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to record: where it starts, with which health, from which step, and how much
    DART noise the expert's executed actions get (``hvla.envs.ExecutionNoise``; 0 = a clean demonstration).

    With ``onset_step`` k the arm is healthy for steps 0..k-1 and ``health`` strikes at step k
    (``hvla.envs.FailureOnset``): every frame's ``observation.health`` is the health in force.
    """

    task_id: int
    init_state_id: int
    health: tuple[float, ...]
    execution_noise: float = 0.0
    onset_step: int | None = None

    def __post_init__(self) -> None:
        if self.onset_step is not None and (self.onset_step < 1 or all(h == 1.0 for h in self.health)):
            raise ValueError(f"onset_step needs a degraded health and must be >= 1, got {self.onset_step} for {self.health}")

    @classmethod
    def make(
        cls, task_id: int, init_state_id: int, health: np.ndarray, execution_noise: float = 0.0, onset_step: int | None = None
    ) -> "EpisodeSpec":
        return cls(
            int(task_id), int(init_state_id) % INIT_STATES_PER_TASK, tuple(float(h) for h in validate_health(health)),
            float(execution_noise), None if onset_step is None else int(onset_step),
        )

    @property
    def seed(self) -> int:
        """A seed that is a pure function of the spec (for the execution noise; specs without an onset
        keep the seeds they had before onsets existed)."""
        fields = asdict(self)
        if self.onset_step is None:
            del fields["onset_step"]
        return zlib.crc32(json.dumps(fields).encode())

    def metadata(self, source: Source) -> EpisodeMetadata:
        """Dataset metadata: which joint is degraded (or healthy / several) and how much."""
        weakness = 1.0 - np.asarray(self.health)
        degraded = np.flatnonzero(weakness > 0)
        joint = HEALTHY if degraded.size == 0 else int(degraded[0]) if degraded.size == 1 else SEVERAL_JOINTS
        return EpisodeMetadata(
            task_id=self.task_id,
            init_state_id=self.init_state_id,
            source=source,
            degraded_joint=joint,
            weakness=float(weakness.max()) if degraded.size else 0.0,
        )


def healthy_plan(episodes_per_task: int, first_init_state: int = 0) -> list[EpisodeSpec]:
    """``episodes_per_task`` healthy episodes of every task."""
    return [
        EpisodeSpec.make(task, first_init_state + k, np.ones(NUM_JOINTS))
        for task in range(NUM_TASKS)
        for k in range(episodes_per_task)
    ]


def with_execution_noise(specs: Iterable[EpisodeSpec], std: float) -> list[EpisodeSpec]:
    """The same episodes played with DART noise of ``std`` on the executed actions."""
    if not 0.0 <= std <= 1.0:
        raise ValueError(f"execution noise std must lie in [0, 1] action units, got {std}")
    return [dataclasses.replace(spec, execution_noise=float(std)) for spec in specs]


def grid_plan(
    episodes_per_cell: int,
    weakness_levels: Iterable[float] = PAPER_WEAKNESS_LEVELS,
    joints: Iterable[int] = range(NUM_JOINTS),
    tasks: Iterable[int] = range(NUM_TASKS),
) -> list[EpisodeSpec]:
    """Every task x joint x weakness level, ``episodes_per_cell`` episodes each (init states 0, 1, ...)."""
    return [
        EpisodeSpec.make(task, k, health_from_weakness(joint, level))
        for task in tasks
        for joint in joints
        for level in weakness_levels
        for k in range(episodes_per_cell)
    ]


def paper_plan() -> list[EpisodeSpec]:
    """The paper's dataset shape: every joint x level with 2 episodes (tasks in turn), plus 50 healthy."""
    degraded = [
        EpisodeSpec.make(index % NUM_TASKS, index // NUM_TASKS, health_from_weakness(joint, level))
        for index, (joint, level) in enumerate(
            (joint, level) for joint in range(NUM_JOINTS) for level in PAPER_WEAKNESS_LEVELS for _ in range(2)
        )
    ]
    return degraded + healthy_plan(5, first_init_state=10)


#: The random plan's default health: one joint at a continuous weakness, a tenth of the episodes healthy.
RANDOM_PLAN_HEALTH = HealthDistribution(healthy_probability=0.1, num_degraded=1, weakness=(0.2, 0.95), continuous=True)


def random_plan(
    episodes: int,
    health: HealthDistribution = RANDOM_PLAN_HEALTH,
    init_states: Sequence[int] = TRAIN_INIT_STATES,
    tasks: Sequence[int] = range(NUM_TASKS),
    seed: int = 0,
) -> list[EpisodeSpec]:
    """``episodes`` random tasks, init states (from ``init_states``: the training split by default) and
    health draws of ``health`` (onsets included): the same distribution the env transforms draw from."""
    rng = np.random.default_rng(seed)
    specs = []
    for _ in range(episodes):
        task, init_state = int(rng.choice(tasks)), int(rng.choice(init_states))
        vector, onset = health.sample(rng)
        specs.append(EpisodeSpec.make(task, init_state, vector, onset_step=onset))
    return specs


def completed_specs(root: Path) -> set[EpisodeSpec]:
    """Specs already recorded (saved or discarded) by the last commit of an earlier run."""
    return {
        EpisodeSpec(**{**entry["spec"], "health": tuple(entry["spec"]["health"])}) for entry in committed_log(Path(root))
    }


def collect(
    specs: list[EpisodeSpec],
    writer: EpisodeWriter,
    factory: EpisodeRunnerFactory,
    source: Source,
    workers: int = 1,
    executor: Executor | None = None,
) -> dict[str, int]:
    """Play and record every spec not yet logged; returns counts of saved / discarded / skipped / successful.

    Episodes run on ``executor`` (default: in this process for one worker, else a pool of
    ``workers`` processes) and are recorded in plan order. They are recorded as ``source``
    unless their rollout carries its own at ``SOURCE_KEY``
    (``hvla.agents.episodes.PolicyFirstEpisodes`` mixes policy and expert episodes).
    """
    done = completed_specs(writer.config.root)
    todo = [spec for spec in specs if spec not in done]
    counts = {"saved": 0, "discarded": 0, "skipped": len(specs) - len(todo), "successful": 0}
    if not todo:
        return counts
    own_executor = executor is None
    if own_executor:
        executor = make_executor("inline" if workers <= 1 else "process", workers, writer.config.root)
    progress = tqdm(total=len(todo), desc="collecting", unit="episode")
    finished = False
    try:
        for job, rollout in run_jobs(executor, play_job, (EpisodeJob(factory, spec) for spec in todo), ordered=True):
            spec = job.start
            episode_source = Source(int(rollout[SOURCE_KEY][0])) if SOURCE_KEY in rollout.keys() else source
            success = bool(rollout["next", "success"].any())
            index = writer.add_episode(rollout, spec.metadata(episode_source), {"spec": asdict(spec), "success": success})
            counts["saved" if index is not None else "discarded"] += 1
            counts["successful"] += success
            progress.update()
            progress.set_postfix(success=f"{counts['successful'] / (counts['saved'] + counts['discarded']):.0%}")
        finished = True
    finally:
        progress.close()
        if own_executor:
            executor.close(cancel=not finished)
        forget_built_runner()
    return counts


def ensure_dataset(
    root: Path,
    specs: list[EpisodeSpec],
    factory: EpisodeRunnerFactory,
    source: Source = Source.SCRIPTED,
    keep_only_successful: bool = True,
    workers: int = 1,
    executor: Executor | None = None,
) -> Path:
    """The dataset at ``root`` with every spec recorded: collects what is missing (a no-op when complete:
    a complete dataset of an older hvla's features is read, not reopened for writing). An interrupted
    collection resumes from its last commit."""
    if set(specs) <= completed_specs(root):
        return Path(root)
    with EpisodeWriter(RecordingConfig(root=Path(root), keep_only_successful=keep_only_successful)) as writer:
        collect(specs, writer, factory, source, workers, executor)
    return Path(root)
