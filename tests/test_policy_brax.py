"""A tiny Brax universal-policy run end to end (Brax's own PPO trainer, the context wrappers).

Slow on CPU (jit compilation of the MJX pipeline dominates: a minute or more, not seconds), so
marked ``brax``; deselect with ``-m "not brax"``. The suite trains once, with the default-context
and random-policy baselines of ``j_star.json``, and prints that budget. (``--no-baselines`` is the
same code for every backend, ``compute_j_star``; ``tests/test_policy.py`` checks it.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("brax")

pytestmark = pytest.mark.brax

FORGETFUL = str(Path(sys.executable).with_name("forgetful"))
TINY = {"num_envs": 4, "batch_size": 4, "num_minibatches": 1, "unroll_length": 5, "num_updates_per_batch": 1,
        "episode_length": 20, "num_evals": 1, "num_eval_envs": 4, "run_evals": False}
STEPS = 200
J_STAR = {"--eval-episodes": "1", "--eval-sets": "1", "--eval-set-size": "3", "--eval-max-steps": "10"}


def _train_policy(out: Path) -> None:
    cmd = [FORGETFUL, "train-policy", "--env", "brax-halfcheetah", "--features", "mass_torso,friction",
           "--steps", str(STEPS), "--seed", "1", "--out", str(out), "--hp", json.dumps(TINY), "--no-progress",
           *[x for kv in J_STAR.items() for x in kv], "--train-contexts", "5", "--baselines"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1500,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]


def _check_artifact(out: Path) -> None:
    from forgetful.policy import UniversalPolicy

    m = json.loads((out / "manifest.json").read_text())
    assert m["backend"] == "brax" and m["algorithm"] == "brax-ppo" and m["steps"] >= STEPS
    assert m["network"]["policy_hidden_layer_sizes"] == [32, 32, 32, 32]
    assert m["observation"]["context_dim"] == 2
    from safetensors.numpy import load_file

    names = load_file(str(out / "policy.safetensors")).keys()
    assert any(n.startswith("policy/") for n in names) and any(n.startswith("normalizer/") for n in names)
    pol = UniversalPolicy.load(out)
    a = pol.act(np.zeros((3, pol.state_dim), np.float32), np.ones((3, 2), np.float32))
    assert a.shape == (3, 6) and np.all(np.abs(a) <= 1.0)
    b1 = pol.act(np.zeros((3, pol.state_dim), np.float32), np.ones((3, 2), np.float32), False,
                 np.random.default_rng(0))
    b2 = pol.act(np.zeros((3, pol.state_dim), np.float32), np.ones((3, 2), np.float32), False,
                 np.random.default_rng(0))
    np.testing.assert_array_equal(b1, b2)
    js = pol.j_star()
    assert js.shape == (1, 3) and np.all(np.isfinite(js))


@pytest.mark.slow
def test_tiny_brax_train_policy_end_to_end(tmp_path, capsys):
    """The full Brax check, once per suite: train, load, act, J* and both baselines."""
    with capsys.disabled():
        print(f"\nfull Brax check budget: brax-halfcheetah, {STEPS} PPO steps, hyperparameters {json.dumps(TINY)}, "
              f"J* {' '.join(f'{k} {v}' for k, v in J_STAR.items())}, with the baselines")
    out = tmp_path / "brax-halfcheetah"
    _train_policy(out)
    _check_artifact(out)
    data = json.loads((out / "j_star.json").read_text())
    for k in ("j_default", "j_random"):
        assert np.asarray(data[k]).shape == (1, 3) and np.all(np.isfinite(data[k])), k


def test_context_wrapper_shows_and_resamples_the_context():
    """The wrapper's observation starts with the normalised context, a new key draws a new
    context, and the context reaches the physics (different gravity, different next state)."""
    import jax
    from brax import envs as brax_envs

    from forgetful.policy.brax_train import make_wrappers

    ContextObsEnv, _ = make_wrappers()
    base = brax_envs.get_environment("ant", backend="mjx")
    table = np.array([[1.0, -9.8], [1.0, -30.0]])
    env = ContextObsEnv(base, ("friction", "gravity"), table, np.array([1.0, -9.8]))
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    seen = {}
    for k in range(12):
        st = reset(jax.random.PRNGKey(k))
        ctx = tuple(np.round(np.asarray(st.info["context"]), 3))
        np.testing.assert_allclose(np.asarray(st.obs[:2]), np.asarray(ctx) / [1.0, -9.8], rtol=1e-6)
        seen.setdefault(ctx, st)
    assert len(seen) == 2  # both training contexts drawn
    # Same state and action, only the context differs: the next state must differ (gravity acts).
    a = np.zeros(base.action_size, np.float32)
    s0 = next(iter(seen.values()))
    qs = []
    for row in table:
        s = s0.replace(info={**s0.info, "context": jax.numpy.asarray(row, dtype=jax.numpy.float32)})
        for _ in range(3):
            s = step(s, a)
        qs.append(np.asarray(s.pipeline_state.q))
    assert not np.allclose(qs[0], qs[1])
    np.testing.assert_allclose(np.asarray(s.obs[:2]), table[1] / [1.0, -9.8], rtol=1e-6)
