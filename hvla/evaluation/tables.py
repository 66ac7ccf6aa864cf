"""The paper's tables from the records, as markdown and LaTeX.

- :func:`per_joint_table` (Table 1): one model, joint x weakness, row averages, healthy rate;
- :func:`comparison_table` (Table 2): joint x model x weakness, bold where a model beats the baseline;
- :func:`per_task_table` (Table 3): task x model, healthy then joint x weakness; columns where
  every model scores 0 on every task are omitted (and named in the caption), as in the paper;
- :func:`conditions_table`: any other conditions (multi-joint, onset, other levels), pooled over tasks;
- :func:`suites_table`: each suite (paper levels, levels between, joint pairs, onsets, healthy) pooled.

Rates are in percent; ``show_ci`` adds the 95% Wilson interval. An average pools the row's
episodes (the mean of its rates when cells have equal counts, as in the paper).
"""

from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from hvla.envs.health_transforms import PAPER_WEAKNESS_LEVELS
from hvla.evaluation.grid import Condition
from hvla.evaluation.stats import Cell
from hvla.health import JOINT_NAMES, NUM_JOINTS

HEALTHY = Condition().name


@dataclass
class Row:
    """Stub labels, then one cell per value column (None: not run); ``bold`` marks cells to emphasise."""

    labels: list[str]
    cells: list[Cell | None]
    bold: list[bool] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.bold = self.bold or [False] * len(self.cells)


@dataclass
class Table:
    """Row blocks separated by rules; a stub label repeated down a block is printed once (multirow)."""

    caption: str
    label: str
    stub: list[str]
    columns: list[str]
    blocks: list[list[Row]]
    #: Optional header over the value columns: (label, number of columns spanned).
    column_groups: list[tuple[str, int]] = field(default_factory=list)
    decimals: int = 1
    show_ci: bool = True

    def cell(self, labels: Sequence[str], column: str) -> Cell | None:
        """The cell of the row with these stub labels in the (first) value column labelled ``column``."""
        index = self.columns.index(column)
        for block in self.blocks:
            for row in block:
                if row.labels == list(labels):
                    return row.cells[index]
        raise KeyError(f"no row {list(labels)} in table {self.label!r}")


# -- rendering --------------------------------------------------------------------------------
def _rate(cell: Cell, decimals: int) -> str:
    return f"{100 * cell.rate:.{decimals}f}"


def _interval(cell: Cell, decimals: int) -> str:
    low, high = cell.interval
    return f"[{100 * low:.{decimals}f}, {100 * high:.{decimals}f}]"


def _stub_labels(block: list[Row], index: int) -> list[str]:
    """The row's labels with the first one blanked after the block's first row when it repeats."""
    labels = list(block[index].labels)
    if index and labels[0] == block[0].labels[0]:
        labels[0] = ""
    return labels


