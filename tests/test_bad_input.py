"""Bad input everywhere: one line naming the value, exit 2, no traceback, nothing stored damaged.

The commands run in-process through ``forgetful.cli.main`` (the real entry point: parsing, the
ForgetfulError-to-exit-2 mapping), against real Redis servers; a few also run as subprocesses to
show the user-facing output. A store with a first run's data in it (trajectories, a round
boundary, published weights) is snapshotted before and compared after every bad command.
"""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
import sys

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings

from faultkit import pendulum_policy, spec_bounds, store_snapshot
from forgetful.errors import ForgetfulError
from forgetful.estimator.models import EstimatorSpec, build
from forgetful.estimator.table import WeightsTable
from forgetful.estimator.weights import WeightsError, load_weights, parse_manifest, serialise
from forgetful.store import (CorruptEntry, Deletion, EmbeddedRedis, TrajectorySchema, TrajectoryStore, connect,
                             decode, encode)
from forgetful.store.deletion import plan_deletion
from forgetful.store.testing import make_trajectory

PASSWORD = "s3cret-pw"
FIRST = "first-run"


@pytest.fixture(scope="module")
def server():
    """A password-protected server holding a first run: trajectories, a boundary, weights v1."""
    pdir, feats = pendulum_policy()
    with EmbeddedRedis(tcp=True, password=PASSWORD) as s:
        from forgetful.estimator.training import TrainConfig
        from forgetful.learner.learner import Learner, LearnerConfig
        from forgetful.policy import UniversalPolicy
        from forgetful.rollout.worker import RolloutWorker, WorkerConfig

        url = f"redis://:{PASSWORD}@127.0.0.1:{s.port}"
        pol = UniversalPolicy.load(pdir)
        client, _ = connect(url)
        store = TrajectoryStore(client, FIRST, seed=0)
        store.declare_schema(TrajectorySchema("pendulum", feats, (pol.state_dim,), "float32", (1,), "float32"))
        w = RolloutWorker(WorkerConfig(run_id=FIRST, actor=0, env="pendulum", features=feats, policy_dir=str(pdir),
                                       estimator="mlp-narrow", num_envs=2), url, pol.train_contexts().values)
        w.collect(1, 600)
        learner = Learner(LearnerConfig(FIRST, 0, Deletion.random(0.8), TrainConfig(max_epochs=1)), w.ident, url)
        learner.train(1)
        store.end_round(1, Deletion.random(0.8))
        learner.close()
        w.close()
        snap = store_snapshot(client, FIRST)
        assert len(snap) >= 5
        yield {"server": s, "url": url, "client": client, "snap": snap, "policy": pdir, "features": feats,
               "ident": w.ident}
        client.close()


def cli(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """Run ``forgetful ARGS`` in-process; (exit code, stdout, stderr)."""
    import forgetful.cli as fcli

    monkeypatch.delenv("FORGETFUL_REDIS_URL", raising=False)
    monkeypatch.delenv("FORGETFUL_REDIS_PASSWORD", raising=False)
    monkeypatch.setattr(sys, "argv", ["forgetful", *args])
    code = 0
    try:
        fcli.main()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code: int, err: str, needle: str) -> None:
    lines = [x for x in err.strip().splitlines() if x.strip()]
    assert code == 2, (code, err)
    assert "Traceback" not in err and len(lines) == 1, err
    assert needle in lines[0], (needle, lines[0])


def _run(*extra: str) -> list[str]:
    return ["run", "--rounds", "1", "--samples-per-round", "200", "--actors", "1", "--quiet", *extra]


RUN_CASES = [
    (["--alpha", "1.5"], "alpha=1.5"),
    (["--alpha", "0"], "alpha=0.0"),
    (["--alpha", "-0.2"], "alpha=-0.2"),
    (["--alpha", "nan"], "alpha=nan"),
    (["--rounds", "0"], "rounds=0"),
    (["--rounds", "-3"], "rounds=-3"),
    (["--samples-per-round", "0"], "samples-per-round=0"),
    (["--actors", "0"], "actors=0"),
    (["--envs-per-actor", "-1"], "envs-per-actor=-1"),
    (["--eval-episodes", "0"], "eval-episodes=0"),
    (["--env", "nope"], "'nope'"),
    (["--features", "zz"], "'zz'"),
    (["--estimator", "cnn"], "'cnn'"),
    (["--deletion", "lifo"], "'lifo'"),
    (["--appendfsync", "sometimes"], "'sometimes'"),
    (["--redis", "redis://127.0.0.1:1/0"], "127.0.0.1:1"),
    (["--redis", "http://127.0.0.1:6379"], "http://127.0.0.1:6379"),
]


