"""How well checkpoints fit each condition of a dataset: the BC loss per (joint, weakness) and action group.

    python recipes/offline_loss.py --data outputs/data/finetune_expert<version> \\
        --checkpoint base=checkpoints/base --checkpoint residual=outputs/finetune_residual/model

L1 on the normalised chunk with unclipped targets (each model's own statistics), on up to
--frames random frames per condition. A model that fits a cell here and still fails it in the
evaluation grid fails in closed loop (its own states), not for lack of fitting the data.
"""

import argparse
from pathlib import Path

import pandas as pd

import hvla  # noqa: F401  (headless rendering)
from hvla.data import open_training_dataset
from hvla.evaluation import parse_checkpoint
from hvla.modules import HealthConditionedVLA
from hvla.objectives.bc import ACTION_GROUPS, chunk_l1_by_condition


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a LeRobot dataset with observation.health and meta.* columns")
    parser.add_argument("--checkpoint", action="append", required=True, help="NAME=PATH or PATH (repeatable)")
    parser.add_argument("--frames", type=int, default=96, help="frames per condition (default: 96)")
    parser.add_argument("--joints", type=int, nargs="*", default=None, help="only these degraded joints (-1: healthy)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.frames < 1:
        parser.error(f"--frames must be at least 1, got {args.frames}")

    dataset = open_training_dataset(args.data)
    tables = {}
    for argument in args.checkpoint:
        agent = parse_checkpoint(argument)
        tables[agent.name] = chunk_l1_by_condition(HealthConditionedVLA.from_pretrained(agent.checkpoint), dataset, args.frames, args.seed)
    table = pd.concat(tables, axis=1).swaplevel(axis=1)[list(ACTION_GROUPS)]
    if args.joints is not None:
        table = table[table.index.get_level_values("joint").isin(args.joints)]
    print(f"L1 on normalised, unclipped targets, up to {args.frames} frames per condition ({args.data}):")
    print(table.round(3).to_string())


if __name__ == "__main__":
    main()
