"""The evaluation protocol: gaps against hand-computed numbers, batched returns, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from forgetful.envs import get_spec, normalise, sample_eval
from forgetful.errors import ForgetfulError
from forgetful.evaluate import (DefaultContext, TrueContext, episode_seed, evaluate_returns, mean_gap,
                                robustness_gap, true_context_factory)
from forgetful.policy import algos
from forgetful.policy.augment import augmented_space
from forgetful.policy.universal import SB3Net, UniversalPolicy

# -- gaps ----------------------------------------------------------------------------------------

J_STAR = np.array([[-100.0, -200.0, 50.0], [-10.0, -20.0, -30.0]])
J_PI = np.array([[-150.0, -260.0, 40.0], [-5.0, -40.0, -30.0]])
# shortfalls (J* - J_pi) / |J*|:  set 0: 0.5, 0.3, 0.2   set 1: -0.5, 1.0, 0.0


def test_robustness_gap_hand_computed_with_negative_j_star():
    g = robustness_gap(J_STAR, J_PI)
    assert g["per_set"] == pytest.approx([0.5, 1.0])
    assert g["mean"] == pytest.approx(0.75)
    assert g["std"] == pytest.approx(0.25)  # population std over the two sets


def test_negative_j_star_uses_magnitude():
    # Dividing by J* itself would flip the sign: doing worse than -10 (here -15) must be a positive gap.
    g = robustness_gap([[-10.0]], [[-15.0]])
    assert g["mean"] == pytest.approx(0.5)
    g = robustness_gap([[-10.0]], [[-5.0]])  # better than the true context: negative
    assert g["mean"] == pytest.approx(-0.5)


def test_mean_gap_hand_computed():
    g = mean_gap(J_STAR, J_PI)
    assert g["per_set"] == pytest.approx([1.0 / 3.0, 1.0 / 6.0])
    assert g["mean"] == pytest.approx(0.25)
    assert g["std"] == pytest.approx(1.0 / 12.0)


def test_gap_errors():
    with pytest.raises(ForgetfulError, match="shape"):
        robustness_gap(J_STAR, J_PI[:, :2])
    with pytest.raises(ForgetfulError, match="J\\*\\(c\\) is 0"):
        robustness_gap([[0.0, -1.0]], [[1.0, -1.0]])


# -- batched returns -----------------------------------------------------------------------------

def _random_weight_policy(env: str, features: tuple[str, ...], algo: str, seed: int = 0) -> UniversalPolicy:
    """A policy with fresh (untrained but fixed) weights: enough to test the evaluator."""
    import torch
    from forgetful.envs import make

    torch.manual_seed(seed)
    e = make(env)
    obs_space = augmented_space(e.observation_space, len(features))
    pk = algos.hyperparameters(env, algo)["policy_kwargs"]
    policy = algos.build_policy(algo, obs_space, e.action_space, pk)
    manifest = {"env": env, "features": list(features), "algorithm": algo, "hyperparameters": {},
                "action_space": algos.space_to_json(e.action_space),
                "observation": {"state_dim": int(np.prod(e.observation_space.shape))}}
    e.close()
    return UniversalPolicy(manifest, SB3Net(algo, policy, manifest))


@pytest.fixture(scope="module")
def pend():
    return _random_weight_policy("pendulum", ("g", "l"), "ddpg")


def test_evaluation_is_deterministic_and_batch_independent(pend):
    ctx = sample_eval("pendulum", ("g", "l"), n=6, seed=100)
    f = true_context_factory(get_spec("pendulum"), ("g", "l"))
    a = evaluate_returns(pend, ctx, f, episodes=3, seed=5)
    b = evaluate_returns(pend, ctx, f, episodes=3, seed=5)
    c = evaluate_returns(pend, ctx, f, episodes=3, seed=5, batch=4)  # other wave layout
    d = evaluate_returns(pend, ctx, f, episodes=3, seed=6)
    assert a.shape == (6,)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a, c, rtol=1e-6)  # same initial states; float32 batching round-off only
    assert not np.allclose(a, d)
    assert np.all(a < 0)  # pendulum rewards are negative


def test_true_and_default_context_agree_at_the_default(pend):
    spec = get_spec("pendulum")
    ctx = np.array([[10.0, 1.0]] * 3)
    true = evaluate_returns(pend, ctx, true_context_factory(spec, ("g", "l")), episodes=2, seed=1)
    dflt = evaluate_returns(pend, ctx, lambda raw: DefaultContext(spec, ("g", "l"), len(raw)), episodes=2, seed=1)
    np.testing.assert_array_equal(true, dflt)


class _Recorder:
    """A provider with per-slot state that must be zeroed at every episode start."""

    def __init__(self, raw, spec):
        self.c = normalise(spec, ("g", "l"), raw)
        self.resets = []
        self.t = np.full(len(raw), -1)
        self.steps_seen = []

    def reset(self, mask, obs):
        self.resets.append(mask.copy())
        self.t[mask] = 0

    def estimate(self, obs, rows=None):
        assert np.all(self.t >= 0), "estimate before reset"
        return self.c if rows is None else self.c[rows]

    def observe(self, actions):
        assert actions.shape == (len(self.c), 1)
        self.t += 1
        self.steps_seen.append(self.t.max())


def test_provider_is_reset_at_every_episode_start(pend):
    spec = get_spec("pendulum")
    made = []

    def factory(raw):
        made.append(_Recorder(raw, spec))
        return made[-1]

    ctx = sample_eval("pendulum", ("g", "l"), n=5, seed=101)
    out = evaluate_returns(pend, ctx, factory, episodes=2, seed=0, batch=4)  # 10 jobs -> waves 4, 4, 2
    assert len(made) == 3
    assert all(len(p.resets) == 1 and p.resets[0].sum() == k for p, k in zip(made, (4, 4, 2)))
    assert all(p.steps_seen[-1] == 200 for p in made)  # pendulum episodes are 200 steps
    ref = evaluate_returns(pend, ctx, true_context_factory(spec, ("g", "l")), episodes=2, seed=0)
    np.testing.assert_allclose(out, ref)


class _RowsSeen:
    """The true context, recording which slots each ``estimate`` call asks for."""

    def __init__(self, raw, spec, features):
        self.c = normalise(spec, features, raw)
        self.asked = []

    def reset(self, mask, obs):
        pass

    def estimate(self, obs, rows=None):
        self.asked.append(None if rows is None else np.array(rows))
        return self.c if rows is None else self.c[rows]

    def observe(self, actions):
        pass


def test_provider_is_asked_for_the_running_episodes_only():
    from forgetful.policy.shipped import shipped_policies

    feats = ("LINK_MASS_1", "LINK_LENGTH_1")
    (folder,) = [d for e, _, d in shipped_policies() if e == "acrobot"]
    pol = UniversalPolicy.load(folder)  # a trained swing-up: its episodes end at different steps
    spec = get_spec("acrobot")
    made = []

    def factory(raw):
        made.append(_RowsSeen(raw, spec, feats))
        return made[-1]

    ctx = sample_eval("acrobot", feats, n=6, seed=100)
    out = evaluate_returns(pol, ctx, factory, episodes=2, seed=0)
    (p,) = made
    assert np.array_equal(p.asked[0], np.arange(12))
    assert all(np.all(np.isin(b, a)) for a, b in zip(p.asked, p.asked[1:]))  # ended slots never come back
    sizes = [len(r) for r in p.asked]
    assert sizes[-1] < 12 and len(sizes) < 500, sizes  # some episodes ended before others, all before the limit
    ref = evaluate_returns(pol, ctx, true_context_factory(spec, feats), episodes=2, seed=0)
    np.testing.assert_array_equal(out, ref)


def test_discrete_episodes_of_different_lengths():
    pol = _random_weight_policy("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"), "ppo")
    ctx = sample_eval("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"), n=3, seed=100)
    f = true_context_factory(get_spec("acrobot"), pol.features)
    r = evaluate_returns(pol, ctx, f, episodes=2, seed=0, max_steps=30)
    assert r.shape == (3,) and np.all(r >= -30) and np.all(r <= 0)


def test_episode_seed_is_layout_free():
    assert episode_seed(0, 3, 1) == episode_seed(0, 3, 1)
    assert len({episode_seed(0, m, e) for m in range(20) for e in range(5)}) == 100


def test_bad_inputs(pend):
    f = true_context_factory(get_spec("pendulum"), ("g", "l"))
    with pytest.raises(ForgetfulError, match="episodes"):
        evaluate_returns(pend, np.ones((2, 2)) * [10, 1], f, episodes=0)
    with pytest.raises(ForgetfulError, match="\\(M, 2\\)"):
        evaluate_returns(pend, np.ones((2, 3)), f)
    with pytest.raises(ForgetfulError, match="vary"):
        evaluate_returns(pend, sample_eval("pendulum", ("g",), n=2), f)
    assert isinstance(TrueContext(np.ones((2, 2))).estimate(None), np.ndarray)


def test_evaluate_sets_matches_per_set_evaluation(pend):
    from forgetful.evaluate import evaluate_sets

    sets = [sample_eval("pendulum", ("g", "l"), n=3, seed=s) for s in (100, 101)]
    f = true_context_factory(get_spec("pendulum"), ("g", "l"))
    both = evaluate_sets(pend, sets, f, episodes=2, seed=4)
    each = np.stack([evaluate_returns(pend, s, f, episodes=2, seed=4) for s in sets])
    assert both.shape == (2, 3)
    np.testing.assert_allclose(both, each, rtol=1e-6)
    with pytest.raises(ForgetfulError, match="cannot evaluate"):
        evaluate_sets(pend, [sample_eval("pendulum", ("g",), n=3)], f)


def test_normalised_gap_divides_by_the_gain_over_random_and_leaves_out_contexts_without_one() -> None:
    from forgetful.evaluate import normalised_gap

    js = [[-100.0, -200.0, -10.0], [-50.0, -60.0, -70.0]]
    jp = [[-120.0, -200.0, -12.0], [-55.0, -70.0, -90.0]]
    jr = [[-200.0, -200.0, -210.0], [-150.0, -160.0, -170.0]]
    g = normalised_gap(js, jp, jr)
    # set 0: context 1 gains nothing over random (left out); max(20/100, 2/200) = 0.2
    # set 1: max(5/100, 10/100, 20/100) = 0.2
    assert g["per_set"] == pytest.approx([0.2, 0.2]) and g["excluded_contexts"] == [1, 0]
    assert g["mean"] == pytest.approx(0.2) and g["std"] == pytest.approx(0.0)
    # near J* = 0 the paper's gap explodes, this one does not
    from forgetful.evaluate import robustness_gap

    assert robustness_gap([[0.2]], [[-30.0]])["mean"] > 100
    assert normalised_gap([[0.2]], [[-30.0]], [[-300.0]])["mean"] == pytest.approx(30.2 / 300.2)
    none = normalised_gap([[-200.0]], [[-200.0]], [[-200.0]])
    assert none["per_set"] == [None] and none["mean"] is None