@pytest.mark.parametrize("args, needle", RUN_CASES, ids=[" ".join(a) for a, _ in RUN_CASES])
def test_run_bad_values(args, needle, server, monkeypatch, capsys, tmp_path) -> None:
    full = _run("--out", str(tmp_path / "o"), "--policy", str(server["policy"]), "--features",
                ",".join(server["features"]), *args)
    if "--redis" not in args:
        full += ["--redis", server["url"]]
    code, _, err = cli(monkeypatch, capsys, *full)
    _one_line_error(code, err, needle)
    assert not (tmp_path / "o" / "result.json").exists()


def test_run_wrong_password_names_server_not_password(server, monkeypatch, capsys, tmp_path) -> None:
    url = f"redis://:wrong-pw@127.0.0.1:{server['server'].port}"
    code, _, err = cli(monkeypatch, capsys, *_run("--out", str(tmp_path), "--redis", url))
    _one_line_error(code, err, f"127.0.0.1:{server['server'].port}")
    assert "wrong-pw" not in err
    url = f"redis://127.0.0.1:{server['server'].port}"  # no password at all
    code, _, err = cli(monkeypatch, capsys, "store", "stats", "--redis", url)
    _one_line_error(code, err, "credentials")


def test_run_into_an_existing_run_id_is_refused(server, monkeypatch, capsys, tmp_path) -> None:
    """A valid command aimed at a run id the store already holds: refused before anything is written."""
    code, _, err = cli(monkeypatch, capsys, *_run("--out", str(tmp_path), "--redis", server["url"], "--policy",
                                                  str(server["policy"]), "--features", ",".join(server["features"]),
                                                  "--run-id", FIRST))
    _one_line_error(code, err, FIRST)


def test_policy_of_another_environment_is_refused(server, monkeypatch, capsys, tmp_path) -> None:
    code, _, err = cli(monkeypatch, capsys, *_run("--out", str(tmp_path), "--env", "acrobot", "--features",
                                                  "LINK_MASS_1", "--policy", str(server["policy"]),
                                                  "--redis", server["url"]))
    _one_line_error(code, err, "is for env 'pendulum'")


def test_policy_with_contexts_out_of_bounds_is_refused(server, monkeypatch, capsys, tmp_path) -> None:
    """An artifact whose training contexts leave the feature's bounds (hand-edited, or another env's)."""
    bad = tmp_path / "pol"
    shutil.copytree(server["policy"], bad)
    f = bad / "train_contexts.json"
    data = json.loads(f.read_text())
    lo, hi = spec_bounds("pendulum", server["features"][0])
    out_of_bounds = hi * 10 + 1

    def poison(node):
        # The first number in the contexts' values becomes out of bounds, wherever the layout keeps it.
        if isinstance(node, dict):
            for k in ("values", "contexts"):
                if k in node:
                    return poison(node[k])
            for v in node.values():
                if poison(v):
                    return True
        if isinstance(node, list) and node:
            if isinstance(node[0], (int, float)):
                node[0] = out_of_bounds
                return True
            return poison(node[0])
        return False

    assert poison(data)
    f.write_text(json.dumps(data))
    code, _, err = cli(monkeypatch, capsys, *_run("--out", str(tmp_path / "o"), "--policy", str(bad), "--features",
                                                  ",".join(server["features"]), "--redis", server["url"]))
    _one_line_error(code, err, "outside the bounds")
    assert f"{out_of_bounds:g}" in err or str(out_of_bounds) in err, err


