"""Paired bootstrap intervals for the report, and the verdict read from an interval.

One job: given paired values (the same unit measured under two conditions: a run seed at
alpha < 1 and the same seed at alpha = 1, or stale and random at one alpha), a 95% interval for
the mean difference, by ``scipy.stats.bootstrap`` with ``paired=True``, and the label that interval
supports. A difference is "b minus a" where lower is better (gaps), so

- the whole interval below 0: ``helps``;
- the whole interval above 0: ``hurts``;
- an interval that contains 0: ``no detectable difference``,

never read from the sign of the mean. The percentile method is used everywhere: BCa is undefined
when every resample ties (two pairs, or equal differences), and one rule for every cell keeps the
tables comparable. The resampling generator is seeded, so a report rebuilt from the same files
prints the same intervals. With n pairs the percentile interval can never be wider than the range
of the n differences: at n = 2 it is essentially [min, max] of the two, so "helps" means only that
both pairs agree in sign; the tables say how many pairs each interval rests on.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

HELPS, HURTS, NO_DIFF = "helps", "hurts", "no detectable difference"
CONFIDENCE = 0.95
RESAMPLES = 9999
SEED = 0


@dataclass(frozen=True)
class Interval:
    """The mean of paired differences (``b - a``) with its bootstrap interval over ``n`` pairs.

    ``low``/``high`` are NaN when ``n < 2`` (no interval can be drawn from one pair)."""

    mean: float
    low: float
    high: float
    n: int

    @property
    def label(self) -> str:
        return verdict(self)

    def text(self, digits: int = 3) -> str:
        """``mean [low, high]``, or the one value with ``n=1``."""
        if self.n == 0:
            return "—"
        if self.n < 2 or not (math.isfinite(self.low) and math.isfinite(self.high)):
            return f"{self.mean:+.{digits}f} (n={self.n})"
        return f"{self.mean:+.{digits}f} [{self.low:+.{digits}f}, {self.high:+.{digits}f}]"


def verdict(iv: Interval) -> str:
    """``helps`` / ``hurts`` / ``no detectable difference`` from the interval alone; ``too few
    pairs (n=k)`` where no interval exists."""
    if iv.n < 2 or not (math.isfinite(iv.low) and math.isfinite(iv.high)):
        return f"too few pairs (n={iv.n})"
    if iv.high < 0:
        return HELPS
    if iv.low > 0:
        return HURTS
    return NO_DIFF


def _mean_diff(a, b, axis=-1):
    return np.mean(np.asarray(b) - np.asarray(a), axis=axis)


def paired_interval(a, b, confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                    seed: int = SEED) -> Interval:
    """The mean of ``b - a`` over pairs and its percentile bootstrap interval (pairs resampled
    together, ``scipy.stats.bootstrap(paired=True)``, generator seeded with ``seed``)."""
    from scipy.stats import bootstrap

    x = np.asarray(a, dtype=np.float64).ravel()
    y = np.asarray(b, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"paired values need equal lengths, got {x.size} and {y.size}")
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    n = int(x.size)
    if n == 0:
        return Interval(float("nan"), float("nan"), float("nan"), 0)
    m = float(np.mean(y - x))
    if n < 2:
        return Interval(m, float("nan"), float("nan"), n)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ties are expected at small n; percentile handles them
        res = bootstrap((x, y), _mean_diff, paired=True, vectorized=True, n_resamples=resamples,
                        confidence_level=confidence, method="percentile", rng=np.random.default_rng(seed))
    ci = res.confidence_interval
    return Interval(m, float(ci.low), float(ci.high), n)


__all__ = ["CONFIDENCE", "HELPS", "HURTS", "Interval", "NO_DIFF", "RESAMPLES", "SEED", "paired_interval", "verdict"]
