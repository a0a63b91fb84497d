"""Which evaluation contexts hold J* near zero, across several artifacts of one task
(docs/policies.md, "LunarLander: where the landers fail"; issue 15's min |J*| >= 10).

    .venv/bin/python scripts/near_zero_contexts.py [--threshold 10] ARTIFACT [ARTIFACT ...]

The artifacts of a task score J* on the same evaluation contexts (the sets of seeds 100-104,
`eval_contexts.json`), so a context can be followed from one artifact to the next. Prints one JSON
object: for each artifact the number of contexts with |J*| < threshold; how many distinct contexts
are below it for at least one artifact, and for how many artifacts each of those is; and the
contexts where every artifact's J* is below the threshold (J* < threshold, so crashes count too),
with the range of their features and of their magnitudes, and the best J* any artifact reached
there. A set of contexts that no artifact lands tells of a task too hard there; contexts that
change from artifact to artifact tell of J* crossing zero. Reads only the stored tables; runs
nothing.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from paired_policies import tables  # this folder's script: an artifact's stored J* and contexts


def near_zero(folders: list[Path], threshold: float = 10.0) -> dict:
    stored = [tables(f) for f in folders]
    sets = stored[0][2]
    for f, (_, _, other) in zip(folders[1:], stored[1:]):
        if other != sets:
            raise SystemExit(f"{folders[0]} and {f} were scored on different evaluation contexts")
    features = sets[0]["features"]
    x = np.concatenate([np.asarray(s["values"], dtype=float) for s in sets])
    j = np.stack([js for js, _, _ in stored])
    low = np.abs(j) < threshold
    times = low.sum(axis=0)
    every = np.all(j < threshold, axis=0)
    out = {"threshold": threshold, "contexts": int(j.shape[1]),
           "below": {str(f): int(n) for f, n in zip(folders, low.sum(axis=1))},
           "below_for_any": int((times > 0).sum()),
           "below_for_how_many": {str(k): int((times == k).sum()) for k in range(1, len(folders) + 1)},
           "under_threshold_for_every": int(every.sum())}
    if every.any():
        out["those_contexts"] = {
            "feature_ranges": {f: [round(float(x[every, i].min()), 2), round(float(x[every, i].max()), 2)]
                               for i, f in enumerate(features)},
            "abs_feature_ranges": {f: [round(float(np.abs(x[every, i]).min()), 2),
                                       round(float(np.abs(x[every, i]).max()), 2)] for i, f in enumerate(features)},
            "best_j_star": [round(float(v), 1) for v in j[:, every].max(axis=0)]}
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threshold", type=float, default=10.0)
    ap.add_argument("artifacts", nargs="+", type=Path)
    a = ap.parse_args()
    print(json.dumps(near_zero(a.artifacts, a.threshold)))
