"""Fine-tune a health-conditioned policy from a health-blind base, end to end: the main job.

    python recipes/bc_finetune.py                       # the main job (recipes/configs/bc_finetune/residual_dagger.yaml)
    python recipes/bc_finetune.py --config_path recipes/configs/bc_finetune/paper.yaml   # the paper's method
    python recipes/bc_finetune.py --config_path recipes/configs/bc_finetune/paper.yaml \\
        --train "include recipes/configs/train/paper.yaml"      # ... with the paper's optimiser settings (15K steps)
    python recipes/bc_finetune.py --data.path DATASET --base CHECKPOINT --output outputs/finetune_x
    python recipes/bc_finetune.py --data.extra_paths "[DATASET_2, DATASET_3]"   # more data beside the recorded plan
    python recipes/bc_finetune.py --dagger.rounds 0       # the default method without its DAgger rounds
    python recipes/bc_finetune.py --data.execution_noise 0.3   # record the data with DART noise as well
    python recipes/bc_finetune.py --dagger.policy_first true   # DAgger labels only where the model fails alone
    python recipes/bc_finetune.py --env.name libero --base outputs/pretrain_libero/model   # on LIBERO-Spatial (docs/libero.md)
    python recipes/bc_finetune.py --help                  # every setting (hvla/configs/bc_finetune.py)
    torchrun --nproc_per_node 8 recipes/bc_finetune.py    # DDP over 8 GPUs (docs/paper_scale.md)

It (1) takes the base checkpoint (``--base``, default the one shipped in ``checkpoints/base``),
(2) records the fine-tuning data with the health-aware expert unless ``--data.path`` is given
(cached under ``outputs/data``, one directory per plan, expert version and, for
``--data.policy_first``, base): every joint x paper weakness level x task plus healthy episodes,
successful ones only, from the training init states (and, with ``--data.healthy_replay_per_task``,
the base's healthy demonstrations to replay beside them; ``--data.extra_paths`` adds datasets of your own), (3) adds a zero-initialised Health Projector
(and, by the default method, the health-gated residual) to the frozen base and trains the
method's parameter groups with L1 chunk BC, resumable from its checkpoints, (4) runs the DAgger
rounds (``hvla.trainers.dagger``) in ``<output>/dagger_round_<i>``, and (5) evaluates base vs
health-conditioned on the evaluation init states (healthy + ``--eval.joints`` x the paper's
levels) and prints the paper's Table 2 (tables and heatmaps under ``<output>/evaluation``; the
frozen base's episodes are played once per base and kept in ``outputs/eval/bc_finetune``).
Under ``torchrun`` rank 0 records the data (and each DAgger round's) while the others wait, every
process trains its shard of each batch, and rank 0 alone evaluates.

Presets (``recipes/configs/bc_finetune/``): ``residual_dagger`` (the defaults: the healthy-anchored
projector and the health-gated residual on unclipped targets, then two DAgger rounds; not the
paper's, the best measured here) and ``paper`` (the paper's trainable set, the Health Projector
and the action queries, on the expert's data, clipped targets, no DAgger).
"""

import shutil

import pandas as pd
import torch

import hvla  # noqa: F401  (headless rendering)
from hvla.agents.episodes import ExpertEpisodes, PolicyFirstEpisodes
from hvla.configs import parse_config
from hvla.configs.bc_finetune import BCFinetuneConfig
from hvla.data import open_training_dataset
from hvla.data.caching import base_evaluation_dir, finetune_data_root, healthy_data_root
from hvla.data.collection import ensure_dataset
from hvla.distributed import main_process_first, process_group
from hvla.envs.health_transforms import PAPER_WEAKNESS_LEVELS
from hvla.evaluation import (
    comparison_table,
    evaluate_grid,
    paired_differences,
    paper_conditions,
    to_markdown,
    write_report,
)
from hvla.evaluation.stats import differences_beyond_noise
from hvla.modules import HealthConditionedVLA
from hvla.trainers.dagger import dagger, describe_action_range, fine_tune


