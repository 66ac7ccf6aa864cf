"""Fine-tune a health-conditioned policy from a health-blind base, end to end: the main job.

    python recipes/bc_finetune.py                       # the main job, on the embedded defaults
    python recipes/bc_finetune.py --method paper        # the paper's trainable set: projector + action queries
    python recipes/bc_finetune.py --method paper --config paper   # ... with the paper's optimiser settings (15K steps)
    python recipes/bc_finetune.py --data DATASET --base CHECKPOINT --output outputs/finetune_x
    python recipes/bc_finetune.py --dagger-rounds 0     # the default method without its DAgger rounds
    python recipes/bc_finetune.py --method paper --trainable health_projector action_queries action_head
    python recipes/bc_finetune.py --execution-noise 0.3   # record the data with DART noise as well
    python recipes/bc_finetune.py --dagger-policy-first   # DAgger labels only where the model fails alone
    python recipes/bc_finetune.py --policy-first --method paper --trainable health_projector --healthy-anchored

With no arguments it (1) takes the base checkpoint shipped in ``checkpoints/base`` (or pretrains
one with ``recipes/pretrain.py``'s defaults if it is missing), (2) records the fine-tuning data
with the health-aware expert if ``outputs/data/finetune_expert<version>`` is missing (cached for
the next run; other ``--episodes-per-cell`` / ``--healthy-per-task`` sizes and another expert get
their own directory):
every joint x paper weakness level x task plus healthy episodes, successful ones only
(``--policy-first``: the base plays each one and the expert demonstrates only where it fails),
(3) adds a zero-initialised Health Projector (and, by the default method, the health-gated
residual) to the frozen base and trains the method's parameter groups with L1 chunk BC,
resumable from its checkpoints, (4) runs the method's DAgger rounds: the last model drives the
same plan with the expert labelling every frame, and a fresh copy of the base trains on all data
so far, in ``<output>/dagger_round_<i>``, and (5) evaluates base vs health-conditioned on held-out
init states (healthy + ``--eval-joints`` x the paper's levels) and prints the paper's Table 2
(tables and heatmaps under ``<output>/evaluation``; the frozen base's episodes are played once per
base and kept in ``outputs/eval/bc_finetune``).

Methods (``--method``; each of their settings is also a flag that overrides it):

- ``residual-dagger`` (default): the healthy-anchored projector and the health-gated residual on
  unclipped targets, then two DAgger rounds. Not the paper's; the best measured here (README,
  "The main job": better than the base pooled, worse at no single cell beyond noise; about half an
  hour).
- ``paper``: the paper's trainable set, the Health Projector and the action queries, on the
  expert's data (README: with the shipped base it is worse than the base on this data).
"""

import argparse
import shutil
import subprocess
import sys
import zlib
from dataclasses import dataclass, fields
from pathlib import Path

import pandas as pd
import torch
from torch.utils.data import ConcatDataset

import hvla  # noqa: F401  (headless rendering)
from hvla.data import open_training_dataset
from hvla.data.collection import EpisodeSpec, ensure_dataset, grid_plan, healthy_plan, with_execution_noise
from hvla.envs.health_transforms import PAPER_WEAKNESS_LEVELS
from hvla.agents.expert import expert_version
from hvla.evaluation import (
    DEGRADED_POOL,
    CheckpointAgent,
    comparison_table,
    evaluate_grid,
    paired_differences,
    paper_conditions,
    to_markdown,
    write_report,
)
from hvla.modules import PAPER_TRAINABLE_GROUPS, HealthConditionedVLA
from hvla.objectives import out_of_range_targets
from hvla.agents.episodes import ExpertEpisodes, ExpertLabelledEpisodes, PolicyFirstEpisodes
from hvla.trainers.bc import TrainConfig, TrainResult, train

SHIPPED_BASE = Path(__file__).resolve().parents[1] / "checkpoints" / "base"


@dataclass(frozen=True)
class Method:
    """What fine-tuning trains and on which data; every field is also a flag of the same name."""

    trainable: tuple[str, ...]
    health_residual: bool
    healthy_anchored: bool
    unclipped_targets: bool
    dagger_rounds: int


METHODS: dict[str, Method] = {
    "residual-dagger": Method(("health_projector", "health_residual"), True, True, True, dagger_rounds=2),
    "paper": Method(PAPER_TRAINABLE_GROUPS, False, False, False, dagger_rounds=0),
}


