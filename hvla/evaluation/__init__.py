"""The evaluation protocol: task x joint x weakness grids, per-episode records, tables, heatmaps, videos.

Pieces, in the order a run uses them (``recipes/evaluate.py`` puts them together):

- :mod:`~hvla.evaluation.grid`: :class:`Condition` (which joints are weak, how much, from
  which step) and suites of them; :func:`grid_episodes` fixes every episode's init state and seed;
- :mod:`~hvla.evaluation.agents`: what is evaluated (:class:`ExpertAgent`, :class:`CheckpointAgent`);
- :mod:`~hvla.evaluation.runner`: the worker side (:func:`run_job`: envs and policy built in
  the worker, episodes played with :func:`hvla.agents.episodes.play`, optional mp4s);
- :mod:`~hvla.evaluation.executors`: where jobs run (``inline``, ``process``, ``submitit``, ``ray``);
- :mod:`~hvla.evaluation.records`: the append-only ``episodes.csv`` and ``run.json`` (resume);
- :mod:`~hvla.evaluation.protocol`: :func:`evaluate` (resumable run) and :func:`write_report`;
- :mod:`~hvla.evaluation.stats`, :mod:`~hvla.evaluation.tables`, :mod:`~hvla.evaluation.plots`;
- :mod:`~hvla.evaluation.paper`: the paper's published Tables 1-3, and a model's records beside them.
"""

from hvla.evaluation.agents import (
    TRUE_HEALTH,
    Agent,
    CheckpointAgent,
    ExpertAgent,
    ResidualAgent,
    parse_checkpoint,
    with_health_sources,
)
from hvla.evaluation.executors import EXECUTORS, Executor, make_executor, run_jobs
from hvla.evaluation.grid import (
    BETWEEN_LEVELS,
    SUITES,
    Condition,
    EvalEpisode,
    between_conditions,
    episode_seed,
    grid_episodes,
    multi_joint_conditions,
    onset_conditions,
    paper_conditions,
)
from hvla.evaluation.paper import PAPER_EPISODES_PER_CELL, beside_the_paper, beside_the_paper_markdown, paper_cells
from hvla.evaluation.protocol import RunStats, agent_ids, evaluate, evaluate_grid, write_report
from hvla.evaluation.records import RECORDS_FILE, EpisodeRecord, RecordsFile, agent_id, latest_agents, read_records
from hvla.evaluation.runner import EpisodeRunner, EvalJob, run_job, write_rollout_video
from hvla.evaluation.stats import (
    DEGRADED_POOL,
    Cell,
    Decision,
    cell_summary,
    differences_beyond_noise,
    fisher_exact_p,
    keep_or_discard,
    mcnemar_exact_p,
    paired_by_suite,
    paired_differences,
    wilson_interval,
)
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

__all__ = [
    "TRUE_HEALTH",
    "EXECUTORS",
    "BETWEEN_LEVELS",
    "RECORDS_FILE",
    "SUITES",
    "Agent",
    "Executor",
    "Cell",
    "CheckpointAgent",
    "Condition",
    "DEGRADED_POOL",
    "EpisodeRecord",
    "EpisodeRunner",
    "EvalEpisode",
    "EvalJob",
    "ExpertAgent",
    "RecordsFile",
    "RunStats",
    "evaluate_grid",
    "Table",
    "between_conditions",
    "cell_summary",
    "mcnemar_exact_p",
    "fisher_exact_p",
    "PAPER_EPISODES_PER_CELL",
    "paper_cells",
    "beside_the_paper",
    "beside_the_paper_markdown",
    "paired_by_suite",
    "paired_differences",
    "comparison_table",
    "conditions_table",
    "record_suites",
    "suites_table",
    "episode_seed",
    "evaluate",
    "agent_id",
    "agent_ids",
    "latest_agents",
    "Decision",
    "differences_beyond_noise",
    "keep_or_discard",
    "grid_episodes",
    "make_executor",
    "multi_joint_conditions",
    "onset_conditions",
    "paper_conditions",
    "parse_checkpoint",
    "ResidualAgent",
    "with_health_sources",
    "per_joint_table",
    "per_task_table",
    "read_records",
    "run_job",
    "run_jobs",
    "to_latex",
    "to_markdown",
    "wilson_interval",
    "write_report",
    "write_rollout_video",
]
