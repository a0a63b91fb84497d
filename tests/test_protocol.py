"""The fair protocol end to end: declared training amounts, the deployment loss, the normalised gap.

Real local Ray cluster (conftest.py), real embedded Redis; tiny budgets (pendulum, 2 rounds x 2,000 steps).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from forgetful.runtime.config import DeployConfig, RunConfig
from forgetful.runtime.coordinator import Run


def _cfg(**kw) -> RunConfig:
    base = dict(env="pendulum", features=("g",), estimator="mlp-narrow", deletion="random", alpha=0.5, rounds=3,
                samples_per_round=2000, seed=0, actors=2, envs_per_actor=4, eval_contexts_per_set=4,
                train_steps=40, deployment_steps=400)
    base.update(kw)
    return RunConfig(**base)


@pytest.fixture(scope="module")
def redis_server():
    from forgetful.store import connect

    client, emb = connect()
    yield client, emb.url
    client.close()
    emb.stop()


@pytest.fixture(scope="module")
def fixed_pair(ray_cluster, redis_server, tmp_path_factory):
    """alpha 0.5 and 1.0 under fixed-steps; alpha 1.0 (which deletes nothing) on a Redis that outlives the run."""
    _, url = redis_server
    out = tmp_path_factory.mktemp("fixed")
    a = Run(_cfg(alpha=0.5), out / "a0.5").execute()
    b = Run(_cfg(alpha=1.0), out / "a1", deploy=DeployConfig(redis=url)).execute()
    return a, b


def test_fixed_steps_train_every_alpha_the_same_amount(fixed_pair) -> None:
    a, b = fixed_pair
    assert a["config"]["train_protocol"] == b["config"]["train_protocol"] == "fixed-steps"
    assert a["config"]["train_steps"] == b["config"]["train_steps"] == 40
    assert a["policy"]["algo"] == "ddpg" and len(a["policy"]["digest"]) == 16  # from the manifest
    assert [r["gradient_steps"] for r in a["rounds"]] == [r["gradient_steps"] for r in b["rounds"]] == [40] * 3
    # ...while the data they trained on differs: alpha 0.5 holds fewer trajectories from round 2 on
    assert a["rounds"][1]["trained_trajectories"] < b["rounds"][1]["trained_trajectories"]


def test_early_stopping_records_the_steps_it_took(ray_cluster, tmp_path) -> None:
    runs = [Run(_cfg(alpha=al, train_protocol="early-stopping", train_steps=None, max_epochs=2, rounds=2),
                tmp_path / str(al)).execute() for al in (0.5, 1.0)]
    for res in runs:
        assert res["config"]["train_protocol"] == "early-stopping" and res["config"]["train_steps"] is None
        for r in res["rounds"]:
            # whole passes over what the run held: recorded, not fixed
            assert isinstance(r["gradient_steps"], int) and r["gradient_steps"] > 0 and r["epochs"] in (1, 2)
    # round 2 of alpha 1.0 holds more windows than alpha 0.5, so its epochs take more steps
    assert runs[1]["rounds"][1]["gradient_steps"] >= runs[0]["rounds"][1]["gradient_steps"]


def test_authors_protocol_200_mlp_steps_and_no_split(ray_cluster, tmp_path) -> None:
    res = Run(_cfg(train_protocol="authors", train_steps=None, rounds=2), tmp_path).execute()
    assert res["config"]["train_protocol"] == "authors"
    for r in res["rounds"]:
        assert r["gradient_steps"] == 200
        assert r["val_loss"] is None  # nothing held out: MLP data is never split


def _own_mse(model, layout, trajs, norm) -> float:
    from forgetful.estimator.features import trajectory_features

    errs = []
    with torch.no_grad():
        for t in trajs:
            pred = model(torch.from_numpy(trajectory_features(layout, t.observations, t.actions)))
            errs.append(((pred.numpy().astype(np.float64) - t.context / norm) ** 2).mean(axis=1))
    return float(np.concatenate(errs).mean())


def test_deployment_loss_and_loss_by_origin_recomputed_from_the_store(fixed_pair, redis_server) -> None:
    """rounds[i].deployment_loss == MSE of weights version i on round i+1's stored trajectories."""
    from forgetful.envs import get_spec
    from forgetful.estimator.models import build
    from forgetful.estimator.table import WeightsTable
    from forgetful.estimator.weights import load_weights
    from forgetful.policy import UniversalPolicy
    from forgetful.rollout.worker import estimator_identity
    from forgetful.store import TrajectoryStore

    _, res = fixed_pair
    client, _ = redis_server
    cfg = res["config"]
    store = TrajectoryStore(client, cfg["run_id"], seed=cfg["seed"])
    table = WeightsTable(store)
    ident = estimator_identity(cfg["run_id"], cfg["env"], tuple(cfg["features"]), cfg["estimator"], cfg["history"],
                               UniversalPolicy.load(res["policy"]["dir"]))
    norm = np.array([get_spec(cfg["env"]).feature(f).norm for f in cfg["features"]])
    stored = store.read()  # alpha 1: every trajectory of every round is still there
    rounds = res["rounds"]
    R = len(rounds)
    models = {}
    for v in range(1, R + 1):
        models[v] = build(ident.spec)
        load_weights(*table.get(v), ident, models[v])
    for i in range(1, R):
        mine = _own_mse(models[i], ident.layout, [t for t in stored if t.round == i + 1], norm)
        assert rounds[i - 1]["deployment_loss"] == pytest.approx(mine, rel=1e-6, abs=1e-9), i
    for r in range(1, R + 1):
        mine = _own_mse(models[R], ident.layout, [t for t in stored if t.round == r], norm)
        assert rounds[R - 1]["loss_by_origin_round"][str(r)] == pytest.approx(mine, rel=1e-6, abs=1e-9), r
    # the last round is scored on a fresh collection that no round trained on and the store never saw
    assert rounds[-1]["deployment_loss"] is not None and rounds[-1]["deployment_loss"] > 0
    assert {t.round for t in stored} == set(range(1, R + 1))


