"""How well checkpoints fit each condition of a dataset: the BC loss per (joint, weakness) and action group.

    python recipes/offline_loss.py --data outputs/data/finetune_expert<version> \\
        --checkpoint "[base=checkpoints/base, residual=outputs/finetune_residual/model]"

L1 on the normalised chunk with unclipped targets (each model's own statistics), on up to
--frames random frames per condition. A model that fits a cell here and still fails it in the
evaluation grid fails in closed loop (its own states), not for lack of fitting the data.
"""

import pandas as pd

import hvla  # noqa: F401  (headless rendering)
from hvla.configs import parse_config
from hvla.configs.offline_loss import OfflineLossConfig
from hvla.data import open_training_dataset
from hvla.devices import autocast, resolve_device
from hvla.evaluation import parse_checkpoint
from hvla.modules import HealthConditionedVLA
from hvla.objectives.bc import ACTION_GROUPS, chunk_l1_by_condition


def main(config: OfflineLossConfig) -> None:
    device = resolve_device(config.device)
    agents = [parse_checkpoint(argument) for argument in config.checkpoint]
    dataset = open_training_dataset(config.data)
    with autocast(device, config.precision):
        tables = {
            agent.name: chunk_l1_by_condition(
                HealthConditionedVLA.from_pretrained(agent.checkpoint, device=device), dataset, config.frames, config.seed
            )
            for agent in agents
        }
    table = pd.concat(tables, axis=1).swaplevel(axis=1)[list(ACTION_GROUPS)]
    if config.joints is not None:
        table = table[table.index.get_level_values("joint").isin(config.joints)]
    print(f"L1 on normalised, unclipped targets, up to {config.frames} frames per condition ({config.data}):")
    print(table.round(3).to_string())


if __name__ == "__main__":
    main(parse_config(OfflineLossConfig))
