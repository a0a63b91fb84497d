"""The NumPy Pendulum batch against gymnasium's Pendulum-v1, copy by copy."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from forgetful.envs import ContextError, make_vec, seeds_per_copy, set_contexts, steps_one_by_one
from forgetful.envs.pendulum_np import PendulumVectorEnv


def _pair(contexts):
    return make_vec("pendulum", contexts), make_vec("pendulum", contexts, gymnasium_copies=True)


def _states(gym_venv) -> np.ndarray:
    return np.array([e.unwrapped.state for e in gym_venv.envs])


def test_make_vec_gives_the_numpy_batch():
    v = make_vec("pendulum", [None] * 3)
    assert isinstance(v, PendulumVectorEnv)
    assert not steps_one_by_one(v) and seeds_per_copy(v)
    g = make_vec("pendulum", [None] * 3, gymnasium_copies=True)
    assert isinstance(g, gym.vector.SyncVectorEnv) and steps_one_by_one(g)


def test_matches_gymnasium_copy_by_copy_across_resets_and_contexts():
    rng = np.random.default_rng(7)
    n = 24
    ctxs = [{"g": float(rng.uniform(2, 20)), "l": float(rng.uniform(0.3, 2.0))} for _ in range(n)]
    ours, ref = _pair(ctxs)
    seeds = [int(s) for s in rng.integers(0, 2**31, n)]
    o1, _ = ours.reset(seed=seeds)
    o2, _ = ref.reset(seed=seeds)
    assert np.array_equal(o1, o2)
    worst_reward = 0.0
    resets = 0
    for _ in range(700):  # several episodes per copy, torques beyond the clip
        a = rng.uniform(-3, 3, (n, 1)).astype(np.float32)
        r1, r2 = ours.step(a), ref.step(a)
        assert np.array_equal(r1[0], r2[0])  # observations, bit for bit
        assert np.array_equal(np.column_stack([ours._th, ours._thdot]), _states(ref))  # float64 states
        assert np.array_equal(r1[2], r2[2]) and np.array_equal(r1[3], r2[3])  # terminated, truncated
        worst_reward = max(worst_reward, float(np.abs(r1[1] - r2[1]).max()))
        if r1[3].any():  # new contexts and seeds for the finished copies only
            m = r1[3]
            idx = list(np.flatnonzero(m))
            new = [{"g": float(rng.uniform(2, 20)), "l": float(rng.uniform(0.3, 2.0))} for _ in idx]
            set_contexts(ours, new, idx)
            set_contexts(ref, new, idx)
            s2 = [int(x) if mm else None for x, mm in zip(rng.integers(0, 2**31, n), m)]
            o1, _ = ours.reset(seed=s2, options={"reset_mask": m})
            o2, _ = ref.reset(seed=s2, options={"reset_mask": m})
            assert np.array_equal(o1, o2)
            resets += 1
    assert resets >= 3
    # rewards: one rounding step of the cost terms at most (gymnasium squares numpy scalars)
    assert worst_reward < 1e-8


def test_context_takes_effect_at_reset_and_is_checked():
    v = make_vec("pendulum", [{"g": 10.0, "l": 1.0}] * 2)
    v.reset(seed=[1, 2])
    v.set_contexts([{"g": 2.0, "l": 1.5}], [1])
    assert v._g.tolist() == [10.0, 10.0]  # pending until the copy's reset
    v.reset(seed=[None, 3], options={"reset_mask": np.array([False, True])})
    assert v._g.tolist() == [10.0, 2.0] and v._l.tolist() == [1.0, 1.5]
    with pytest.raises(ContextError, match="l=-1"):
        v.set_contexts([{"l": -1.0}], [0])
    with pytest.raises(ValueError, match="2 seeds for 3 copies"):
        make_vec("pendulum", [None] * 3).reset(seed=[1, 2])


def test_step_before_reset_is_refused():
    v = PendulumVectorEnv(make_vec("pendulum", [None]).spec_, [None, None])
    with pytest.raises(gym.error.ResetNeeded):
        v.step(np.zeros((2, 1), np.float32))


def test_shipped_j_star_reproduced_by_the_batch():
    """J* stored by training (gymnasium's Pendulum) is what the NumPy batch measures now."""
    from forgetful.envs import get_spec
    from forgetful.evaluate import evaluate_returns, true_context_factory
    from forgetful.policy import UniversalPolicy, shipped_policy_dir

    pol = UniversalPolicy.load(shipped_policy_dir("pendulum", ("g", "l")))
    data = pol.j_star_data()
    s = pol.eval_sets()[0]
    j = evaluate_returns(pol, s, true_context_factory(get_spec("pendulum"), ("g", "l")),
                         episodes=int(data["episodes"]), seed=int(data["seed"]))
    # On the CPU that stored it (an Intel Xeon) this agreed to 1e-6. Another CPU (an AMD EPYC,
    # 2026-12-17) rounds the policy's float32 products differently in the last bit, and the
    # swing-up amplifies that on a few contexts: 1.3e-5 relative at worst there, the median 1.3e-9.
    # The batch's own dynamics are checked bit for bit against gymnasium on this machine above.
    rel = np.abs(j - pol.j_star()[0]) / np.abs(pol.j_star()[0])
    assert np.median(rel) < 1e-6 and rel.max() < 1e-3, (np.median(rel), rel.max())