def test_normalised_gap_recomputed_from_eval_and_the_j_star_table(fixed_pair) -> None:
    for res in fixed_pair:
        data = json.loads((Path(res["policy"]["dir"]) / "j_star.json").read_text())
        m = res["eval_protocol"]["contexts_per_set"]
        per_set, base_per_set = [], []
        for s in range(res["eval_protocol"]["sets"]):
            rows = [e for e in res["eval"] if e["set"] == s]
            j_rand = np.asarray(data["j_random"][s][:m], dtype=np.float64)
            js = np.array([e["j_star"] for e in rows])
            per_set.append(max((js - np.array([e["j_pi"] for e in rows])) / (js - j_rand)))
            base_per_set.append(max((js - np.array([e["j_default"] for e in rows])) / (js - j_rand)))
        assert res["normalised_gap"]["per_set"] == pytest.approx(per_set, rel=1e-12)
        assert res["normalised_gap"]["mean"] == pytest.approx(float(np.mean(per_set)), rel=1e-12)
        assert res["normalised_gap"]["std"] == pytest.approx(float(np.std(per_set)), rel=1e-9, abs=1e-12)
        assert res["baseline"]["normalised_gap"]["per_set"] == pytest.approx(base_per_set, rel=1e-12)
        # the paper's gap is kept exactly as defined beside it
        assert set(res["robustness_gap"]) >= {"mean", "std", "per_set"}


def test_run_identity_names_the_policy(tmp_path) -> None:
    import shutil

    from forgetful.policy import shipped_policy_dir

    a = _cfg().validated()
    copy = tmp_path / "policy"
    shutil.copytree(shipped_policy_dir("pendulum", "g"), copy)
    same = _cfg(policy=str(copy)).validated()
    assert same.policy_digest == a.policy_digest and same.run_id == a.run_id  # same artifact, same run
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["note"] = "retrained"
    (copy / "manifest.json").write_text(json.dumps(manifest))
    other = _cfg(policy=str(copy)).validated()
    assert other.policy_digest != a.policy_digest and other.run_id != a.run_id


def test_a_sweep_varying_only_the_policy_makes_distinct_runs(tmp_path) -> None:
    import shutil

    from forgetful.experiments.sweep import parse_sweep
    from forgetful.policy import shipped_policy_dir

    folders = []
    for name in ("old", "retrained"):
        d = tmp_path / name
        shutil.copytree(shipped_policy_dir("pendulum", "g"), d)
        m = json.loads((d / "manifest.json").read_text())
        m["note"] = name
        (d / "manifest.json").write_text(json.dumps(m))
        folders.append(str(d))
    spec = parse_sweep({"grid": {"env": "pendulum", "features": ["g"], "policy": folders, "seed": [0]}})
    assert len(spec.runs) == 2 and len({c.run_id for c in spec.runs}) == 2
    assert len({c.policy_digest for c in spec.runs}) == 2
