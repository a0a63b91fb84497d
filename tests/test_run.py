"""The round loop end to end on a real local Ray cluster and a real embedded Redis."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forgetful.runtime.config import RunConfig
from forgetful.runtime.coordinator import Run

REQUIRED = ["config", "robustness_gap", "mean_gap", "baseline", "eval", "rounds", "throughput", "versions", "seed"]
ROUND_KEYS = ["round", "collected_trajectories", "collected_steps", "store_trajectories", "store_by_origin_round",
              "deleted_trajectories", "train_loss", "val_loss", "weights_version", "seconds"]


def _tiny(**kw) -> RunConfig:
    base = dict(env="pendulum", features=("g",), estimator="mlp-narrow", deletion="random", alpha=0.8, rounds=2,
                samples_per_round=2000, seed=0, actors=2, envs_per_actor=4, eval_contexts_per_set=4,
                train_steps=30, deployment_steps=400)
    base.update(kw)
    return RunConfig(**base)


@pytest.fixture(scope="module")
def tiny_result(ray_cluster, tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    res = Run(_tiny(), out).execute()
    return out, res


def test_tiny_run_result_keys_budgets_and_tags(tiny_result) -> None:
    out, res = tiny_result
    on_disk = json.loads((out / "result.json").read_text())
    assert on_disk["robustness_gap"] == res["robustness_gap"]
    for k in REQUIRED:
        assert k in res, k
    assert set(res["robustness_gap"]) >= {"mean", "std", "per_set"} and len(res["robustness_gap"]["per_set"]) == res["eval_protocol"]["sets"]
    assert set(res["mean_gap"]) >= {"mean", "std"}
    assert set(res["baseline"]) >= {"robustness_gap", "mean_gap"}
    assert set(res["throughput"]) >= {"rollout_env_steps_per_second", "learner_samples_per_second"}
    assert res["throughput"]["rollout_env_steps_per_second"] > 0
    assert res["config"]["samples_per_round"] == 2000 and res["config"]["history"] == 4  # defaults filled in
    assert len(res["eval"]) == res["eval_protocol"]["sets"] * 4 and {"context", "j_star", "j_pi"} <= set(res["eval"][0])
    rounds = res["rounds"]
    assert [r["round"] for r in rounds] == [1, 2]
    for r in rounds:
        for k in ROUND_KEYS:
            assert k in r, k
        assert r["collected_steps"] == 2000  # exactly, in whole trajectories
        assert r["weights_version"] == r["round"]
        assert r["weights_versions_used"] == [r["round"] - 1]  # round 1: true context (version 0)
    r1, r2 = rounds
    # store composition as the learner saw it, consistent with random deletion of round(0.2 * N)
    assert r1["store_by_origin_round"] == {"1": r1["collected_trajectories"]}
    assert r1["deleted_trajectories"] == round(0.2 * r1["collected_trajectories"])
    assert r2["store_by_origin_round"] == {"1": r1["collected_trajectories"] - r1["deleted_trajectories"],
                                           "2": r2["collected_trajectories"]}
    assert r2["store_trajectories"] == sum(r2["store_by_origin_round"].values())
    assert r2["deleted_trajectories"] == round(0.2 * r2["store_trajectories"])


def test_placement_names_every_rollout_actor_with_its_node(ray_cluster, tiny_result) -> None:
    """result.json's placement: {rollout actor: Ray node id}; this cluster is one machine, one node."""
    import ray

    out, res = tiny_result
    assert json.loads((out / "result.json").read_text())["placement"] == res["placement"]
    assert sorted(res["placement"]) == [f"rollout-{a}" for a in range(res["config"]["actors"])]
    alive = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
    assert len(alive) == 1 and set(res["placement"].values()) == alive, (res["placement"], alive)


def test_same_seed_reproduces_the_figures(ray_cluster, tiny_result, tmp_path) -> None:
    _, first = tiny_result
    again = Run(_tiny(), tmp_path).execute()
    for a, b in zip(first["rounds"], again["rounds"]):
        for k in ("collected_trajectories", "store_by_origin_round", "deleted_trajectories", "train_loss", "val_loss"):
            assert a[k] == b[k], k
    assert [e["j_pi"] for e in first["eval"]] == [e["j_pi"] for e in again["eval"]]
    assert first["robustness_gap"] == again["robustness_gap"]


