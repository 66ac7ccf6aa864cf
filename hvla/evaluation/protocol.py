"""Run the grid for several agents (resumable) and write the report (tables, heatmaps).

:func:`evaluate` plays every episode not yet in ``<out>/episodes.csv``, in jobs of a few
episodes on an executor, and appends each job's records as it finishes; :func:`evaluate_grid` is
the one call recipes use (a grid on local worker processes, returning the records). :func:`write_report`
turns the records into the paper's tables (markdown and LaTeX), a per-cell summary with
Wilson intervals and the heatmaps.
"""

import dataclasses
import time
from collections.abc import Collection, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm import tqdm

from hvla.envs import MAX_EPISODE_STEPS, NUM_TASKS, EnvBackend
from hvla.evaluation.agents import Agent
from hvla.evaluation.code_version import episode_code_version
from hvla.evaluation.executors import Executor, make_executor, run_jobs
from hvla.evaluation.grid import Condition, EvalEpisode, grid_episodes
from hvla.evaluation.paper import beside_the_paper, beside_the_paper_markdown
from hvla.evaluation.plots import condition_order, joint_weakness_matrix, plot_heatmap, task_condition_matrix
from hvla.evaluation.records import (
    RECORDS_FILE,
    RecordsFile,
    agent_id,
    exclusive_run,
    latest_agents,
    read_records,
    record_agents,
)
from hvla.evaluation.runner import EvalJob, run_job
from hvla.evaluation.stats import cell_summary, paired_by_suite, paired_differences
from hvla.evaluation.tables import (
    Table,
    comparison_table,
    conditions_table,
    per_joint_table,
    per_task_table,
    record_suites,
    suites_table,
    to_latex,
    to_markdown,
)


@dataclass(frozen=True)
class RunStats:
    """What one agent's part of a run played, and how fast (wall time includes worker start-up)."""

    agent: str
    episodes: int
    skipped: int
    successes: int
    env_steps: int
    wall_s: float
    #: Worker CPU seconds over the episodes: the run's cost on a machine with nothing else to do.
    cpu_s: float

    @property
    def episodes_per_s(self) -> float:
        return self.episodes / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def env_steps_per_s(self) -> float:
        return self.env_steps / self.wall_s if self.wall_s > 0 else float("nan")

    def idle_machine_s(self, episodes: int, workers: int) -> float:
        """Wall seconds ``episodes`` such episodes would take on ``workers`` otherwise idle cores (from CPU time)."""
        return self.cpu_s / self.episodes * episodes / workers if self.episodes else float("nan")


def video_path(out: Path, model: str, episode: EvalEpisode) -> Path:
    return out / "videos" / model / f"T{episode.task_id}_{episode.condition.name}_ep{episode.episode}.mp4"


def make_jobs(
    agent: Agent,
    episodes: Sequence[EvalEpisode],
    out: Path,
    max_episode_steps: int,
    episodes_per_job: int,
    video_cells: Collection[tuple[int, str]] = (),
    backend: EnvBackend = EnvBackend(),
) -> list[EvalJob]:
    """Jobs of ``episodes_per_job`` consecutive episodes; episode 0 of each ``video_cells`` (task, condition) is filmed."""
    if episodes_per_job < 1:
        raise ValueError(f"episodes_per_job must be >= 1, got {episodes_per_job}")

    def video(episode: EvalEpisode) -> str | None:
        filmed = episode.episode == 0 and (episode.task_id, episode.condition.name) in video_cells
        return str(video_path(out, agent.name, episode)) if filmed else None

    return [
        EvalJob(agent, tuple(part), tuple(video(e) for e in part), max_episode_steps, backend)
        for part in (episodes[i : i + episodes_per_job] for i in range(0, len(episodes), episodes_per_job))
    ]


def unrecorded_episodes(
    records: RecordsFile, agents: dict[str, str], episodes: Sequence[EvalEpisode]
) -> dict[str, list[EvalEpisode]]:
    """Each model's episodes not yet in ``records`` under its agent id (``agents``: name -> id);
    raises ValueError on one recorded from another start."""
    recorded = records.done_keys()
    missing = {model: [] for model in agents}
    for model, agent in agents.items():
        for episode in episodes:
            start = recorded.get((model, agent, *episode.key))
            if start is None:
                missing[model].append(episode)
            elif start != (episode.seed, episode.init_state_id):
                raise ValueError(
                    f"{records.path}: {model} {episode.key} was recorded with (seed, init state) {start}, this run "
                    f"plays {(episode.seed, episode.init_state_id)} (another run seed or first init state): "
                    "use another output directory"
                )
    return missing


