"""Warm starts (`train-policy --init-from`): a training starts from a finished PPO artifact's weights,
its record says which, a warm-started run resumes like any other, and a bad artifact is refused with
one line before anything is written."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from forgetful.policy import PolicyConfig, shipped_policy_dir, train_policy
from forgetful.policy.train import config_from_checkpoint
from test_policy_checkpoint import _assert_same_end, _snapshot, _Stop, _stop_after_first_checkpoint

FORGETFUL = str(Path(sys.executable).with_name("forgetful"))
SMALL_NET = {"net_arch": [32, 32], "activation": "tanh"}
TINY_EVAL = dict(eval_episodes=1, n_eval_sets=1, eval_set_size=2, eval_max_steps=20, progress=False,
                 val_contexts=2)
HP = {"n_envs": 2, "n_steps": 32, "batch_size": 32, "policy_kwargs": SMALL_NET}
ACRO = ("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"))


def _weights(folder: Path) -> dict:
    return load_file(str(folder / "policy.safetensors"))


def _same(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(a[k].shape == b[k].shape and bool((a[k] == b[k]).all()) for k in a)


@pytest.fixture(scope="module")
def an_artifact(tmp_path_factory) -> Path:
    return train_policy(PolicyConfig(*ACRO, tmp_path_factory.mktemp("ws") / "start", algo="ppo", steps=256,
                                     seed=0, overrides=HP, **TINY_EVAL))


def test_a_warm_start_begins_at_the_artifacts_weights(tmp_path, an_artifact):
    """With a learning rate of 0 nothing moves, so the run ends with the artifact's weights exactly;
    the same run without --init-from ends with its own random ones. The starting weights are
    validated at step 0 and score what they scored as the artifact's best."""
    still = dict(algo="ppo", steps=128, seed=0, overrides={**HP, "learning_rate": 0.0}, **TINY_EVAL)
    warm = train_policy(PolicyConfig(*ACRO, tmp_path / "warm", init_from=an_artifact, **still))
    cold = train_policy(PolicyConfig(*ACRO, tmp_path / "cold", **still))
    assert _same(_weights(warm), _weights(an_artifact))
    assert not _same(_weights(cold), _weights(an_artifact))
    m, start = (json.loads((d / "manifest.json").read_text()) for d in (warm, an_artifact))
    assert m["checkpoint"]["history"][0] == [0, start["checkpoint"]["best_return"]]
    rec = m["init_from"]
    assert rec["folder"] == str(an_artifact.resolve()) and rec["steps"] == start["steps"] == 256
    assert rec["sha256"] == hashlib.sha256((an_artifact / "policy.safetensors").read_bytes()).hexdigest()
    assert rec["best_step"] == start["checkpoint"]["best_step"] and rec["context_sampling"] == "authors"
    assert m["steps"] == 128 and "init_from" not in json.loads((cold / "manifest.json").read_text())


def test_a_warm_start_trains_from_there(tmp_path, an_artifact):
    """With a learning rate the weights move, and stay near the artifact's: the final training
    state (the last checkpoint) differs from them by a little, a cold start's by a lot."""
    from forgetful.policy import checkpoint as ck

    run = dict(algo="ppo", steps=128, seed=2, overrides=HP, val_every=64, checkpoint_every=128, **TINY_EVAL)
    warm = train_policy(PolicyConfig(*ACRO, tmp_path / "moved", init_from=an_artifact, **run))
    cold = train_policy(PolicyConfig(*ACRO, tmp_path / "cold", **run))
    start = _weights(an_artifact)

    def distance(folder: Path) -> float:
        t = load_file(str(folder / "checkpoint" / ck.STATE_FILE))
        return max(float((t["params/policy/" + k] - v).abs().max()) for k, v in start.items())
    near, far = distance(warm), distance(cold)
    assert 0 < near < 0.05 < far, (near, far)
    history = json.loads((warm / "manifest.json").read_text())["checkpoint"]["history"]
    assert [s for s, _ in history][:2] == [0, 64]


def test_a_stopped_warm_start_resumes_as_if_never_stopped(tmp_path, monkeypatch, an_artifact):
    common = dict(algo="ppo", steps=192, seed=4, overrides=HP, val_every=64, checkpoint_every=64,
                  init_from=an_artifact, **TINY_EVAL)
    full = train_policy(PolicyConfig(*ACRO, tmp_path / "full", **common))
    with monkeypatch.context() as mp:
        _stop_after_first_checkpoint(mp)
        with pytest.raises(_Stop):
            train_policy(PolicyConfig(*ACRO, tmp_path / "part", **common))
    part = train_policy(config_from_checkpoint(tmp_path / "part" / "checkpoint"))
    _assert_same_end(full, part)
    mf, mp_ = (json.loads((d / "manifest.json").read_text()) for d in (full, part))
    assert mf["init_from"] == mp_["init_from"] and mf["checkpoint"]["history"] == mp_["checkpoint"]["history"]


def test_bad_init_from_is_one_line_exit_2_and_writes_nothing(tmp_path, an_artifact):
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("hello")
    sac = shipped_policy_dir("pendulum", "g,l")
    before = {d: _snapshot(d) for d in (plain, an_artifact, sac)}
    out = tmp_path / "never"
    acro = ["--env", "acrobot", "--features", "LINK_MASS_1,LINK_LENGTH_1", "--algo", "ppo"]
    small = ["--hp", json.dumps(HP)]
    cases = [
        ([*acro, *small, "--init-from", str(plain)], f"--init-from {plain}: {plain} is not a policy folder"),
        (["--env", "mountaincar", "--features", "gravity,force", "--algo", "ppo", *small, "--init-from",
          str(an_artifact)], f"--init-from {an_artifact} is a policy of environment 'acrobot', not 'mountaincar'"),
        (["--env", "acrobot", "--features", "LINK_MASS_1", "--algo", "ppo", *small, "--init-from",
          str(an_artifact)], "is a policy with features 'LINK_MASS_1,LINK_LENGTH_1', not 'LINK_MASS_1'"),
        ([*acro, "--init-from", str(an_artifact)], "has the network {'net_arch': [32, 32]"),
        ([*acro, "--hp", json.dumps({**HP, "normalize": True}), "--init-from", str(an_artifact)],
         "warm starts are for runs without observation normalisation"),
        (["--env", "pendulum", "--features", "g,l", "--algo", "sac", "--init-from", str(sac)],
         "a sac artifact holds its inference network only"),
        (["--env", "pendulum", "--features", "g,l", "--algo", "ppo", "--init-from", str(sac)],
         "is a policy of algorithm 'sac', not 'ppo'"),
    ]
    for args, msg in cases:
        r = subprocess.run([FORGETFUL, "train-policy", *args, "--out", str(out), "--no-progress"],
                           capture_output=True, text=True, timeout=180)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0], (args, r.stderr)
    assert not out.exists()
    assert {d: _snapshot(d) for d in before} == before
