"""Universal policies: the augmented observation, tiny end-to-end training, artifacts, loading."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forgetful.envs import get_spec
from forgetful.errors import ForgetfulError
from forgetful.evaluate import (evaluate_protocol, robustness_gap, true_context_factory)
from forgetful.policy import (PolicyConfig, UniversalPolicy, augment, shipped_policy_dir, train_policy)

FORGETFUL = str(Path(sys.executable).with_name("forgetful"))
TINY_EVAL = ["--eval-episodes", "2", "--eval-sets", "2", "--eval-set-size", "4", "--eval-max-steps", "50"]


def test_augment_puts_context_first():
    s = np.arange(6, dtype=np.float32).reshape(2, 3)
    c = np.array([[1.0, 2.0], [3.0, 4.0]])
    out = augment(s, c)
    assert out.dtype == np.float32 and out.shape == (2, 5)
    np.testing.assert_array_equal(out[:, :2], c)
    np.testing.assert_array_equal(out[:, 2:], s)
    with pytest.raises(ForgetfulError, match="same N"):
        augment(s, c[:1])


@pytest.fixture(scope="module")
def tiny_pendulum(tmp_path_factory) -> Path:
    """`forgetful train-policy` end to end through the CLI with a tiny budget."""
    out = tmp_path_factory.mktemp("pol") / "pendulum"
    cmd = [FORGETFUL, "train-policy", "--env", "pendulum", "--features", "g,l",
           "--steps", "400", "--seed", "3", "--out", str(out), "--hp", '{"learning_starts": 100}',
           "--val-every", "200", *TINY_EVAL]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["out"] == str(out) and summary["j_star"] < 0
    return out




def test_tiny_train_writes_complete_artifact(tiny_pendulum):
    d = tiny_pendulum
    names = {p.name for p in d.iterdir()}
    assert {"policy.safetensors", "manifest.json", "train_contexts.json", "eval_contexts.json",
            "j_star.json"} <= names
    assert not any(n.endswith((".zip", ".pkl", ".pt")) for n in names)  # nothing pickled
    m = json.loads((d / "manifest.json").read_text())
    assert m["env"] == "pendulum" and m["features"] == ["g", "l"] and m["algorithm"] == "ddpg"
    assert m["policy_kwargs"] == {"net_arch": [400, 300], "activation": "relu"}
    assert m["hyperparameters"]["learning_starts"] == 100 and m["hyperparameters"]["gamma"] == 0.98
    assert m["steps"] >= 400 and m["seed"] == 3 and "train-policy" in m["command"]
    assert m["versions"]["stable-baselines3"] and m["versions"]["torch"].startswith("2.13")
    assert m["observation"]["state_dim"] == 3 and m["observation"]["context_dim"] == 2
    from safetensors.torch import load_file

    keys = load_file(str(d / "policy.safetensors")).keys()
    assert keys and all(k.startswith("actor.") for k in keys)
    assert (d / "policy.safetensors").stat().st_size < 5_000_000


def test_loaded_policy_acts_and_reproduces_j_star(tiny_pendulum):
    pol = UniversalPolicy.load(tiny_pendulum)
    assert pol.env == "pendulum" and pol.features == ("g", "l") and not pol.discrete
    sets = pol.eval_sets()
    assert len(sets) == 2 and len(sets[0]) == 4 and pol.j_star().shape == (2, 4)
    assert len(pol.train_contexts()) == 300
    s = np.zeros((5, 3), np.float32)
    c = np.ones((5, 2), np.float32)
    a = pol.act(s, c)
    assert a.shape == (5, 1) and a.dtype == np.float32 and np.all(np.abs(a) <= 2.0)
    s1 = pol.act(s, c, deterministic=False, rng=np.random.default_rng(1))
    s2 = pol.act(s, c, deterministic=False, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(s1, s2)
    assert not np.allclose(s1, a)
    with pytest.raises(ForgetfulError, match="rng"):
        pol.act(s, c, deterministic=False)
    # UP-true through the protocol gives back the stored J* exactly: a zero gap.
    res = evaluate_protocol(pol, true_context_factory(get_spec("pendulum"), pol.features), episodes=2, seed=0)
    np.testing.assert_allclose(res["j_pi"], pol.j_star(), rtol=1e-6)
    assert res["robustness_gap"]["mean"] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ForgetfulError, match="episodes=2"):
        evaluate_protocol(pol, true_context_factory(get_spec("pendulum"), pol.features), episodes=3)


def test_load_refuses_bad_folders(tmp_path, tiny_pendulum):
    with pytest.raises(ForgetfulError, match="manifest.json is missing"):
        UniversalPolicy.load(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ForgetfulError, match="not valid JSON"):
        UniversalPolicy.load(tmp_path)
    m = json.loads((tiny_pendulum / "manifest.json").read_text())
    (tmp_path / "manifest.json").write_text(json.dumps({**m, "format": "other/9"}))
    with pytest.raises(ForgetfulError, match="format"):
        UniversalPolicy.load(tmp_path)
    del m["algorithm"]
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ForgetfulError, match="algorithm"):
        UniversalPolicy.load(tmp_path)


def test_train_policy_refuses_bad_input(tmp_path):
    with pytest.raises(ForgetfulError, match="unknown environment 'nope'"):
        train_policy(PolicyConfig("nope", "g", tmp_path / "x"))
    with pytest.raises(ForgetfulError, match="unknown feature 'zz'"):
        train_policy(PolicyConfig("pendulum", "zz", tmp_path / "x"))
    with pytest.raises(ForgetfulError, match="needs discrete"):
        train_policy(PolicyConfig("pendulum", "g", tmp_path / "x", algo="dqn", steps=10))
    with pytest.raises(ForgetfulError, match="unknown algorithm 'a2c'"):
        train_policy(PolicyConfig("pendulum", "g", tmp_path / "x", algo="a2c"))
    with pytest.raises(ForgetfulError, match="'bogus' is not a setting of ppo"):
        train_policy(PolicyConfig("acrobot", "LINK_MASS_1", tmp_path / "x", steps=10, overrides={"bogus": 1}))


def test_cli_error_is_one_line():
    r = subprocess.run([FORGETFUL, "train-policy", "--env", "nope", "--features", "g", "--out", "/tmp/never"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error: unknown environment 'nope'") and "Traceback" not in r.stderr


def test_shipped_policy_dir_error_names_env_and_features():
    with pytest.raises(ForgetfulError, match="'acrobot' with features 'LINK_MASS_1'.*shipped:"):
        shipped_policy_dir("acrobot", "LINK_MASS_1")


def test_tiny_train_discrete_ppo_and_dqn(tmp_path):
    for env, feats, algo in (("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"), "ppo"),
                             ("mountaincar", ("gravity", "force"), "dqn")):
        out = train_policy(PolicyConfig(env, feats, tmp_path / env, algo=algo, steps=256, progress=False,
                                        overrides={"n_envs": 2} if algo == "ppo" else {"learning_starts": 64},
                                        eval_episodes=1, n_eval_sets=1, eval_set_size=3, eval_max_steps=20))
        pol = UniversalPolicy.load(out)
        a = pol.act(np.zeros((4, pol.state_dim), np.float32), np.ones((4, 2), np.float32))
        assert pol.discrete and a.dtype == np.int64 and a.shape == (4,)
        b = pol.act(np.zeros((64, pol.state_dim), np.float32), np.ones((64, 2), np.float32),
                    deterministic=False, rng=np.random.default_rng(0))
        assert set(np.unique(b)) <= set(range(pol.action_space.n))
        assert pol.j_star().shape == (1, 3)


def test_tiny_train_mujoco_sac(tmp_path):
    pytest.importorskip("mujoco")
    out = train_policy(PolicyConfig("halfcheetah", ("mass_torso", "friction"), tmp_path / "hc", steps=300,
                                    progress=False, eval_episodes=1, n_eval_sets=1, eval_set_size=2,
                                    eval_max_steps=20, val_contexts=2, val_every=150))
    pol = UniversalPolicy.load(out)
    assert pol.manifest["algorithm"] == "sac" and pol.manifest["hyperparameters"]["learning_starts"] == 150
    a = pol.act(np.zeros((3, pol.state_dim), np.float32), np.ones((3, 2), np.float32))
    assert a.shape == (3, 6) and np.all(np.abs(a) <= 1.0)
    assert robustness_gap(pol.j_star(), pol.j_star())["mean"] == 0.0


def test_training_wrapper_resamples_and_shows_the_context():
    from forgetful.envs import make, normalise, sample_train
    from forgetful.policy import ContextResamplingEnv

    ctxs = sample_train("pendulum", ("g", "l"), n=5, seed=0)
    norm = normalise(get_spec("pendulum"), ("g", "l"), ctxs.values)

    def episode_contexts(seed):
        env = ContextResamplingEnv(make("pendulum"), ctxs, seed=seed)
        out = []
        for k in range(8):
            obs, _ = env.reset(seed=k)
            assert obs.shape == (5,)
            row = int(np.argmin(np.abs(norm - obs[:2]).sum(axis=1)))
            np.testing.assert_allclose(obs[:2], norm[row], rtol=1e-6)
            assert env.unwrapped.g == pytest.approx(ctxs.values[row, 0])  # it reached the physics
            obs2, *_ = env.step(np.zeros(1, np.float32))
            np.testing.assert_allclose(obs2[:2], obs[:2])  # fixed within the episode
            out.append(row)
        return out

    a = episode_contexts(1)
    assert len(set(a)) > 1  # a new draw per episode
    assert a == episode_contexts(1)  # seeded


def test_loading_a_policy_imports_no_training_module():
    code = ("import sys, numpy as np\n"
            "from forgetful.policy import UniversalPolicy, shipped_policy_dir\n"
            "p = UniversalPolicy.load(shipped_policy_dir('pendulum', 'g'))\n"
            "p.act(np.zeros((1, 3), np.float32), np.ones((1, 1), np.float32))\n"
            "bad = [m for m in ('forgetful.policy.train', 'forgetful.policy.brax_train', 'forgetful.policy.checkpoint',"
            " 'forgetful.policy.progress') if m in sys.modules]\n"
            "print(bad)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]"


# -- observation normalisation (normalize: SB3's VecNormalize, statistics frozen in the artifact) -----

NORM_HP = {"n_envs": 2, "n_steps": 32, "batch_size": 32,
           "policy_kwargs": {"net_arch": [32, 32], "activation": "relu"}, "normalize": True}
NORM_RUN = dict(algo="ppo", steps=256, seed=2, progress=False, eval_episodes=1, n_eval_sets=1, eval_set_size=2,
                eval_max_steps=20, val_contexts=2)
ACROBOT = ("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"))


def _random_rows(pol, n: int, seed: int):
    rng = np.random.default_rng(seed)
    return (rng.normal(0, 2, (n, pol.state_dim)).astype(np.float32),
            rng.uniform(0.5, 1.5, (n, len(pol.features))).astype(np.float32))


def test_normalized_artifact_round_trips_and_acts_like_sb3(tmp_path, monkeypatch):
    """Only the final weights are validated, so the artifact must hold the final weights and the final
    VecNormalize statistics: loaded, it acts as SB3's policy.predict(vec_normalize.normalize_obs(obs))."""
    from safetensors.torch import load_file

    from forgetful.policy import train as tr

    live = {}
    real = tr._Validator.__call__

    def spy(self, policy, step):
        live.update(policy=policy, vn=self.vec_normalize)
        return real(self, policy, step)
    monkeypatch.setattr(tr._Validator, "__call__", spy)
    out = train_policy(PolicyConfig(*ACROBOT, tmp_path / "a", overrides=NORM_HP, val_every=10_000, **NORM_RUN))
    m = json.loads((out / "manifest.json").read_text())
    assert m["hyperparameters"]["normalize"] == {"norm_obs": True, "norm_reward": True, "clip_obs": 10.0,
                                                 "clip_reward": 10.0, "epsilon": 1e-8, "gamma": 0.99}
    assert m["observation"]["normalisation"]["epsilon"] == 1e-8 and m["observation"]["normalisation"]["clip_obs"] == 10
    assert m["checkpoint"]["best_step"] == 256
    vn = live["vn"]
    t = load_file(str(out / "policy.safetensors"))
    np.testing.assert_array_equal(t["obs_norm/mean"].numpy(), vn.obs_rms.mean)
    np.testing.assert_array_equal(t["obs_norm/var"].numpy(), vn.obs_rms.var)
    assert float(t["obs_norm/count"]) == vn.obs_rms.count == 256 + 2 + 1e-4  # every step's and reset's rows
    pol = UniversalPolicy.load(out)
    norm = pol.obs_normalizer
    assert norm is not None and norm.epsilon == vn.epsilon and norm.clip_obs == vn.clip_obs
    np.testing.assert_array_equal(norm.mean, vn.obs_rms.mean)
    assert not np.allclose(norm.mean, 0.0) and not np.allclose(norm.var, 1.0)  # the statistics moved
    s, c = _random_rows(pol, 512, 0)
    want, _ = live["policy"].predict(vn.normalize_obs(augment(s, c)), deterministic=True)
    np.testing.assert_array_equal(pol.act(s, c), want)
    raw, _ = live["policy"].predict(augment(s, c), deterministic=True)
    assert (raw != want).any()  # the normalisation changes the actions: the equality above is not vacuous
    # frozen at inference: acting leaves the statistics as they were
    before = norm.mean.copy(), norm.var.copy(), norm.count
    pol.act(s * 3 + 1, c)
    assert (norm.mean == before[0]).all() and (norm.var == before[1]).all() and norm.count == before[2]
    with pytest.raises(ValueError):
        norm.mean[0] = 1.0


