"""Evaluation throughput on a small grid, and the paper protocol's projected wall time.

Agents: the default ``HealthConditionedVLA`` (``HealthVLAConfig()``, randomly initialised:
the same compute as a trained one, but it never succeeds, so every episode runs the full 220
steps: the slowest case) and the health-aware scripted expert. Each runs on ``inline`` (one
process) and ``process`` workers, after a warm-up episode per worker (spawn, env and model
build), so the rates are steady-state; the recipe's own figures include start-up.

    python benchmarks/eval_speed.py [--workers 2] [--tasks 0 1 2 3] [--episodes 2]
    python benchmarks/eval_speed.py --env libero [--fast-render]     # on LIBERO-Spatial (the libero extra)

Projections, for the paper protocol's 2,900 episodes per model: at the measured episodes/s
(this grid's mix of episode lengths); on idle cores, from the workers' CPU time per episode
(what the run costs when no other process competes for the cores: a lower bound, assuming the
workers scale perfectly); and the worst case on idle cores, every episode 220 steps. Other
processes on the machine slow the measured rates: the load average is printed.
"""

import argparse
import os
import tempfile
from pathlib import Path

import torch

import hvla  # noqa: F401  (headless rendering)
from hvla.envs import ENV_BACKENDS, MAX_EPISODE_STEPS, EnvBackend
from hvla.evaluation import CheckpointAgent, Condition, ExpertAgent, evaluate, grid_episodes, make_executor
from hvla.modules import HealthConditionedVLA, HealthVLAConfig

PAPER_EPISODES = 2900


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=os.cpu_count())
    parser.add_argument("--tasks", nargs="+", type=int, default=[0, 1, 2, 3])
    parser.add_argument("--episodes", type=int, default=2, help="episodes per cell")
    parser.add_argument("--episodes-per-job", type=int, default=4)
    parser.add_argument("--env", choices=ENV_BACKENDS, default="mujoco", help="the simulator")
    parser.add_argument("--fast-render", action="store_true", help="LIBERO only: shadows, reflections, multisampling off")
    args = parser.parse_args()
    backend = EnvBackend(args.env, args.fast_render)
    conditions = [Condition(), Condition.single(1, 0.5), Condition.single(3, 0.5)]
    episodes = grid_episodes(conditions, args.tasks, args.episodes)

    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        torch.manual_seed(0)
        HealthConditionedVLA(HealthVLAConfig()).save_pretrained(scratch / "default")
        agents = [CheckpointAgent(scratch / "default", "default-vla"), ExpertAgent(health_aware=True)]
        print(f"{backend}: {len(episodes)} episodes per agent ({len(args.tasks)} tasks x {len(conditions)} conditions x "
              f"{args.episodes}), {os.cpu_count()} cores, load average before: {os.getloadavg()[0]:.1f}")
        print()
        print("| agent | executor | workers | episodes | env steps | episodes/s | env steps/s | CPU ms/step "
              "| paper protocol at this rate | on idle cores (CPU time) | worst case on idle cores |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for executor_name, workers in (("inline", 1), ("process", args.workers)):
            executor = make_executor(executor_name, workers, scratch)
            try:
                for agent in agents:
                    warm_up = grid_episodes([Condition()], args.tasks[:1], workers, run_seed=1)
                    warm_out = scratch / f"warm-{executor_name}"
                    evaluate([agent], warm_up, warm_out, executor, MAX_EPISODE_STEPS, 1, progress=False, backend=backend)
                    (stats,) = evaluate(
                        [agent], episodes, scratch / f"run-{executor_name}", executor, MAX_EPISODE_STEPS,
                        args.episodes_per_job, progress=False, backend=backend,
                    )
                    cpu_per_step = stats.cpu_s / stats.env_steps
                    worst_idle = PAPER_EPISODES * MAX_EPISODE_STEPS * cpu_per_step / workers
                    print(f"| {agent.name} | {executor_name} | {workers} | {stats.episodes} | {stats.env_steps} "
                          f"| {stats.episodes_per_s:.2f} | {stats.env_steps_per_s:.0f} | {1000 * cpu_per_step:.2f} "
                          f"| {PAPER_EPISODES / stats.episodes_per_s / 60:.1f} min "
                          f"| {stats.idle_machine_s(PAPER_EPISODES, workers) / 60:.1f} min | {worst_idle / 60:.1f} min |")
            finally:
                executor.close()
    print()
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