def run_settings(max_episode_steps: int, backend: EnvBackend) -> dict[str, Any]:
    """What besides the agent decides an episode's outcome: the run's settings and the code that plays it
    (:mod:`~hvla.evaluation.code_version`)."""
    return {
        "max_episode_steps": max_episode_steps,
        "backend": asdict(backend),
        "episode_code": episode_code_version(backend.name),
    }


def agent_ids(agents: Sequence[Agent], max_episode_steps: int, backend: EnvBackend) -> dict[str, str]:
    """Each agent's id (name -> id) under :func:`run_settings` (see :func:`~hvla.evaluation.records.agent_id`)."""
    settings = run_settings(max_episode_steps, backend)
    return {agent.name: agent_id({**agent.identity(), **settings}) for agent in agents}


def evaluate(
    agents: Sequence[Agent],
    episodes: Sequence[EvalEpisode],
    out: Path,
    executor: Executor,
    max_episode_steps: int,
    episodes_per_job: int = 8,
    video_cells: Collection[tuple[int, str]] = (),
    progress: bool = True,
    backend: EnvBackend = EnvBackend(),
) -> list[RunStats]:
    """Play every (agent, episode) not yet recorded under ``out`` on ``executor``'s workers, in the simulator
    ``backend``; one :class:`RunStats` per agent.

    Records are keyed by agent id: a retrained checkpoint, another episode limit or simulator
    plays its episodes afresh. Runs into the same ``out`` take turns (the second plays what the
    first left missing). Raises ValueError if ``out`` holds the same episode with another seed or
    init state.
    """
    names = [agent.name for agent in agents]
    if len(set(names)) != len(names):
        raise ValueError(f"agent names must be unique, got {names}")
    if max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    ids = agent_ids(agents, max_episode_steps, backend)
    with exclusive_run(out):
        records = RecordsFile(out / RECORDS_FILE)
        missing = unrecorded_episodes(records, ids, episodes)
        settings = run_settings(max_episode_steps, backend)
        record_agents(out, {ids[a.name]: {"model": a.name, "description": a.describe(), **a.identity(), **settings} for a in agents})
        stats = []
        for agent in agents:
            todo = missing[agent.name]
            jobs = make_jobs(agent, todo, out, max_episode_steps, episodes_per_job, video_cells, backend)
            bar = tqdm(total=len(todo), desc=agent.name, unit="episode", disable=not progress or not todo)
            played = successes = steps = 0
            cpu = 0.0
            start = time.perf_counter()
            for _, results in run_jobs(executor, run_job, jobs):
                results = [dataclasses.replace(r, agent_id=ids[agent.name]) for r in results]
                records.append(results)
                played += len(results)
                successes += sum(r.success for r in results)
                steps += sum(r.steps for r in results)
                cpu += sum(r.cpu_time_s for r in results)
                bar.update(len(results))
                rate = steps / (time.perf_counter() - start)
                bar.set_postfix(success=f"{successes / played:.0%}", steps_per_s=f"{rate:.0f}")
            bar.close()
            wall = time.perf_counter() - start
            stats.append(RunStats(agent.name, played, len(episodes) - len(todo), successes, steps, wall, cpu))
        return stats


def _write_table(table: Table, directory: Path, stem: str, agents: str) -> list[Path]:
    """``table`` as markdown and LaTeX, its caption naming the agent id behind each model."""
    directory.mkdir(parents=True, exist_ok=True)
    table = dataclasses.replace(table, caption=f"{table.caption} (agents: {agents})")
    markdown, latex = directory / f"{stem}.md", directory / f"{stem}.tex"
    markdown.write_text(to_markdown(table))
    latex.write_text(to_latex(table))
    return [markdown, latex]


