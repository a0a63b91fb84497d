"""Shared helper of the environment-copy tests: a detached rollout worker's rounds 1 and 2 with
our copies and with gymnasium's, and the check that they are the same trajectories step for step.

Not a test module (no ``test_`` prefix): the tests import it as a plain helper.
"""

from __future__ import annotations

import functools

import numpy as np


def worker_rounds(monkeypatch, env: str, features: tuple[str, ...], gymnasium_copies: bool, num_envs: int,
                  budget: int, run_id: str):
    """Rounds 1 (true context) and 2 (an untrained estimator, version 1) of a detached worker with
    the environment's shipped policy; returns (the rounds' kept trajectories, whether the worker's
    copies are stepped one by one)."""
    import torch

    from forgetful.envs import make_vec, steps_one_by_one
    from forgetful.estimator.weights import serialise
    from forgetful.policy import UniversalPolicy, shipped_policy_dir
    from forgetful.rollout import worker as W

    pdir = shipped_policy_dir(env, features)
    contexts = UniversalPolicy.load(pdir).train_contexts().values
    monkeypatch.setattr(W, "make_vec", functools.partial(make_vec, gymnasium_copies=gymnasium_copies))
    torch.manual_seed(0)  # the same untrained estimator for every worker
    w = W.RolloutWorker(W.WorkerConfig(run_id=run_id, actor=0, env=env, features=features, policy_dir=str(pdir),
                                       estimator="mlp-narrow", num_envs=num_envs, seed=3), None, contexts)
    try:
        w.apply_weights(1, *serialise(w.model, w.ident, version=1, round_=1))
        return [w.collect(r, budget, store=False).kept for r in (1, 2)], steps_one_by_one(w.venv)
    finally:
        w.close()


def assert_same_rounds(ours, ref, budget: int) -> None:
    """Each round: the same trajectories (ids, flags, every array) and exactly ``budget`` steps."""
    for r1, r2 in zip(ours, ref):
        assert len(r1) == len(r2) and sum(t.steps for t in r1) == budget
        for a, b in zip(r1, r2):
            assert a.id == b.id and a.terminated == b.terminated and a.truncated == b.truncated
            for f in ("observations", "actions", "rewards", "context"):
                assert np.array_equal(getattr(a, f), getattr(b, f)), f
