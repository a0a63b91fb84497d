"""The lean LunarLander against gymnasium's own, step for step, and the shipped lander's J* again."""

from __future__ import annotations


import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.lunar_lander import LunarLander

from forgetful.envs import get_spec, make_vec, set_contexts, steps_one_by_one
from forgetful.envs.lunarlander_lean import LeanLunarLander, make_lean

FEATS = ("GRAVITY_X", "GRAVITY_Y")


def _contexts(rng, n):
    # the evaluation's range and beyond it (the bounds are GRAVITY_X [-20, 20], GRAVITY_Y [-20, 0.01])
    return [{"GRAVITY_X": float(rng.uniform(-8, 8)), "GRAVITY_Y": float(rng.uniform(-18, -2))} for _ in range(n)]


def test_make_vec_gives_lean_copies_and_gymnasium_ones_on_request():
    v = make_vec("lunarlander", [None] * 3)
    assert steps_one_by_one(v) and all(type(e.unwrapped) is LeanLunarLander for e in v.envs)
    g = make_vec("lunarlander", [None] * 3, gymnasium_copies=True)
    assert all(type(e.unwrapped) is LunarLander for e in g.envs)
    assert v.envs[0].spec.max_episode_steps == g.envs[0].spec.max_episode_steps == 1000
    assert v.single_observation_space == g.single_observation_space
    assert v.single_action_space == g.single_action_space


def test_matches_gymnasium_bit_for_bit_across_resets_and_contexts():
    """Random actions held a few steps (crashes, flights off the screen, leg contacts) and
    masked resets with new contexts and seeds: every observation, reward and flag is gymnasium's."""
    rng = np.random.default_rng(5)
    n = 8
    ctxs = _contexts(rng, n)
    ours, ref = make_vec("lunarlander", ctxs), make_vec("lunarlander", ctxs, gymnasium_copies=True)
    seeds = [int(s) for s in rng.integers(0, 2**31, n)]
    assert np.array_equal(ours.reset(seed=seeds)[0], ref.reset(seed=seeds)[0])
    ended = {"terminated": 0, "engines": set()}
    for t in range(1500):
        if t % 4 == 0:
            a = rng.integers(0, 4, n)
        ended["engines"] |= set(a.tolist())
        o1, r1, te1, tr1, _ = ours.step(a)
        o2, r2, te2, tr2, _ = ref.step(a)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2), t
        assert np.array_equal(te1, te2) and np.array_equal(tr1, tr2), t
        done = te1 | tr1
        if done.any():
            ended["terminated"] += int(te1.sum())
            idx = np.flatnonzero(done).tolist()
            new = _contexts(rng, len(idx))
            set_contexts(ours, new, idx)
            set_contexts(ref, new, idx)
            s = [int(x) if d else None for x, d in zip(rng.integers(0, 2**31, n), done)]
            # one options dict each: SyncVectorEnv.reset takes "reset_mask" out of the dict it is given
            o1 = ours.reset(seed=s, options={"reset_mask": done})[0]
            o2 = ref.reset(seed=s, options={"reset_mask": done})[0]
            assert np.array_equal(o1[done], o2[done])
    assert ended["terminated"] >= 20 and ended["engines"] == {0, 1, 2, 3}


def test_one_env_keeps_gymnasium_semantics():
    ours, ref = make_lean(), gym.make("LunarLander-v3")
    for e in (ours, ref):
        e.reset(seed=3)
    # gymnasium's generator is shared by reset and step: after an episode both are in the same state
    for t in range(200):
        a = [0, 2, 2, 1, 3][t % 5]
        x, y = ours.step(a), ref.step(np.int64(a))
        assert np.array_equal(x[0], y[0]) and x[1:4] == y[1:4], t
        if x[2] or x[3]:
            break
    assert np.array_equal(ours.unwrapped.np_random.random(3), ref.unwrapped.np_random.random(3))
    with pytest.raises(ValueError, match=r"integer in \[0, 4\), got 4"):
        ours.step(4)
    with pytest.raises(ValueError, match="got 1.0"):
        ours.step(1.0)
    lean = LeanLunarLander()
    with pytest.raises(RuntimeError, match="before reset"):
        lean.step(0)


def test_rollout_worker_collects_the_same_trajectories_with_the_lean_copies(monkeypatch):
    """The shipped lander (its landings end episodes with the +100 of a body gone to sleep), true
    context in round 1, an estimator in round 2: the same rounds with either kind of copies."""
    from rolloutkit import assert_same_rounds, worker_rounds

    ours, _ = worker_rounds(monkeypatch, "lunarlander", FEATS, False, 6, 2500, "lean-check")
    ref, _ = worker_rounds(monkeypatch, "lunarlander", FEATS, True, 6, 2500, "lean-check")
    assert_same_rounds(ours, ref, 2500)


def test_shipped_j_star_reproduced_by_the_lean_copies():
    """J* stored by training (gymnasium's copies) is what the lean copies measure now, on 10 contexts."""
    from forgetful.evaluate import evaluate_returns, true_context_factory
    from forgetful.policy import UniversalPolicy, shipped_policy_dir

    spec = get_spec("lunarlander")
    pol = UniversalPolicy.load(shipped_policy_dir("lunarlander", FEATS))
    data = pol.j_star_data()
    s = pol.eval_sets()[0]
    rows = np.arange(0, len(s), 10)
    j = evaluate_returns(pol, s.values[rows], true_context_factory(spec, FEATS), episodes=int(data["episodes"]),
                         seed=int(data["seed"]), seed_ids=rows)
    # Discrete actions: the same dynamics give the same returns unless the policy's float32
    # products round differently on another CPU and flip an argmax.
    assert np.allclose(j, pol.j_star()[0][rows], rtol=0, atol=1e-9), (j, pol.j_star()[0][rows])