def write_report(
    records: pd.DataFrame,
    out: Path,
    models: Sequence[str],
    levels: Sequence[float],
    joints: Sequence[int],
    beside_paper: Mapping[str, str] | None = None,
) -> list[Path]:
    """Tables (``models[0]`` is the baseline), ``cells.csv`` and heatmaps under ``out``; returns the files written.

    Each model is its latest agent (see :func:`~hvla.evaluation.records.latest_agents`); captions
    and ``cells.csv`` name its agent id (``run.json`` says what it is). ``beside_paper`` (our model ->
    the paper's, see :mod:`~hvla.evaluation.paper`) adds ``beside_paper_<model>.md`` (per condition)
    and ``beside_paper_<model>_per_task.csv``.
    """
    records = records[records["model"].isin(models)]
    if records.empty:
        raise ValueError(f"no records of {list(models)} to report on")
    records = latest_agents(records)
    ids = records.groupby("model")["agent_id"].first()
    agents = ", ".join(f"{model} = {ids[model]}" for model in models if model in ids)
    tables, plots = out / "tables", out / "plots"
    written = []
    conditions = condition_order(records)
    paper = {Condition().name} | {Condition.single(j, w).name for j in joints for w in levels}
    if paper & set(conditions):  # the joint x level tables (an onset-only run has none of their cells)
        for model in models:
            written += _write_table(per_joint_table(records, model, levels, joints), tables, f"per_joint_{model}", agents)
        written += _write_table(per_task_table(records, models, levels, joints), tables, "per_task", agents)
        if len(models) > 1:
            written += _write_table(comparison_table(records, models, levels, joints), tables, "comparison", agents)
    for model in models[1:]:
        path = tables / f"paired_{model}_vs_{models[0]}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        paired_differences(records, model, models[0], by_joint=True).to_csv(path, index=False)
        written.append(path)
    others = [c for c in conditions if c not in paper]
    if others:
        written += _write_table(conditions_table(records, models, others), tables, "conditions", agents)
    suites = record_suites(records, levels)
    if suites[suites != "healthy"].nunique() > 1:  # more than one suite of degradations: each one pooled
        written += _write_table(suites_table(records, models, levels), tables, "suites", agents)
        for model in models[1:]:
            path = tables / f"paired_suites_{model}_vs_{models[0]}.csv"
            paired_by_suite(records, model, models[0], suites).to_csv(path, index=False)
            written.append(path)

    for model, paper_model in (beside_paper or {}).items():
        table = beside_the_paper(records, model, paper_model)
        path = tables / f"beside_paper_{model}.md"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{model} ({ids[model]}) beside the paper's {paper_model}, pooled over tasks\n\n"
                        + beside_the_paper_markdown(table, model, paper_model))
        per_task = tables / f"beside_paper_{model}_per_task.csv"
        beside_the_paper(records, model, paper_model, by=("task", "condition")).to_csv(per_task, index=False)
        written += [path, per_task]

    summary = pd.concat(
        [
            cell_summary(records, ["model", "agent_id", "task", "condition"]),
            cell_summary(records, ["model", "agent_id", "condition"]),
        ]
    ).astype({"task": "Int64"})  # empty task: pooled over tasks
    summary.to_csv(out / "cells.csv", index=False)
    written.append(out / "cells.csv")

    matrices = {
        model: (joint_weakness_matrix(records, model), task_condition_matrix(records, model, conditions))
        for model in models
    }
    has_single_joint_cells = all(by_joint.size for by_joint, _ in matrices.values())  # not in a healthy-only run
    for model, (by_joint, by_task) in matrices.items():
        title = f"{model}: success"
        if has_single_joint_cells:
            written.append(plot_heatmap(by_joint, title, plots / f"joint_weakness_{model}.png", xlabel="weakness w"))
        written.append(plot_heatmap(by_task, title, plots / f"task_condition_{model}.png"))
    baseline_joint, baseline_task = matrices[models[0]]
    for model in models[1:]:
        by_joint, by_task = matrices[model]
        stem, title = plots / f"difference_{model}_minus_{models[0]}", f"{model} minus {models[0]}"
        if has_single_joint_cells:
            written.append(plot_heatmap(by_joint - baseline_joint, title, Path(f"{stem}_joint_weakness.png"), True, "weakness w"))
        written.append(plot_heatmap(by_task - baseline_task, title, Path(f"{stem}_task_condition.png"), True))
    return written


def evaluate_grid(
    agents: Sequence[Agent],
    conditions: Sequence[Condition],
    out: Path,
    tasks: Sequence[int] = range(NUM_TASKS),
    episodes_per_cell: int = 10,
    workers: int = 2,
    first_init_state: int = 0,
    seed: int = 0,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    backend: EnvBackend = EnvBackend(),
) -> pd.DataFrame:
    """Play (or resume) ``agents`` on ``conditions`` x ``tasks`` in worker processes; the records of
    these agents (their current agent ids) under ``out``."""
    episodes = grid_episodes(conditions, tasks, episodes_per_cell, seed, first_init_state)
    executor = make_executor("process", workers, out / "submitit")
    finished = False
    try:
        evaluate(agents, episodes, Path(out), executor, max_episode_steps, backend=backend)
        finished = True
    finally:
        executor.close(cancel=not finished)
    records = read_records(Path(out) / RECORDS_FILE)
    return records[records["agent_id"].isin(agent_ids(agents, max_episode_steps, backend).values())]
