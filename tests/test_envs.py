"""Contexts must provably reach the physics: same context reproduces, a changed feature changes."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import forgetful.envs as E

GYM_ENVS = [n for n, s in E.REGISTRY.items() if s.backend == "gymnasium"]
BRAX_ENVS = [n for n, s in E.REGISTRY.items() if s.backend == "brax"]


def _actions(space: gym.Space, n: int, seed: int = 7) -> list:
    rng = np.random.default_rng(seed)
    if isinstance(space, gym.spaces.Discrete):
        return [int(a) for a in rng.integers(space.n, size=n)]
    return [rng.uniform(space.low, space.high).astype(space.dtype) for _ in range(n)]


def _rollout(env: gym.Env, actions: list, seed: int = 0) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        out.append(np.append(obs, r))
        if term or trunc:
            break
    return np.concatenate([np.ravel(o) for o in out])


def _changed_value(f: E.Feature) -> float:
    v = f.default + 0.4 * f.spread
    return min(v, f.upper) if v != f.default else f.default + 0.1


@pytest.mark.parametrize("name", GYM_ENVS)
def test_every_feature_reaches_the_physics(name: str) -> None:
    spec = E.get_spec(name)
    env0 = E.make(name)
    acts = _actions(env0.action_space, 60)
    for f in spec.features:
        ctx = {f.name: _changed_value(f)}
        a = _rollout(E.make(name, ctx), acts)
        b = _rollout(E.make(name, ctx), acts)
        d = _rollout(E.make(name), acts)
        assert a.shape == b.shape and np.array_equal(a, b), f"{name}.{f.name}: same context not reproducible"
        assert a.shape != d.shape or not np.allclose(a, d), f"{name}.{f.name}: changing it changed nothing"


@pytest.mark.parametrize("name", GYM_ENVS)
def test_gymnasium_env_checker(name: str) -> None:
    env = E.make(name, seed=0)
    check_env(env.unwrapped, skip_render_check=True)
    check_env(env, skip_render_check=True)


def test_lunarlander_context_survives_reset_and_does_not_leak() -> None:
    a = E.make("lunarlander", {"GRAVITY_X": 3.0, "GRAVITY_Y": -15.0})
    b = E.make("lunarlander")
    for seed in range(3):
        a.reset(seed=seed)
        b.reset(seed=seed)
        assert tuple(a.unwrapped.world.gravity) == pytest.approx((3.0, -15.0))
        assert tuple(b.unwrapped.world.gravity) == pytest.approx((0.0, -10.0))


def test_acrobot_context_is_per_instance() -> None:
    a = E.make("acrobot", {"LINK_MASS_1": 4.0})
    b = E.make("acrobot")
    a.reset(seed=0)
    b.reset(seed=0)
    assert a.unwrapped.LINK_MASS_1 == 4.0
    assert b.unwrapped.LINK_MASS_1 == 1.0
    assert type(a.unwrapped).LINK_MASS_1 == 1.0


def test_mujoco_friction_is_a_scale_not_compounded() -> None:
    env = E.make("halfcheetah", {"friction": 2.0})
    base = env.unwrapped._forgetful_base["friction"].copy()
    for _ in range(3):
        env.reset(seed=0)
    assert np.allclose(env.unwrapped.model.geom_friction[:, 0], 2.0 * base)


@pytest.mark.parametrize("bad, match", [
    (lambda: E.make("nosuchenv"), "unknown environment 'nosuchenv'.*pendulum"),
    (lambda: E.make("pendulum", {"gravity": 3.0}), "unknown feature 'gravity'.*g, l"),
    (lambda: E.make("pendulum", {"g": -1.0}), r"g=-1.0 is outside the bounds \[0.0, inf\]"),
    (lambda: E.make("lunarlander", {"GRAVITY_Y": 5.0}), "GRAVITY_Y=5.0 is outside"),
    (lambda: E.make("acrobot", {"LINK_MASS_1": float("nan")}), "LINK_MASS_1=nan"),
    (lambda: E.sample_train("pendulum", "g,zz"), "unknown feature 'zz'"),
])
def test_bad_names_and_bounds_are_refused(bad, match) -> None:
    with pytest.raises(E.ContextError, match=match):
        bad()


@pytest.mark.parametrize("numpy_batch", [True, False])
def test_vector_env_steps_copies_with_their_own_contexts(numpy_batch: bool) -> None:
    ctxs = [{"g": 5.0}, {"g": 15.0}, {"g": 5.0}]
    venv = E.make_vec("pendulum", ctxs, seed=3, gymnasium_copies=not numpy_batch)
    venv.reset(seed=[1, 2, 1])
    acts = np.full((3, 1), 0.5, dtype=np.float32)
    for _ in range(20):
        obs, *_ = venv.step(acts)
    assert np.allclose(obs[0], obs[2]) and not np.allclose(obs[0], obs[1])
    # reset only copy 1 with a new context
    E.set_contexts(venv, [{"g": 5.0}], indices=[1])
    obs2, _ = venv.reset(seed=[1, 1, 1], options={"reset_mask": np.array([False, True, False])})
    assert np.allclose(obs2[0], obs[0])
    for _ in range(20):
        obs3, *_ = venv.step(acts)
    held = venv.envs[1].context if hasattr(venv, "envs") else venv.contexts[1]
    assert held["g"] == 5.0


def test_sampling_reproducible_and_within_bounds() -> None:
    for name, spec in E.REGISTRY.items():
        feats = spec.feature_names
        a = E.sample_train(name, feats, seed=3)
        b = E.sample_train(name, feats, seed=3)
        c = E.sample_train(name, feats, seed=4)
        assert np.array_equal(a.values, b.values) and not np.array_equal(a.values, c.values)
        assert a.values.shape == (300, len(feats))
        sets = E.sample_eval_sets(name, feats)
        assert [s.seed for s in sets] == [100, 101, 102, 103, 104]
        for s in [a, *sets]:
            for j, f in enumerate(feats):
                ft = spec.feature(f)
                assert np.all(s.values[:, j] >= ft.lower) and np.all(s.values[:, j] <= ft.upper)
                assert np.std(s.values[:, j]) > 0, f"{name}.{f} never varies"
        for s in sets:
            for j, f in enumerate(feats):
                ft = spec.feature(f)
                assert np.all(np.abs(s.values[:, j] - ft.default) <= 0.5 * ft.spread + 1e-12)


def test_contexts_roundtrip_as_json(tmp_path) -> None:
    sets = E.sample_eval_sets("lunarlander", "GRAVITY_X,GRAVITY_Y", n_sets=2, size=5)
    E.save_contexts(tmp_path / "c.json", sets)
    json.loads((tmp_path / "c.json").read_text())  # plain data
    back = E.load_contexts(tmp_path / "c.json")
    assert all(np.array_equal(x.values, y.values) for x, y in zip(sets, back))


def test_envs_cli_json() -> None:
    out = subprocess.run([sys.executable, "-m", "forgetful.cli", "envs", "--json"], capture_output=True,
                         text=True, check=True).stdout
    data = json.loads(out)
    assert [e["name"] for e in data] == ["pendulum", "lunarlander", "acrobot", "mountaincar", "ant",
                                         "halfcheetah", "brax-ant", "brax-halfcheetah"]
    for e in data:
        assert e["features"] and all(set(f) == {"name", "default", "lower", "upper"} for f in e["features"])


@pytest.mark.brax
@pytest.mark.parametrize("name", BRAX_ENVS)
def test_brax_every_feature_reaches_the_physics(name: str) -> None:
    pytest.importorskip("brax")
    spec = E.get_spec(name)
    env = E.make(name)
    acts = _actions(env.action_space, 8)
    base = _rollout(env, acts)
    for f in spec.features:
        env.set_context({f.name: _changed_value(f) * (3.0 if f.name != "gravity" else 1.0)})
        a = _rollout(env, acts)
        b = _rollout(env, acts)
        assert np.array_equal(a, b), f"{name}.{f.name}: not reproducible"
        assert a.shape != base.shape or not np.allclose(a, base), f"{name}.{f.name}: changing it changed nothing"
        env.set_context(None)
    # the vmapped batch: one system per copy
    venv = E.make_vec(name, [None, {spec.features[0].name: _changed_value(spec.features[0]) * 3.0}], seed=0)
    venv.reset(seed=0)
    venv._rng = np.random.default_rng(0)
    # same reset key for both copies so only the context differs
    import jax

    key = jax.random.PRNGKey(0)
    venv._state = venv._core.reset(venv._sys, jax.numpy.stack([key, key]))
    for a in acts[:6]:
        obs, *_ = venv.step(np.stack([a, a]))
    assert not np.allclose(obs[0], obs[1])


def test_uniform_training_contexts_are_drawn_like_the_evaluation_sets() -> None:
    # lunarlander: GRAVITY_X's default is 0, so the reference's normal and the evaluation's
    # uniform differ most there; the uniform draw of a seed is exactly the evaluation sampler's
    for name, spec in E.REGISTRY.items():
        feats = spec.feature_names
        u = E.sample_train(name, feats, 200, seed=7, sampling="uniform")
        assert u.kind == "train" and u.seed == 7 and u.values.shape == (200, len(feats))
        assert np.array_equal(u.values, E.sample_eval(name, feats, 200, seed=7).values)
        assert not np.array_equal(u.values, E.sample_train(name, feats, 200, seed=7).values)
        for j, f in enumerate(feats):
            ft = spec.feature(f)
            assert np.all(np.abs(u.values[:, j] - ft.default) <= 0.5 * ft.spread + 1e-12)
    gx = E.sample_train("lunarlander", "GRAVITY_X", 2000, seed=0, sampling="uniform").values[:, 0]
    assert 0.35 < np.mean(np.abs(gx) >= 3) < 0.45  # 40% of a uniform [-5, 5]; the normal gives about 23%
    with pytest.raises(E.ContextError, match="unknown context sampling 'evaluation'; valid: authors, uniform, edges"):
        E.sample_train("pendulum", "g", sampling="evaluation")


def test_edge_training_contexts_hold_the_ends_of_the_evaluation_range_more_often() -> None:
    # the arcsine density over the evaluation range: inside it, seeded, and its outer fifth at each
    # end holds 1 - (2 / pi) asin(0.6) = 59.0% of the draws (a uniform: 40%)
    for name, spec in E.REGISTRY.items():
        feats = spec.feature_names
        e = E.sample_train(name, feats, 200, seed=7, sampling="edges")
        assert e.kind == "train" and e.seed == 7 and e.values.shape == (200, len(feats))
        assert np.array_equal(e.values, E.sample_train(name, feats, 200, seed=7, sampling="edges").values)
        assert not np.array_equal(e.values, E.sample_train(name, feats, 200, seed=8, sampling="edges").values)
        assert not np.array_equal(e.values, E.sample_train(name, feats, 200, seed=7, sampling="uniform").values)
        for j, f in enumerate(feats):
            ft = spec.feature(f)
            assert np.all(np.abs(e.values[:, j] - ft.default) <= 0.5 * ft.spread + 1e-12)
    gx = E.sample_train("lunarlander", "GRAVITY_X", 4000, seed=0, sampling="edges").values[:, 0]
    expected = 1 - 2 / np.pi * np.arcsin(0.6)
    assert abs(np.mean(np.abs(gx) >= 3) - expected) < 0.03  # 4,000 draws: standard error 0.008
    assert 0.45 < np.mean(gx > 0) < 0.55
