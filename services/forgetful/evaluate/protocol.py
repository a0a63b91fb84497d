"""The evaluation protocol over a policy's stored evaluation sets: J_pi against J*, the gaps.

One path for everything that scores an estimator: :func:`evaluate_run` (runs and sweeps, with
J_pi computed wherever the caller says, e.g. shared among rollout actors) and
:func:`evaluate_protocol` (any context provider, in this process) share :func:`score_sets`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import ForgetfulError
from .gaps import mean_gap, normalised_gap, robustness_gap
from .providers import ContextProvider, default_context_factory
from .returns import default_baseline, evaluate_returns, random_returns, true_returns

#: ``j_pi_fn(rows, seed_ids) -> J_pi`` for the rows of all sets at once (``seed_ids``: each row's
#: index within its set, so that it starts from the initial states J* started from).
JPiFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def score_sets(policy, j_pi_fn: JPiFn, episodes: int, seed: int, contexts_per_set: int = 0) -> dict:
    """J_pi on the first ``contexts_per_set`` (0: all) contexts of every evaluation set, the gaps
    against J*, and the default-context baseline.

    J*, J_default and J_random come from the artifact's ``j_star.json`` when it was computed with
    the same ``episodes`` and ``seed`` (the first contexts of a set keep their episode seeds
    whatever the set size, so the artifact's values for them stay valid); else they are evaluated.
    Returns ``robustness_gap``, ``mean_gap``, ``normalised_gap``, ``baseline`` (the same three for
    the default context), ``eval`` (one entry per context) and ``protocol``.
    """
    sets = policy.eval_sets()
    data = policy.j_star_data()
    m = min([len(s) for s in sets] + ([contexts_per_set] if contexts_per_set else []))
    same = int(data["episodes"]) == episodes and int(data["seed"]) == seed
    max_steps = data.get("max_steps")
    all_rows = np.concatenate([s.values[:m] for s in sets])
    all_pi = np.asarray(j_pi_fn(all_rows, np.tile(np.arange(m), len(sets))), dtype=np.float64).reshape(len(sets), m)
    js, jd, jr, ctxs = [], [], [], []
    for si, s in enumerate(sets):
        raw = s.values[:m]
        if same:
            j_star = np.asarray(data["j_star"][si][:m], dtype=np.float64)
            j_def = (np.asarray(data["j_default"][si][:m], dtype=np.float64) if "j_default" in data
                     else default_baseline(policy, raw, episodes, seed, max_steps=max_steps))
            j_rnd = (np.asarray(data["j_random"][si][:m], dtype=np.float64) if "j_random" in data
                     else random_returns(policy.env, policy.features, raw, episodes, seed, max_steps=max_steps))
        else:
            j_star = true_returns(policy, raw, episodes, seed, max_steps=max_steps)
            j_def = default_baseline(policy, raw, episodes, seed, max_steps=max_steps)
            j_rnd = random_returns(policy.env, policy.features, raw, episodes, seed, max_steps=max_steps)
        js.append(j_star), jd.append(j_def), jr.append(j_rnd), ctxs.append(raw)
    JS, JP, JD, JR = np.stack(js), all_pi, np.stack(jd), np.stack(jr)
    feats = tuple(policy.features)
    ev = [{"set": si, "context": dict(zip(feats, map(float, ctxs[si][i]))), "j_star": float(JS[si, i]),
           "j_pi": float(JP[si, i]), "j_default": float(JD[si, i]), "j_random": float(JR[si, i])}
          for si in range(len(sets)) for i in range(m)]
    return {
        "robustness_gap": robustness_gap(JS, JP), "mean_gap": mean_gap(JS, JP),
        "normalised_gap": normalised_gap(JS, JP, JR),
        "baseline": {"robustness_gap": robustness_gap(JS, JD), "mean_gap": mean_gap(JS, JD),
                     "normalised_gap": normalised_gap(JS, JD, JR)},
        "eval": ev,
        "protocol": {"sets": len(sets), "contexts_per_set": m, "episodes": episodes, "seed": seed,
                     "j_star_from_artifact": same, "max_steps": max_steps},
    }


def evaluate_run(policy, model, layout, episodes: int, seed: int, contexts_per_set: int = 0,
                 j_pi_fn: JPiFn | None = None) -> dict:
    """:func:`score_sets` for an estimator ``model`` (history ``layout``) feeding ``policy``.

    ``j_pi_fn`` computes J_pi elsewhere (a run shares the rows among its rollout actors, which
    hold the same weights); by default it is computed here with ``model``.
    """
    from ..estimator.online import EstimatorProvider

    if j_pi_fn is None:
        max_steps = policy.j_star_data().get("max_steps")

        def j_pi_fn(rows, seed_ids):
            return evaluate_returns(policy, rows, lambda c: EstimatorProvider(model, layout, len(c)), episodes, seed,
                                    max_steps=max_steps, seed_ids=seed_ids)
    return score_sets(policy, j_pi_fn, episodes, seed, contexts_per_set)


def evaluate_protocol(policy, provider_factory: Callable[[np.ndarray], ContextProvider], episodes: int = 10,
                      seed: int = 0, batch: int | None = None) -> dict:
    """J_pi on every evaluation set of ``policy`` and the gaps against its stored J*.

    Returns ``{"j_pi": (S, M) list, "j_star": (S, M) list, "contexts": per set (M, F) raw lists,
    "robustness_gap": {...}, "mean_gap": {...}, "episodes", "seed"}``. ``episodes`` and ``seed``
    must be the ones J* was computed with (stored in ``j_star.json``), so that both sides start
    from the same initial states; a mismatch is an error.
    """
    data = policy.j_star_data()
    if int(data["episodes"]) != episodes or int(data["seed"]) != seed:
        raise ForgetfulError(f"J* of {policy.dir} was computed with episodes={data['episodes']}, "
                             f"seed={data['seed']}; evaluate with the same (got episodes={episodes}, seed={seed})")
    sets = policy.eval_sets()
    max_steps = data.get("max_steps")

    def j_pi_fn(rows, seed_ids):
        return evaluate_returns(policy, rows, provider_factory, episodes, seed, batch, max_steps, seed_ids=seed_ids)

    res = score_sets(policy, j_pi_fn, episodes, seed)
    m = res["protocol"]["contexts_per_set"]
    by_set = [[e for e in res["eval"] if e["set"] == si] for si in range(len(sets))]
    return {"j_pi": [[e["j_pi"] for e in rows] for rows in by_set],
            "j_star": [[e["j_star"] for e in rows] for rows in by_set],
            "contexts": [s.values[:m].tolist() for s in sets],
            "robustness_gap": res["robustness_gap"], "mean_gap": res["mean_gap"],
            "normalised_gap": res["normalised_gap"], "episodes": episodes, "seed": seed}


def baseline_protocol(policy, episodes: int = 10, seed: int = 0, batch: int | None = None) -> dict:
    """The protocol for K with the default context (result.json's ``baseline``).

    Uses the stored ``j_default`` of ``j_star.json`` when it was computed with the same episodes and
    seed, else evaluates it.
    """
    data = policy.j_star_data()
    if "j_default" in data and int(data["episodes"]) == episodes and int(data["seed"]) == seed:
        j_star = np.asarray(data["j_star"], dtype=np.float64)
        j_def = np.asarray(data["j_default"], dtype=np.float64)
        return {"j_pi": j_def.tolist(), "robustness_gap": robustness_gap(j_star, j_def),
                "mean_gap": mean_gap(j_star, j_def), "episodes": episodes, "seed": seed}
    from ..envs import get_spec

    return evaluate_protocol(policy, default_context_factory(get_spec(policy.env), policy.features),
                             episodes, seed, batch)
