"""Refine a health-conditioned BC policy on-policy under random health vectors (PPO or GRPO-style).

    python recipes/rl_refine.py                                  # the CPU run, on the embedded defaults
    python recipes/rl_refine.py --config tiny --eval-episodes-per-cell 0   # a smoke test in seconds
    python recipes/rl_refine.py --advantage gae --shaping-coef 1.0         # PPO + GAE, dense shaping
    python recipes/rl_refine.py --checkpoint CKPT --output outputs/rl_x --num-envs 8

With no arguments it (1) takes the health-conditioned checkpoint of ``recipes/bc_finetune.py``
(``outputs/finetune/dagger_round_2/model``; runs that recipe first if it is missing), (2) evaluates it on a
degraded grid (held-out init states 40.., cached in ``<output>/evaluation_before.csv``),
(3) refines it: every episode draws a task, an init state (0..39) and a health vector (one or two
joints, weakness uniform in [0.2, 0.95], 10% healthy); one decision is one 8-step chunk; the
advantage is GRPO-style over groups of rollouts from the same start (``--advantage group``) or
GAE with a value head (``--advantage gae``); ClipPPOLoss updates the Health Projector, the action
queries and the RL heads (resumable from ``<output>/latest``), (4) evaluates the refined policy
on the same grid, prints both and writes tables, ``cells.csv`` and heatmaps under
``<output>/evaluation``, and (5) prints the measured speed and the wall time projected
for the default run from it.
"""

import argparse
import subprocess
import sys
from pathlib import Path

import pandas as pd
import torch

import hvla  # noqa: F401  (headless rendering)
from hvla.envs.health_transforms import PAPER_WEAKNESS_LEVELS
from hvla.keys import CHUNK_SIZE
from hvla.modules import PAPER_TRAINABLE_GROUPS, HealthConditionedVLA
from hvla.trainers.rl import RefineConfig, refine
from hvla.evaluation import CheckpointAgent, comparison_table, evaluate_grid, paper_conditions, to_markdown, write_report

#: The final model of ``recipes/bc_finetune.py`` on its defaults (after its two DAgger rounds).
BC_CHECKPOINT = Path("outputs/finetune/dagger_round_2/model")
#: Evaluation uses init states from here on; refinement draws from 0..39.
FIRST_EVAL_INIT_STATE = 40


def evaluate_models(agents: list[CheckpointAgent], args: argparse.Namespace) -> pd.DataFrame:
    """Healthy plus every task x joint x paper level, on held-out init states (resumes under <output>/evaluation)."""
    conditions = paper_conditions(args.eval_joints, PAPER_WEAKNESS_LEVELS)
    return evaluate_grid(
        agents, conditions, args.output / "evaluation", episodes_per_cell=args.eval_episodes_per_cell,
        workers=args.workers, first_init_state=FIRST_EVAL_INIT_STATE,
    )


