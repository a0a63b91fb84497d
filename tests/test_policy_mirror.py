"""Mirrored policies (`forgetful policy mirror`): LunarLander's reflection is a symmetry of the real
environment, a mirrored policy acts as its source on the kept side and through the reflection on
the other, the command writes an artifact whose J* tables are the source's where nothing is
reflected, and bad input is refused with one line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forgetful.envs import make, sample_eval_sets, save_contexts
from forgetful.policy import PolicyConfig, UniversalPolicy, shipped_policy_dir, train_policy
from forgetful.policy.mirror import REFLECTIONS, SIDES, Reflection
from forgetful.policy.train import compute_j_star

FORGETFUL = str(Path(sys.executable).with_name("forgetful"))
LANDER = ("lunarlander", ("GRAVITY_X", "GRAVITY_Y"))
ROOT = Path(__file__).resolve().parents[1]
# an unmirrored lander to mirror: the PPO 1.2M shipped until 2026-12-24 (the shipped one is mirrored now)
UNMIRRORED = ROOT / "policy-attempts" / "lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m-shipped-before"
R = REFLECTIONS["lunarlander"]
TERRAIN = [10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0, 11]  # chunk i of 11 becomes chunk 10 - i; the 12th is the wrap


class _ReflectedDraws:
    """A generator for the reflected world: the terrain's chunks in reverse order, the initial push's
    x negated, and the second dispersion draw of every step (the one along the lander's side axis)
    negated. gymnasium's LunarLander draws, in order: 12 terrain heights, the push's x and y, then
    two dispersion values per step."""

    def __init__(self, g: np.random.Generator):
        self.g, self.scalars = g, 0

    def uniform(self, low=0.0, high=1.0, size=None):
        r = self.g.uniform(low, high, size)
        if size is not None:
            return r[TERRAIN]
        self.scalars += 1
        return -r if self.scalars == 1 or (self.scalars >= 3 and self.scalars % 2 == 0) else r

    def __getattr__(self, name):
        return getattr(self.g, name)


def _reflected_episode_gap(reflection: Reflection, gx: float, gy: float, seed: int) -> tuple[float, int, int]:
    """Largest |reflected state - state| or reward difference over one episode of random actions,
    and the two episodes' lengths."""
    a = make("lunarlander", {"GRAVITY_X": gx, "GRAVITY_Y": gy})
    b = make("lunarlander", {"GRAVITY_X": -gx, "GRAVITY_Y": gy})
    a.reset(seed=0), b.reset(seed=0)
    a.unwrapped._np_random = np.random.default_rng(seed)
    b.unwrapped._np_random = _ReflectedDraws(np.random.default_rng(seed))
    oa, ob = a.reset()[0], b.reset()[0]
    gap = float(np.abs(reflection.states(oa[None])[0] - ob).max())
    rng = np.random.default_rng(seed + 1)
    for t in range(1, 1001):
        act = int(rng.integers(4))
        oa, ra, ta, tra, _ = a.step(act)
        ob, rb, tb, trb, _ = b.step(int(reflection.actions(np.array([act]))[0]))
        gap = max(gap, float(np.abs(reflection.states(oa[None])[0] - ob).max()), abs(ra - rb))
        if ta or tra or tb or trb:
            return gap, t if (ta or tra) else 0, t if (tb or trb) else 0
    return gap, 1000, 1000


@pytest.mark.parametrize("gx,gy,seed", [(3.7, -8.2, 5), (-4.9, -14.0, 6), (1.0, -5.0, 7)])
def test_the_reflected_world_follows_the_reflected_actions(gx, gy, seed):
    """The reflection is a symmetry of gymnasium's LunarLander (the lean copies are gymnasium's to
    the bit, tests/test_lunarlander_lean.py): a world at -gx built from reflected draws, given the
    reflected actions, stays the reflection of the world at gx, to Box2D's float32 round-off, and
    its episode ends at the same step with the same rewards. A wrong action map does not."""
    gap, ta, tb = _reflected_episode_gap(R, gx, gy, seed)
    assert ta == tb > 20 and gap < 0.1, (gap, ta, tb)
    unswapped = Reflection(R.feature, R.state_sign, R.state_swap, (0, 1, 2, 3))
    gap, _, _ = _reflected_episode_gap(unswapped, gx, gy, seed)
    assert gap > 1.0


@pytest.fixture(scope="module")
def lander() -> UniversalPolicy:
    return UniversalPolicy.load(UNMIRRORED)


def _rows(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    s = rng.normal(0, 0.5, (n, 8)).astype(np.float32)
    s[:, 6:] = rng.integers(0, 2, (n, 2))
    c = np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(0.5, 1.5, n)], axis=1).astype(np.float32)
    c[:5, 0] = 0.0  # the default's GRAVITY_X is on both sides: never reflected
    return s, c


