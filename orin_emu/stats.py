"""Per-step metrics and timelines of a run in memory bounded by a constant, not by ``--steps`` or
by the emulated time.

``Series`` (one per-step metric) keeps its values up to ``EXACT_SAMPLES`` steps, and its
statistics are then numpy's on the full array (p50/p95/p99 by ``np.percentile``'s linear rule,
pairwise sums): exactly what a run reported before it streamed. Beyond that count the values
are folded into a running sum, min and max and a quantile sketch, and dropped:

* min and max stay exact; sums and means are a running sum of per-block sums (relative error
  below 1e-13 for the 10^7 steps a run may have);
* p50/p95/p99 come from a DDSketch (Masson, Rim and Lee, "DDSketch: a fast and fully-mergeable
  quantile sketch with relative-error guarantees", VLDB 2019): logarithmic buckets of ratio
  gamma = (1 + alpha) / (1 - alpha), so each reported quantile is within ``SKETCH_ALPHA``
  (relative) of the exact ``np.percentile`` of all the samples. Latencies between 1 us and 1 h
  fill at most ~11,000 buckets at alpha = 1e-3.

``keep_all`` keeps every value (what ``--samples`` asks for: 8 bytes per step).

``Timeline`` keeps (t_s, temp_c, clock_mhz) rows at a stride that doubles whenever more than
2 x ``points`` are kept; ``rows()`` is every S-th row plus the last, S the smallest power of two
with N / S <= ``points`` for N rows in all (up to 2 x ``points`` rows this is the former
``rows[::ceil(N / points)]``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from orin_emu.errors import EmuError

EXACT_SAMPLES = 1 << 20  # assumption: exact statistics up to ~10^6 steps, 8 MB per metric
SKETCH_ALPHA = 1e-3  # relative accuracy of p50/p95/p99 beyond EXACT_SAMPLES (0.1 %)
SKETCH_MIN = 1e-12  # smaller values count as 0 (no metric here is meaningful below 1 ps)
TIMELINE_POINTS = 200  # clock/temperature timelines are thinned to at most this many points


class QuantileSketch:
    """DDSketch of positive values (see the module docstring): counts per log bucket."""

    def __init__(self, alpha: float = SKETCH_ALPHA):
        self.gamma = (1.0 + alpha) / (1.0 - alpha)
        self._log_gamma = math.log(self.gamma)
        self.counts: dict[int, int] = {}
        self.zeros = 0  # values <= SKETCH_MIN
        self.n = 0

    def add(self, values: np.ndarray) -> None:
        positive = values[values > SKETCH_MIN]
        self.zeros += len(values) - len(positive)
        self.n += len(values)
        buckets = np.ceil(np.log(positive) / self._log_gamma).astype(np.int64)
        keys, counts = np.unique(buckets, return_counts=True)
        for key, c in zip(keys.tolist(), counts.tolist(), strict=True):
            self.counts[key] = self.counts.get(key, 0) + c

    def _at_rank(self, rank: int, order: list[int], cumulative: np.ndarray) -> float:
        """The bucket value of the sample with 0-based ``rank`` (within alpha of it)."""
        if rank < self.zeros:
            return 0.0
        key = order[int(np.searchsorted(cumulative, rank - self.zeros, side="right"))]
        return 2.0 * self.gamma**key / (self.gamma + 1.0)

    def quantile(self, q: float) -> float:
        """The q-quantile (0..1) by np.percentile's linear rule, within alpha (relative)."""
        order = sorted(self.counts)
        cumulative = np.cumsum([self.counts[k] for k in order])
        h = q * (self.n - 1)
        lo, hi = (self._at_rank(r, order, cumulative) for r in (math.floor(h), math.ceil(h)))
        return lo + (h - math.floor(h)) * (hi - lo)