def main(config: BCFinetuneConfig) -> None:
    method = config.method
    torch.set_num_threads(config.threads)
    if not (config.base / "config.json").is_file():
        raise SystemExit(f"no base checkpoint at {config.base} (missing config.json): "
                         f"make one with `python recipes/pretrain.py --export {config.base}` or pass --base")

    with process_group(config.train.device) as world:
        if world.is_main:
            print(f"method: trains {', '.join(method.trainable)}; residual {method.health_residual}, healthy-anchored "
                  f"{method.healthy_anchored}, clipped targets {config.train.clip_action_targets}, "
                  f"{config.dagger.rounds} DAgger round(s)")
        with main_process_first():
            data = config.data.path or ensure_dataset(
                finetune_data_root(config.data.episodes_per_cell, config.data.healthy_per_task, config.data.execution_noise,
                                   config.base if config.data.policy_first else None, config.data.random_specs(), config.env),
                config.data.plan(),
                PolicyFirstEpisodes(config.base, backend=config.env, device=config.train.device, precision=config.train.precision)
                if config.data.policy_first else ExpertEpisodes(backend=config.env),
                workers=config.workers,
            )
            release = config.data.release
            dataset = open_training_dataset(data, features=config.data.features, release=release)
            replay = [open_training_dataset(path, features=config.data.features, release=release) for path in config.data.extra_paths]
            if config.data.healthy_replay_per_task:
                replay.append(open_training_dataset(ensure_dataset(
                    healthy_data_root(config.data.healthy_replay_per_task, 0, 0.0, config.env), config.data.replay_plan(),
                    ExpertEpisodes(backend=config.env),
                    workers=config.workers,
                ), release=release))
        if world.is_main:
            print(describe_action_range(HealthConditionedVLA.from_pretrained(config.base), dataset, str(data)))
        result = fine_tune(config.base, [dataset, *replay], method, config.train, config.output, config.logger)
        result = dagger(config.base, dataset, config.data.clean_plan(), result, method, config.dagger, config.train,
                        config.output, config.workers, config.logger, replay=replay, backend=config.env, release=release)
    if not world.is_main:
        return
    print(f"the health-conditioned model: {result.model_dir}")
    if not config.eval.enabled:
        return

    # A fresh evaluation for this model; the frozen base's episodes come from its cache.
    evaluation = config.eval
    out = config.output / "evaluation"
    shutil.rmtree(out, ignore_errors=True)
    grid = {
        "conditions": paper_conditions(evaluation.joints, PAPER_WEAKNESS_LEVELS), "workers": evaluation.workers,
        "episodes_per_cell": evaluation.episodes_per_cell, "first_init_state": evaluation.first_init_state,
        "backend": config.env,
    }
    ours = evaluate_grid([evaluation.agent(result.model_dir, "health-conditioned")], out=out, **grid)
    base_dir = base_evaluation_dir(config.base, evaluation.execute_steps, config.env)
    base_records = evaluate_grid([evaluation.agent(config.base, "base")], out=base_dir, **grid)
    base_records = base_records[base_records["model"] == "base"].merge(ours[["task", "condition", "episode"]])
    records = pd.concat([base_records, ours], ignore_index=True)
    models = ["base", "health-conditioned"]
    write_report(records, out, models, PAPER_WEAKNESS_LEVELS, evaluation.joints)
    print(f"\nsuccess (%), {evaluation.episodes_per_cell} episode(s) per task and condition, evaluation init states "
          f"(tables, heatmaps: {out}; the base's episodes: {base_dir}):")
    print(to_markdown(comparison_table(records, models, PAPER_WEAKNESS_LEVELS, evaluation.joints)))
    print("\nhealth-conditioned vs base on the same episodes (exact McNemar test):")
    print(differences_beyond_noise(paired_differences(records, *models[::-1])))


if __name__ == "__main__":
    main(parse_config(BCFinetuneConfig))
