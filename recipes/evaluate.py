"""Evaluate checkpoints and the scripted expert on the task x joint x weakness grid; write tables, heatmaps, videos.

    python recipes/evaluate.py --expert "[aware]"                  # the ceiling, the paper's grid
    python recipes/evaluate.py --checkpoint "[base=checkpoints/base, ours=outputs/finetune/dagger_round_2/model]" \\
        --expert "[aware]"                                          # Tables 1-3: base vs ours
    python recipes/evaluate.py --expert "[aware]" --tasks "[0, 1]" --joints "[1, 3]" --episodes 2   # a subset
    python recipes/evaluate.py --expert "[aware]" --suites "[multi, onset, between]"              # extra suites
    python recipes/evaluate.py --expert "[aware]" --video_cells "[0:healthy, 0:J1-w0.5]"          # + mp4s
    python recipes/evaluate.py --env.name libero --env.fast_render true --expert "[aware]" --episodes 1   # on LIBERO-Spatial
    python recipes/evaluate.py --executor submitit --submitit_cluster slurm --workers 64 \\
        --submitit_option "[slurm_partition=cpu]" --checkpoint "[ours=...]"             # on Slurm
    python recipes/evaluate.py --report_only true --out outputs/eval   # tables and plots again
    python recipes/evaluate.py --env.name libero --checkpoint "[base=BASE, ours=OURS]" \\
        --beside_paper "[base=baseline, ours=ours]"                 # beside the paper's Tables 1-3
    python recipes/evaluate.py --help                                  # every setting (hvla/configs/evaluate.py)

The paper's grid: 10 tasks x (healthy + J0..J6 at w in {0.3, 0.5, 0.7, 0.9}) x 10 episodes
(2,900 per model); episode k of a cell starts from init state --first_init_state + k (mod 50;
default the evaluation split's start, 30) with a seed derived from (--seed, task, condition, k).
Suites: ``paper``; ``between`` (single joints at --between_levels); ``multi`` (every pair of
--joints at --multi_level); ``onset`` (healthy until each --onset_steps step, then one joint at
each --levels). Records go to ``<out>/episodes.csv``: re-running the same command plays only what
is missing; adding a checkpoint adds its episodes to the same tables. The first model (or
--baseline) is the one the others are compared to (bold where better). ``--env.name`` picks the
simulator (ours, or LIBERO with the ``libero`` extra); ``--executor`` where episodes run
(hvla/evaluation/executors.py).
"""

import os
import time

import hvla  # noqa: F401  (headless rendering)
from hvla.configs import parse_config
from hvla.configs.evaluate import EvaluateConfig
from hvla.envs import NUM_TASKS, PAPER_WEAKNESS_LEVELS
from hvla.evaluation import (
    RECORDS_FILE,
    Agent,
    evaluate,
    grid_episodes,
    make_executor,
    read_records,
    write_report,
)
from hvla.health import NUM_JOINTS

#: Episodes of the paper's protocol for one model: 10 tasks x 29 conditions x 10 episodes.
PAPER_EPISODES = NUM_TASKS * (1 + NUM_JOINTS * len(PAPER_WEAKNESS_LEVELS)) * 10


def run(config: EvaluateConfig, agents: list[Agent]) -> None:
    """Play what is missing, then print what was played and how fast."""
    conditions = config.conditions()
    episodes = grid_episodes(conditions, config.tasks, config.episodes, config.seed, config.first_init_state)
    print(f"{len(episodes)} episodes per model ({len(config.tasks)} tasks x {len(set(conditions))} conditions x "
          f"{config.episodes}), {len(agents)} model(s) on {config.env.name}, {config.workers} {config.executor} worker(s); "
          f"load average before: {os.getloadavg()[0]:.1f}")
    executor = make_executor(config.executor, config.workers, config.out / "submitit", config.submitit_cluster,
                             config.submitit_options(), config.ray_address)
    finished = False
    try:
        stats = evaluate(agents, episodes, config.out, executor, config.max_episode_steps, config.episodes_per_job,
                         config.filmed_cells(), backend=config.env)
        finished = True
    except KeyboardInterrupt:
        raise SystemExit(f"interrupted: the finished episodes are in {config.out / RECORDS_FILE}; run again to resume") from None
    finally:
        executor.close(cancel=not finished)
    for s in stats:
        line = f"{s.agent}: {s.episodes} episodes played ({s.skipped} already recorded)"
        if s.episodes:
            line += (f", {s.successes} successful, {s.env_steps} env steps in {s.wall_s:.1f} s (with start-up): "
                     f"{s.episodes_per_s:.2f} episodes/s, {s.env_steps_per_s:.0f} env steps/s; at this rate the "
                     f"paper protocol ({PAPER_EPISODES} episodes) takes {PAPER_EPISODES / s.episodes_per_s / 60:.1f} min"
                     f" ({s.idle_machine_s(PAPER_EPISODES, config.workers) / 60:.1f} min on {config.workers} idle cores, "
                     f"from CPU time)")
        print(line)
    print(f"load average after: {os.getloadavg()[0]:.1f} (other work on this machine slows the figures above)")


def report(config: EvaluateConfig, agents: list[Agent]) -> None:
    """Tables and heatmaps of every model in the records, the baseline first."""
    records = read_records(config.out / RECORDS_FILE)
    recorded = list(dict.fromkeys(records["model"]))
    baseline = config.baseline or (agents[0].name if agents else next(iter(recorded), None))
    if baseline not in recorded:
        raise SystemExit(f"baseline {baseline!r} has no records in {config.out}; recorded models: {recorded}")
    models = [baseline] + [m for m in recorded if m != baseline]
    start = time.perf_counter()
    written = write_report(records, config.out, models, config.levels, config.joints, config.paper_pairs())
    print(f"report ({time.perf_counter() - start:.1f} s): {len(written)} files under {config.out}, e.g. {written[0]}")


def check_paper_models(config: EvaluateConfig, agents: list[Agent]) -> None:
    """Every --beside_paper model is evaluated now or already recorded under --out (checked before playing)."""
    path = config.out / RECORDS_FILE
    known = {agent.name for agent in agents} | (set(read_records(path)["model"]) if path.is_file() else set())
    unknown = sorted(set(config.paper_pairs()) - known)
    if unknown:
        raise SystemExit(f"--beside_paper names {unknown}, neither evaluated now nor recorded in {path}; models: {sorted(known)}")


def main(config: EvaluateConfig) -> None:
    agents = config.agents()
    check_paper_models(config, agents)
    if not config.report_only:
        run(config, agents)
    report(config, agents)


if __name__ == "__main__":
    main(parse_config(EvaluateConfig))