def to_markdown(table: Table) -> str:
    def entry(cell: Cell | None, bold: bool) -> str:
        if cell is None:
            return "–"
        text = f"**{_rate(cell, table.decimals)}**" if bold else _rate(cell, table.decimals)
        return f"{text} {_interval(cell, table.decimals)}" if table.show_ci else text

    columns = list(table.columns)
    if table.column_groups:
        names = [name for name, span in table.column_groups for _ in range(span)]
        columns = [f"{group} {column}".strip() for group, column in zip(names, columns, strict=True)]
    header = [*table.stub, *columns]
    lines = [f"**{table.caption}**", "", "| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for block in table.blocks:
        for index, row in enumerate(block):
            values = [entry(cell, bold) for cell, bold in zip(row.cells, row.bold, strict=True)]
            lines.append("| " + " | ".join([*_stub_labels(block, index), *values]) + " |")
    return "\n".join(lines) + "\n"


def _latex_escape(text: str) -> str:
    return text.replace("\\", r"\textbackslash{}").replace("_", r"\_").replace("%", r"\%").replace("&", r"\&")


def to_latex(table: Table) -> str:
    def entry(cell: Cell | None, bold: bool) -> str:
        if cell is None:
            return "--"
        text = rf"\textbf{{{_rate(cell, table.decimals)}}}" if bold else _rate(cell, table.decimals)
        return rf"{text}\,{{\scriptsize{_interval(cell, table.decimals)}}}" if table.show_ci else text

    stub_width, value_count = len(table.stub), len(table.columns)
    lines = [
        r"\begin{table*}[t]" if value_count > 8 else r"\begin{table}[t]",
        rf"\caption{{{_latex_escape(table.caption)}}}",
        rf"\label{{{table.label}}}",
        r"\centering",
        *([r"\scriptsize", r"\setlength{\tabcolsep}{2pt}"] if value_count > 8 else []),
        r"\begin{tabular}{" + "l|" * stub_width + "c" * value_count + "}",
        r"\toprule",
    ]
    if table.column_groups:
        groups = [rf"\multicolumn{{{span}}}{{c}}{{{_latex_escape(name)}}}" for name, span in table.column_groups]
        lines.append(" & ".join([""] * stub_width + groups) + r" \\")
    header = [rf"\textbf{{{_latex_escape(label)}}}" for label in table.stub] + [_latex_escape(c) for c in table.columns]
    lines += [" & ".join(header) + r" \\", r"\midrule"]
    for number, block in enumerate(table.blocks):
        for index, row in enumerate(block):
            labels = [_latex_escape(label) for label in _stub_labels(block, index)]
            spans = len(block) > 1 and all(r.labels[0] == block[0].labels[0] for r in block)
            if index == 0 and spans and stub_width > 1:
                labels[0] = rf"\multirow{{{len(block)}}}{{*}}{{{labels[0]}}}"
            values = [entry(cell, bold) for cell, bold in zip(row.cells, row.bold, strict=True)]
            lines.append(" & ".join(labels + values) + r" \\")
        lines.append(r"\midrule" if number < len(table.blocks) - 1 else r"\bottomrule")
    lines += [r"\end{tabular}", r"\end{table*}" if value_count > 8 else r"\end{table}"]
    return "\n".join(lines) + "\n"


# -- the tables -------------------------------------------------------------------------------
class _Cells:
    """Successes and episodes per (model, condition) or (model, task, condition) of the records."""

    def __init__(self, records: pd.DataFrame) -> None:
        counts = records.groupby(["model", "task", "condition"])["success"].agg(["sum", "size"])
        self._by_task = {
            key: (int(s), int(n)) for key, s, n in zip(counts.index, counts["sum"], counts["size"], strict=True)
        }

    def get(self, model: str, conditions: Sequence[str], task: int | None = None) -> Cell | None:
        """Pooled over ``conditions`` (and over tasks unless ``task`` is given); None if nothing was run."""
        successes = episodes = 0
        for (m, t, condition), (s, n) in self._by_task.items():
            if m == model and condition in conditions and (task is None or t == task):
                successes, episodes = successes + s, episodes + n
        return Cell(successes, episodes) if episodes else None


def _name(joint: int, level: float) -> str:
    return Condition.single(joint, level).name


def _level_label(level: float) -> str:
    return f"w={level:g}"


def _beats(cell: Cell | None, baseline: Cell | None) -> bool:
    return cell is not None and baseline is not None and cell.rate > baseline.rate


def _model_rows(stub: list[str], models: Sequence[str], grid: list[list[Cell | None]]) -> list[Row]:
    """One row per model (``stub`` + its name, cells ``grid[i]``), bold where it beats ``models[0]``'s cell."""
    return [
        Row([*stub, model], cells, [i > 0 and _beats(c, b) for c, b in zip(cells, grid[0], strict=True)])
        for i, (model, cells) in enumerate(zip(models, grid, strict=True))
    ]


def _pooled_rows(cells: "_Cells", models: Sequence[str], groups: Sequence[tuple[str, Collection[str]]]) -> list[Row]:
    """One row per (label, conditions): each model pooled over those conditions and the tasks, bold where it beats ``models[0]``."""
    rows = []
    for label, conditions in groups:
        row = [cells.get(model, conditions) for model in models]
        rows.append(Row([label], row, [i > 0 and _beats(c, row[0]) for i, c in enumerate(row)]))
    return rows


def _check_models(records: pd.DataFrame, models: Sequence[str]) -> None:
    """Every model has records, of one agent only (two agents under one name never share a row)."""
    missing = sorted(set(models) - set(records["model"]))
    if missing:
        raise ValueError(f"no records of model(s) {missing}; the records hold {sorted(set(records['model']))}")
    if "agent_id" in records:
        agents = records[records["model"].isin(models)].groupby("model")["agent_id"].unique()
        mixed = {model: list(ids) for model, ids in agents.items() if len(ids) > 1}
        if mixed:
            raise ValueError(
                f"records of several agents under one name {mixed}: keep one per name "
                "(hvla.evaluation.records.latest_agents keeps each name's latest)"
            )


def per_joint_table(
    records: pd.DataFrame, model: str, levels: Sequence[float], joints: Sequence[int] = range(NUM_JOINTS)
) -> Table:
    """Table 1: one model's success rate per joint and weakness level, row averages, healthy rate."""
    _check_models(records, [model])
    cells = _Cells(records)
    rows = []
    for joint in joints:
        names = [_name(joint, level) for level in levels]
        rows.append(Row([JOINT_NAMES[joint]], [cells.get(model, [n]) for n in names] + [cells.get(model, names)]))
    healthy = Row(["Healthy"], [None] * len(levels) + [cells.get(model, [HEALTHY])])
    return Table(
        caption=f"{model}: success rate (%) under single-joint malfunctions, 95% Wilson intervals",
        label=f"tab:per_joint_{model}",
        stub=["Joint"],
        columns=[*map(_level_label, levels), "Avg."],
        blocks=[rows, [healthy]],
    )


def comparison_table(
    records: pd.DataFrame,
    models: Sequence[str],
    levels: Sequence[float],
    joints: Sequence[int] = range(NUM_JOINTS),
) -> Table:
    """Table 2: every joint x model x level; bold where a model beats the baseline (``models[0]``)."""
    _check_models(records, models)
    cells = _Cells(records)
    blocks = []
    for joint in joints:
        names = [_name(joint, level) for level in levels]
        grid = [[cells.get(model, [n]) for n in names] + [cells.get(model, names)] for model in models]
        blocks.append(_model_rows([JOINT_NAMES[joint]], models, grid))
    healthy = [[None] * len(levels) + [cells.get(model, [HEALTHY])] for model in models]
    blocks.append(_model_rows(["Healthy"], models, healthy))
    others = ", ".join(models[1:])
    return Table(
        caption=f"Success rate (%): {others} vs. {models[0]} (bold: better than {models[0]}), 95% Wilson intervals",
        label="tab:comparison",
        stub=["Joint", "Model"],
        columns=[*map(_level_label, levels), "Avg."],
        blocks=blocks,
    )


def per_task_table(
    records: pd.DataFrame,
    models: Sequence[str],
    levels: Sequence[float],
    joints: Sequence[int] = range(NUM_JOINTS),
) -> Table:
    """Table 3: per task and model, healthy then joint x level; bold where a model beats ``models[0]``."""
    _check_models(records, models)
    cells = _Cells(records)
    tasks = sorted(int(t) for t in records.loc[records["model"].isin(models), "task"].unique())
    columns = [(None, "H", HEALTHY)] + [
        (joint, f"{level:g}".removeprefix("0"), _name(joint, level)) for joint in joints for level in levels
    ]
    omitted = [
        name
        for joint, _, name in columns
        if joint is not None
        and all((cell := cells.get(m, [name], t)) is None or cell.successes == 0 for m in models for t in tasks)
    ]
    columns = [column for column in columns if column[2] not in omitted]
    blocks = []
    for task in tasks:
        grid = [[cells.get(model, [name], task) for _, _, name in columns] for model in models]
        blocks.append(_model_rows([str(task)], models, grid))
    groups = [("", 1)] + [
        (JOINT_NAMES[joint], span)
        for joint in joints
        if (span := sum(1 for j, _, _ in columns if j == joint))
    ]
    labels = [label for _, label, _ in columns]
    caption = f"Per-task success rate (%), {', '.join(models)}"
    if len(models) > 1:
        caption += f"; bold: better than {models[0]}"
    if omitted:
        caption += f". Omitted (every model 0% on every task): {', '.join(omitted)}"
    return Table(caption, "tab:per_task", ["T", "Model"], labels, blocks, groups, decimals=0, show_ci=False)


def conditions_table(records: pd.DataFrame, models: Sequence[str], conditions: Sequence[str]) -> Table:
    """Any conditions (rows) x models, pooled over tasks; bold where a model beats ``models[0]``."""
    _check_models(records, models)
    rows = _pooled_rows(_Cells(records), models, [(condition, [condition]) for condition in conditions])
    return Table(
        caption="Success rate (%) per condition, pooled over tasks, 95% Wilson intervals",
        label="tab:conditions",
        stub=["Condition"],
        columns=list(models),
        blocks=[rows],
    )


#: The suites :func:`record_suites` tells apart, in the order tables list them.
SUITE_ORDER: tuple[str, ...] = ("paper", "between", "multi", "onset", "healthy")


def record_suites(records: pd.DataFrame, levels: Sequence[float] = PAPER_WEAKNESS_LEVELS) -> pd.Series:
    """The suite of each record: ``healthy``, ``onset`` (a failure mid-episode), ``multi`` (several weak
    joints), ``paper`` (one joint at one of ``levels``) or ``between`` (one joint at another level)."""
    at_level = np.isclose(records["weakness"].to_numpy(float)[:, None], np.asarray(levels, float)[None, :]).any(axis=1)
    suite = np.select(
        [records["onset_step"].notna(), records["num_degraded"] == 0, records["num_degraded"] > 1, at_level],
        ["onset", "healthy", "multi", "paper"],
        default="between",
    )
    return pd.Series(suite, index=records.index, name="suite")


def suites_table(records: pd.DataFrame, models: Sequence[str], levels: Sequence[float] = PAPER_WEAKNESS_LEVELS) -> Table:
    """Each suite present (rows) x models, pooled over its conditions and the tasks; bold where a model beats ``models[0]``."""
    _check_models(records, models)
    suites = record_suites(records, levels)
    groups = [set(records.loc[suites == suite, "condition"]) for suite in SUITE_ORDER]
    labelled = [(f"{suite} ({len(group)} conditions)", group) for suite, group in zip(SUITE_ORDER, groups, strict=True) if group]
    rows = _pooled_rows(_Cells(records), models, labelled)
    return Table(
        caption="Success rate (%) per suite, pooled over its conditions and the tasks, 95% Wilson intervals",
        label="tab:suites",
        stub=["Suite"],
        columns=list(models),
        blocks=[rows],
    )
