"""The control loop's own figures: periods, missed deadlines, and the recent compute times
and neighbour data ages whose quantiles an agent's status reports."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np


class Recent:
    """The last `size` samples of a figure, in a ring (no growing list, no copy to read)."""

    def __init__(self, size: int = 2_000, every_s: float = 2.0):
        self.values = np.zeros(size)
        self.n = 0
        self.every_s = every_s  # the quantiles of 2,000 samples move slowly: cached this long
        self._cached: tuple[float, dict[str, float] | None] = (-math.inf, None)

    def append(self, x: float) -> None:
        self.values[self.n % self.values.size] = x
        self.n += 1

    def __len__(self) -> int:
        return min(self.n, self.values.size)

    def quantiles_ms(self) -> dict[str, float] | None:
        if not self.n:
            return None
        now = time.monotonic()
        if now - self._cached[0] >= self.every_s:
            v = np.sort(self.values[:len(self)])
            p50, p99 = (_linear(v, q) * 1e3 for q in (0.50, 0.99))
            self._cached = (now, {"p50": round(p50, 3), "p99": round(p99, 3)})
        return self._cached[1]


def _linear(ordered: np.ndarray, q: float) -> float:
    """`numpy.percentile`'s default (linear) quantile of sorted values, without its overhead
    (a 100-agent host asks for 200 of them every two seconds)."""
    pos = q * (ordered.size - 1)
    lo = int(pos)
    hi = min(lo + 1, ordered.size - 1)
    return float(ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo))


@dataclass
class LoopStats:
    periods: int = 0
    missed_deadlines: int = 0
    compute_s: Recent = field(default_factory=Recent)  # the last 2,000 periods
    neighbour_age_s: Recent = field(default_factory=Recent)  # the last 2,000 data used