def test_resume_of_nothing_is_refused(monkeypatch, capsys, tmp_path) -> None:
    code, _, err = cli(monkeypatch, capsys, "run", "--resume", str(tmp_path / "nothing"))
    _one_line_error(code, err, "nothing")


STORE_CASES = [
    (["--redis", "redis://127.0.0.1:1"], "127.0.0.1:1"),
    (["--redis", "ftp://x"], "ftp://x"),
    (["--run", "no-such-run"], "no-such-run"),
]


@pytest.mark.parametrize("args, needle", STORE_CASES, ids=[" ".join(a) for a, _ in STORE_CASES])
def test_store_stats_bad_values(args, needle, server, monkeypatch, capsys) -> None:
    full = ["store", "stats", *args] + ([] if "--redis" in args else ["--redis", server["url"]])
    code, _, err = cli(monkeypatch, capsys, *full)
    _one_line_error(code, err, needle)


OTHER_CASES = [
    (["estimators", "--input-dim", "0"], "--input-dim 0"),
    (["estimators", "--output-dim", "-2"], "--output-dim -2"),
    (["train-policy", "--env", "nope", "--features", "g", "--out", "OUT"], "'nope'"),
    (["train-policy", "--env", "pendulum", "--features", "zz", "--out", "OUT"], "'zz'"),
    (["train-policy", "--env", "pendulum", "--features", "g", "--out", "OUT", "--steps", "0"], "0"),
    (["train-policy", "--env", "pendulum", "--features", "g", "--out", "OUT", "--hp", "[1]"], "[1]"),
    (["theory", "ridge", "--n", "1"], "1"),
    (["theory", "ridge", "--lambda", "-1"], "-1"),
    (["theory", "ridge", "--sigma", "-0.5"], "-0.5"),
]


@pytest.mark.parametrize("args, needle", OTHER_CASES, ids=[" ".join(a) for a, _ in OTHER_CASES])
def test_other_commands_bad_values(args, needle, monkeypatch, capsys, tmp_path) -> None:
    args = [str(tmp_path / "p") if a == "OUT" else a for a in args]
    code, _, err = cli(monkeypatch, capsys, *args)
    _one_line_error(code, err, needle)
    assert not (tmp_path / "p" / "manifest.json").exists()


def test_subprocess_output_is_one_line(server, tmp_path) -> None:
    """The real console script: one line on stderr, exit 2, the password never printed."""
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "store", "stats", "--redis",
                        f"redis://:wrong-pw@127.0.0.1:{server['server'].port}"],
                       capture_output=True, text=True, timeout=120)
    _one_line_error(p.returncode, p.stderr, "refused the credentials")
    assert "wrong-pw" not in p.stderr


def test_nothing_stored_was_damaged(server) -> None:
    """After every bad command above against this server, the first run's keys are unchanged."""
    assert store_snapshot(server["client"], FIRST) == server["snap"]


# -- weights ---------------------------------------------------------------------------------
def _ident_and_model(server):
    ident = server["ident"]
    return ident, build(ident.spec)


def test_weights_of_another_architecture_are_refused(server) -> None:
    from dataclasses import replace

    ident, model = _ident_and_model(server)
    wide_ident = replace(ident, spec=EstimatorSpec("mlp-wide", ident.spec.input_dim, ident.spec.output_dim))
    manifest, blob = serialise(build(wide_ident.spec), wide_ident, version=1, round_=1)
    with pytest.raises(WeightsError, match="estimator"):
        load_weights(manifest, blob, ident, model)
    # Same manifest fields as this model but tensors of other shapes (a forged manifest).
    m = parse_manifest(serialise(model, ident, version=1, round_=1)[0])
    from safetensors.torch import save

    import hashlib

    other = save({k: torch.zeros(*(d + 1 for d in v.shape)) for k, v in model.state_dict().items()})
    m.sha256, m.size_bytes = hashlib.sha256(other).hexdigest(), len(other)
    with pytest.raises(WeightsError, match="do not match"):
        load_weights(m.SerializeToString(), other, ident, model)


