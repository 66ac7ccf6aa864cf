"""Fine-tune a health-conditioned policy from a health-blind base: the paper's method, end to end.

    python recipes/bc_finetune.py                       # the main job, on the embedded defaults
    python recipes/bc_finetune.py --data DATASET --base CHECKPOINT --output outputs/finetune_x
    python recipes/bc_finetune.py --config paper        # the paper's optimiser settings (15K steps)
    python recipes/bc_finetune.py --trainable health_projector action_queries action_head

With no arguments it (1) takes the base checkpoint shipped in ``checkpoints/base`` (or pretrains
one with ``recipes/pretrain.py``'s defaults if it is missing), (2) records the fine-tuning data
with the health-aware expert if ``outputs/data/finetune`` is missing (cached for the next run):
every joint x paper weakness level x task plus healthy episodes, successful ones only,
(3) adds a zero-initialised Health Projector to the base and trains only it and the action
queries (``--trainable`` picks other groups) with L1 chunk BC, resumable from its checkpoints,
and (4) prints a success table of base vs health-conditioned on degraded configurations.
"""

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

import hvla  # noqa: F401  (headless rendering)
from hvla.data import open_training_dataset
from hvla.data.collection import EpisodeSpec, ensure_dataset, grid_plan, healthy_plan
from hvla.envs.health_transforms import PAPER_WEAKNESS_LEVELS
from hvla.health import JOINT_NAMES, health_from_weakness
from hvla.modules import PAPER_TRAINABLE_GROUPS, HealthConditionedVLA
from hvla.rollouts import ExpertEpisodes, PolicyEpisodes, success_rates
from hvla.training import TrainConfig, train

SHIPPED_BASE = Path(__file__).resolve().parents[1] / "checkpoints" / "base"


def finetune_plan(episodes_per_cell: int, healthy_per_task: int) -> list[EpisodeSpec]:
    """Every task x joint x paper level (init states 0..), plus healthy episodes (init states 20..)."""
    return grid_plan(episodes_per_cell) + healthy_plan(healthy_per_task, first_init_state=20)


def evaluation_starts(joints: list[int], episodes_per_task: int) -> list[EpisodeSpec]:
    """Held-out init states (from 30 on) for every task, healthy and each joint x paper level."""
    healths = [np.ones(7)] + [health_from_weakness(j, w) for j in joints for w in PAPER_WEAKNESS_LEVELS]
    return [
        EpisodeSpec.make(task, 30 + k, health)
        for health in healths
        for task in range(10)
        for k in range(episodes_per_task)
    ]


def check_fits(model: HealthConditionedVLA, dataset) -> None:
    """The base must read what the dataset holds: a clear error instead of a shape failure mid-training."""
    size = model.config.backbone.image_size
    stored = dataset.meta.features["observation.images.agentview"]["shape"][0]
    if stored != size:
        raise ValueError(f"the base checkpoint reads {size}x{size} images, the dataset holds {stored}x{stored}")


def print_table(records) -> None:
    table = records.pivot_table(index=["joint", "weakness"], columns="model", values="success", aggfunc="mean") * 100
    table.index = [("healthy" if j == -1 else f"{JOINT_NAMES[j]} w={w:.1f}") for j, w in table.index]
    print("\nsuccess rate (%) over held-out init states, all tasks:")
    print(table.round(1).to_markdown())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", type=Path, default=None, help="health-blind base checkpoint (default: the shipped one)")
    parser.add_argument("--data", type=Path, default=None, help="fine-tuning dataset (default: record one)")
    parser.add_argument("--episodes-per-cell", type=int, default=1, help="when recording: per task x joint x level")
    parser.add_argument("--healthy-per-task", type=int, default=5, help="when recording: healthy episodes per task")
    parser.add_argument("--output", type=Path, default=Path("outputs/finetune"))
    parser.add_argument("--config", choices=["cpu", "paper"], default="cpu")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--trainable", nargs="+", default=list(PAPER_TRAINABLE_GROUPS))
    parser.add_argument("--eval-joints", type=int, nargs="*", default=[1, 3, 5])
    parser.add_argument("--eval-episodes-per-task", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--logger", default="csv", help="torchrl logger: csv, tensorboard, wandb, ...")
    args = parser.parse_args()
    torch.set_num_threads(2)

    base = args.base or SHIPPED_BASE
    if not (base / "config.json").is_file():
        if args.base is not None:
            raise FileNotFoundError(f"no checkpoint at {base} (missing config.json)")
        print(f"no base checkpoint at {base}: pretraining one (recipes/pretrain.py)")
        subprocess.run([sys.executable, str(Path(__file__).with_name("pretrain.py")), "--export", str(base)], check=True)
    data = args.data or ensure_dataset(
        Path("outputs/data/finetune"),
        finetune_plan(args.episodes_per_cell, args.healthy_per_task),
        ExpertEpisodes(),
        workers=args.workers,
    )
    dataset = open_training_dataset(data)
    policy = HealthConditionedVLA.from_base(base)
    check_fits(policy, dataset)
    # The frozen head keeps the normalisation statistics it was trained with (from_base copies them).
    train_config = TrainConfig.paper() if args.config == "paper" else TrainConfig(steps=600, lr=1e-3, warmup_steps=50)
    if args.steps is not None:
        train_config.steps = args.steps
    result = train(policy, dataset, train_config, args.output, trainable=args.trainable, logger_type=args.logger)
    print(f"fine-tuned {result.steps} steps ({', '.join(args.trainable)}), final loss {result.final_loss:.4f}")

    starts = evaluation_starts(args.eval_joints, args.eval_episodes_per_task)
    models = {"base": PolicyEpisodes(base), "health-conditioned": PolicyEpisodes(result.model_dir)}
    records = success_rates(models, starts, args.workers)
    records.to_csv(args.output / "evaluation.csv", index=False)
    print_table(records)


if __name__ == "__main__":
    main()
