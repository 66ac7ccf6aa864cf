"""Evaluate checkpoints and the scripted expert on the task x joint x weakness grid; write tables, heatmaps, videos.

    python recipes/evaluate.py --expert aware                       # the ceiling, the paper's grid
    python recipes/evaluate.py --checkpoint base=checkpoints/base \\
        --checkpoint ours=outputs/finetune/dagger_round_2/model --expert aware   # Tables 1-3: base vs ours
    python recipes/evaluate.py --expert aware --tasks 0 1 --joints 1 3 --episodes 2   # a subset
    python recipes/evaluate.py --expert aware --suites multi onset between           # extra suites
    python recipes/evaluate.py --expert aware --video-cells 0:healthy 0:J1-w0.5       # + mp4s
    python recipes/evaluate.py --backend libero --fast-render --expert aware --episodes 1   # on LIBERO-Spatial
    python recipes/evaluate.py --executor submitit --submitit-cluster slurm --workers 64 \\
        --submitit-option slurm_partition=cpu --checkpoint ours=...                   # on Slurm
    python recipes/evaluate.py --report-only --out outputs/eval   # tables and plots again

The paper's grid: 10 tasks x (healthy + J0..J6 at w in {0.3, 0.5, 0.7, 0.9}) x 10 episodes
(2,900 per model); episode k of a cell starts from init state --first-init-state + k (mod 50) with a seed derived
from (--seed, task, condition, k). Suites: ``paper``; ``between`` (single joints at
--between-levels); ``multi`` (every pair of --joints at --multi-level); ``onset`` (healthy
until each --onset-steps step, then one joint at each --levels). Records go to
``<out>/episodes.csv``: re-running the same command plays only what is missing; adding a
--checkpoint adds its episodes to the same tables. The first model (or --baseline) is the one
the others are compared to (bold where better). ``--backend`` picks the simulator (ours, or
LIBERO with the ``libero`` extra); ``--executor`` where episodes run (hvla/evaluation/executors.py).
"""

import argparse
import os
import time
from pathlib import Path

import hvla  # noqa: F401  (headless rendering)
from hvla.envs import MAX_EPISODE_STEPS, NUM_TASKS, PAPER_WEAKNESS_LEVELS, EnvBackend
from hvla.evaluation import (
    EXECUTORS,
    BETWEEN_LEVELS,
    RECORDS_FILE,
    SUITES,
    ExpertAgent,
    between_conditions,
    evaluate,
    grid_episodes,
    make_executor,
    multi_joint_conditions,
    onset_conditions,
    paper_conditions,
    parse_checkpoint,
    read_records,
    write_report,
)
from hvla.health import NUM_JOINTS

#: Episodes of the paper's protocol for one model: 10 tasks x 29 conditions x 10 episodes.
PAPER_EPISODES = NUM_TASKS * (1 + NUM_JOINTS * len(PAPER_WEAKNESS_LEVELS)) * 10


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add = parser.add_argument_group("what to evaluate").add_argument
    add("--checkpoint", action="append", default=[], metavar="[NAME=]PATH", help="save_pretrained dir (repeatable)")
    add(
        "--execute-steps", type=int, default=None,
        help="checkpoints run this many actions of each chunk before re-planning (default: the whole chunk, as the paper)",
    )
    add("--expert", action="append", default=[], choices=["aware", "blind"], help="the scripted expert (repeatable)")
    add("--baseline", default=None, help="the model the tables compare to (default: the first given)")
    add = parser.add_argument_group("the grid").add_argument
    add("--suites", nargs="+", choices=SUITES, default=["paper"])
    add("--tasks", nargs="+", type=int, default=list(range(NUM_TASKS)))
    add("--joints", nargs="*", type=int, default=list(range(NUM_JOINTS)), help="none: healthy only")
    add("--levels", nargs="+", type=float, default=list(PAPER_WEAKNESS_LEVELS), help="weakness levels of the tables")
    add("--between-levels", nargs="+", type=float, default=list(BETWEEN_LEVELS))
    add("--multi-level", type=float, default=0.5, help="weakness of both joints in the multi suite")
    add("--onset-steps", nargs="+", type=int, default=[60], help="env steps at which onset failures strike")
    add("--episodes", type=int, default=10, help="episodes per (task, condition) cell")
    add(
        "--first-init-state", type=int, default=0,
        help="episode k starts from init state first + k (mod 50); 40 evaluates on states no recipe trains on",
    )
    add("--max-episode-steps", type=int, default=MAX_EPISODE_STEPS)
    add("--seed", type=int, default=0)
    add = parser.add_argument_group("running").add_argument
    add("--out", type=Path, default=Path("outputs/eval"))
    add("--executor", choices=EXECUTORS, default="process", help="where episodes run")
    EnvBackend.add_arguments(parser.add_argument_group("the simulator"))
    add("--workers", type=int, default=os.cpu_count(), help="jobs in parallel (default: one per core)")
    add("--episodes-per-job", type=int, default=8)
    add("--submitit-cluster", default=None, help="slurm or local (default: slurm if there, else local)")
    add("--submitit-option", action="append", default=[], metavar="KEY=VALUE", help="e.g. slurm_partition=cpu")
    add("--ray-address", default=None, help="a running Ray cluster (default: start a local one)")
    add("--video-cells", nargs="+", default=[], metavar="TASK:CONDITION", help="film episode 0, e.g. 0:J1-w0.5")
    add("--report-only", action="store_true", help="only rebuild the tables and plots from the records")
    return parser.parse_args()


