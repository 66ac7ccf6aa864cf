"""Pretrain the health-blind base policy on healthy expert demonstrations.

Our analogue of VLA-Adapter-LIBERO-Spatial-Pro: a ``HealthConditionedVLA`` with
``use_health=False`` trained end to end (all parameters) with L1 chunk BC. Without ``--data``
it first records healthy expert episodes (cached under ``outputs/data``).

    python recipes/pretrain.py                                   # CPU default
    python recipes/pretrain.py --steps 6000 --output outputs/pretrain_long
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
from hvla.data.collection import ensure_dataset, healthy_plan
from hvla.modules import CompactBackboneConfig, HealthConditionedVLA, HealthVLAConfig
from hvla.evaluation import CheckpointAgent, Condition, evaluate_grid
from hvla.rollouts import ExpertEpisodes
from hvla.training import TrainConfig, train

#: The CPU default: the compact backbone with 16 action queries (64 in the paper's model).
CPU_BASE_CONFIG = HealthVLAConfig(use_health=False, backbone=CompactBackboneConfig(num_action_queries=16))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=None, help="a healthy dataset (default: record one)")
    parser.add_argument("--episodes-per-task", type=int, default=30, help="when recording the healthy dataset")
    parser.add_argument("--output", type=Path, default=Path("outputs/pretrain"))
    parser.add_argument("--config", choices=["cpu", "paper"], default="cpu")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--eval-episodes-per-task", type=int, default=5)
    parser.add_argument("--export", type=Path, default=None, help="copy the trained model here")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="torch threads for training")
    parser.add_argument("--logger", default="csv", help="torchrl logger: csv, tensorboard, wandb, ...")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    data = args.data or ensure_dataset(
        Path(f"outputs/data/healthy_{args.episodes_per_task}"), healthy_plan(args.episodes_per_task), ExpertEpisodes(), workers=args.workers
    )
    dataset = open_training_dataset(data)
    train_config = TrainConfig.paper() if args.config == "paper" else TrainConfig(steps=3000)
    if args.steps is not None:
        train_config.steps = args.steps
    if args.batch_size is not None:
        train_config.batch_size = args.batch_size
    policy = HealthConditionedVLA(CPU_BASE_CONFIG)
    policy.set_normalization_stats(load_quantile_stats(data))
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
            [CheckpointAgent(result.model_dir, "base")], [Condition()], out,
            episodes_per_cell=args.eval_episodes_per_task, workers=args.workers, first_init_state=40,
        )
        per_task = records.groupby("task")["success"].mean().mul(100).round(1)
        print("healthy success per task (%):", per_task.to_dict())
        print(f"healthy success over {len(records)} episodes: {100 * records['success'].mean():.1f}%")


if __name__ == "__main__":
    main()