def test_best_weights_carry_the_statistics_of_their_step(tmp_path, monkeypatch):
    """The validation scores are made to fall, so the first validation (step 64) keeps the best weights:
    the artifact holds the statistics that validation saw, not the final ones."""
    from forgetful.evaluate import returns

    seen = []

    def falling_scores(policy, contexts, episodes=10, seed=0, **kw):
        nm = policy.obs_normalizer
        seen.append((nm.mean.copy(), nm.var.copy(), nm.count))
        return np.full(len(contexts), -float(len(seen)))
    monkeypatch.setattr(returns, "true_returns", falling_scores)
    out = train_policy(PolicyConfig(*ACROBOT, tmp_path / "b", overrides=NORM_HP, val_every=64, **NORM_RUN))
    m = json.loads((out / "manifest.json").read_text())
    assert m["checkpoint"]["best_step"] == 64 and len(seen) == 5  # 64, 128, 192, 256 and the final weights
    norm = UniversalPolicy.load(out).obs_normalizer
    np.testing.assert_array_equal(norm.mean, seen[0][0])
    np.testing.assert_array_equal(norm.var, seen[0][1])
    assert norm.count == seen[0][2] == 64 + 2 + 1e-4 and seen[-1][2] == 256 + 2 + 1e-4


def test_artifacts_without_normalisation_act_on_the_raw_observation():
    """Every shipped artifact trained without normalize has no statistics and acts exactly as SB3's
    own policy on [context, state], as before normalisation existed; one trained with it (Acrobot and
    MountainCar since 2026-12-16) carries its statistics and acts as SB3's policy on the observation
    normalised with them. A mirrored one (LunarLander since 2026-12-24) acts so on its kept side, and
    on the other side takes SB3's action for the reflected state and context, reflected back."""
    from safetensors.torch import load_file

    from forgetful.policy import algos
    from forgetful.policy.shipped import shipped_policies

    normalised = set()
    for _, _, folder in shipped_policies():
        pol = UniversalPolicy.load(folder)
        tensors = load_file(str(folder / "policy.safetensors"))
        trained_with = "normalize" in pol.manifest["hyperparameters"]
        assert (pol.obs_normalizer is not None) == trained_with == ("normalisation" in pol.manifest["observation"])
        assert any(k.startswith("obs_norm/") for k in tensors) == trained_with, folder.name
        sb3 = algos.build_policy(pol.algorithm, algos.space_from_json(pol.manifest["observation"]["space"]),
                                 pol.action_space, pol.manifest["policy_kwargs"])
        sb3.load_state_dict({k: v for k, v in tensors.items() if not k.startswith("obs_norm/")}, strict=False)
        s, c = _random_rows(pol, 256, 1)
        flip = np.zeros(len(s), dtype=bool)
        if pol.mirror is not None:  # both sides of the mirrored feature, half the rows each
            m = pol.mirror
            c[::2, m.index] *= -1
            flip = c[:, m.index] > 0 if m.kept == "negative" else c[:, m.index] < 0
            assert 0 < flip.sum() < len(s)
        s_in, c_in = s.copy(), c.copy()
        if flip.any():
            s_in[flip] = pol.mirror.reflection.states(s[flip])
            c_in[flip, pol.mirror.index] *= -1
        obs = augment(s_in, c_in)
        if trained_with:
            normalised.add(folder.name)
            obs = pol.obs_normalizer(obs)
        want, _ = sb3.predict(obs, deterministic=True)
        if flip.any():
            want = want.copy()
            want[flip] = pol.mirror.reflection.actions(want[flip])
        got = pol.act(s, c)
        if pol.discrete:
            np.testing.assert_array_equal(got, want, err_msg=folder.name)
        else:
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-6, err_msg=folder.name)
    assert normalised == {"acrobot-LINK_MASS_1+LINK_LENGTH_1", "mountaincar-gravity+force"}


