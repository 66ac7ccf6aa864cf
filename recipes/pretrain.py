"""Pretrain the health-blind base policy on healthy expert demonstrations.

Our analogue of VLA-Adapter-LIBERO-Spatial-Pro: a ``HealthConditionedVLA`` with
``use_health=False`` trained end to end (all parameters) with L1 chunk BC. Without ``--data.path``
it first records healthy expert episodes from the training init states (cached under ``outputs/data``).

    python recipes/pretrain.py                                   # CPU default
    python recipes/pretrain.py --train.steps 6000 --output outputs/pretrain_long
    python recipes/pretrain.py --train.steps 9000 --train.decay_step 6000 --output outputs/pretrain_long   # extend it with a decay
    python recipes/pretrain.py --data.noisy_episodes_per_task 30 --init outputs/pretrain/model \\
        --output outputs/pretrain_dart    # warm start on clean + DART-noise demonstrations
    python recipes/pretrain.py --data.path outputs/data/healthy_30 --data.extra_paths "[outputs/data/dart_0.15]" \\
        --output outputs/pretrain_mixed   # beside more datasets (e.g. DART at another noise, from recipes/collect.py)
    python recipes/pretrain.py --train "include recipes/configs/train/paper.yaml" --data.path /path/to/dataset   # the paper's optimiser
    python recipes/pretrain.py --data.path /path/to/libero_spatial --data.features "include recipes/configs/features/libero.yaml" \
        --data.features.image_size 128 --eval.episodes_per_cell 0   # on LeRobot's LIBERO data (docs/data.md)
    python recipes/pretrain.py --env.name libero --output outputs/pretrain_libero   # on LIBERO-Spatial (docs/libero.md)
    python recipes/pretrain.py --data.path outputs/data/healthy_30 --data.release.radius 0.025 --data.release.height 0.04 \
        --init outputs/pretrain/model --output outputs/pretrain_release   # gripper opened just before each release (docs/data.md)
    python recipes/pretrain.py --help                            # every setting (hvla/configs/pretrain.py)
    torchrun --nproc_per_node 8 recipes/pretrain.py --data.path /path/to/dataset   # DDP over 8 GPUs (docs/paper_scale.md)

The trained model is written to ``<output>/model``; ``--export checkpoints/base`` replaces that
directory by a copy of it (the small base checkpoint shipped in the repository was made this way).
Under ``torchrun`` rank 0 records the data while the others wait, every process trains its shard
of each batch, and rank 0 alone exports and evaluates.
"""

import shutil

import torch

import hvla  # noqa: F401  (headless rendering)
from hvla.agents.episodes import ExpertEpisodes
from hvla.configs import parse_config
from hvla.configs.pretrain import PretrainConfig
from hvla.data import concat_datasets, dataset_quantile_stats, open_training_dataset
from hvla.data.caching import healthy_data_root
from hvla.data.collection import ensure_dataset
from hvla.distributed import main_process_first, process_group
from hvla.evaluation import evaluate_grid, paper_conditions
from hvla.modules import CompactBackboneConfig, HealthConditionedVLA, HealthVLAConfig
from hvla.trainers import check_dataset_fits, export_model, train

#: The CPU default: the compact backbone with 16 action queries (64 in the paper's model).
CPU_BASE_CONFIG = HealthVLAConfig(use_health=False, backbone=CompactBackboneConfig(num_action_queries=16))


def main(config: PretrainConfig) -> None:
    torch.set_num_threads(config.threads)
    if config.init is None:
        torch.manual_seed(config.train.seed)  # the initial weights follow --train.seed too
        policy = HealthConditionedVLA(CPU_BASE_CONFIG)
    else:
        policy = HealthConditionedVLA.from_pretrained(config.init)
        if policy.config != CPU_BASE_CONFIG:
            raise SystemExit(f"--init {config.init} is not a base of this recipe's config (use_health=False, compact backbone)")
    data = config.data
    with process_group(config.train.device) as world:
        with main_process_first():
            root = data.path or ensure_dataset(
                healthy_data_root(data.episodes_per_task, data.noisy_episodes_per_task, data.execution_noise, config.env),
                data.plan(), ExpertEpisodes(backend=config.env), workers=config.workers,
            )
            datasets = [
                open_training_dataset(path, features=data.features, successful_only=data.successful_only, release=data.release)
                for path in (root, *data.extra_paths)
            ]
        if config.init is None:
            check_dataset_fits(policy, datasets[0])  # before its statistics are computed
            policy.set_normalization_stats(dataset_quantile_stats(datasets[0]))
        result = train(policy, concat_datasets(datasets), config.train, config.output, trainable=None, logger_type=config.logger)
    if not world.is_main:
        return
    print(f"trained {result.steps} steps, {result.losses()}; model in {result.model_dir}")
    if config.export is not None:
        print(f"exported to {export_model(result.model_dir, config.export)}")
    evaluation = config.eval
    if evaluation.enabled:
        out = config.output / "evaluation"
        shutil.rmtree(out, ignore_errors=True)
        records = evaluate_grid(
            [evaluation.agent(result.model_dir, "base")], paper_conditions(evaluation.joints), out,
            episodes_per_cell=evaluation.episodes_per_cell, workers=evaluation.workers,
            first_init_state=evaluation.first_init_state, backend=config.env,
        )
        per_task = records.groupby("task")["success"].mean().mul(100).round(1)
        print("success per task (%):", per_task.to_dict())
        print(f"success over {len(records)} episodes: {100 * records['success'].mean():.1f}%")


if __name__ == "__main__":
    main(parse_config(PretrainConfig))
