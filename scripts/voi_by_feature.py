"""Where a policy does well, and where its J* beats the default-context return, by the value of
one context feature (docs/policies.md, "LunarLander: where the landers fail").

    .venv/bin/python scripts/voi_by_feature.py FEATURE EDGES ARTIFACT [ARTIFACT ...]
    .venv/bin/python scripts/voi_by_feature.py GRAVITY_X=-5,-3,-1,1,3,5 services/forgetful/policies/lunarlander-GRAVITY_X+GRAVITY_Y

Reads only the artifact's stored tables (``j_star.json``, ``eval_contexts.json``, the manifest's
feature list). For each bin ``[lo, hi)`` of the feature's raw value (the last bin includes ``hi``):
the number of evaluation contexts, the mean and 10th percentile of J*, the mean default-context
return, the share of contexts where J* beats it, and how many have ``|J*| < 10`` (the floor of
issue 15's ``min_abs_j_star``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def breakdown(folder: Path, feature: str, edges: list[float]) -> dict:
    man = json.loads((folder / "manifest.json").read_text())
    data = json.loads((folder / "j_star.json").read_text())
    sets = json.loads((folder / "eval_contexts.json").read_text())
    if feature not in man["features"]:
        raise SystemExit(f"{folder}: no feature {feature!r} (features: {', '.join(man['features'])})")
    col = man["features"].index(feature)
    x = np.concatenate([np.asarray(s["values"], dtype=np.float64)[:, col] for s in sets])
    js = np.concatenate([np.asarray(r, dtype=np.float64) for r in data["j_star"]])
    jd = np.concatenate([np.asarray(r, dtype=np.float64) for r in data["j_default"]])
    bins = []
    for i, (lo, hi) in enumerate(zip(edges, edges[1:])):
        m = (x >= lo) & ((x <= hi) if i == len(edges) - 2 else (x < hi))
        if m.any():
            bins.append({"range": [lo, hi], "contexts": int(m.sum()), "j_star_mean": float(js[m].mean()),
                         "j_star_p10": float(np.percentile(js[m], 10)), "j_default_mean": float(jd[m].mean()),
                         "beats": float((js[m] > jd[m]).mean()), "abs_j_star_below_10": int((np.abs(js[m]) < 10).sum())})
    return {"policy": folder.name, "feature": feature, "contexts": int(len(js)), "bins": bins}


if __name__ == "__main__":
    if len(sys.argv) < 3 or "=" not in sys.argv[1]:
        raise SystemExit(__doc__.split("\n\n")[1])
    name, _, spec = sys.argv[1].partition("=")
    try:
        cuts = sorted(float(v) for v in spec.split(","))
    except ValueError:
        raise SystemExit(f"bin edges {spec!r} are not comma-separated numbers") from None
    if len(cuts) < 2:
        raise SystemExit(f"bin edges {spec!r}: give at least two")
    for arg in sys.argv[2:]:
        print(json.dumps(breakdown(Path(arg), name, cuts)))