class Series:
    """One per-step metric, streamed (see the module docstring)."""

    def __init__(self, exact: int = EXACT_SAMPLES, keep_all: bool = False):
        self.exact, self.keep_all = exact, keep_all
        self.count = 0
        self._blocks: list[np.ndarray] | None = []  # None once folded into the sketch
        self._values: np.ndarray | None = None
        self._sum, self._min, self._max = 0.0, math.inf, -math.inf
        self.sketch: QuantileSketch | None = None

    @property
    def kept(self) -> bool:
        return self._blocks is not None

    def extend(self, values) -> None:
        block = np.asarray(values, dtype=np.float64)
        if not len(block):
            return
        self.count += len(block)
        if self.kept:
            self._blocks.append(block)
            self._values = None
            if self.keep_all or self.count <= self.exact:
                return
            blocks, self._blocks, self.sketch = self._blocks, None, QuantileSketch()
            block = np.concatenate(blocks)
        self._fold(block)

    def _fold(self, block: np.ndarray) -> None:
        self._sum += float(block.sum())
        self._min = min(self._min, float(block.min()))
        self._max = max(self._max, float(block.max()))
        self.sketch.add(block)

    @property
    def values(self) -> np.ndarray:
        """Every value, in step order (only while kept: up to ``exact`` steps, or all)."""
        if not self.kept:
            raise EmuError(
                f"per-step values are kept for up to {self.exact} steps (this run has "
                f"{self.count}); ask for all samples to keep them"
            )
        if self._values is None:
            self._values = np.concatenate(self._blocks) if self._blocks else np.zeros(0)
        return self._values

    def sum(self) -> float:
        return float(self.values.sum()) if self.kept else self._sum

    def mean(self) -> float:
        return float(self.values.mean()) if self.kept else self._sum / self.count

    def summary(self, scale: float = 1.0) -> dict[str, float]:
        """mean, p50, p95, p99, min and max of the values times ``scale``."""
        if self.kept:
            v = self.values * scale
            p50, p95, p99 = np.percentile(v, [50, 95, 99])
            return {"mean": float(v.mean()), "p50": float(p50), "p95": float(p95),
                    "p99": float(p99), "min": float(v.min()), "max": float(v.max())}  # fmt: skip
        low, high = self._min, self._max
        quantiles = (min(max(self.sketch.quantile(q), low), high) for q in (0.5, 0.95, 0.99))
        p50, p95, p99 = (x * scale for x in quantiles)
        return {"mean": self._sum / self.count * scale, "p50": p50, "p95": p95, "p99": p99,
                "min": low * scale, "max": high * scale}  # fmt: skip


class Timeline:
    """(t_s, temp_c, clock_mhz) rows, decimated as they come (see the module docstring)."""

    def __init__(self, points: int = TIMELINE_POINTS):
        self.points, self.stride, self.count = points, 1, 0
        self._kept: list[tuple[float, float, float]] = []
        self._last: tuple[float, float, float] | None = None

    def append(self, row: tuple[float, float, float]) -> None:
        if self.count % self.stride == 0:
            self._kept.append(row)
            if len(self._kept) > 2 * self.points:
                self._kept, self.stride = self._kept[::2], self.stride * 2
        self.count += 1
        self._last = row

    def rows(self) -> list[tuple[float, float, float]]:
        ratio = self.count / self.points
        stride = 1 if ratio <= 1 else 1 << math.ceil(math.log2(ratio))
        picked = self._kept[:: stride // self.stride]
        return picked + ([self._last] if (self.count - 1) % stride else [])

    def __iter__(self) -> Iterator[tuple[float, float, float]]:
        return iter(self.rows())


class StepMetrics:
    """What each step of a run produced, streamed: latency (s), energy (J), FLOPs, the time in
    prefill and decode chunks (s), and how many steps overran the control period."""

    def __init__(self, samples: bool = False):
        self.latency = Series(keep_all=samples)  # --samples keeps every latency
        self.energy, self.flops, self.prefill, self.decode = (Series() for _ in range(4))
        self.misses = 0

    @property
    def steps(self) -> int:
        return self.latency.count

    def add(self, latency, energy, flops, prefill, decode, misses: int = 0) -> None:
        """One block of steps (sequences of equal length)."""
        for series, values in zip(
            (self.latency, self.energy, self.flops, self.prefill, self.decode),
            (latency, energy, flops, prefill, decode),
            strict=True,
        ):
            series.extend(values)
        self.misses += misses
