"""Pretrain the health-blind base policy on healthy expert demonstrations.

Our analogue of VLA-Adapter-LIBERO-Spatial-Pro: a ``HealthConditionedVLA`` with
``use_health=False`` trained end to end (all parameters) with L1 chunk BC. Without ``--data``
it first records healthy expert episodes (cached under ``outputs/data``).

    python recipes/pretrain.py                                   # CPU default
    python recipes/pretrain.py --steps 6000 --output outputs/pretrain_long
    python recipes/pretrain.py --steps 9000 --decay-step 6000 --output outputs/pretrain_long   # extend it with a decay
    python recipes/pretrain.py --episodes-per-task 40 --noisy-episodes-per-task 40 --init outputs/pretrain/model \
        --output outputs/pretrain_dart    # warm start on clean + DART-noise demonstrations
    python recipes/pretrain.py --config paper --data /path/to/dataset   # the paper's optimiser settings

The trained model is written to ``<output>/model``; ``--export checkpoints/base`` copies it
there (the small base checkpoint shipped in the repository was made this way).
"""

import argparse
import shutil
from pathlib import Path

import torch

import hvla  # noqa: F401  (headless rendering)
from hvla.data import load_quantile_stats, open_training_dataset
from hvla.data.collection import ensure_dataset, healthy_plan, with_execution_noise
from hvla.modules import CompactBackboneConfig, HealthConditionedVLA, HealthVLAConfig
from hvla.evaluation import CheckpointAgent, Condition, evaluate_grid
from hvla.agents.expert import expert_version
from hvla.agents.episodes import ExpertEpisodes
from hvla.trainers.bc import TrainConfig, train

#: The CPU default: the compact backbone with 16 action queries (64 in the paper's model).
CPU_BASE_CONFIG = HealthVLAConfig(use_health=False, backbone=CompactBackboneConfig(num_action_queries=16))
#: Init states from here on are never demonstrated; the base is evaluated on them.
HELD_OUT_INIT_STATE = 40


def record_healthy_dataset(clean_per_task: int, noisy_per_task: int, noise: float, workers: int) -> Path:
    """The healthy expert dataset (cached under ``outputs/data``): clean demonstrations of init states
    0.., plus ``noisy_per_task`` DART episodes of the same init states."""
    plan = healthy_plan(clean_per_task)
    name = f"healthy_{clean_per_task}_expert{expert_version()}"
    if noisy_per_task > 0:
        plan += with_execution_noise(healthy_plan(noisy_per_task), noise)
        name += f"_dart_{noisy_per_task}x{noise:g}"
    return ensure_dataset(Path("outputs/data") / name, plan, ExpertEpisodes(), workers=workers)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=None, help="a healthy dataset (default: record one)")
    parser.add_argument("--episodes-per-task", type=int, default=30, help="when recording the healthy dataset")
    parser.add_argument(
        "--noisy-episodes-per-task", type=int, default=0,
        help="when recording: also this many per task with DART noise on the executed actions (labels stay the expert's)",
    )
    parser.add_argument("--execution-noise", type=float, default=0.3, help="std of that noise, in action units")
    parser.add_argument("--init", type=Path, default=None, help="start from this base model (weights and normalisation)")
    parser.add_argument("--output", type=Path, default=Path("outputs/pretrain"))
    parser.add_argument("--config", choices=["cpu", "paper"], default="cpu")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument(
        "--decay-step", type=int, default=None,
        help="multiply the learning rate by 0.1 from this step on; a finished run can be extended with one",
    )
    parser.add_argument("--eval-episodes-per-task", type=int, default=5)
    parser.add_argument(
        "--execute-steps", type=int, default=None,
        help="evaluation: run this many actions of each chunk before re-planning (default: the whole chunk, as the paper)",
    )
    parser.add_argument("--export", type=Path, default=None, help="copy the trained model here")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="torch threads for training")
    parser.add_argument("--logger", default="csv", help="torchrl logger: csv, tensorboard, wandb, ...")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if max(args.episodes_per_task, args.noisy_episodes_per_task) > HELD_OUT_INIT_STATE:
        parser.error(f"demonstrations may use init states 0..{HELD_OUT_INIT_STATE - 1}; the later ones are held out for evaluation")

    data = args.data or record_healthy_dataset(args.episodes_per_task, args.noisy_episodes_per_task, args.execution_noise, args.workers)
    dataset = open_training_dataset(data)
    train_config = TrainConfig.paper() if args.config == "paper" else TrainConfig(steps=3000)
    if args.steps is not None:
        train_config.steps = args.steps
    if args.batch_size is not None:
        train_config.batch_size = args.batch_size
    if args.decay_step is not None:
        train_config.decay_step = args.decay_step
    if args.init is None:
        policy = HealthConditionedVLA(CPU_BASE_CONFIG)
        policy.set_normalization_stats(load_quantile_stats(data))
    else:
        policy = HealthConditionedVLA.from_pretrained(args.init)
        if policy.config != CPU_BASE_CONFIG:
            raise ValueError(f"--init {args.init} is not a base of this recipe's config (use_health=False, compact backbone)")
    result = train(policy, dataset, train_config, args.output, trainable=None, logger_type=args.logger)
    print(f"trained {result.steps} steps, final loss {result.final_loss:.4f}; model in {result.model_dir}")
    if args.export is not None:
        shutil.copytree(result.model_dir, args.export, dirs_exist_ok=True)
        print(f"exported to {args.export}")
    if args.eval_episodes_per_task > 0:
        # Held-out init states: the demonstrations start from 0..episodes_per_task-1.
        out = args.output / "evaluation"
        shutil.rmtree(out, ignore_errors=True)
        records = evaluate_grid(
            [CheckpointAgent(result.model_dir, "base", args.execute_steps)], [Condition()], out,
            episodes_per_cell=args.eval_episodes_per_task, workers=args.workers, first_init_state=HELD_OUT_INIT_STATE,
        )
        per_task = records.groupby("task")["success"].mean().mul(100).round(1)
        print("healthy success per task (%):", per_task.to_dict())
        print(f"healthy success over {len(records)} episodes: {100 * records['success'].mean():.1f}%")


if __name__ == "__main__":
    main()