def apply_method(args: argparse.Namespace) -> None:
    """Fill every method setting not given as a flag from ``args.method``."""
    method = METHODS[args.method]
    for field in fields(Method):
        if getattr(args, field.name) is None:
            setattr(args, field.name, getattr(method, field.name))
    args.trainable = list(args.trainable)


def finetune_plan(episodes_per_cell: int, healthy_per_task: int, execution_noise: float = 0.0) -> list[EpisodeSpec]:
    """Every task x joint x paper level (init states 0..), plus healthy episodes (init states 20..);
    with ``execution_noise``, each of them once more with that DART noise."""
    clean = grid_plan(episodes_per_cell) + healthy_plan(healthy_per_task, first_init_state=20)
    if execution_noise == 0:
        return clean
    return clean + with_execution_noise(clean, execution_noise)


def default_data_root(
    episodes_per_cell: int, healthy_per_task: int, execution_noise: float = 0.0, policy_first: Path | None = None
) -> Path:
    """Where the recorded fine-tuning data is cached: one directory per plan and expert version
    (and per base, for policy-first data, named after a checksum of its weights)."""
    name = f"finetune_expert{expert_version()}"
    if (episodes_per_cell, healthy_per_task) != (1, 5):
        name += f"_{episodes_per_cell}per_cell_{healthy_per_task}healthy"
    if execution_noise:
        name += f"_dart{execution_noise:g}"
    if policy_first is not None:
        name += f"_policy_first_{weights_checksum(policy_first):08x}"
    return Path("outputs/data") / name


def weights_checksum(checkpoint: Path) -> int:
    """CRC32 of a checkpoint's files: recorded policy rollouts belong to exactly these weights."""
    checksum = 0
    for path in sorted(checkpoint.iterdir()):
        if path.is_file():
            checksum = zlib.crc32(path.read_bytes(), checksum)
    return checksum


def base_evaluation_dir(base: Path, execute_steps: int | None) -> Path:
    """Where the frozen base's evaluation episodes are kept: every fine-tuning run of the same
    weights (and the same re-planning) compares against the same episodes, played once."""
    name = f"base_{weights_checksum(base):08x}" + (f"_execute{execute_steps}" if execute_steps else "")
    return Path("outputs/eval/bc_finetune") / name


def expert_labelled_data_root(data: Path, driver: Path, expert_share: float, policy_first: bool = False) -> Path:
    """Where the DAgger rollouts of ``driver`` over ``data``'s plan are cached (one per driver's weights)."""
    kind = "dagger_policy_first" if policy_first else "dagger"
    return Path("outputs/data") / f"{data.name}_{kind}{expert_share:g}_{weights_checksum(driver):08x}"


def dagger_episodes(driver: Path, expert_share: float, policy_first: bool) -> ExpertLabelledEpisodes | PolicyFirstEpisodes:
    """DAgger rollouts of ``driver`` labelled by the expert (``policy_first``: only where it fails alone)."""
    labelled = ExpertLabelledEpisodes(driver, expert_share)
    return PolicyFirstEpisodes(driver, fallback=labelled) if policy_first else labelled


def check_fits(model: HealthConditionedVLA, dataset) -> None:
    """The base must read what the dataset holds: a clear error instead of a shape failure mid-training."""
    size = model.config.backbone.image_size
    stored = dataset.meta.features["observation.images.agentview"]["shape"][0]
    if stored != size:
        raise ValueError(f"the base checkpoint reads {size}x{size} images, the dataset holds {stored}x{stored}")


def report_action_range(base: HealthConditionedVLA, dataset, name: str) -> None:
    """Print the share of ``dataset``'s frames per degraded joint whose action the base's statistics would clip."""
    outside = out_of_range_targets(base, dataset)
    print(f"{name}: frames with actions outside the base's q01/q99, by degraded joint (-1: healthy; clipped as targets"
          f" unless --unclipped-targets): {', '.join(f'{joint}: {share:.0%}' for joint, share in outside.items())}")


def fine_tune(base: Path, datasets: list, config: TrainConfig, output: Path, args: argparse.Namespace) -> TrainResult:
    """A fresh health-conditioned copy of ``base`` trained on ``datasets`` (resumes in ``output``)."""
    policy = HealthConditionedVLA.from_base(base, healthy_anchored=args.healthy_anchored, health_residual=args.health_residual)
    check_fits(policy, datasets[0])
    # The frozen head keeps the normalisation statistics it was trained with (from_base copies them).
    dataset = datasets[0] if len(datasets) == 1 else ConcatDataset(datasets)
    result = train(policy, dataset, config, output, trainable=args.trainable, logger_type=args.logger)
    print(f"fine-tuned {result.steps} steps ({', '.join(args.trainable)}) on {len(dataset)} frames, final loss {result.final_loss:.4f}")
    return result


