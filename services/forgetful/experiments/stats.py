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

Where the same comparison was run with several policies of one environment (the same training
command with other seeds), :func:`nested_interval` treats the policy as a random factor: a
two-stage bootstrap that redraws the policies, then the seeds within each drawn policy.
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


def nested_interval(strata, confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                    seed: int = SEED) -> Interval:
    """The mean, over strata, of the mean over each stratum's clusters of the cluster's mean unit
    value, and its two-stage percentile bootstrap interval.

    ``strata``: a sequence of strata (environments: fixed, never resampled), each a sequence of
    clusters (the policies trained for it), each a sequence of unit values (one difference per run
    seed). Each resample draws, in every stratum, as many clusters as it has with replacement, and
    in each drawn cluster as many units as it has with replacement, so the interval covers the
    spread between policies as well as between seeds. With k clusters in a stratum the interval
    spans about the range of their means: a verdict needs every policy to agree. ``n`` of the
    result counts the clusters; non-finite units are dropped, and empty clusters and strata with
    it."""
    groups = []
    for stratum in strata:
        cs = [c[np.isfinite(c)] for c in (np.asarray(c, dtype=np.float64).ravel() for c in stratum)]
        cs = [c for c in cs if c.size]
        if cs:
            groups.append(cs)
    n = sum(len(g) for g in groups)
    if n == 0:
        return Interval(float("nan"), float("nan"), float("nan"), 0)
    m = float(np.mean([np.mean([c.mean() for c in g]) for g in groups]))
    if n < 2:
        return Interval(m, float("nan"), float("nan"), n)
    rng = np.random.default_rng(seed)
    cols = np.arange(resamples)
    total = np.zeros(resamples)
    for g in groups:
        k = len(g)
        picks = rng.integers(0, k, size=(resamples, k))
        acc = np.zeros(resamples)
        for p in range(k):  # the p-th drawn cluster: each cluster's own redrawn units, then the pick
            means = np.stack([c[rng.integers(0, c.size, size=(resamples, c.size))].mean(axis=1) for c in g])
            acc += means[picks[:, p], cols]
        total += acc / k
    total /= len(groups)
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(total, [tail, 100 - tail])
    return Interval(m, float(low), float(high), n)


__all__ = [
    "CONFIDENCE",
    "HELPS",
    "HURTS",
    "NO_DIFF",
    "RESAMPLES",
    "SEED",
    "Interval",
    "nested_interval",
    "paired_interval",
    "verdict",
]