@pytest.mark.parametrize("kind", ["random", "torch-save", "truncated"])
def test_weights_that_are_not_safetensors_are_refused(server, kind, tmp_path) -> None:
    import hashlib
    import io

    ident, model = _ident_and_model(server)
    manifest, good = serialise(model, ident, version=1, round_=1)
    if kind == "random":
        blob = np.random.default_rng(0).bytes(4096)
    elif kind == "truncated":
        blob = good[: len(good) // 2]
    else:
        buf = io.BytesIO()
        torch.save(model.state_dict(), buf)
        blob = buf.getvalue()
    m = parse_manifest(manifest)
    # Unchanged manifest: the digest refuses it. Digest forged to match: the format refuses it.
    with pytest.raises(WeightsError):
        load_weights(manifest, blob, ident, model)
    m.sha256, m.size_bytes = hashlib.sha256(blob).hexdigest(), len(blob)
    with pytest.raises(WeightsError, match="not safetensors|do not match"):
        load_weights(m.SerializeToString(), blob, ident, model)


def test_manifest_that_does_not_decode_is_refused(server) -> None:
    ident, model = _ident_and_model(server)
    with pytest.raises(WeightsError):
        load_weights(b"\xff\xfe garbage", b"", ident, model)
    store = TrajectoryStore(server["client"], "weights-probe")
    with pytest.raises(WeightsError):
        WeightsTable(store).publish(1, b"\xff\xfe garbage", b"")


# -- property tests the store tests do not have ---------------------------------------------
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2048))
def test_decode_never_fails_other_than_corrupt_entry(data) -> None:
    """Arbitrary bytes decode to a trajectory or raise CorruptEntry: no other exception escapes."""
    try:
        t = decode(data)
    except CorruptEntry:
        return
    assert len(t.observations) == len(t.actions) + 1


_GOOD = encode(make_trajectory(T=7))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, len(_GOOD) - 1), st.integers(0, 255)), min_size=1, max_size=8),
       st.integers(0, len(_GOOD)))
def test_mutated_encodings_are_refused_or_consistent(edits, cut) -> None:
    """Flipped bytes and truncations of a real encoding: CorruptEntry, or a self-consistent value
    (which the store's schema and id checks then judge)."""
    b = bytearray(_GOOD)
    for pos, val in edits:
        b[pos] = val
    for data in (bytes(b), _GOOD[:cut]):
        try:
            t = decode(data)
        except CorruptEntry:
            continue
        assert len(t.observations) == len(t.actions) + 1 and t.rewards.shape == (len(t.actions),)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 5), st.integers(1, 300)), max_size=60),
       st.sampled_from(["random", "stale", "uniform", "none"]), st.floats(0.01, 1.0), st.integers(0, 2**32),
       st.integers(1, 50))
def test_deletion_plan_properties(members, name, alpha, seed, round_) -> None:
    """Any store contents: random and stale delete exactly round((1-alpha) N) distinct stored ids,
    stale the oldest ones; uniform and none delete nothing; the same inputs give the same plan."""
    rows = [(f"r{r}-a0-e{i}", r, t) for i, (r, t) in enumerate(members)]
    d = Deletion.parse(name, alpha if name != "none" else 1.0)
    plan = plan_deletion(rows, d, seed, round_)
    assert plan == plan_deletion(list(rows), d, seed, round_)
    assert len(set(plan)) == len(plan) and set(plan) <= {r[0] for r in rows}
    if name in ("uniform", "none"):
        assert plan == []
        return
    assert len(plan) == d.delete_count(len(rows))
    if name == "stale" and plan:
        kept_rounds = [r for i, r, _ in rows if i not in set(plan)]
        del_rounds = [r for i, r, _ in rows if i in set(plan)]
        assert not kept_rounds or max(del_rounds) <= min(kept_rounds), (del_rounds, kept_rounds)


def test_pickled_trajectory_list_is_not_a_trajectory(tmp_path) -> None:
    """A pickle stream of real trajectories is refused as such (never unpickled)."""
    data = pickle.dumps([make_trajectory()])
    with pytest.raises(CorruptEntry, match="pickle"):
        decode(data)


def test_bad_input_errors_are_forgetful_errors() -> None:
    assert issubclass(WeightsError, ForgetfulError) and issubclass(CorruptEntry, ForgetfulError)