def differences_beyond_noise(paired: pd.DataFrame, alpha: float = 0.05) -> str:
    """The cells where the two models differ at p < ``alpha`` (from ``paired_differences``), and the pooled grid."""
    def describe(row) -> str:
        return f"{row.condition} ({row.baseline_successes} -> {row.model_successes} of {row.pairs}, p={row.p_value:.2g})"

    cells = paired[paired["condition"] != DEGRADED_POOL]
    significant = cells[cells["p_value"] < alpha]
    better = significant[significant["model_successes"] > significant["baseline_successes"]]
    worse = significant[significant["model_successes"] < significant["baseline_successes"]]
    pooled = paired[paired["condition"] == DEGRADED_POOL]
    return "\n".join([
        f"better at p < {alpha}: {', '.join(map(describe, better.itertuples())) or 'none'}",
        f"worse at p < {alpha}: {', '.join(map(describe, worse.itertuples())) or 'none'}",
        *(f"pooled: {describe(row)}" for row in pooled.itertuples()),
    ])


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, with the method's settings filled in where no flag overrides them."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", type=Path, default=None, help="health-blind base checkpoint (default: the shipped one)")
    parser.add_argument("--data", type=Path, default=None, help="fine-tuning dataset (default: record one)")
    parser.add_argument("--episodes-per-cell", type=int, default=1, help="when recording: per task x joint x level")
    parser.add_argument("--healthy-per-task", type=int, default=5, help="when recording: healthy episodes per task")
    parser.add_argument(
        "--execution-noise", type=float, default=0.0,
        help="when recording: every episode once more with this DART noise std (labels stay the expert's)",
    )
    parser.add_argument(
        "--policy-first", action="store_true",
        help="when recording: the base plays each episode and the expert demonstrates only those it fails",
    )
    parser.add_argument("--method", choices=list(METHODS), default="residual-dagger", help="what trains on which data (above)")
    parser.add_argument(
        "--dagger-rounds", type=int, default=None,
        help="DAgger: this many rounds of recording the latest model's rollouts with expert labels and retraining on all data",
    )
    parser.add_argument(
        "--expert-share", type=float, default=None,
        help="DAgger: probability that a chunk of a recorded rollout is executed from the expert instead of the model (default 0.5)",
    )
    parser.add_argument(
        "--dagger-policy-first", action="store_true",
        help="DAgger: keep the model's own episode where it succeeds alone; expert labels only where it fails",
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/finetune"))
    parser.add_argument("--config", choices=["cpu", "paper"], default="cpu")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the config's)")
    parser.add_argument("--trainable", nargs="+", default=None, help="parameter groups to train")
    parser.add_argument(
        "--unclipped-targets", action=argparse.BooleanOptionalAction, default=None,
        help="keep action targets beyond the base's q01/q99 beyond [-1, 1] (a weak joint needs larger commands)",
    )
    parser.add_argument(
        "--healthy-anchored", action=argparse.BooleanOptionalAction, default=None,
        help="projector f(h) - f(1): healthy input = the base's",
    )
    parser.add_argument(
        "--health-residual", action=argparse.BooleanOptionalAction, default=None,
        help="add the health-gated residual on the head's chunk (zero when healthy); train it with --trainable health_residual",
    )
    parser.add_argument("--eval-joints", type=int, nargs="*", default=list(range(7)))
    parser.add_argument("--eval-episodes", type=int, default=1, help="per task and condition")
    parser.add_argument(
        "--execute-steps", type=int, default=None,
        help="evaluation: run this many actions of each chunk before re-planning (default: the whole chunk, as the paper)",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="torch threads for training")
    parser.add_argument("--logger", default="csv", help="torchrl logger: csv, tensorboard, wandb, ...")
    args = parser.parse_args(argv)
    apply_method(args)
    if "health_residual" in args.trainable and not args.health_residual:
        parser.error("--trainable health_residual needs the residual: add --health-residual")
    if args.dagger_rounds == 0 and (args.expert_share is not None or args.dagger_policy_first):
        parser.error("--expert-share and --dagger-policy-first set DAgger rounds: add --dagger-rounds N (N >= 1)")
    if args.expert_share is None:
        args.expert_share = 0.5
    if not 0.0 <= args.expert_share <= 1.0:
        parser.error(f"--expert-share is a probability, got {args.expert_share}")
    if args.policy_first and args.execution_noise:
        parser.error("--execution-noise perturbs the scripted expert; --policy-first records the base's own episodes")
    return args


def main() -> None:
    args = parse_args()
    print(f"method {args.method}: trains {', '.join(args.trainable)}; residual {args.health_residual}, healthy-anchored "
          f"{args.healthy_anchored}, unclipped targets {args.unclipped_targets}, {args.dagger_rounds} DAgger round(s)")
    torch.set_num_threads(args.threads)

    base = args.base or SHIPPED_BASE
    if not (base / "config.json").is_file():
        if args.base is not None:
            raise FileNotFoundError(f"no checkpoint at {base} (missing config.json)")
        print(f"no base checkpoint at {base}: pretraining one (recipes/pretrain.py)")
        subprocess.run([sys.executable, str(Path(__file__).with_name("pretrain.py")), "--export", str(base)], check=True)
    data = args.data or ensure_dataset(
        default_data_root(args.episodes_per_cell, args.healthy_per_task, args.execution_noise, base if args.policy_first else None),
        finetune_plan(args.episodes_per_cell, args.healthy_per_task, args.execution_noise),
        PolicyFirstEpisodes(base) if args.policy_first else ExpertEpisodes(),
        workers=args.workers,
    )
    train_config = TrainConfig.paper() if args.config == "paper" else TrainConfig(steps=600, lr=1e-3, warmup_steps=50)
    if args.steps is not None:
        train_config.steps = args.steps
    if args.lr is not None:
        train_config.lr = args.lr
    train_config.clip_action_targets = not args.unclipped_targets
    base_model = HealthConditionedVLA.from_pretrained(base)
    datasets = [open_training_dataset(data)]
    report_action_range(base_model, datasets[0], str(data))
    result = fine_tune(base, datasets, train_config, args.output, args)
    for round_index in range(1, args.dagger_rounds + 1):
        # Successful episodes only: after a failure the expert's waypoint schedule may have
        # moved on (it advances on time-outs) while the bowl was never grasped.
        labelled = ensure_dataset(
            expert_labelled_data_root(data, result.model_dir, args.expert_share, args.dagger_policy_first),
            finetune_plan(args.episodes_per_cell, args.healthy_per_task),
            dagger_episodes(result.model_dir, args.expert_share, args.dagger_policy_first),
            workers=args.workers,
        )
        datasets.append(open_training_dataset(labelled))
        report_action_range(base_model, datasets[-1], str(labelled))
        result = fine_tune(base, datasets, train_config, args.output / f"dagger_round_{round_index}", args)
    print(f"the health-conditioned model: {result.model_dir}")

    # Held-out init states (the fine-tuning data starts from 0..24); a fresh evaluation for this
    # model, and the frozen base's episodes from its cache (played once per base and grid).
    out = args.output / "evaluation"
    shutil.rmtree(out, ignore_errors=True)
    grid = dict(
        conditions=paper_conditions(args.eval_joints, PAPER_WEAKNESS_LEVELS),
        episodes_per_cell=args.eval_episodes, workers=args.workers, first_init_state=30,
    )
    ours = evaluate_grid([CheckpointAgent(result.model_dir, "health-conditioned", args.execute_steps)], out=out, **grid)
    base_dir = base_evaluation_dir(base, args.execute_steps)
    base_records = evaluate_grid([CheckpointAgent(base, "base", args.execute_steps)], out=base_dir, **grid)
    played_here = ours[["task", "condition", "episode"]]
    base_records = base_records[base_records["model"] == "base"].merge(played_here)
    records = pd.concat([base_records, ours], ignore_index=True)
    models = ["base", "health-conditioned"]
    write_report(records, out, models, PAPER_WEAKNESS_LEVELS, args.eval_joints)
    print(f"\nsuccess (%), {args.eval_episodes} episode(s) per task and condition, held-out init states "
          f"(tables, heatmaps: {out}; the base's episodes: {base_dir}):")
    print(to_markdown(comparison_table(records, models, PAPER_WEAKNESS_LEVELS, args.eval_joints)))
    print("\nhealth-conditioned vs base on the same episodes (exact McNemar test):")
    print(differences_beyond_noise(paired_differences(records, *models[::-1])))


if __name__ == "__main__":
    main()
