"""The share of contexts where J* beats the default context, remeasured on fresh evaluation sets
(docs/policies.md, "Pendulum (g, l): near ties, and what three seeds showed").

    .venv/bin/python scripts/voi_fresh_sets.py ARTIFACT [--sets N] [--first-seed S] [--episodes E]

An artifact's stored share comes from its own five evaluation sets (seeds 100-104). This script
draws N more sets the same way (``forgetful.envs.sample_eval_sets``, seeds S, S+1, ...; default
5 sets from seed 105, so none is one of the stored ones), plays J* and the default-context
returns on them exactly as ``train-policy`` does (deterministic, E episodes a context, episode
seed 0), and prints one JSON line: the stored share, the fresh share and both pooled, each with
its 95% Wilson interval. Nothing is written.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "services"))


def play(pol, sets, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """J* and the default-context returns of ``pol`` on ``sets``, as ``compute_j_star`` plays them."""
    from forgetful.envs import get_spec
    from forgetful.evaluate.providers import default_context_factory, true_context_factory
    from forgetful.evaluate.returns import evaluate_sets

    spec = get_spec(pol.env)
    return (evaluate_sets(pol, sets, true_context_factory(spec, pol.features), episodes, 0),
            evaluate_sets(pol, sets, default_context_factory(spec, pol.features), episodes, 0))


def fresh_share(folder: Path, n_sets: int, first_seed: int, episodes: int) -> dict:
    from forgetful.envs import sample_eval_sets
    from forgetful.policy import UniversalPolicy
    from forgetful.policy.value import share_interval

    pol = UniversalPolicy.load(folder)
    stored = json.loads((folder / "j_star.json").read_text())
    if first_seed <= max(stored["sets"]):
        raise SystemExit(f"--first-seed {first_seed} overlaps the artifact's evaluation sets {stored['sets']}")
    sets = sample_eval_sets(pol.env, pol.features, n_sets, len(stored["j_star"][0]), first_seed)
    js, jd = play(pol, sets, episodes)

    def share(a, b) -> dict:
        a, b = np.ravel(a), np.ravel(b)
        lo, hi = share_interval(a, b)
        return {"contexts": int(a.size), "share": float(np.mean(a > b)), "ci95": [lo, hi]}

    return {"policy": folder.name, "episodes": episodes, "stored_sets": stored["sets"],
            "fresh_sets": [s.seed for s in sets],
            "stored": share(stored["j_star"], stored["j_default"]), "fresh": share(js, jd),
            "pooled": share(np.concatenate([np.ravel(stored["j_star"]), np.ravel(js)]),
                            np.concatenate([np.ravel(stored["j_default"]), np.ravel(jd)]))}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("artifact", type=Path)
    ap.add_argument("--sets", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=105)
    ap.add_argument("--episodes", type=int, default=10)
    a = ap.parse_args()
    print(json.dumps(fresh_share(a.artifact, a.sets, a.first_seed, a.episodes)))
