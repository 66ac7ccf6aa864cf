"""Plots (PNG): success-rate heatmaps per model and their differences, training loss and RL learning curves.

Matrices come from the records (:func:`joint_weakness_matrix`, :func:`task_condition_matrix`,
rates in [0, 1], NaN where nothing was run); :func:`plot_heatmap` draws one, annotated in
percent. A difference map (model minus baseline) uses a diverging scale centred on 0.
"""

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402

from hvla.health import JOINT_NAMES  # noqa: E402


def joint_weakness_matrix(records: pd.DataFrame, model: str) -> pd.DataFrame:
    """Rates of single-joint conditions present from the reset: rows are the joints run, columns w (healthy first)."""
    rows = records[records["model"] == model]
    static = rows[rows["onset_step"].isna()]
    single = static[static["num_degraded"] == 1]
    matrix = single.groupby(["joint", "weakness"])["success"].mean().unstack("weakness").sort_index(axis=1)
    matrix.columns = [f"{w:g}" for w in matrix.columns]
    healthy = static.loc[static["num_degraded"] == 0, "success"]
    if len(healthy):
        matrix.insert(0, "0 (healthy)", healthy.mean())
    matrix.index = [JOINT_NAMES[joint] for joint in matrix.index]
    return matrix


def condition_order(records: pd.DataFrame) -> list[str]:
    """The recorded conditions, healthy first, then by onset, number of weak joints, joint and weakness."""
    keys = records.drop_duplicates("condition").assign(
        _onset=records["onset_step"].fillna(-1), _joint=records["joint"].fillna(-1)
    )
    ordered = keys.sort_values(["_onset", "num_degraded", "_joint", "weakness", "condition"])
    return list(ordered["condition"])


def task_condition_matrix(records: pd.DataFrame, model: str, conditions: Sequence[str] | None = None) -> pd.DataFrame:
    """Rates per task (rows) and condition (columns, in ``conditions`` or :func:`condition_order`)."""
    rows = records[records["model"] == model]
    order = list(conditions) if conditions is not None else condition_order(records)
    matrix = rows.groupby(["task", "condition"])["success"].mean().unstack("condition")
    matrix = matrix.reindex(columns=order).sort_index()
    matrix.index = [f"T{task}" for task in matrix.index]
    return matrix


def plot_heatmap(matrix: pd.DataFrame, title: str, path: Path, difference: bool = False, xlabel: str = "") -> Path:
    """Draw ``matrix`` (rates in [0, 1], or differences in [-1, 1]) annotated in percent; returns ``path``."""
    values = matrix.to_numpy(dtype=float)
    height, width = values.shape
    figure, axes = plt.subplots(figsize=(max(5.0, 0.55 * width + 2.5), max(3.0, 0.42 * height + 1.6)))
    colormap = plt.get_cmap("RdBu" if difference else "viridis").with_extremes(bad="lightgrey")
    image = axes.imshow(np.ma.masked_invalid(values), cmap=colormap, vmin=-1.0 if difference else 0.0, vmax=1.0, aspect="auto")
    font = 7 if width > 12 else 9
    for (row, column), value in np.ndenumerate(values):
        if np.isfinite(value):
            dark = abs(value) > 0.6 if difference else value < 0.5
            text = f"{100 * value:+.0f}" if difference else f"{100 * value:.0f}"
            axes.text(column, row, text, ha="center", va="center", fontsize=font, color="white" if dark else "black")
    axes.set_xticks(range(width), [str(c) for c in matrix.columns])
    axes.set_yticks(range(height), list(matrix.index))
    if width > 6:
        plt.setp(axes.get_xticklabels(), rotation=60, ha="right", rotation_mode="anchor")
    axes.set_xlabel(xlabel)
    axes.set_title(title)
    figure.colorbar(image, ax=axes, label="success rate difference" if difference else "success rate")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def plot_loss_curve(
    history: list[tuple[int, float]], path: Path, validation: list[tuple[int, float]] | None = None
) -> None:
    """Training loss per optimiser step (and a moving average), and the validation loss if given, as a PNG."""
    if not history:
        return
    steps, losses = zip(*history, strict=True)
    window = max(1, len(losses) // 50)
    smooth = torch.tensor(losses).unfold(0, window, 1).mean(1).tolist() if len(losses) >= window else list(losses)
    figure, axis = plt.subplots(figsize=(6, 3.5))
    axis.plot(steps, losses, alpha=0.3, label="loss")
    axis.plot(steps[window - 1 :], smooth, label=f"mean of {window}")
    if validation:
        axis.plot(*zip(*validation, strict=True), marker="o", label="validation (held-out episodes)")
    axis.set_xlabel("optimiser step")
    axis.set_ylabel("L1 on normalised chunk")
    axis.set_yscale("log")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_learning_curve(history: list[dict[str, float]], path: Path) -> None:
    """Success rate of the exploring policy and the PPO loss, per iteration, as a PNG."""
    if not history:
        return
    iterations = [record["iteration"] for record in history]
    figure, (success, loss) = plt.subplots(1, 2, figsize=(10, 3.5))
    success.plot(iterations, [100 * record["success_rate"] for record in history], marker=".")
    success.set_xlabel("iteration")
    success.set_ylabel("training success rate (%)")
    success.set_ylim(-2, 102)
    for name in ("loss", "loss_objective", "loss_critic"):
        values = [record.get(name, math.nan) for record in history]
        if not all(math.isnan(v) for v in values):
            loss.plot(iterations, values, marker=".", label=name)
    loss.set_xlabel("iteration")
    loss.set_ylabel("PPO loss (mean over minibatches)")
    if loss.lines:
        loss.legend()
    else:
        loss.set_title("no update yet: every group was uniform", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_success_curve(history: list[dict[str, float]], path: Path) -> None:
    """Success rate of the exploring policy (episodes ending in each iteration) against env steps and wall time, as a PNG."""
    records = [record for record in history if record["episodes"]]
    if not records:
        return
    success = [100 * record["success_rate"] for record in records]
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
    for axis, x, label in (
        (axes[0], [record["total_env_steps"] for record in records], "env steps"),
        (axes[1], [record["wall_s"] / 60 for record in records], "wall time (min)"),
    ):
        axis.plot(x, success, marker=".", alpha=0.4)
        window = max(1, len(success) // 10)
        smooth = [
            sum(success[max(0, i - window + 1) : i + 1]) / len(success[max(0, i - window + 1) : i + 1])
            for i in range(len(success))
        ]
        axis.plot(x, smooth, label=f"running mean ({window} iterations)")
        axis.set_xlabel(label)
        axis.set_ylim(-2, 102)
    axes[0].set_ylabel("training success rate (%)")
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
