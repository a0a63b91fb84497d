"""Estimator architectures, history features, training, weights (format, manifest checks, versions)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from forgetful.estimator.features import HistoryLayout, OnlineHistory, trajectory_features
from forgetful.estimator.models import ARCHITECTURES, EstimatorSpec, build, count_macs, count_params, describe
from forgetful.estimator.online import EstimatorProvider
from forgetful.estimator.table import WeightsTable
from forgetful.estimator.training import TrainConfig, is_validation, make_example, train_round
from forgetful.estimator.weights import EstimatorIdentity, WeightsError, load_weights, serialise
from forgetful.store import TrajectoryStore, connect

PAPER = {"mlp-wide": (47426, 46976), "mlp-narrow": (8322, 8128), "lstm": (7362, 7616), "gru": (5538, 5760)}


def test_parameter_counts_and_macs_equal_the_papers_table() -> None:
    for row in describe(23, 2):
        assert (row["params"], row["macs"]) == PAPER[row["name"]]


def test_estimators_cli_json() -> None:
    out = subprocess.run([sys.executable, "-m", "forgetful.cli", "estimators", "--json"], check=True,
                         capture_output=True, text=True).stdout
    rows = json.loads(out)
    assert {r["name"]: (r["params"], r["macs"]) for r in rows} == PAPER


def test_unknown_estimator_is_refused() -> None:
    with pytest.raises(Exception, match="unknown estimator 'cnn'.*mlp-wide"):
        EstimatorSpec("cnn", 23, 2)


def _random_episode(rng, T, layout):
    obs = rng.normal(size=(T + 1, layout.obs_dim)).astype(np.float32)
    acts = (rng.integers(layout.act_dim, size=T) if layout.discrete
            else rng.normal(size=(T, layout.act_dim)).astype(np.float32))
    return obs, acts


@pytest.mark.parametrize("discrete", [False, True])
def test_online_history_matches_offline_features(discrete: bool) -> None:
    layout = HistoryLayout(obs_dim=3, act_dim=4 if discrete else 1, k=4, discrete=discrete)
    rng = np.random.default_rng(0)
    obs, acts = _random_episode(rng, 9, layout)
    offline = trajectory_features(layout, obs, acts)
    assert offline.shape == (9, layout.input_dim)
    assert np.all(offline[0, : layout.k * (layout.obs_dim + layout.act_dim)] == 0)  # zero padding
    hist = OnlineHistory(layout, 2)
    hist.reset(np.array([True, True]))
    for t in range(9):
        f = hist.features(np.stack([obs[t], obs[t]]))
        assert np.array_equal(f[0], offline[t])
        hist.push(np.stack([acts[t], acts[t]]))
    # a reset slot starts from zeros again, the other keeps its window
    hist.reset(np.array([True, False]))
    f = hist.features(np.stack([obs[0], obs[0]]))
    assert np.array_equal(f[0], offline[0]) and not np.array_equal(f[1], offline[0])


def test_recurrent_step_equals_sequence_forward_and_resets() -> None:
    torch.manual_seed(0)
    for arch in ("lstm", "gru"):
        layout = HistoryLayout(3, 1, 2, False)
        model = build(EstimatorSpec(arch, layout.input_dim, 2))
        rng = np.random.default_rng(1)
        obs, acts = _random_episode(rng, 6, layout)
        x = trajectory_features(layout, obs, acts)
        with torch.no_grad():
            seq = model(torch.from_numpy(x)[None])[0].numpy()
        prov = EstimatorProvider(model, layout, 1)
        for ep in range(2):  # the second episode must not inherit the first one's state
            prov.reset(np.array([True]), obs[:1])
            for t in range(6):
                y = prov.estimate(obs[t:t + 1])
                prov.observe(acts[t:t + 1])
                np.testing.assert_allclose(y[0], seq[t], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_training_beats_predict_the_mean(arch: str) -> None:
    """The context is readable from the dynamics (x_{t+1} = 0.5 x_t + a_t + c): training must find it."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    layout = HistoryLayout(obs_dim=1, act_dim=1, k=2, discrete=False)
    exs = []
    for i in range(120):
        c = rng.uniform(0.5, 1.5)
        a = rng.uniform(-1, 1, size=(30, 1)).astype(np.float32)
        x = np.zeros((31, 1), np.float32)
        for t in range(30):
            x[t + 1] = 0.5 * x[t] + a[t] + c
        exs.append(make_example(layout, x, a, np.array([c], np.float32)))
    model = build(EstimatorSpec(arch, layout.input_dim, 1))
    cfg = TrainConfig.for_arch(arch, max_epochs=20, min_epochs=20)
    rep = train_round(model, model.__class__.__name__ == "RecurrentEstimator", exs[:96], exs[96:], cfg, 0)
    assert rep.val_loss is not None and rep.val_loss < 0.25 * rep.val_loss_predict_mean
    assert rep.samples_processed > 0 and rep.epochs >= 1


def test_validation_split_is_stable_and_near_its_fraction() -> None:
    ids = [f"r1-a0-e{i}" for i in range(2000)]
    a = [is_validation(i, 3, 0.2) for i in ids]
    assert a == [is_validation(i, 3, 0.2) for i in ids]
    assert 0.17 < np.mean(a) < 0.23


@pytest.fixture()
def store():
    client, embedded = connect()
    yield TrajectoryStore(client, "weights-test", seed=0)
    client.close()
    embedded.stop()


def _ident(arch="mlp-narrow", run="weights-test", features=("g",)):
    layout = HistoryLayout(3, 1, 4, False)
    return EstimatorIdentity(run, EstimatorSpec(arch, layout.input_dim, len(features)), layout, "pendulum",
                             features, (10.0,) * len(features))


def test_weights_roundtrip_and_refusals(store) -> None:
    ident = _ident()
    model = build(ident.spec)
    manifest, blob = serialise(model, ident, version=1, round_=1, train_loss=0.1, val_loss=0.2)
    other, m = load_weights(manifest, blob, ident)
    assert m.version == 1 and m.format == "safetensors"
    for a, b in zip(model.state_dict().values(), other.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(WeightsError, match="estimator='mlp-narrow'"):
        load_weights(manifest, blob, _ident("mlp-wide"))
    with pytest.raises(WeightsError, match="features"):
        load_weights(manifest, blob, _ident(features=("l",)))
    with pytest.raises(WeightsError, match="digest"):
        load_weights(manifest, blob[:-1] + b"x", ident)
    import pickle

    evil = pickle.dumps({"x": 1})
    m2 = serialise(model, ident, 1, 1)[0]
    with pytest.raises(WeightsError):
        # a pickle blob with a manifest that claims it: refused as not-safetensors/digest, never unpickled
        load_weights(m2, evil, ident)
    with pytest.raises(WeightsError, match="does not decode"):
        load_weights(b"\xff\xff garbage", blob, ident)


def test_weights_versions_move_forward_only(store) -> None:
    ident = _ident()
    table = WeightsTable(store)
    model = build(ident.spec)
    m1, b1 = serialise(model, ident, 1, 1)
    assert table.publish(1, m1, b1) is True
    assert table.publish(1, m1, b1) is False  # identical re-publish after a restart: a no-op
    m3, b3 = serialise(model, ident, 3, 3)
    with pytest.raises(WeightsError, match="skip"):
        table.publish(3, m3, b3)
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    m1b, b1b = serialise(model, ident, 1, 1)
    with pytest.raises(WeightsError, match="already published"):
        table.publish(1, m1b, b1b)
    assert table.latest_version() == 1
    with pytest.raises(WeightsError, match="not published"):
        table.get(2)
