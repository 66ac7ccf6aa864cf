"""Success rates with 95% Wilson score intervals, per cell of the records, and paired tests between models."""

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist

import pandas as pd


def wilson_interval(successes: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion: (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n).

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n successes.
    """
    if episodes < 1 or not 0 <= successes <= episodes:
        raise ValueError(f"need 0 <= successes <= episodes and episodes >= 1, got {successes} of {episodes}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p, n = successes / episodes, episodes
    centre = p + z * z / (2 * n)
    margin = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    denominator = 1 + z * z / n
    return max(0.0, (centre - margin) / denominator), min(1.0, (centre + margin) / denominator)


@dataclass(frozen=True)
class Cell:
    """Successes out of episodes in one table cell."""

    successes: int
    episodes: int

    @property
    def rate(self) -> float:
        return self.successes / self.episodes

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)


def cell_summary(records: pd.DataFrame, by: Sequence[str]) -> pd.DataFrame:
    """One row per group of ``by``: episodes, successes, rate and the 95% Wilson interval (all in [0, 1])."""
    grouped = records.groupby(list(by), sort=False, dropna=False)["success"]
    summary = grouped.agg(episodes="size", successes="sum").reset_index()
    summary["successes"] = summary["successes"].astype(int)
    summary["rate"] = summary["successes"] / summary["episodes"]
    intervals = [wilson_interval(s, n) for s, n in zip(summary["successes"], summary["episodes"], strict=True)]
    summary["ci_low"] = [low for low, _ in intervals]
    summary["ci_high"] = [high for _, high in intervals]
    return summary


def mcnemar_exact_p(only_model: int, only_baseline: int) -> float:
    """Two-sided exact McNemar p-value for paired successes: under "no difference" the pairs that
    only one of the two won split Bin(only_model + only_baseline, 1/2). Numpy counts (pandas sums) are
    read as Python ints, whose powers do not overflow."""
    only_model, only_baseline = int(only_model), int(only_baseline)
    if only_model < 0 or only_baseline < 0:
        raise ValueError(f"counts must be >= 0, got {only_model} and {only_baseline}")
    discordant = only_model + only_baseline
    tail = sum(math.comb(discordant, i) for i in range(min(only_model, only_baseline) + 1)) / 2**discordant
    return min(1.0, 2 * tail)


def fisher_exact_p(successes_a: int, episodes_a: int, successes_b: int, episodes_b: int) -> float:
    """Two-sided Fisher's exact p-value for two independent success rates (unpaired episodes, e.g. ours
    against a published number): the probability, given the pooled successes, of a split between the two
    no likelier than the one observed (hypergeometric)."""
    for successes, episodes in ((successes_a, episodes_a), (successes_b, episodes_b)):
        if episodes < 1 or not 0 <= successes <= episodes:
            raise ValueError(f"need 0 <= successes <= episodes and episodes >= 1, got {successes} of {episodes}")
    total = successes_a + successes_b

    def probability(k: int) -> float:
        return math.comb(episodes_a, k) * math.comb(episodes_b, total - k) / math.comb(episodes_a + episodes_b, total)

    observed = probability(successes_a)
    splits = range(max(0, total - episodes_b), min(total, episodes_a) + 1)
    return min(1.0, sum(p for p in map(probability, splits) if p <= observed * (1 + 1e-9)))


#: The pooled row of :func:`paired_differences`: every condition but the healthy one.
DEGRADED_POOL = "degraded (all)"


def paired_differences(
    records: pd.DataFrame, model: str, baseline: str, healthy: str = "healthy", by_joint: bool = False
) -> pd.DataFrame:
    """Per condition (and pooled over every degraded one), ``model`` against ``baseline`` on the
    episodes both played (same task, condition and episode index, so the same init state and
    seed): pairs, each one's successes, the pairs only one of them won, and the exact McNemar p.
    ``by_joint``: also pooled over each single joint's levels (rows ``"J<j> (all levels)"``)."""
    keys = ["task", "condition", "episode"]
    outcome = {name: records[records["model"] == name].set_index(keys)["success"].astype(bool) for name in (model, baseline)}
    pairs = pd.concat([outcome[model].rename("model"), outcome[baseline].rename("baseline")], axis=1, join="inner")
    if pairs.empty:
        raise ValueError(f"{model!r} and {baseline!r} share no (task, condition, episode): nothing to pair")
    pairs = pairs.reset_index()
    pooled = pairs[pairs["condition"] != healthy].assign(condition=DEGRADED_POOL)
    joint = pairs["condition"].str.extract(r"^(J\d)-w[\d.]+$", expand=False)
    per_joint = pairs[joint.notna()].assign(condition=joint.dropna() + " (all levels)") if by_joint else pairs.iloc[:0]
    rows = []
    for condition, group in pd.concat([pairs, per_joint, pooled]).groupby("condition", sort=False):
        only_model = int((group["model"] & ~group["baseline"]).sum())
        only_baseline = int((group["baseline"] & ~group["model"]).sum())
        rows.append({
            "condition": condition, "pairs": len(group),
            "model_successes": int(group["model"].sum()), "baseline_successes": int(group["baseline"].sum()),
            "only_model": only_model, "only_baseline": only_baseline, "p_value": mcnemar_exact_p(only_model, only_baseline),
        })
    return pd.DataFrame(rows)


def paired_by_suite(records: pd.DataFrame, model: str, baseline: str, suites: pd.Series) -> pd.DataFrame:
    """:func:`paired_differences` pooled per suite (``suites``: one per record, e.g. from
    :func:`hvla.evaluation.tables.record_suites`), a row per suite and the pool of all but ``"healthy"``."""
    # Pairs are keyed by (task, condition, episode): the suite takes the condition's place, and the episode key keeps
    # the condition so that each suite's episodes stay distinct.
    relabelled = records.assign(episode=records["condition"] + "#" + records["episode"].astype(str), condition=suites)
    return paired_differences(relabelled, model, baseline, healthy="healthy")


def differences_beyond_noise(paired: pd.DataFrame, alpha: float = 0.05) -> str:
    """The cells of :func:`paired_differences` where the model is better or worse than the baseline at
    p < ``alpha``, and the pooled degraded grid, one line each."""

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


@dataclass(frozen=True)
class Decision:
    """Whether a refined policy replaces the one it started from, and why."""

    keep: bool
    reason: str


def keep_or_discard(paired: pd.DataFrame, healthy: str = "healthy", alpha: float = 0.05) -> Decision:
    """The keep-or-discard rule over :func:`paired_differences` (refined as the model, its start as the
    baseline): keep only if the pooled degraded grid is better at p < ``alpha`` and the healthy arm
    (when evaluated) wins no fewer episodes."""
    rows = paired.set_index("condition")
    if DEGRADED_POOL not in rows.index:
        return Decision(False, "no degraded episodes were evaluated")
    pooled = rows.loc[DEGRADED_POOL]

    def counts(row: pd.Series) -> str:
        return f"{int(row.baseline_successes)} -> {int(row.model_successes)} of {int(row.pairs)}"

    grid = f"degraded {counts(pooled)} (p={pooled.p_value:.2g})"
    if not (pooled.model_successes > pooled.baseline_successes and pooled.p_value < alpha):
        return Decision(False, f"{grid}: not better at p < {alpha}")
    if healthy in rows.index and rows.loc[healthy].model_successes < rows.loc[healthy].baseline_successes:
        return Decision(False, f"{grid}, but healthy {counts(rows.loc[healthy])}")
    return Decision(True, f"{grid}, healthy not lower")
