"""Confidence intervals and paired tests for navigation results (never a number without its n).

- Success rate: Wilson score interval (binomial; well-behaved near 0 and 1 where the normal
  approximation is not).
- Means of per-episode values (SPL, SoftSPL, exit ratio, ...): percentile bootstrap over
  episodes, seeded. Steps within an episode are correlated, so step-level quantities are first
  reduced per episode (or resampled by episode), never treated as independent draws.
- Paired comparisons on the same episodes: exact McNemar test (binomial on the discordant
  pairs) for success, Wilcoxon signed-rank for SPL.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

Z95 = 1.959963984540054  # two-sided 95% normal quantile
BOOTSTRAP = 2000  # resamples: Monte Carlo error of a 95% percentile bound ~0.5% of its width


@dataclass(frozen=True)
class Estimate:
    mean: float
    low: float
    high: float
    n: int

    @property
    def ci95(self) -> list[float]:
        return [self.low, self.high]


def wilson(successes: Sequence[float]) -> Estimate:
    """Mean of 0/1 outcomes with its Wilson 95% interval."""
    x = np.asarray(successes, np.float64)
    n = len(x)
    if n == 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    p = float(x.mean())
    denom = 1 + Z95**2 / n
    centre = (p + Z95**2 / (2 * n)) / denom
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / denom
    return Estimate(p, max(0.0, centre - half), min(1.0, centre + half), n)


def bootstrap(values: Sequence[float], seed: int = 0, weights: Sequence[float] | None = None):
    """Mean (weighted: sum(v w) / sum(w), e.g. a per-step ratio pooled over episodes) with a
    seeded percentile-bootstrap 95% interval over the units (episodes)."""
    v = np.asarray(values, np.float64)
    n = len(v)
    if n == 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    mean = float((v * w).sum() / w.sum()) if w.sum() > 0 else math.nan
    idx = np.random.default_rng(seed).integers(0, n, (BOOTSTRAP, n))
    sw = w[idx].sum(1)
    means = np.where(sw > 0, (v[idx] * w[idx]).sum(1) / np.maximum(sw, 1e-300), np.nan)
    low, high = np.nanpercentile(means, [2.5, 97.5])
    return Estimate(mean, float(low), float(high), n)


def mcnemar(a: Sequence[float], b: Sequence[float]) -> dict:
    """Exact McNemar test of paired 0/1 outcomes (same episodes): p-value and the counts."""
    a, b = np.asarray(a) > 0.5, np.asarray(b) > 0.5
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    n = only_a + only_b
    p = 1.0 if n == 0 else float(stats.binomtest(only_a, n, 0.5).pvalue)
    return {"test": "McNemar (exact)", "only_a": only_a, "only_b": only_b, "p": p, "n": len(a)}


def wilcoxon(a: Sequence[float], b: Sequence[float]) -> dict:
    """Wilcoxon signed-rank test of paired values (zero differences dropped)."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    nz = d[d != 0]
    p = 1.0 if len(nz) == 0 else float(stats.wilcoxon(nz).pvalue)
    return {"test": "Wilcoxon signed-rank", "mean_diff": float(d.mean()) if len(d) else math.nan,
            "p": p, "n": len(d)}  # fmt: skip
