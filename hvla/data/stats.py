"""Exact quantile statistics, written into LeRobot's own ``meta/stats.json``.

LeRobot stores, for every feature, quantiles that are count-weighted averages of per-episode
histogram quantiles: not the dataset's quantiles. BOUNDS_Q99 normalisation needs the real q01/q99,
so ``write_exact_quantiles`` recomputes every stored quantile (q01, q10, q50, q90, q99) of
``QUANTILE_FEATURES`` from all frames of the data parquet files and overwrites those entries in
``meta/stats.json``; min/max/mean/std/count (already exact) and the other features are kept.

Overwriting is safe: LeRobot reads ``stats.json`` only when loading metadata (``load_stats``) and
feeds it to normalisers unchanged. It does re-aggregate it when appending (``resume``) or merging,
which brings the averaged quantiles back: ``EpisodeWriter`` recomputes them whenever it closes,
and after editing a dataset with LeRobot's own tools call ``write_exact_quantiles`` again.
"""

from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.compute_stats import DEFAULT_QUANTILES
from lerobot.datasets.io_utils import load_stats, write_stats
from lerobot.utils.constants import ACTION, OBS_STATE

from hvla.data.features import OBS_HEALTH
from hvla.data.reading import TrainingDataset, read_frame_table

#: Features whose stored quantiles are exact.
QUANTILE_FEATURES: tuple[str, ...] = (OBS_STATE, OBS_HEALTH, ACTION)


def _quantile_key(quantile: float) -> str:
    """LeRobot's stats key of a quantile: 0.01 -> "q01"."""
    return f"q{round(quantile * 100):02d}"


def compute_exact_quantiles(root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """``{feature: {"q01": ..., "q99": ...}}`` over all frames (numpy's linear interpolation)."""
    table = read_frame_table(root, list(QUANTILE_FEATURES))
    quantiles = {}
    for name in QUANTILE_FEATURES:
        column = table[name].combine_chunks()
        values = np.asarray(column.flatten()).reshape(len(column), -1)
        quantiles[name] = {_quantile_key(q): np.quantile(values, q, axis=0) for q in DEFAULT_QUANTILES}
    return quantiles


def dataset_quantile_stats(dataset: TrainingDataset) -> dict[str, dict[str, torch.Tensor]]:
    """``load_quantile_stats``' dict, exact over ``dataset``'s frames as its items read them (through its
    ``FeatureMap``): the statistics of any dataset, hvla's or not, without writing into it."""
    stats = {}
    for name in QUANTILE_FEATURES:
        values = dataset.column(name).numpy()
        stats[name] = {
            _quantile_key(q): torch.as_tensor(np.quantile(values, q, axis=0), dtype=torch.float32) for q in (0.01, 0.99)
        }
    return stats


def write_exact_quantiles(root: str | Path) -> None:
    """Overwrite the quantiles of ``QUANTILE_FEATURES`` in ``meta/stats.json`` with exact ones."""
    root = Path(root)
    stats = load_stats(root)
    if stats is None:
        raise FileNotFoundError(f"no meta/stats.json under {root}: the dataset has no saved episode")
    for name, quantiles in compute_exact_quantiles(root).items():
        stats[name].update(quantiles)
    write_stats(stats, root)


def load_quantile_stats(root: str | Path) -> dict[str, dict[str, torch.Tensor]]:
    """``{feature: {"q01": tensor, "q99": tensor}}`` for ``QUANTILE_FEATURES``, from ``meta/stats.json``."""
    stats = load_stats(Path(root))
    if stats is None:
        raise FileNotFoundError(f"no meta/stats.json under {root}")
    return {
        name: {key: torch.as_tensor(stats[name][key], dtype=torch.float32) for key in ("q01", "q99")}
        for name in QUANTILE_FEATURES
    }
