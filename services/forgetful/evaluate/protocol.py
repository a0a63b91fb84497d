"""The full protocol over a policy's stored evaluation sets, against its stored J*."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import ForgetfulError
from .gaps import mean_gap, robustness_gap
from .providers import ContextProvider, default_context_factory
from .returns import evaluate_sets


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
    j_star = np.asarray(data["j_star"], dtype=np.float64)
    max_steps = data.get("max_steps")
    j_pi = evaluate_sets(policy, sets, provider_factory, episodes, seed, batch, max_steps)
    return {"j_pi": j_pi.tolist(), "j_star": j_star.tolist(), "contexts": [s.values.tolist() for s in sets],
            "robustness_gap": robustness_gap(j_star, j_pi), "mean_gap": mean_gap(j_star, j_pi),
            "episodes": episodes, "seed": seed}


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