@pytest.mark.parametrize("kept", SIDES)
def test_a_mirrored_policy_acts_as_its_source_on_the_kept_side_and_reflected_on_the_other(lander, kept):
    s, c = _rows(400)
    m = lander.mirrored(kept)
    a, base = m.act(s, c), lander.act(s, c)
    other = c[:, 0] > 0 if kept == "negative" else c[:, 0] < 0
    assert other.sum() > 100 and (~other).sum() > 100
    np.testing.assert_array_equal(a[~other], base[~other])
    rc = c.copy()
    rc[:, 0] *= -1
    np.testing.assert_array_equal(a[other], R.actions(lander.act(R.states(s), rc))[other])
    # equivariant by construction: the reflected row gets the reflected action (off the boundary)
    off = c[:, 0] != 0
    np.testing.assert_array_equal(m.act(R.states(s), rc)[off], R.actions(a)[off])
    # stochastic actions: the same draws, reflected where the row is
    g1, g2 = np.random.default_rng(3), np.random.default_rng(3)
    np.testing.assert_array_equal(m.act(s[~other], c[~other], False, g1), lander.act(s[~other], c[~other], False, g2))


@pytest.fixture(scope="module")
def tiny_source(tmp_path_factory) -> Path:
    """The 1.2M lander with two evaluation sets of four contexts and 2 episodes of 100 steps."""
    d = tmp_path_factory.mktemp("mirror") / "source"
    shutil.copytree(UNMIRRORED, d)
    save_contexts(d / "eval_contexts.json", sample_eval_sets(*LANDER, n_sets=2, size=4))
    compute_j_star(d, episodes=2, seed=0, max_steps=100)
    return d


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([FORGETFUL, "policy", "mirror", *args], capture_output=True, text=True, timeout=300)


def test_policy_mirror_writes_an_artifact_paired_with_its_source(tiny_source, tmp_path):
    out = tmp_path / "mirrored"
    p = _cli(str(tiny_source), "--out", str(out), "--choice-contexts", "6", "--choice-episodes", "1")
    assert p.returncode == 0, p.stderr
    printed = json.loads(p.stdout)
    m = json.loads((out / "manifest.json").read_text())
    block = m["mirror"]
    means = block["choice"]["mean_return"]
    assert set(means) == {"source", *SIDES} and block["kept"] == max(SIDES, key=means.get) == printed["kept"]
    assert block["choice"]["contexts"] == 6 and block["choice"]["contexts_seed"] == 20_000
    assert block["source"]["folder"] == str(tiny_source)
    assert (out / "policy.safetensors").read_bytes() == (tiny_source / "policy.safetensors").read_bytes()
    src, new = (json.loads((d / "j_star.json").read_text()) for d in (tiny_source, out))
    assert (new["episodes"], new["seed"], new["max_steps"]) == (2, 0, 100)
    assert set(new["summary"]["value_of_information"]) >= {"share_j_star_beats_default", "min_abs_j_star"}
    pol = UniversalPolicy.load(out)
    gx = np.stack([s.values[:, 0] for s in pol.eval_sets()])
    kept = gx <= 0 if block["kept"] == "negative" else gx >= 0
    np.testing.assert_allclose(np.array(new["j_star"])[kept], np.array(src["j_star"])[kept], rtol=1e-9)
    # the default-context baseline tells the policy GRAVITY_X = 0: nothing is reflected there
    np.testing.assert_allclose(new["j_default"], src["j_default"], rtol=1e-9)
    assert pol.mirror is not None and pol.mirror.kept == block["kept"]


