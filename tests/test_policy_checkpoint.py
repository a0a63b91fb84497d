"""Resumable policy training: a run stopped after a checkpoint and resumed ends where an uninterrupted
run of the same seed ends (every tensor, every counter), and bad --resume input is refused cleanly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file

from forgetful.errors import ForgetfulError
from forgetful.policy import PolicyConfig, train_policy
from forgetful.policy import checkpoint as ck
from forgetful.policy.train import config_from_checkpoint

FORGETFUL = str(Path(sys.executable).with_name("forgetful"))
SMALL_NET = {"net_arch": [32, 32], "activation": "relu"}
TINY_EVAL = dict(eval_episodes=1, n_eval_sets=1, eval_set_size=2, eval_max_steps=20, progress=False,
                 val_contexts=2)


def _tensors(folder: Path) -> dict:
    return load_file(str(folder / "checkpoint" / ck.STATE_FILE))


def _assert_same_end(a: Path, b: Path) -> None:
    """Two finished runs: identical final checkpoints (weights, optimisers, buffers, RNGs, counters),
    identical shipped weights and identical J* tables."""
    ta, tb = _tensors(a), _tensors(b)
    assert set(ta) == set(tb)
    differ = [k for k in ta if ta[k].shape != tb[k].shape or not bool((ta[k] == tb[k]).all())]
    assert differ == []
    ma = json.loads((a / "checkpoint" / ck.META_FILE).read_text())
    mb = json.loads((b / "checkpoint" / ck.META_FILE).read_text())
    assert ma["algorithm_state"] == mb["algorithm_state"] and ma["validation"] == mb["validation"]
    assert ma["num_timesteps"] == mb["num_timesteps"]
    wa, wb = load_file(str(a / "policy.safetensors")), load_file(str(b / "policy.safetensors"))
    assert all(bool((wa[k] == wb[k]).all()) for k in wa) and set(wa) == set(wb)
    ja, jb = (json.loads((d / "j_star.json").read_text()) for d in (a, b))
    assert ja["j_star"] == jb["j_star"] and ja["summary"] == jb["summary"]


class _Stop(Exception):
    pass


def _stop_after_first_checkpoint(monkeypatch):
    """Interrupt a run the moment its first checkpoint is on disk (as a kill right after it would)."""
    real = ck.write_checkpoint
    written = []

    def write_then_stop(folder, meta, tensors):
        real(folder, meta, tensors)
        written.append(meta["num_timesteps"])
        raise _Stop
    monkeypatch.setattr(ck, "write_checkpoint", write_then_stop)
    return written


@pytest.mark.parametrize("env,feats,algo,hp,steps,every", [
    ("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"), "ppo",
     {"n_envs": 2, "n_steps": 32, "batch_size": 32, "policy_kwargs": SMALL_NET}, 256, 64),
    ("mountaincar", ("gravity", "force"), "dqn",
     {"learning_starts": 50, "train_freq": 4, "gradient_steps": 2, "target_update_interval": 40,
      "batch_size": 16, "policy_kwargs": SMALL_NET}, 300, 100),
    ("pendulum", ("g",), "sac", {"learning_starts": 50, "batch_size": 16, "policy_kwargs": SMALL_NET}, 200, 80),
    # with VecNormalize (rl-zoo's normalize: true): its statistics and return accumulator resume too
    ("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"), "ppo",
     {"n_envs": 2, "n_steps": 32, "batch_size": 32, "policy_kwargs": SMALL_NET, "normalize": True}, 256, 64),
    ("mountaincar", ("gravity", "force"), "dqn",
     {"learning_starts": 50, "train_freq": 4, "gradient_steps": 2, "target_update_interval": 40,
      "batch_size": 16, "policy_kwargs": SMALL_NET, "normalize": {"norm_reward": True, "clip_obs": 5.0}}, 300, 100),
    # linear schedules (rl-zoo's lin_<start>): a function of the whole run's progress, resumed parts included
    ("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"), "ppo",
     {"n_envs": 2, "n_steps": 32, "batch_size": 32, "policy_kwargs": SMALL_NET, "learning_rate": "lin_1e-3",
      "clip_range": "lin_0.2"}, 256, 64),
], ids=["ppo-acrobot", "dqn-mountaincar", "sac-pendulum", "ppo-acrobot-normalize", "dqn-mountaincar-normalize",
        "ppo-acrobot-schedules"])
def test_stopped_and_resumed_equals_uninterrupted(tmp_path, monkeypatch, env, feats, algo, hp, steps, every):
    common = dict(algo=algo, steps=steps, seed=5, overrides=hp, val_every=every, checkpoint_every=every,
                  **TINY_EVAL)
    full = train_policy(PolicyConfig(env, feats, tmp_path / "full", **common))
    with monkeypatch.context() as m:
        written = _stop_after_first_checkpoint(m)
        with pytest.raises(_Stop):
            train_policy(PolicyConfig(env, feats, tmp_path / "part", **common))
    assert 0 < written[0] < steps  # stopped part-way
    assert not (tmp_path / "part" / "manifest.json").exists()
    part = train_policy(config_from_checkpoint(tmp_path / "part" / "checkpoint"))
    _assert_same_end(full, part)
    parts = json.loads((part / "manifest.json").read_text())["training_parts"]
    assert [p["from_step"] for p in parts] == [0, written[0]] and parts[-1]["envs_restarted"] == []
    if "normalize" in hp:  # the same statistics: every observation counted once, none twice at the resume
        vn = ck.read_checkpoint_meta(part / "checkpoint")["algorithm_state"]["vec_normalize"]
        n_envs = hp.get("n_envs", 1)
        assert vn["obs_rms"]["count"] == vn["ret_rms"]["count"] + n_envs == steps + n_envs + 1e-4
        t = _tensors(part)
        assert {"vec_normalize/obs_rms/mean", "vec_normalize/obs_rms/var", "vec_normalize/ret_rms/var",
                "vec_normalize/returns", "vec_normalize/old_obs", "last_original_obs"} <= set(t)
        w = load_file(str(part / "policy.safetensors"))
        assert {"obs_norm/mean", "obs_norm/var", "obs_norm/count"} <= set(w)


def test_killed_cli_run_resumes_bit_identically(tmp_path):
    """The real thing: `forgetful train-policy --checkpoint-every` killed with SIGKILL, then `--resume`."""
    args = ["train-policy", "--env", "pendulum", "--features", "g,l", "--steps", "400", "--seed", "3",
            "--hp", json.dumps({"learning_starts": 100, "batch_size": 32, "policy_kwargs": SMALL_NET}),
            "--val-every", "100", "--checkpoint-every", "100", "--eval-episodes", "1", "--eval-sets", "1",
            "--eval-set-size", "2", "--eval-max-steps", "20", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([FORGETFUL, *args, "--out", str(tmp_path / "full")], capture_output=True, text=True,
                       timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    proc = subprocess.Popen([FORGETFUL, *args, "--out", str(tmp_path / "part")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    meta = tmp_path / "part" / "checkpoint" / ck.META_FILE
    t0 = time.time()
    while not meta.exists() and proc.poll() is None and time.time() - t0 < 240:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = json.loads(meta.read_text())["num_timesteps"]
    assert done < 400 and not (tmp_path / "part" / "manifest.json").exists()
    r = subprocess.run([FORGETFUL, "train-policy", "--resume", str(tmp_path / "part" / "checkpoint"), "--no-progress"],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    _assert_same_end(tmp_path / "full", tmp_path / "part")
    m = json.loads((tmp_path / "part" / "manifest.json").read_text())
    assert m["command"].endswith("--out " + str(tmp_path / "part")) and "--resume" in m["resume_commands"][0]


def test_box2d_resume_restarts_episodes_but_restores_the_rest(tmp_path, monkeypatch):
    """LunarLander's Box2D world cannot be written down: a resumed run starts new episodes in every env
    copy (recorded as envs_restarted). Everything else (weights, optimiser, RNGs, counters, context
    draws) is restored exactly: loading a checkpoint and writing it again gives the same bytes."""
    common = dict(algo="ppo", steps=128, seed=1, val_every=64, checkpoint_every=64,
                  overrides={"n_envs": 2, "n_steps": 32, "batch_size": 32, "policy_kwargs": SMALL_NET},
                  **TINY_EVAL)
    with monkeypatch.context() as m:
        _stop_after_first_checkpoint(m)
        with pytest.raises(_Stop):
            train_policy(PolicyConfig("lunarlander", ("GRAVITY_X", "GRAVITY_Y"), tmp_path / "ll", **common))
    folder = tmp_path / "ll" / "checkpoint"
    meta = ck.read_checkpoint_meta(folder)
    assert all(e["episode"] is None for e in meta["algorithm_state"]["envs"])

    # rebuild the model the way a resumed run does and read its state back out
    from forgetful.policy import train as tr

    seen = {}
    real = ck.set_algorithm_state

    def capture(model, data, tensors):
        cut = real(model, data, tensors)
        again, t2 = ck.algorithm_state(model)
        seen.update(cut=cut, data=data, again=again, tensors=tensors, t2=t2)
        raise _Stop
    monkeypatch.setattr(ck, "set_algorithm_state", capture)
    with pytest.raises(_Stop):
        tr.train_policy(config_from_checkpoint(folder))
    assert seen["cut"] == [0, 1]
    for k in ("params", "counters", "rng", "replay_buffer"):
        assert seen["again"].get(k) == seen["data"].get(k), k
    assert [e["draws"] for e in seen["again"]["envs"]] == [e["draws"] for e in seen["data"]["envs"]]
    for k, v in seen["tensors"].items():
        if k.startswith(("params/", "rng/", "variables/")):
            assert bool((seen["t2"][k] == v).all()), k


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): (p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def a_checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ck") / "pend"
    train_policy(PolicyConfig("pendulum", ("g", "l"), out, steps=120, seed=0, checkpoint_every=60, val_every=60,
                              overrides={"learning_starts": 50, "batch_size": 16, "policy_kwargs": SMALL_NET},
                              **TINY_EVAL))
    return out / "checkpoint"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([FORGETFUL, *args], capture_output=True, text=True, timeout=180)


def test_bad_resume_and_checkpoint_input_is_one_line_exit_2(tmp_path, a_checkpoint):
    not_ck = tmp_path / "plain"
    not_ck.mkdir()
    (not_ck / "notes.txt").write_text("hello")
    before, before_ck = _snapshot(not_ck), _snapshot(a_checkpoint.parent)
    cases = [
        (["train-policy", "--resume", str(not_ck)], f"--resume {not_ck} is not a training checkpoint"),
        (["train-policy", "--resume", str(a_checkpoint), "--env", "acrobot"],
         f"--resume {a_checkpoint} is a checkpoint of environment 'pendulum', not 'acrobot'"),
        (["train-policy", "--resume", str(a_checkpoint), "--features", "g"],
         "is a checkpoint with features 'g,l', not 'g'"),
        (["train-policy", "--resume", str(a_checkpoint), "--seed", "4"], "seed is 0 in the checkpoint, got 4"),
        (["train-policy", "--resume", str(a_checkpoint), "--steps", "50"], "--steps 50 is below the 120 steps"),
        (["train-policy", "--resume", str(a_checkpoint), "--context-sampling", "uniform"],
         "context_sampling is 'authors' in the checkpoint, got 'uniform'"),
        (["train-policy", "--env", "pendulum", "--features", "g", "--out", str(not_ck), "--checkpoint-every", "0"],
         "--checkpoint-every must be a positive number of steps, got 0"),
        (["train-policy", "--env", "pendulum", "--features", "g", "--out", str(not_ck), "--val-every", "-5"],
         "--val-every must be a positive number of steps, got -5"),
    ]
    for args, msg in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0], (args, r.stderr)
    assert _snapshot(not_ck) == before and _snapshot(a_checkpoint.parent) == before_ck
    with pytest.raises(ForgetfulError, match="not a training checkpoint"):
        ck.read_checkpoint_meta(not_ck)
    (not_ck / ck.META_FILE).write_text(json.dumps({"format": "other/2"}))
    (not_ck / ck.STATE_FILE).write_bytes(b"")
    with pytest.raises(ForgetfulError, match="format 'other/2'"):
        ck.read_checkpoint_meta(not_ck)


def test_a_checkpoint_older_than_a_setting_resumes_with_its_default(tmp_path, a_checkpoint):
    """A checkpoint written before --context-sampling existed has no such key: it resumes as the
    default (authors) and refuses another value."""
    import shutil

    old = tmp_path / "old-checkpoint"
    shutil.copytree(a_checkpoint, old)
    meta = json.loads((old / ck.META_FILE).read_text())
    del meta["config"]["context_sampling"]
    (old / ck.META_FILE).write_text(json.dumps(meta))
    with pytest.raises(ForgetfulError, match="context_sampling is 'authors' in the checkpoint, got 'uniform'"):
        train_policy(config_from_checkpoint(old, out=tmp_path / "never", context_sampling="uniform"))
    out = train_policy(config_from_checkpoint(old, out=tmp_path / "resumed"))
    assert json.loads((out / "manifest.json").read_text())["context_sampling"] == "authors"


def test_checkpoint_holds_nothing_pickled_and_the_whole_training_state(a_checkpoint):
    names = {p.name for p in a_checkpoint.iterdir()}
    assert names == {ck.META_FILE, ck.STATE_FILE}
    t = load_file(str(a_checkpoint / ck.STATE_FILE))
    meta = ck.read_checkpoint_meta(a_checkpoint)
    for prefix in ("params/policy/critic.", "params/policy/actor_target.", "params/actor.optimizer/state/",
                   "params/critic.optimizer/state/", "replay/observations", "rng/torch", "best/actor."):
        assert any(k.startswith(prefix) for k in t), prefix
    rb_meta = meta["algorithm_state"]["replay_buffer"]
    assert meta["num_timesteps"] == 120 and rb_meta["full"] and rb_meta["pos"] == 0  # buffer capped at 120
    rb = t["replay/observations"].numpy()
    assert rb.shape[0] == 120 and np.isfinite(rb).all()
