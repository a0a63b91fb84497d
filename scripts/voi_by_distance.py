"""Where a policy's J* beats its default-context return, by how far each evaluation context lies
from the default one (docs/policies.md, "Pendulum (g, l): near ties, and what three seeds showed").

    .venv/bin/python scripts/voi_by_distance.py ARTIFACT [ARTIFACT ...]

Reads only the artifact's stored tables (``j_star.json``, ``eval_contexts.json``, the manifest's
context norms and defaults): the distance of a context is the Euclidean norm of
``(value - default) / norm`` over its features, and a context is a near tie where
``|J* - J_default| < 2% of |J*|``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

BANDS = ((0.0, 0.1), (0.1, 0.2), (0.2, 0.3), (0.3, 0.5), (0.5, np.inf))


def breakdown(folder: Path) -> dict:
    man = json.loads((folder / "manifest.json").read_text())
    data = json.loads((folder / "j_star.json").read_text())
    sets = json.loads((folder / "eval_contexts.json").read_text())
    feats = man["features"]
    norms = np.array([man["context"]["norms"][f] for f in feats], dtype=np.float64)
    default = np.array([man["context"]["defaults"][f] for f in feats], dtype=np.float64)
    ctx = np.concatenate([np.asarray(s["values"], dtype=np.float64) for s in sets])
    js = np.concatenate([np.asarray(r, dtype=np.float64) for r in data["j_star"]])
    jd = np.concatenate([np.asarray(r, dtype=np.float64) for r in data["j_default"]])
    dist = np.linalg.norm((ctx - default) / norms, axis=1)
    beats = js > jd
    tie = np.abs(js - jd) < 0.02 * np.abs(js)
    return {"policy": folder.name, "contexts": int(len(js)), "beats": float(beats.mean()),
            "near_ties": float(tie.mean()), "beats_outside_near_ties": float(beats[~tie].mean()),
            "bands": [{"distance": f"{lo}-{hi}", "contexts": int(m.sum()), "beats": float(beats[m].mean())}
                      for lo, hi in BANDS for m in [(dist >= lo) & (dist < hi)] if m.any()]}


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(json.dumps(breakdown(Path(arg))))