def test_stale_and_uniform_compositions(ray_cluster, tmp_path) -> None:
    res = Run(_tiny(deletion="stale", alpha=0.5, rounds=3), tmp_path / "stale").execute()
    r = res["rounds"]
    # stale deletes the oldest first: after round 2's boundary nothing of round 1 is left
    # (round 1 had n1 - round(0.5 n1) left, fewer than round(0.5 * store) at round 2)
    assert "1" not in r[2]["store_by_origin_round"]
    res = Run(_tiny(deletion="uniform", alpha=0.5), tmp_path / "uniform").execute()
    r = res["rounds"]
    assert all(x["deleted_trajectories"] == 0 for x in r)
    assert r[1]["store_by_origin_round"] == {"1": r[0]["collected_trajectories"], "2": r[1]["collected_trajectories"]}
    assert r[1]["trained_trajectories"] < r[1]["store_trajectories"]


def test_pendulum_estimator_learns_and_beats_the_default_context(ray_cluster, tmp_path) -> None:
    """Validation error well below predict-the-mean; robustness gap below the non-adaptive baseline."""
    res = Run(_tiny(rounds=3, samples_per_round=6000, train_protocol="early-stopping", train_steps=None,
                    eval_contexts_per_set=20), tmp_path).execute()
    last = res["rounds"][-1]
    assert last["val_loss"] is not None and last["val_loss"] < 0.7 * last["val_loss_predict_mean"], last
    assert res["robustness_gap"]["mean"] < res["baseline"]["robustness_gap"]["mean"], (
        res["robustness_gap"], res["baseline"])


