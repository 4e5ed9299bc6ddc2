"""Statistics over seeds: means with Student-t confidence intervals, paired reductions.

For n seeds with values x_i: mean m, sample std s, and the 95% interval
m +- t_{0.975, n-1} s / sqrt(n). The reduction of the proposed method against a
baseline is computed per seed (paired: the seed fixes the obstacle noise and the fading
for every method), r_i = 100 (1 - E_proposed,i / E_baseline,i) %, and summarised the same
way. With one seed the interval is undefined (NaN), not zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class Estimate:
    n: int
    mean: float
    ci_low: float
    ci_high: float
    median: float
    std: float

    def as_dict(self) -> dict:
        return {"n": self.n, "mean": self.mean, "ci_low": self.ci_low, "ci_high": self.ci_high,
                "median": self.median, "std": self.std}


def estimate(values: Sequence[float], level: float = 0.95) -> Estimate:
    x = np.asarray([v for v in values if v is not None], dtype=float)
    n = len(x)
    if n == 0:
        nan = math.nan
        return Estimate(0, nan, nan, nan, nan, nan)
    mean = float(x.mean())
    median = float(np.median(x))
    if n == 1:
        return Estimate(1, mean, math.nan, math.nan, median, math.nan)
    std = float(x.std(ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2.0, n - 1)) * std / math.sqrt(n)
    return Estimate(n, mean, mean - half, mean + half, median, std)


def paired_reductions_percent(proposed: Sequence[float], baseline: Sequence[float]) -> list[float]:
    if len(proposed) != len(baseline):
        raise ValueError("paired samples need the same seeds")
    return [100.0 * (1.0 - p / b) for p, b in zip(proposed, baseline)]