def test_policy_mirror_refuses_bad_input_and_keeps_what_is_there(tiny_source, tmp_path):
    before = {p.name: p.read_bytes() for p in tiny_source.iterdir()}
    pendulum = shipped_policy_dir("pendulum", ("g", "l"))
    for args, names in [([str(pendulum), "--out", str(tmp_path / "a")], "'pendulum'"),
                        ([str(tiny_source), "--out", str(tmp_path / "b"), "--keep", "sideways"], "'sideways'"),
                        ([str(tiny_source), "--out", str(tmp_path / "c"), "--choice-contexts", "0"], "0"),
                        ([str(tiny_source), "--out", str(tiny_source)], str(tiny_source)),
                        ([str(tmp_path / "nothing"), "--out", str(tmp_path / "d")], "nothing")]:
        p = _cli(*args)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and names in p.stderr, (args, p.stderr)
    assert not any((tmp_path / x).exists() for x in "abcd")
    assert {p.name: p.read_bytes() for p in tiny_source.iterdir()} == before
    taken = tmp_path / "taken"
    shutil.copytree(tiny_source, taken)
    p = _cli(str(tiny_source), "--out", str(taken))
    assert p.returncode == 2 and "already holds a policy" in p.stderr
    assert (taken / "j_star.json").read_bytes() == (tiny_source / "j_star.json").read_bytes()


def test_a_mirrored_policy_is_refused_as_a_warm_start_and_as_a_source(tiny_source, tmp_path):
    out = tmp_path / "m"
    assert _cli(str(tiny_source), "--out", str(out), "--keep", "negative", "--choice-contexts", "2",
                "--choice-episodes", "1").returncode == 0
    assert json.loads((out / "manifest.json").read_text())["mirror"]["choice"]["by"] == "given (--keep)"
    p = _cli(str(out), "--out", str(tmp_path / "again"))
    assert p.returncode == 2 and "already a mirrored policy" in p.stderr
    from forgetful.policy.artifact import PolicyArtifactError

    with pytest.raises(PolicyArtifactError, match="mirrored policy"):
        train_policy(PolicyConfig(*LANDER, tmp_path / "warm", algo="ppo", steps=64, init_from=out,
                                  eval_episodes=1, n_eval_sets=1, eval_set_size=2, progress=False))
    assert not (tmp_path / "warm").exists()


COMMITTED = sorted((ROOT / "policy-attempts").glob("lunarlander-*-mirror"))


@pytest.mark.parametrize("folder", COMMITTED, ids=lambda p: p.name)
def test_the_committed_mirrored_landers_are_their_sources_on_the_kept_side(folder):
    """Each mirrored lander in policy-attempts/ names a source that is in the repository, unchanged
    (its digest), with the same weights and evaluation contexts; its stored J* equals the source's
    on the kept side, and its default-context baseline is the source's. To 0.01 of return, not to
    the bit: the shipped lander's tables were computed by an earlier version of the evaluation,
    whose float32 round-off moved one of its 500 J* by 0.0015 and its default baseline by 0.0007
    (its random baseline, which involves no policy, was drawn by an earlier seeding and is not
    compared); a wrong reflection moves them by tens."""
    from forgetful.policy.value import value_of_information
    from forgetful.runtime.config import policy_digest

    block = json.loads((folder / "manifest.json").read_text())["mirror"]
    # the source by its digest: where it was when mirrored, or where it was moved to since (the
    # lander shipped until 2026-12-24 now lives in policy-attempts/)
    where = [ROOT / block["source"]["folder"], *(p.parent for p in (ROOT / "policy-attempts").glob("*/manifest.json"))]
    src = next((d for d in where if (d / "manifest.json").is_file() and policy_digest(d) == block["source"]["digest"]),
               None)
    assert src is not None, block["source"]
    for name in ("policy.safetensors", "eval_contexts.json", "train_contexts.json"):
        assert (folder / name).read_bytes() == (src / name).read_bytes(), name
    new, old = (json.loads((d / "j_star.json").read_text()) for d in (folder, src))
    gx = np.stack([s.values[:, 0] for s in UniversalPolicy.load(folder).eval_sets()])
    kept = gx <= 0 if block["kept"] == "negative" else gx >= 0
    assert 0.3 < kept.mean() < 0.7
    np.testing.assert_allclose(np.array(new["j_star"])[kept], np.array(old["j_star"])[kept], rtol=0, atol=0.01)
    np.testing.assert_allclose(new["j_default"], old["j_default"], rtol=0, atol=0.01)
    assert new["summary"]["value_of_information"] == value_of_information(new["j_star"], new["j_default"],
                                                                          new["j_random"])


TINY_PPO = {"n_envs": 2, "n_steps": 64, "batch_size": 64, "policy_kwargs": {"net_arch": [16, 16], "activation": "tanh"}}