def test_normalize_bad_values_are_refused(tmp_path):
    cases = [("dict(norm_obs=True, norm_reward=False)", "normalize must be true, false or an object"),
             ({"norm_obs": True, "clip": 5}, "normalize key 'clip' is not a VecNormalize setting"),
             ({"clip_obs": 0}, "normalize clip_obs must be a positive number, got 0"),
             ({"gamma": 1.5}, "normalize gamma must be a positive number <= 1, got 1.5"),
             ({"norm_reward": "yes"}, "normalize norm_reward must be true or false, got 'yes'")]
    for value, msg in cases:
        with pytest.raises(ForgetfulError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            train_policy(PolicyConfig(*ACROBOT, tmp_path / "x", steps=10, overrides={"normalize": value}))
    assert not (tmp_path / "x").exists()
    r = subprocess.run([FORGETFUL, "train-policy", "--env", "acrobot", "--features", "LINK_MASS_1", "--out",
                        str(tmp_path / "y"), "--hp", '{"normalize": {"norm_obs": true, "clip": 5}}'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "error: normalize key 'clip' is not a VecNormalize setting (known: norm_obs, norm_reward, clip_obs, "
        "clip_reward, epsilon, gamma)"]
    assert not (tmp_path / "y").exists()


def test_context_sampling_uniform_trains_and_validates_on_uniform_contexts(tmp_path, monkeypatch):
    from forgetful.envs import load_contexts, sample_train
    from forgetful.policy import algos
    from forgetful.policy import train as T

    drawn = []

    def recording(env, feats, n, seed, sampling="authors"):
        drawn.append((n, seed, sampling))
        return sample_train(env, feats, n, seed, sampling)
    monkeypatch.setattr(T, "sample_train", recording)

    cfg = dict(steps=128, seed=3, n_train_contexts=6, val_contexts=2, val_every=64, eval_episodes=1, n_eval_sets=1,
               eval_set_size=2, eval_max_steps=20, baselines=False, progress=False,
               overrides={"n_envs": 2, "n_steps": 32, "batch_size": 32, "learning_rate": "lin_1e-3"})
    out = train_policy(PolicyConfig("lunarlander", "GRAVITY_X", tmp_path / "u", algo="ppo", context_sampling="uniform",
                                    **cfg))
    m = json.loads((out / "manifest.json").read_text())
    assert m["context_sampling"] == "uniform" and m["hyperparameters"]["learning_rate"] == "lin_1e-3"
    js = json.loads((out / "j_star.json").read_text())  # baselines=False: J* alone, no value of information
    assert "j_default" not in js and "j_random" not in js and "value_of_information" not in js["summary"]
    assert drawn == [(6, 3, "uniform"), (2, 3 + T.VALIDATION_SEED_OFFSET, "uniform")]  # training, validation
    tr = load_contexts(out / "train_contexts.json")
    assert np.array_equal(tr.values, sample_train("lunarlander", "GRAVITY_X", 6, 3, "uniform").values)
    assert not np.array_equal(tr.values, sample_train("lunarlander", "GRAVITY_X", 6, 3).values)
    # the schedule is used: the same run at a constant rate ends with other weights
    const = train_policy(PolicyConfig("lunarlander", "GRAVITY_X", tmp_path / "c", algo="ppo",
                                      context_sampling="uniform",
                                      **{**cfg, "overrides": {**cfg["overrides"], "learning_rate": 1e-3}}))
    from safetensors.numpy import load_file

    a, b = load_file(str(out / "policy.safetensors")), load_file(str(const / "policy.safetensors"))
    assert any(not np.array_equal(a[k], b[k]) for k in a)
    sched = algos.schedules({"learning_rate": "lin_3e-4", "clip_range": 0.2})
    assert sched["clip_range"] == 0.2 and sched["learning_rate"](1.0) == pytest.approx(3e-4)
    assert sched["learning_rate"](0.25) == pytest.approx(7.5e-5)


def test_bad_context_sampling_and_schedules_are_refused(tmp_path):
    with pytest.raises(ForgetfulError, match="--context-sampling 'normal' is not one of authors, uniform, edges"):
        train_policy(PolicyConfig(*ACROBOT, tmp_path / "x", steps=10, context_sampling="normal"))
    for value, msg in (("lin_fast", "learning_rate='lin_fast': a schedule is written lin_<start>"),
                       ("exp_1e-3", "learning_rate='exp_1e-3': a schedule is written lin_<start>"),
                       ("lin_0", "learning_rate='lin_0': the schedule's start must be positive")):
        with pytest.raises(ForgetfulError, match=msg.replace("(", r"\(").replace("[", r"\[")):
            train_policy(PolicyConfig(*ACROBOT, tmp_path / "x", steps=10, overrides={"learning_rate": value}))
    assert not (tmp_path / "x").exists()
    r = subprocess.run([FORGETFUL, "train-policy", "--env", "acrobot", "--features", "LINK_MASS_1", "--out",
                        str(tmp_path / "y"), "--context-sampling", "wide"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "error: --context-sampling 'wide' is not one of authors, uniform, edges"]
    assert not (tmp_path / "y").exists()
