"""The value of information of a universal policy: how much knowing the true context is worth.

Computed from an artifact's stored ``j_star.json`` tables (J*, the default-context returns and the
random-policy returns, one number per evaluation set and context), never by new episodes:

- ``share_j_star_beats_default``: the share of contexts where J*(c) > J_default(c) (strictly);
- ``mean_gain_over_default``: the mean over contexts of (J* - J_default) / (J* - J_random), the part
  of what the true context gains over random actions that the default context gives away; contexts
  where J* equals J_random (0 / 0: the policy does no better than random there) are left out and
  counted in ``n_gain_undefined``; where J* is barely above J_random (MountainCar's -200 floor) the
  ratio explodes, so ``median_gain_over_default`` is given beside it;
- ``min_abs_j_star``: min |J*(c)| (a robustness gap divides by |J*|; near 0 it explodes).

Beside the summary, :func:`share_interval` gives the share's 95% Wilson interval: the evaluation
contexts are independent draws, each a win for J* or not, so the share is a binomial proportion
(500 contexts: about +-3.5 points), and an acceptance threshold inside the interval is neither met
nor missed beyond the sampling of contexts.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ForgetfulError

KEYS = ("share_j_star_beats_default", "mean_gain_over_default", "min_abs_j_star")


def value_of_information(j_star: Any, j_default: Any, j_random: Any) -> dict[str, Any]:
    """The summary above from three equally shaped tables (any shape; every entry is one context)."""
    js = np.asarray(j_star, dtype=np.float64).ravel()
    jd = np.asarray(j_default, dtype=np.float64).ravel()
    jr = np.asarray(j_random, dtype=np.float64).ravel()
    if not (js.shape == jd.shape == jr.shape) or js.size == 0:
        raise ForgetfulError(f"J*, default and random tables must be equal and non-empty; got {js.size}, "
                             f"{jd.size}, {jr.size} contexts")
    den = js - jr
    ok = den != 0
    ratio = (js[ok] - jd[ok]) / den[ok]
    gain = float(np.mean(ratio)) if ok.any() else float("nan")
    median = float(np.median(ratio)) if ok.any() else float("nan")
    return {"share_j_star_beats_default": float(np.mean(js > jd)), "mean_gain_over_default": gain,
            "median_gain_over_default": median,
            "min_abs_j_star": float(np.min(np.abs(js))), "j_star_mean": float(np.mean(js)),
            "n_contexts": int(js.size), "n_gain_undefined": int((~ok).sum())}


def share_interval(j_star: Any, j_default: Any, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson interval (``scipy.stats.binomtest``) of ``share_j_star_beats_default``."""
    from scipy.stats import binomtest

    js = np.asarray(j_star, dtype=np.float64).ravel()
    jd = np.asarray(j_default, dtype=np.float64).ravel()
    if js.shape != jd.shape or js.size == 0:
        raise ForgetfulError(f"J* and default tables must be equal and non-empty; got {js.size}, {jd.size} contexts")
    ci = binomtest(int((js > jd).sum()), int(js.size)).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _tables(data: dict[str, Any], where: str, keys: tuple[str, ...]) -> list:
    missing = [k for k in keys if k not in data]
    if missing:
        raise ForgetfulError(f"{where} lacks {', '.join(missing)} (train-policy writes them unless "
                             f"--no-baselines)")
    return [data[k] for k in keys]


def from_j_star_data(data: dict[str, Any], where: str = "j_star.json") -> dict[str, Any]:
    return value_of_information(*_tables(data, where, ("j_star", "j_default", "j_random")))


def _read_j_star(folder: str | Path) -> tuple[Path, dict[str, Any]]:
    f = Path(folder) / "j_star.json"
    if not f.is_file():
        raise ForgetfulError(f"{folder} has no j_star.json (not a policy folder, or J* was never computed)")
    try:
        return f, json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise ForgetfulError(f"{f} is not valid JSON: {e}") from None


def artifact_share_interval(folder: str | Path, confidence: float = 0.95) -> tuple[float, float]:
    """:func:`share_interval` of a policy folder, from its stored tables (never stored itself)."""
    f, data = _read_j_star(folder)
    return share_interval(*_tables(data, str(f), ("j_star", "j_default")), confidence)


def artifact_value(folder: str | Path, write: bool = False) -> tuple[dict[str, Any], bool]:
    """``(value_of_information, recomputed)`` of a policy folder: the stored summary when present,
    else recomputed from its tables (and written into ``j_star.json`` when ``write``)."""
    f, data = _read_j_star(folder)
    stored = data.get("summary", {}).get("value_of_information")
    if stored is not None:
        return stored, False
    voi = from_j_star_data(data, str(f))
    if write:
        data.setdefault("summary", {})["value_of_information"] = voi
        f.write_text(json.dumps(data))
    return voi, True


def failures(voi: dict[str, Any], min_share_beats_default: float | None = None,
             min_j_star_mean: float | None = None, min_abs_j_star: float | None = None,
             min_gain: float | None = None) -> list[str]:
    """The acceptance thresholds ``voi`` misses, one phrase each (empty: it passes)."""
    out = []
    for key, limit, flag in (("share_j_star_beats_default", min_share_beats_default, "--min-share-beats-default"),
                             ("j_star_mean", min_j_star_mean, "--min-j-star-mean"),
                             ("min_abs_j_star", min_abs_j_star, "--min-abs-j-star"),
                             ("mean_gain_over_default", min_gain, "--min-gain")):
        if limit is not None and not (voi[key] >= limit):
            out.append(f"{key} {voi[key]:.4g} < {flag} {limit:g}")
    return out