def test_train_policy_mirror_trains_on_the_kept_side_and_writes_a_mirrored_artifact(tmp_path):
    from forgetful.envs import sample_train
    from forgetful.policy.train import config_from_checkpoint

    d = train_policy(PolicyConfig(*LANDER, tmp_path / "m", algo="ppo", steps=256, mirror="positive",
                                  overrides=TINY_PPO, eval_episodes=1, n_eval_sets=1, eval_set_size=4,
                                  eval_max_steps=50, val_contexts=2, progress=False, checkpoint_every=128))
    assert config_from_checkpoint(d / "checkpoint").mirror == "positive"  # a resume trains the same side
    m = json.loads((d / "manifest.json").read_text())
    assert m["mirror"]["feature"] == "GRAVITY_X" and m["mirror"]["kept"] == "positive" and "trained" in m["mirror"]
    trained = UniversalPolicy.load(d).train_contexts().values
    drawn = sample_train(*LANDER, 300, 0, "authors").values
    assert (trained[:, 0] >= 0).all() and (drawn[:, 0] < 0).sum() > 100
    np.testing.assert_array_equal(trained[:, 0], np.abs(drawn[:, 0]))
    np.testing.assert_array_equal(trained[:, 1], drawn[:, 1])
    assert UniversalPolicy.load(d).mirror.kept == "positive"


def test_train_policy_mirror_refuses_bad_input(tmp_path):
    base = [FORGETFUL, "train-policy", "--algo", "ppo", "--steps", "64", "--no-progress"]
    for args, names in [(["--env", "pendulum", "--features", "g,l", "--mirror", "negative"], "'pendulum'"),
                        (["--env", "lunarlander", "--features", "GRAVITY_Y", "--mirror", "negative"], "GRAVITY_X"),
                        (["--env", "lunarlander", "--features", "GRAVITY_X,GRAVITY_Y", "--mirror", "sideways"],
                         "'sideways'")]:
        p = subprocess.run([*base, *args, "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and names in p.stderr, (args, p.stderr)
        assert not (tmp_path / "out").exists()


def test_a_rollout_worker_acts_through_the_mirror(tmp_path):
    """A detached rollout worker given a mirrored artifact collects with the mirrored policy: every
    recorded action is the mirrored policy's for the recorded state and the context it was fed, and
    on the reflected side many are not what the unmirrored source would have done."""
    from forgetful.rollout import worker as W

    d = tmp_path / "mirrored"
    shutil.copytree(UNMIRRORED, d)
    m = json.loads((d / "manifest.json").read_text())
    (d / "manifest.json").write_text(json.dumps({**m, "mirror": {"feature": "GRAVITY_X", "kept": "negative"}}))
    mirrored, source = UniversalPolicy.load(d), UniversalPolicy.load(UNMIRRORED)
    w = W.RolloutWorker(W.WorkerConfig(run_id="mirror", actor=0, env="lunarlander", features=LANDER[1],
                                       policy_dir=str(d), estimator="mlp-narrow", num_envs=8, seed=3,
                                       deterministic=True), None, mirrored.train_contexts().values)
    try:
        kept = w.collect(1, 1600, store=False).kept
    finally:
        w.close()
    reflected = differ = 0
    for t in kept:
        s, c = t.observations[:-1], t.context_estimates
        np.testing.assert_array_equal(t.actions, mirrored.act(s, c))
        if t.context[0] > 0:
            reflected += len(t.actions)
            differ += int((source.act(s, c) != t.actions).sum())
    assert reflected > 200 and differ > 0.1 * reflected, (reflected, differ)


def test_the_shipped_lander_is_the_committed_mirror_trained_artifact():
    """The LunarLander policy shipped since 2026-12-24 is the lander trained on negative GRAVITY_X
    only and acting through the reflection elsewhere, byte for byte the folder committed in
    policy-attempts/ (which configs/paper-lunarlander-mirror-trained.yaml names)."""
    shipped = shipped_policy_dir(*LANDER)
    kept = ROOT / "policy-attempts" / "lunarlander-GRAVITY_X+GRAVITY_Y-ppo-10m-ft-5m-uniform-ft-5m-val200-ft-5m-mirror-trained"
    assert sorted(p.name for p in shipped.iterdir()) == sorted(p.name for p in kept.iterdir())
    for p in kept.iterdir():
        assert (shipped / p.name).read_bytes() == p.read_bytes(), p.name
    pol = UniversalPolicy.load(shipped)
    assert pol.mirror is not None and pol.mirror.kept == "negative"
