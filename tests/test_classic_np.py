"""The NumPy Acrobot and MountainCar batches against gymnasium's own environments, copy by copy."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from forgetful.envs import ContextError, get_spec, make_vec, seeds_per_copy, set_contexts, steps_one_by_one
from forgetful.envs.acrobot_np import AcrobotVectorEnv
from forgetful.envs.mountaincar_np import MountainCarVectorEnv
from forgetful.envs.numpy_batch import scalar_square

# context ranges wider than the evaluation's (x0.1 to x10 of the defaults are the bounds)
_DRAW = {
    "acrobot": lambda rng: {"LINK_MASS_1": float(rng.uniform(0.2, 5.0)), "LINK_LENGTH_1": float(rng.uniform(0.2, 5.0))},
    "mountaincar": lambda rng: {"gravity": float(rng.uniform(0.0005, 0.006)), "force": float(rng.uniform(0.0003, 0.003))},
}
_CLASS = {"acrobot": AcrobotVectorEnv, "mountaincar": MountainCarVectorEnv}


def _state(name: str, env) -> np.ndarray:
    """A gymnasium copy's state as the batch holds it (float64)."""
    return np.asarray(env.unwrapped.state, dtype=np.float64)


def _batch_state(name: str, v) -> np.ndarray:
    return v._s.T if name == "acrobot" else np.column_stack([v._pos, v._vel])


@pytest.mark.parametrize("name", ["acrobot", "mountaincar"])
def test_make_vec_gives_the_numpy_batch(name):
    v = make_vec(name, [None] * 3)
    assert isinstance(v, _CLASS[name])
    assert not steps_one_by_one(v) and seeds_per_copy(v)
    assert v.max_episode_steps == gym.spec(get_spec(name).env_id).max_episode_steps
    g = make_vec(name, [None] * 3, gymnasium_copies=True)
    assert isinstance(g, gym.vector.SyncVectorEnv) and steps_one_by_one(g)
    assert v.single_observation_space == g.single_observation_space
    assert v.single_action_space == g.single_action_space


@pytest.mark.parametrize("name", ["acrobot", "mountaincar"])
def test_matches_gymnasium_bit_for_bit_across_resets_and_contexts(name):
    rng = np.random.default_rng(11)
    n = 32
    ctxs = [_DRAW[name](rng) for _ in range(n)]
    ours, ref = make_vec(name, ctxs), make_vec(name, ctxs, gymnasium_copies=True)
    seeds = [int(s) for s in rng.integers(0, 2**31, n)]
    o1, _ = ours.reset(seed=seeds)
    o2, _ = ref.reset(seed=seeds)
    assert np.array_equal(o1, o2)
    ended = 0
    terminated_seen = 0
    steps = 1500 if name == "acrobot" else 800  # several episodes per copy
    for t in range(steps):
        # actions that hold for a while, so that the acrobot swings up and the car climbs
        if t % 7 == 0:
            a = rng.integers(0, 3, n)
        r1, r2 = ours.step(a), ref.step(a)
        assert np.array_equal(r1[0], r2[0]), t  # observations
        assert np.array_equal(_batch_state(name, ours), np.array([_state(name, e) for e in ref.envs])), t
        assert np.array_equal(r1[1], r2[1]), t  # rewards
        assert np.array_equal(r1[2], r2[2]) and np.array_equal(r1[3], r2[3]), t  # terminated, truncated
        done = np.asarray(r1[2]) | np.asarray(r1[3])
        terminated_seen += int(np.asarray(r1[2]).sum())
        if done.any():  # new contexts and seeds (some None: the copy's generator goes on) for those
            idx = list(np.flatnonzero(done))
            new = [_DRAW[name](rng) for _ in idx]
            set_contexts(ours, new, idx)
            set_contexts(ref, new, idx)
            s2 = [(int(x) if x % 3 else None) if d else None for x, d in zip(rng.integers(0, 2**31, n), done)]
            o1, _ = ours.reset(seed=s2, options={"reset_mask": done})
            o2, _ = ref.reset(seed=s2, options={"reset_mask": done})
            assert np.array_equal(o1, o2)
            ended += len(idx)
    assert ended >= n and terminated_seen > 0  # episodes ended both ways, and copies were reset


