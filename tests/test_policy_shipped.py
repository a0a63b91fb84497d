"""Every shipped universal policy loads and, told the true context, beats the default-context baseline
and a random policy on its evaluation sets."""

from __future__ import annotations

import numpy as np
import pytest

from forgetful.evaluate import default_baseline, random_returns, true_returns
from forgetful.policy import SHIPPED, UniversalPolicy, shipped_policy_dir
from forgetful.policy.shipped import shipped_policies

SHIPPED_NOW = shipped_policies()


def test_every_listed_policy_is_shipped():
    for env, feats in SHIPPED:
        d = shipped_policy_dir(env, feats)
        assert (d / "policy.safetensors").stat().st_size < 5_000_000
        assert not any(p.suffix in (".zip", ".pkl", ".pt") for p in d.iterdir())


@pytest.mark.parametrize("env,feats,folder", SHIPPED_NOW, ids=[p.name for _, _, p in SHIPPED_NOW])
def test_shipped_policy_beats_default_context_and_random(env, feats, folder):
    pol = UniversalPolicy.load(folder)
    assert pol.env == env and pol.features == feats
    assert "train-policy" in pol.manifest["command"]
    sets = pol.eval_sets()
    assert len(sets) == 5 and all(len(s) == 100 for s in sets)
    data = pol.j_star_data()
    js = pol.j_star()
    assert js.shape == (5, 100) and data["episodes"] == 10
    # The stored numbers (10 episodes, all 500 contexts).
    assert js.mean() > np.mean(data["j_default"]) and js.mean() > np.mean(data["j_random"])
    # A fresh, smaller check: 10 contexts of every set, 2 episodes, other initial states.
    sub = np.concatenate([s.values[:10] for s in sets])
    true = true_returns(pol, sub, episodes=2, seed=11)
    dflt = default_baseline(pol, sub, episodes=2, seed=11)
    rnd = random_returns(env, feats, sub, episodes=2, seed=11)
    assert true.mean() > dflt.mean(), (true.mean(), dflt.mean())
    assert true.mean() > rnd.mean(), (true.mean(), rnd.mean())