def build_conditions(args: argparse.Namespace) -> list:
    suites = {
        "paper": lambda: paper_conditions(args.joints, args.levels),
        "between": lambda: between_conditions(args.joints, args.between_levels),
        "multi": lambda: multi_joint_conditions(args.joints, args.multi_level),
        "onset": lambda: onset_conditions(args.joints, args.levels, args.onset_steps),
    }
    return [condition for suite in args.suites for condition in suites[suite]()]


def parse_video_cells(cells: list[str], tasks: list[int], conditions: list) -> set[tuple[int, str]]:
    names = {condition.name for condition in conditions}
    parsed = set()
    for cell in cells:
        task, sep, condition = cell.partition(":")
        if not sep or not task.isdigit() or int(task) not in tasks or condition not in names:
            raise ValueError(f"--video-cells {cell!r}: expected TASK:CONDITION, task in {tasks}, one of {sorted(names)}")
        parsed.add((int(task), condition))
    return parsed


def parse_options(options: list[str]) -> dict:
    parsed = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or not key:
            raise ValueError(f"--submitit-option {option!r}: expected KEY=VALUE")
        parsed[key] = int(value) if value.isdigit() else value
    return parsed


def run(args: argparse.Namespace, agents: list, conditions: list) -> None:
    """Play what is missing, then print what was played and how fast."""
    episodes = grid_episodes(conditions, args.tasks, args.episodes, args.seed, args.first_init_state)
    video_cells = parse_video_cells(args.video_cells, args.tasks, conditions)
    print(f"{len(episodes)} episodes per model ({len(args.tasks)} tasks x {len(set(conditions))} conditions x "
          f"{args.episodes}), {len(agents)} model(s) on {args.backend}, {args.workers} {args.executor} worker(s); "
          f"load average before: {os.getloadavg()[0]:.1f}")
    options = parse_options(args.submitit_option)
    executor = make_executor(args.executor, args.workers, args.out / "submitit", args.submitit_cluster, options,
                           args.ray_address)
    finished = False
    try:
        stats = evaluate(
            agents, episodes, args.out, executor, args.max_episode_steps, args.episodes_per_job, video_cells,
            backend=EnvBackend.from_args(args),
        )
        finished = True
    except KeyboardInterrupt:
        raise SystemExit(f"interrupted: the finished episodes are in {args.out / RECORDS_FILE}; run again to resume")
    finally:
        executor.close(cancel=not finished)
    for s in stats:
        line = f"{s.agent}: {s.episodes} episodes played ({s.skipped} already recorded)"
        if s.episodes:
            line += (f", {s.successes} successful, {s.env_steps} env steps in {s.wall_s:.1f} s (with start-up): "
                     f"{s.episodes_per_s:.2f} episodes/s, {s.env_steps_per_s:.0f} env steps/s; at this rate the "
                     f"paper protocol ({PAPER_EPISODES} episodes) takes {PAPER_EPISODES / s.episodes_per_s / 60:.1f} min"
                     f" ({s.idle_machine_s(PAPER_EPISODES, args.workers) / 60:.1f} min on {args.workers} idle cores, "
                     f"from CPU time)")
        print(line)
    print(f"load average after: {os.getloadavg()[0]:.1f} (other work on this machine slows the figures above)")


def report(args: argparse.Namespace, agents: list) -> None:
    """Tables and heatmaps of every model in the records, the baseline first."""
    records = read_records(args.out / RECORDS_FILE)
    recorded = list(dict.fromkeys(records["model"]))
    baseline = args.baseline or (agents[0].name if agents else next(iter(recorded), None))
    if baseline not in recorded:
        raise SystemExit(f"baseline {baseline!r} has no records in {args.out}; recorded models: {recorded}")
    models = [baseline] + [m for m in recorded if m != baseline]
    start = time.perf_counter()
    written = write_report(records, args.out, models, args.levels, args.joints)
    print(f"report ({time.perf_counter() - start:.1f} s): {len(written)} files under {args.out}, e.g. {written[0]}")


def main() -> None:
    args = parse_args()
    agents = [parse_checkpoint(c, args.execute_steps) for c in args.checkpoint] + [ExpertAgent(kind == "aware") for kind in args.expert]
    if not args.report_only:
        if not agents:
            raise SystemExit("nothing to evaluate: give --checkpoint and/or --expert (or --report-only)")
        run(args, agents, build_conditions(args))
    report(args, agents)


if __name__ == "__main__":
    main()
