"""Two policy artifacts of one task, paired context by context on their stored evaluation tables
(docs/policies.md, "Warm starts from the 10M lander").

    .venv/bin/python scripts/paired_policies.py BEFORE AFTER [AFTER ...]

Every artifact of a task scores J* and the default-context return on the same evaluation contexts
with the same initial states (the sets of seeds 100-104, `eval_contexts.json`), so a difference
can be taken per context. For each AFTER against BEFORE it prints, as one JSON line: the mean
difference in J* with its 95% t-interval over the contexts, each artifact's share of contexts where
J* beats its own default-context return, how many contexts only one of the two wins, and the exact
two-sided McNemar p-value of those discordant contexts (a binomial test at one half). Reads only
the stored tables; runs nothing.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats


def tables(folder: Path) -> tuple[np.ndarray, np.ndarray, list]:
    j = json.loads((folder / "j_star.json").read_text())
    sets = json.loads((folder / "eval_contexts.json").read_text())
    return np.ravel(j["j_star"]), np.ravel(j["j_default"]), sets


def paired(before: Path, after: Path) -> dict:
    ja, da, sa = tables(before)
    jb, db, sb = tables(after)
    if sa != sb:
        raise SystemExit(f"{before} and {after} were scored on different evaluation contexts")
    d = jb - ja
    lo, hi = stats.t.interval(0.95, d.size - 1, loc=d.mean(), scale=stats.sem(d))
    wa, wb = ja > da, jb > db
    only_after, only_before = int((wb & ~wa).sum()), int((wa & ~wb).sum())
    p = stats.binomtest(only_after, only_after + only_before).pvalue if only_after + only_before else 1.0
    return {"before": str(before), "after": str(after), "contexts": int(d.size),
            "j_star_difference": round(float(d.mean()), 2), "ci95": [round(float(lo), 2), round(float(hi), 2)],
            "share_before": round(float(wa.mean()), 3), "share_after": round(float(wb.mean()), 3),
            "won_only_after": only_after, "won_only_before": only_before, "mcnemar_p": round(float(p), 4)}


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit("usage: " + next(line.strip() for line in __doc__.splitlines() if "paired_policies.py" in line))
    base = Path(sys.argv[1])
    for arg in sys.argv[2:]:
        print(json.dumps(paired(base, Path(arg))))