def test_acrobot_squares_as_gymnasiums_numpy_scalars():
    x = np.random.default_rng(3).standard_normal(20_000) * 30
    assert np.array_equal(scalar_square(x), [np.float64(v) ** 2 for v in x])
    assert scalar_square(x).shape == x.shape


@pytest.mark.parametrize("name", ["acrobot", "mountaincar"])
def test_context_takes_effect_at_reset_and_bad_input_is_refused(name):
    spec = get_spec(name)
    f0 = spec.features[0]
    v = make_vec(name, [None] * 2)
    v.reset(seed=[1, 2])
    v.set_contexts([{f0.name: f0.default * 2}], [1])
    assert v._ctx[:, 0].tolist() == [f0.default, f0.default]  # pending until the copy's reset
    assert v.contexts[1][f0.name] == f0.default * 2
    v.reset(seed=[None, 3], options={"reset_mask": np.array([False, True])})
    assert v._ctx[:, 0].tolist() == [f0.default, f0.default * 2]
    with pytest.raises(ContextError, match=f"{f0.name}=-1"):
        v.set_contexts([{f0.name: -1.0}], [0])
    v.step(np.array([0, 1]))
    before = _batch_state(name, v).copy()
    with pytest.raises(ValueError, match="action 3 is not one of 0..2"):
        v.step(np.array([0, 3]))
    with pytest.raises(ValueError, match="action 1.5 is not one of 0..2"):
        v.step(np.array([1.5, 0.0]))
    assert v._t.tolist() == [1, 1] and np.array_equal(_batch_state(name, v), before)  # refused: no change
    with pytest.raises(ValueError, match="2 seeds for 3 copies"):
        make_vec(name, [None] * 3).reset(seed=[1, 2])
    with pytest.raises(gym.error.ResetNeeded):
        make_vec(name, [None] * 2).step(np.zeros(2, np.int64))


@pytest.mark.parametrize("name", ["acrobot", "mountaincar"])
def test_shipped_j_star_reproduced_by_the_batch(name):
    """J* stored by training (gymnasium's copies) is what the NumPy batch measures now, on one set."""
    from forgetful.evaluate import evaluate_returns, true_context_factory
    from forgetful.policy import UniversalPolicy, shipped_policy_dir

    spec = get_spec(name)
    feats = tuple(spec.feature_names)
    pol = UniversalPolicy.load(shipped_policy_dir(name, feats))
    data = pol.j_star_data()
    s = pol.eval_sets()[0]
    rows = np.arange(0, len(s), 10)  # 10 of the set's contexts keep the test short
    j = evaluate_returns(pol, s.values[rows], true_context_factory(spec, feats), episodes=int(data["episodes"]),
                         seed=int(data["seed"]), seed_ids=rows)
    # Discrete actions: the same dynamics give the same returns unless the policy's float32
    # products round differently on another CPU and flip an argmax (not seen on the CPUs used).
    assert np.allclose(j, pol.j_star()[0][rows], rtol=0, atol=1e-9), (j, pol.j_star()[0][rows])


@pytest.mark.parametrize("name", ["acrobot", "mountaincar"])
def test_rollout_worker_collects_the_same_trajectories_with_the_batch(name, monkeypatch):
    """A rollout worker steps a NumPy batch whole (idle copies too, their results ignored) and
    gymnasium's copies one by one: the rounds it collects are the same, step for step."""
    from rolloutkit import assert_same_rounds, worker_rounds

    feats = tuple(get_spec(name).feature_names)
    ours, stepwise = worker_rounds(monkeypatch, name, feats, False, 8, 1200, "np-check")
    ref, ref_stepwise = worker_rounds(monkeypatch, name, feats, True, 8, 1200, "np-check")
    assert not stepwise and ref_stepwise
    assert_same_rounds(ours, ref, 1200)
