"""The two deletion rules beyond the paper's: age-weighted (soft) and adaptive; and the run's
deletion declared once on the store. Real Redis; the end-to-end runs on a real local Ray cluster."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from forgetful.errors import ForgetfulError
from forgetful.estimator.training import weighted_batches
from forgetful.runtime.config import RunConfig
from forgetful.runtime.coordinator import Run
from forgetful.store import Deletion, StoreError, TrajectorySchema, TrajectoryStore, connect
from forgetful.store.testing import make_round


@pytest.fixture(scope="module")
def client():
    c, emb = connect()
    yield c
    c.close()
    emb.stop()


def _store(client, run_id, seed=0):
    s = TrajectoryStore(client, run_id, seed=seed)
    s.declare_schema(TrajectorySchema.of(make_round(run_id, 1, 1)[0]))
    return s


def test_age_weighted_draws_each_round_in_proportion_to_alpha_to_its_age() -> None:
    """Expected per-round weight = alpha^age (relative to the newest round), within sampling error."""
    alpha, sizes = 0.8, [40, 55, 50, 45]  # rounds 1..4, trained in round 4
    d = Deletion.age_weighted(alpha)
    origin = np.repeat(np.arange(1, 5), sizes)
    w = torch.tensor([d.age_weight(4 - r) for r in origin], dtype=torch.float64)
    draws = weighted_batches(w, 64, 4000, torch.Generator().manual_seed(7)).flatten().numpy()
    counts = np.bincount(origin[draws], minlength=5)[1:]
    n = len(draws)
    expect_share = np.array([alpha ** (4 - r) * sizes[r - 1] for r in range(1, 5)])
    expect_share /= expect_share.sum()
    sigma = np.sqrt(n * expect_share * (1 - expect_share))
    assert np.all(np.abs(counts - n * expect_share) < 4 * sigma), (counts, n * expect_share)
    per_traj = counts / np.array(sizes)
    assert per_traj / per_traj[-1] == pytest.approx([alpha ** 3, alpha ** 2, alpha, 1.0], rel=0.05)


def test_age_weighted_and_adaptive_at_the_store(client) -> None:
    s = _store(client, "soft")
    s.declare_deletion(Deletion.age_weighted(0.5))
    s.add(make_round("soft", 1, 40))
    rep = s.end_round(1)  # the declared rule: deletes nothing
    assert rep.deleted == 0 and rep.strategy == "age-weighted" and s.count() == 40
    assert s.stats()["deletion"] == "age-weighted(0.5)"
    a = _store(client, "adapt")
    declared = a.declare_deletion(Deletion.adaptive([0.5, 0.8, 1.0]))
    a.add(make_round("adapt", 1, 40))
    with pytest.raises(StoreError, match="chosen alpha"):
        a.end_round(1)
    with pytest.raises(ForgetfulError, match="not one of"):
        declared.chosen(0.9)
    rep = a.end_round(1, declared.chosen(0.5))  # random deletion at the chosen alpha
    assert rep.strategy == "adaptive" and rep.alpha == 0.5 and rep.deleted == 20 and a.count() == 20


def test_the_store_refuses_a_second_deletion_for_the_same_run(client) -> None:
    s = _store(client, "declared")
    s.declare_deletion(Deletion.random(0.8))
    s.declare_deletion(Deletion.random(0.8))  # the same again: fine
    other = TrajectoryStore(client, "declared")  # another process attaching
    with pytest.raises(StoreError, match=r"declared with deletion random\(0.8\), not stale\(0.8\)"):
        other.declare_deletion(Deletion.stale(0.8))
    s.add(make_round("declared", 1, 10))
    with pytest.raises(StoreError, match="declared with deletion"):
        other.end_round(1, Deletion.random(0.5))
    with pytest.raises(StoreError, match="declared with deletion"):
        other.training_set(1, Deletion.uniform(0.8))
    assert other.end_round(1).deleted == 2  # omitted: the declared random(0.8)
    assert other.declared_deletion() == Deletion.random(0.8)


def _cfg(**kw) -> RunConfig:
    base = dict(env="pendulum", features=("g",), estimator="mlp-narrow", rounds=3, samples_per_round=2000, seed=0,
                actors=2, envs_per_actor=4, eval_contexts_per_set=3, train_steps=30, deployment_steps=400)
    base.update(kw)
    return RunConfig(**base)


def test_age_weighted_run_deletes_nothing_and_trains_the_fixed_amount(ray_cluster, tmp_path) -> None:
    res = Run(_cfg(deletion="age-weighted", alpha=0.5), tmp_path).execute()
    assert res["config"]["deletion"] == "age-weighted"
    assert all(r["deleted_trajectories"] == 0 for r in res["rounds"])
    assert [r["gradient_steps"] for r in res["rounds"]] == [30, 30, 30]
    assert res["rounds"][-1]["store_trajectories"] == sum(r["collected_trajectories"] for r in res["rounds"])


@pytest.mark.parametrize("arch", ["mlp-narrow", "lstm"])
def test_adaptive_candidates_trained_together_score_as_trained_one_by_one(arch: str) -> None:
    """choose_alpha under fixed steps (recurrent candidates trained together, one compiled call per
    chunk for all alphas; MLP candidates compiled one by one): the same losses and choice as the
    eager loop training each in turn."""
    from forgetful.estimator.features import HistoryLayout
    from forgetful.estimator.fused import jax_available
    from forgetful.estimator.models import EstimatorSpec, build
    from forgetful.estimator.training import TrainConfig, make_example
    from forgetful.learner.adaptive import choose_alpha

    if not jax_available():
        pytest.skip("jax is not installed (the candidates are trained one by one)")
    layout = HistoryLayout(3, 1, 2, False)
    stored = [t for r in (1, 2, 3) for t in make_round("ad", r, 24, T=40 + 5 * r)]
    spec = EstimatorSpec(arch, layout.input_dim, 2)
    torch.manual_seed(0)
    start = build(spec).state_dict()

    def example(t):
        return make_example(layout, t.observations, t.actions, t.context / 2.0)

    choices = {}
    for backend in ("auto", "eager"):
        cfg = TrainConfig(batch_size=2 if spec.recurrent else 64, steps=20, val_fraction=0.0,
                          protocol="fixed-steps", backend=backend)
        choices[backend] = choose_alpha(Deletion.adaptive([0.5, 0.8, 1.0]), stored, 3, 7, spec, start, cfg,
                                        example, round_seed=3007)
    a, e = choices["auto"], choices["eager"]
    assert set(a.losses) == set(e.losses) == {0.5, 0.8, 1.0} and a.held_out == e.held_out
    for alpha in e.losses:
        assert a.losses[alpha] == pytest.approx(e.losses[alpha], rel=1e-4)
    assert len(set(e.losses.values())) == 3  # the candidates differ: the comparison is not of one model
    assert a.alpha == e.alpha


def test_adaptive_chooses_from_store_data_only(ray_cluster, tmp_path) -> None:
    """Planted evaluation contexts (all at one extreme) change nothing of the choice."""
    from forgetful.policy import shipped_policy_dir

    planted = tmp_path / "planted-policy"
    shutil.copytree(shipped_policy_dir("pendulum", "g"), planted)
    sets = json.loads((planted / "eval_contexts.json").read_text())
    lo = min(v[0] for st in sets for v in st["values"])
    for st in sets:  # every evaluation context at the lightest gravity of the sets
        st["values"] = [[lo] for _ in st["values"]]
    (planted / "eval_contexts.json").write_text(json.dumps(sets))
    runs = [Run(_cfg(deletion="adaptive", alpha_set=(0.5, 0.8, 1.0), policy=p), tmp_path / name).execute()
            for name, p in (("shipped", ""), ("planted", str(planted)))]
    a, b = runs
    assert a["config"]["alpha_set"] == [0.5, 0.8, 1.0] and a["config"]["alpha"] == 1.0
    for ra, rb in zip(a["rounds"], b["rounds"]):
        assert ra["alpha_chosen"] in (0.5, 0.8, 1.0)
        assert ra["alpha_chosen"] == rb["alpha_chosen"] and ra["alpha_losses"] == rb["alpha_losses"]
        assert set(ra["alpha_losses"]) == {"0.5", "0.8", "1.0"}
        # the boundary deleted what random deletion at the chosen alpha deletes
        assert ra["deleted_trajectories"] == int(np.floor((1 - ra["alpha_chosen"]) * ra["store_trajectories"] + 0.5))
    assert [e["context"] for e in a["eval"]] != [e["context"] for e in b["eval"]]  # the planted sets were used