@pytest.mark.parametrize("args, needle", [
    (["--alpha", "1.5"], "alpha=1.5 must be in (0, 1]"),
    (["--alpha", "0"], "alpha=0.0 must be in (0, 1]"),
    (["--rounds", "0"], "rounds=0 must be a positive integer"),
    (["--samples-per-round", "-5"], "samples-per-round=-5"),
    (["--env", "nope"], "unknown environment 'nope'"),
    (["--features", "zz"], "unknown feature 'zz'"),
    (["--estimator", "cnn"], "unknown estimator 'cnn'"),
    (["--deletion", "lifo"], "unknown deletion strategy 'lifo'"),
    (["--redis", "redis://127.0.0.1:1/0"], "127.0.0.1:1"),
    (["--train-steps", "0"], "train-steps=0 must be a positive integer"),
    (["--train-steps", "-3"], "train-steps=-3 must be a positive integer"),
    (["--train-protocol", "nope"], "unknown train protocol 'nope'"),
    (["--train-protocol", "authors", "--train-steps", "5"], "train-steps=5 applies to --train-protocol fixed-steps"),
    (["--max-epochs", "4"], "max-epochs=4 applies to --train-protocol early-stopping"),
    (["--deletion", "age-weighted", "--alpha", "0"], "alpha=0.0 must be in (0, 1]"),
    (["--deletion", "adaptive", "--alpha-set", "0.5,1.7"], "alpha 1.7 is outside (0, 1]"),
    (["--deletion", "random", "--alpha-set", "0.5"], "applies to --deletion adaptive only"),
    (["--env", "acrobot", "--features", "LINK_MASS_1", "--policy", "POLICY_G"], "is for env 'pendulum'"),
])
def test_bad_input_is_one_line_error(args, needle, tmp_path) -> None:
    from forgetful.policy import shipped_policy_dir

    args = [str(shipped_policy_dir("pendulum", "g")) if a == "POLICY_G" else a for a in args]
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "run", "--out", str(tmp_path / "o"), *args],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = [line for line in p.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert needle in lines[0], lines[0]
    assert not (Path(tmp_path / "o") / "result.json").exists()


def test_rollout_worker_in_one_process_budget_and_no_terminal_leak(tmp_path) -> None:
    """The plain worker class: exact budget in whole trajectories, each from its own reset."""
    from forgetful.policy import UniversalPolicy, shipped_policy_dir
    from forgetful.rollout.worker import RolloutWorker, WorkerConfig, split_budget
    from forgetful.store import TrajectorySchema, TrajectoryStore, connect

    assert split_budget(10, 3) == [4, 3, 3] and sum(split_budget(20000, 7)) == 20000
    pdir = shipped_policy_dir("pendulum", "g")
    pol = UniversalPolicy.load(pdir)
    client, emb = connect()
    try:
        store = TrajectoryStore(client, "worker-test", seed=0)
        store.declare_schema(TrajectorySchema("pendulum", ("g",), (3,), "float32", (1,), "float32"))
        w = RolloutWorker(WorkerConfig(run_id="worker-test", actor=0, env="pendulum", features=("g",),
                                       policy_dir=str(pdir), estimator="mlp-narrow", num_envs=3),
                          emb.url, pol.train_contexts().values)
        rep = w.collect(1, 1000)  # 5 whole 200-step episodes
        assert rep.steps == 1000 and rep.trajectories == 5
        trajs = store.read()
        assert sum(t.steps for t in trajs) == 1000
        for t in trajs:
            assert t.observations.shape[0] == t.steps + 1 and t.weights_version == 0 and t.round == 1
            # the first observation is a fresh reset: pendulum starts with |theta_dot| <= 1
            assert abs(float(t.observations[0, 2])) <= 1.0
            assert np.allclose(t.context_estimates, t.context[None, :] / 10.0)
        again = w.collect(1, 1000)  # a retried task: same ids, nothing new stored
        assert again.new_trajectories == 0 and sorted(again.ids) == sorted(t.id for t in trajs)
        # round 2 acts with the estimator of version 1, published by an in-process learner
        from forgetful.estimator.training import TrainConfig
        from forgetful.learner.learner import Learner, LearnerConfig
        from forgetful.store import Deletion

        learner = Learner(LearnerConfig("worker-test", 0, Deletion.random(0.8), TrainConfig(max_epochs=1)),
                          w.ident, emb.url)
        assert learner.train(1)["weights_version"] == 1
        rep2 = w.collect(2, 450)  # two whole episodes and one cut at the budget
        assert rep2.steps == 450 and rep2.weights_version == 1 and w.version == 1
        r2 = [t for t in store.read() if t.round == 2]
        assert sorted(t.steps for t in r2) == [50, 200, 200]
        assert [t.truncated for t in r2 if t.steps == 50] == [True]
        from forgetful.estimator.weights import WeightsError

        with pytest.raises(WeightsError, match="backwards"):
            w.apply_weights(0, b"", b"")
        learner.close()
        w.close()
    finally:
        client.close()
        emb.stop()


@pytest.mark.parametrize("env,feats,num_envs,budget", [
    ("pendulum", ("g",), 4, 1000),  # 4 copies in step (slices), then one copy alone (gathers)
    ("mountaincar", ("gravity", "force"), 3, 600),  # copies at different steps: terminations
])
def test_collected_trajectories_replay_step_for_step_in_the_env(env, feats, num_envs, budget) -> None:
    """Every stored step is the env's own: from the trajectory's seed and context, gymnasium's env
    stepped with the recorded actions gives the recorded observations, rewards and ending."""
    from forgetful.envs import get_spec, make
    from forgetful.policy import UniversalPolicy, shipped_policy_dir
    from forgetful.rollout.worker import RolloutWorker, WorkerConfig

    pdir = shipped_policy_dir(env, ",".join(feats))
    pol = UniversalPolicy.load(pdir)
    w = RolloutWorker(WorkerConfig(run_id="replay", actor=0, env=env, features=feats, policy_dir=str(pdir),
                                   estimator="mlp-narrow", num_envs=num_envs, seed=3), None, pol.train_contexts().values)
    rep = w.collect(1, budget, store=False)
    w.close()
    assert rep.steps == budget and sum(t.steps for t in rep.kept) == budget
    norms = np.array([get_spec(env).feature(f).norm for f in feats])
    ended = set()
    for t in rep.kept:
        e = make(env, dict(zip(feats, t.context)))
        o, _ = e.reset(seed=t.seed)
        assert np.array_equal(np.asarray(o, np.float32), t.observations[0])
        for k in range(t.steps):
            o, r, term, trunc, _ = e.step(t.actions[k])
            assert np.array_equal(np.asarray(o, np.float32), t.observations[k + 1]), (t.episode, k)
            assert abs(float(r) - float(t.rewards[k])) <= 1e-5 * max(1.0, abs(float(r)))
            assert (term and k == t.steps - 1) or not term
        assert t.terminated == bool(term)
        ended.add("terminated" if t.terminated else "truncated")
        assert np.allclose(t.context_estimates, (t.context / norms)[None, :].astype(np.float32))
        e.close()
    if env == "mountaincar":
        assert "terminated" in ended  # the copies left their common step
