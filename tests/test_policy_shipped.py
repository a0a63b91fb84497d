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


# Policies known to gain nothing from the true context get a strict expected failure here, so the
# failure stays visible and a retrained policy that does gain turns it into a pass. None now: the
# retrained Acrobot (1M PPO steps) and MountainCar (300k DQN steps) policies beat their baselines,
# Acrobot narrowly (docs/policies.md).
NO_CONTEXT_GAIN: set[str] = set()


def _params(check_default: bool):
    out = []
    for env, feats, folder in SHIPPED_NOW:
        marks = ()
        if check_default and folder.name in NO_CONTEXT_GAIN:
            marks = (pytest.mark.xfail(strict=True, reason="policy gains nothing from the true context (see docs/policies.md)"),)
        out.append(pytest.param(env, feats, folder, id=folder.name, marks=marks))
    return out


def _load_checked(env, feats, folder):
    pol = UniversalPolicy.load(folder)
    assert pol.env == env and pol.features == feats
    assert "train-policy" in pol.manifest["command"]
    sets = pol.eval_sets()
    assert len(sets) == 5 and all(len(s) == 100 for s in sets)
    data = pol.j_star_data()
    assert pol.j_star().shape == (5, 100) and data["episodes"] == 10
    # a smaller fresh check: 10 contexts of every set, 2 episodes, other initial states than J*
    sub = np.concatenate([s.values[:10] for s in sets])
    return pol, data, sub


@pytest.mark.parametrize("env,feats,folder", _params(False))
def test_shipped_policy_beats_random(env, feats, folder):
    pol, data, sub = _load_checked(env, feats, folder)
    assert pol.j_star().mean() > np.mean(data["j_random"])
    true = true_returns(pol, sub, episodes=2, seed=11)
    rnd = random_returns(env, feats, sub, episodes=2, seed=11)
    assert true.mean() > rnd.mean(), (true.mean(), rnd.mean())


@pytest.mark.parametrize("env,feats,folder", _params(True))
def test_shipped_policy_beats_default_context(env, feats, folder):
    pol, data, sub = _load_checked(env, feats, folder)
    assert pol.j_star().mean() > np.mean(data["j_default"]), (pol.j_star().mean(), np.mean(data["j_default"]))
    true = true_returns(pol, sub, episodes=2, seed=11)
    dflt = default_baseline(pol, sub, episodes=2, seed=11)
    assert true.mean() > dflt.mean(), (true.mean(), dflt.mean())
