"""The robustness gap and the mean gap between J* (UP-true) and J_pi (UP fed by an estimator).

Per evaluation set s and context c the relative shortfall is ``(J*(c) - J_pi(c)) / |J*(c)|``: the
denominator is the *magnitude* of J*, so the sign of the shortfall says whether the estimator did
worse (positive) or better (negative) than the true context, even where every return is negative
(Pendulum, MountainCar, Acrobot). The robustness gap of a set is the maximum over its contexts;
the mean gap is the mean. Over sets we report the mean and the *population* standard deviation
(``ddof = 0``: the sets are the whole population measured, not a sample of a larger one).
A J* of exactly 0 makes the shortfall undefined: it is an error, never silently skipped.

Where J* comes near 0 that relative shortfall measures the denominator rather than the estimator,
so beside it :func:`normalised_gap` divides by what the true context gains over random actions,
``J*(c) - J_random(c)``: the share of that gain which the estimator loses (0 as good as the true
context, 1 no better than random actions). A context where J* does not beat random actions (the
policy fails there even with the true context, e.g. MountainCar episodes that never reach the
goal: -200 either way) has no gain to lose: it is left out of that set's maximum and counted in
``excluded_contexts``; a set with no context left has no value (None).
"""

from __future__ import annotations

import numpy as np

from ..errors import ForgetfulError


def _shortfall(j_star, j_pi) -> np.ndarray:
    js = np.atleast_2d(np.asarray(j_star, dtype=np.float64))
    jp = np.atleast_2d(np.asarray(j_pi, dtype=np.float64))
    if js.shape != jp.shape:
        raise ForgetfulError(f"J* has shape {js.shape} but J_pi {jp.shape}; they must match (sets, contexts)")
    if js.size == 0:
        raise ForgetfulError("empty J* / J_pi")
    if np.any(js == 0):
        s, c = np.argwhere(js == 0)[0]
        raise ForgetfulError(f"J*(c) is 0 for set {s}, context {c}: the relative gap is undefined there")
    return (js - jp) / np.abs(js)


def robustness_gap(j_star, j_pi) -> dict:
    """``{"mean", "std", "per_set"}``: per set max_c (J* - J_pi) / |J*|; mean and population std over sets."""
    per = _shortfall(j_star, j_pi).max(axis=1)
    return {"mean": float(per.mean()), "std": float(per.std(ddof=0)), "per_set": [float(x) for x in per]}


def mean_gap(j_star, j_pi) -> dict:
    """``{"mean", "std", "per_set"}``: per set the mean shortfall over contexts; mean and population std over sets."""
    per = _shortfall(j_star, j_pi).mean(axis=1)
    return {"mean": float(per.mean()), "std": float(per.std(ddof=0)), "per_set": [float(x) for x in per]}


def normalised_gap(j_star, j_pi, j_random) -> dict:
    """``{"mean", "std", "per_set", "excluded_contexts"}``: per set max_c (J* - J_pi) / (J* - J_random)
    over the contexts where J* beats random actions; mean and population std over the sets that
    have such contexts (None when none has)."""
    js, jp, jr = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (j_star, j_pi, j_random))
    if not js.shape == jp.shape == jr.shape or js.size == 0:
        raise ForgetfulError(f"J* {js.shape}, J_pi {jp.shape} and J_random {jr.shape} must have one non-empty "
                             f"(sets, contexts) shape")
    gain = js - jr
    ok = gain > 0
    ratio = np.where(ok, (js - jp) / np.where(ok, gain, 1.0), -np.inf)
    per = [float(r.max()) if o.any() else None for r, o in zip(ratio, ok)]
    vals = np.array([v for v in per if v is not None])
    return {"mean": float(vals.mean()) if vals.size else None, "std": float(vals.std(ddof=0)) if vals.size else None,
            "per_set": per, "excluded_contexts": [int((~o).sum()) for o in ok]}
