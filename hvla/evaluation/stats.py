"""Success rates with 95% Wilson score intervals, per cell of the records."""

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