def print_projection(history: list[dict[str, float]], run: RefineConfig, target: RefineConfig) -> None:
    """Measured speed, and the wall time of ``target`` if every episode ran to its step limit (an upper bound)."""
    collect_s = sum(r["collect_s"] for r in history)
    env_steps = sum(r["env_steps"] for r in history)
    decision_epochs = run.ppo_epochs * sum(r["trained_decisions"] for r in history)
    print(
        f"\nmeasured over {len(history)} iteration(s), {run.num_envs} env(s), {torch.get_num_threads()} torch thread(s): "
        f"{env_steps / collect_s:.1f} env steps/s collecting (policy inference included)"
    )
    if decision_epochs == 0:
        print("no update was measured (every group was uniform): measure with more iterations or --advantage gae")
        return
    per_decision_epoch = sum(r["update_s"] for r in history) / decision_epochs
    max_decisions = -(-target.max_episode_steps // CHUNK_SIZE)
    per_episode = target.max_episode_steps * collect_s / env_steps + max_decisions * target.ppo_epochs * per_decision_epoch
    hours = target.iterations * target.episodes_per_iteration * per_episode / 3600
    print(
        f"{per_decision_epoch * 1e3:.0f} ms per decision and PPO epoch updating; projected for {target.iterations} "
        f"iterations x {target.episodes_per_iteration} episodes, {target.ppo_epochs} PPO epochs: "
        f"at most {per_episode:.1f} s per episode, {hours:.1f} h"
    )


def training_summary(history: list[dict[str, float]]) -> str:
    """The exploring policy's success in the first and second half of the run, the log-std at its
    ends and the median over iterations of the approximate KL (iterations without an update skipped)."""
    half = len(history) // 2

    def success(records: list[dict[str, float]]) -> float:
        return 100 * sum(r["success_rate"] * r["episodes"] for r in records) / max(1, sum(r["episodes"] for r in records))

    kl = pd.Series([r["kl_approx"] for r in history if "kl_approx" in r], dtype=float)
    return (
        f"training success {success(history[:half]):.1f}% (first half) -> {success(history[half:]):.1f}% (second half); "
        f"log-std {history[0]['log_std']:.2f} -> {history[-1]['log_std']:.2f}; median approximate KL {kl.median():.3f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, default=None, help=f"health-conditioned BC checkpoint (default: {BC_CHECKPOINT})")
    parser.add_argument("--output", type=Path, default=Path("outputs/rl_refine"))
    parser.add_argument("--config", choices=["cpu", "tiny"], default="cpu")
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--episodes-per-iteration", type=int, default=None)
    parser.add_argument("--advantage", choices=["group", "gae"], default=None)
    parser.add_argument("--group-size", type=int, default=None)
    parser.add_argument("--lr", type=float, default=None, help="policy learning rate (default 1e-4)")
    parser.add_argument("--shaping-coef", type=float, default=None, help="potential-based bowl-to-plate shaping (gae only)")
    parser.add_argument("--num-degraded", type=int, nargs="+", default=None, help="degraded joints per episode (choices, default 1 2)")
    parser.add_argument("--weakness", type=float, nargs=2, default=None, metavar=("LO", "HI"), help="weakness range (default 0.2 0.95)")
    parser.add_argument("--healthy-probability", type=float, default=None, help="share of healthy episodes (default 0.1)")
    parser.add_argument("--num-envs", type=int, default=None, help="envs stepped in parallel processes")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--trainable", nargs="+", default=list(PAPER_TRAINABLE_GROUPS))
    parser.add_argument("--eval-joints", type=int, nargs="*", default=[1, 3, 5])
    parser.add_argument("--eval-episodes-per-cell", type=int, default=1, help="0 skips the evaluations")
    parser.add_argument("--workers", type=int, default=2, help="evaluation processes")
    parser.add_argument("--logger", default="csv", help="torchrl logger: csv, tensorboard, wandb, ...")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (on a busy 2-core machine 2 made the policy 15x slower)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    checkpoint = args.checkpoint or BC_CHECKPOINT
    if not (checkpoint / "config.json").is_file():
        if args.checkpoint is not None:
            raise FileNotFoundError(f"no checkpoint at {checkpoint} (missing config.json)")
        print(f"no health-conditioned checkpoint at {checkpoint}: fine-tuning one (recipes/bc_finetune.py)")
        subprocess.run([sys.executable, str(Path(__file__).with_name("bc_finetune.py"))], check=True)
    policy = HealthConditionedVLA.from_pretrained(checkpoint)
    if not policy.config.use_health:
        raise ValueError(f"{checkpoint} is health-blind; refine a health-conditioned one (recipes/bc_finetune.py)")

    overrides = {
        field: value
        for field, value in (
            ("iterations", args.iterations),
            ("episodes_per_iteration", args.episodes_per_iteration),
            ("advantage", args.advantage),
            ("group_size", args.group_size),
            ("lr", args.lr),
            ("shaping_coef", args.shaping_coef),
            ("num_degraded", None if args.num_degraded is None else tuple(args.num_degraded)),
            ("weakness", None if args.weakness is None else tuple(args.weakness)),
            ("healthy_probability", args.healthy_probability),
            ("num_envs", args.num_envs),
            ("seed", args.seed),
        )
        if value is not None
    }
    config = RefineConfig.tiny(**overrides) if args.config == "tiny" else RefineConfig(**overrides)
    args.output.mkdir(parents=True, exist_ok=True)
    evaluating = args.eval_episodes_per_cell > 0
    if evaluating:
        evaluate_models([CheckpointAgent(checkpoint, "bc")], args)

    result = refine(policy, config, args.output, trainable=args.trainable, logger_type=args.logger)
    last = result.history[-1]
    print(f"refined {result.iterations} iterations; last training success rate {100 * last['success_rate']:.1f}%; model in {result.model_dir}")
    print(training_summary(result.history))

    if evaluating:
        records = evaluate_models([CheckpointAgent(checkpoint, "bc"), CheckpointAgent(result.model_dir, "rl")], args)
        write_report(records, args.output / "evaluation", ["bc", "rl"], PAPER_WEAKNESS_LEVELS, args.eval_joints)
        print(f"tables, cells.csv and heatmaps: {args.output / 'evaluation'}")
        print(to_markdown(comparison_table(records, ["bc", "rl"], PAPER_WEAKNESS_LEVELS, args.eval_joints)))
        degraded = records[records["condition"] != "healthy"].groupby("model")["success"]
        rates, counts = degraded.mean() * 100, degraded.size()
        print(f"degraded grid: bc {rates['bc']:.1f}% -> rl {rates['rl']:.1f}% ({counts['rl']} episodes each)")
    # The meaningful run: the CPU defaults' scale with this run's other choices.
    scale = ("iterations", "episodes_per_iteration")
    print_projection(result.history, config, RefineConfig(**{k: v for k, v in overrides.items() if k not in scale}))


if __name__ == "__main__":
    main()
