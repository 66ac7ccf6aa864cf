"""The paper's published success rates (its Tables 1-3, on LIBERO-Spatial) and a model's records beside them.

``paper_per_task.csv`` is the paper's Table 3 as printed: success (%) per task, model and condition, for
its VLA-Adapter baseline (4 episodes per cell) and its health-conditioned model (10 per cell). Its
Tables 1 and 2 are the means of Table 3 over the ten tasks. Table 3 leaves out J1 and J3 at w = 0.9
("both models 0% on all tasks"); :func:`paper_cells` puts them back as 0.
"""

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from hvla.evaluation.grid import Condition
from hvla.evaluation.stats import DEGRADED_POOL, cell_summary, fisher_exact_p

#: The paper's models, and the episodes behind each of its (task, condition) cells.
PAPER_EPISODES_PER_CELL = {"baseline": 4, "ours": 10}
_PER_TASK = Path(__file__).with_name("paper_per_task.csv")
_OMITTED = ("J1-w0.9", "J3-w0.9")
_HEALTHY = Condition().name


def paper_cells() -> pd.DataFrame:
    """One row per (model, task, condition) of the paper: its ``episodes`` and ``successes`` (from the printed rates)."""
    wide = pd.read_csv(_PER_TASK)
    for condition in _OMITTED:
        wide[condition] = 0
    cells = wide.melt(id_vars=["task", "model"], var_name="condition", value_name="percent")
    cells["episodes"] = cells["model"].map(PAPER_EPISODES_PER_CELL)
    cells["successes"] = (cells["percent"] * cells["episodes"] / 100).round().astype(int)
    return cells.drop(columns="percent")


def beside_the_paper(
    records: pd.DataFrame, model: str, paper_model: str, by: Sequence[str] = ("condition",), alpha: float = 0.05
) -> pd.DataFrame:
    """``model``'s records beside the paper's ``paper_model`` per group of ``by`` (``("condition",)``: Tables 1
    and 2; ``("task", "condition")``: Table 3): our episodes, successes, rate and 95% Wilson interval, the
    paper's episodes, successes and rate, and Fisher's exact p of the two rates (independent episodes).
    ``beyond_noise`` marks p < ``alpha``. The paper's side counts only the tasks and conditions ours has;
    per condition, a last row pools the degraded ones (``DEGRADED_POOL``)."""
    if paper_model not in PAPER_EPISODES_PER_CELL:
        raise ValueError(f"unknown paper model {paper_model!r}; the paper's: {sorted(PAPER_EPISODES_PER_CELL)}")
    ours = records[records["model"] == model]
    if ours.empty:
        raise ValueError(f"no records of {model!r}; models in the records: {sorted(records['model'].unique())}")
    by = list(by)
    paper = paper_cells()
    paper = paper[(paper["model"] == paper_model) & paper["task"].isin(ours["task"].unique())]  # the same tasks as ours
    paper = paper[paper["condition"].isin(ours["condition"].unique())]
    if by == ["condition"]:  # and every degraded condition pooled
        ours = pd.concat([ours, ours[ours["condition"] != _HEALTHY].assign(condition=DEGRADED_POOL)])
        paper = pd.concat([paper, paper[paper["condition"] != _HEALTHY].assign(condition=DEGRADED_POOL)])
    paper = paper.groupby(by)[["episodes", "successes"]].sum()
    table = cell_summary(ours, by).set_index(by).join(paper.add_prefix("paper_"), how="inner")
    table["paper_rate"] = table["paper_successes"] / table["paper_episodes"]
    table["p_value"] = [
        fisher_exact_p(k, n, pk, pn)
        for k, n, pk, pn in zip(table["successes"], table["episodes"], table["paper_successes"], table["paper_episodes"])
    ]
    table["beyond_noise"] = table["p_value"] < alpha
    return table.reset_index()


def beside_the_paper_markdown(table: pd.DataFrame, model: str, paper_model: str) -> str:
    """A Markdown table of :func:`beside_the_paper`: ours (k/n, %, Wilson 95%), the paper's, and Fisher's p."""
    keys = [column for column in ("task", "condition") if column in table.columns]
    header = [*keys, f"{model}", "95% CI", f"paper's {paper_model}", "p (Fisher)", "beyond noise"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for row in table.itertuples(index=False):
        cells = [str(getattr(row, key)) for key in keys]
        cells += [
            f"{100 * row.rate:.1f}% ({row.successes}/{row.episodes})",
            f"[{100 * row.ci_low:.0f}, {100 * row.ci_high:.0f}]",
            f"{100 * row.paper_rate:.1f}% ({row.paper_successes}/{row.paper_episodes})",
            f"{row.p_value:.2g}",
            "yes" if row.beyond_noise else "",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
