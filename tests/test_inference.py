"""The lean MLP forward (`forgetful.inference`) gives exactly the modules' outputs, in the policies and
the estimator provider alike, and refuses what it cannot run exactly."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from forgetful.errors import ForgetfulError
from forgetful.estimator.features import HistoryLayout
from forgetful.estimator.models import EstimatorSpec, build
from forgetful.estimator.online import EstimatorProvider
from forgetful.inference import MLPForward
from forgetful.policy import algos
from forgetful.policy.universal import SB3Net


@pytest.mark.parametrize("act", [nn.ReLU, nn.Tanh, lambda: nn.ELU(0.7), lambda: nn.LeakyReLU(0.03)])
def test_mlp_forward_is_bit_identical_to_the_module(act) -> None:
    torch.manual_seed(0)
    seq = nn.Sequential(nn.Flatten(), nn.Linear(7, 33), act(), nn.Linear(33, 5), act(), nn.Linear(5, 2))
    fwd = MLPForward.of(seq)
    assert fwd is not None
    x = torch.randn(64, 7)
    x0 = x.clone()
    with torch.no_grad():
        want = seq(x)
    got = fwd(x)
    assert torch.equal(got, want)
    assert torch.equal(x, x0)  # the input is never written to
    # a weight update loaded into the module in place is seen by the next call
    seq.load_state_dict({k: v * 2 for k, v in seq.state_dict().items()})
    with torch.no_grad():
        assert torch.equal(fwd(x), seq(x)) and not torch.equal(fwd(x), want)


def test_mlp_forward_refuses_what_it_cannot_run_exactly() -> None:
    assert MLPForward.of(nn.Sequential(nn.Linear(3, 4), nn.Dropout(0.1))) is None
    assert MLPForward.of(nn.Sequential(nn.ReLU(), nn.Linear(3, 4))) is None  # would write the input
    assert MLPForward.of(nn.Sequential()) is None
    assert MLPForward.of(nn.LSTM(3, 4)) is None
    fwd = MLPForward.of(nn.Sequential(nn.Linear(3, 4)))
    with pytest.raises(ValueError, match=r"\(N, features\).*\(2, 2, 3\)"):
        fwd(torch.zeros(2, 2, 3))


@pytest.mark.parametrize("algo", ["ddpg", "td3", "sac", "dqn", "ppo"])
def test_sb3_fast_path_acts_exactly_like_the_sb3_modules(algo: str) -> None:
    torch.manual_seed(1)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
    discrete = algo in ("dqn", "ppo")
    act_space = gym.spaces.Discrete(3) if discrete else gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
    pk = {"net_arch": [32, 16], "activation": "tanh" if algo == "sac" else "relu"}
    policy = algos.build_policy(algo, obs_space, act_space, pk)
    manifest = {"hyperparameters": {"exploration_final_eps": 0.3, "action_noise_sigma": 0.2}}
    fast = SB3Net(algo, policy, manifest)
    slow = SB3Net(algo, policy, manifest)
    assert fast._fast is not None
    slow._fast = None
    obs = np.random.default_rng(0).normal(size=(40, 5)).astype(np.float32)
    for det in (True, False):
        a = fast.act(obs, det, np.random.default_rng(3))
        b = slow.act(obs, det, np.random.default_rng(3))
        assert a.dtype == b.dtype and np.array_equal(a, b), (algo, det)


def test_discrete_ppo_fast_path_gives_the_distributions_probabilities_to_the_bit() -> None:
    torch.manual_seed(4)
    space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    policy = algos.build_policy("ppo", space, gym.spaces.Discrete(5), {"net_arch": [8, 8], "activation": "tanh"})
    fast = SB3Net("ppo", policy, {})._fast
    assert fast is not None
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 7, 64, 300):  # the logits' scale spread wide, so some rows are nearly one-hot
        x = torch.as_tensor((rng.normal(size=(n, 4)) * rng.uniform(0.1, 30)).astype(np.float32))
        with torch.no_grad():
            ref = policy.get_distribution(x).distribution.probs
        assert torch.equal(fast(x), ref), n


def test_continuous_ppo_keeps_the_sb3_path() -> None:
    space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    acts = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    policy = algos.build_policy("ppo", space, acts, {"net_arch": [8], "activation": "tanh"})
    assert SB3Net("ppo", policy, {})._fast is None


def test_a_rebuilt_policy_has_no_optimiser_to_step() -> None:
    space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    policy = algos.build_policy("sac", space, gym.spaces.Box(-1.0, 1.0, (2,), np.float32), {"net_arch": [8]})
    for opt in (policy.actor.optimizer, policy.critic.optimizer):
        assert isinstance(opt, algos.ActingOnly)
        with pytest.raises(ForgetfulError, match="acts only"):
            opt.step()


def test_loading_and_acting_with_every_shipped_policy_leaves_torch_dynamo_unimported() -> None:
    """Building a torch optimiser imports torch._dynamo (about 2 s of every process that loads a
    policy: a sweep's run child and its rollout actor); a policy rebuilt to act builds none."""
    code = """
import sys
import numpy as np
from forgetful.policy.shipped import shipped_policies
from forgetful.policy.universal import UniversalPolicy
for env, feats, folder in shipped_policies():
    p = UniversalPolicy.load(folder)
    a = p.act(np.zeros((3, p.state_dim), np.float32), np.zeros((3, len(feats)), np.float32))
    assert len(a) == 3, (env, a)
print(len(shipped_policies()), "torch._dynamo" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    n, dynamo = out.stdout.split()
    assert int(n) >= 4 and dynamo == "False", out.stdout


@pytest.mark.parametrize("arch", ["mlp-narrow", "mlp-wide"])
def test_estimator_provider_fast_path_matches_the_module(arch: str) -> None:
    torch.manual_seed(2)
    layout = HistoryLayout(3, 1, 4, False)
    model = build(EstimatorSpec(arch, layout.input_dim, 2))
    fast, slow = EstimatorProvider(model, layout, 16), EstimatorProvider(model, layout, 16)
    assert fast._forward is not None
    slow._forward = None
    rng = np.random.default_rng(0)
    for p in (fast, slow):
        p.reset(np.ones(16, bool))
    for _ in range(6):
        obs = rng.normal(size=(16, 3)).astype(np.float32)
        acts = rng.normal(size=(16, 1)).astype(np.float32)
        assert np.array_equal(fast.estimate(obs), slow.estimate(obs))
        fast.observe(acts)
        slow.observe(acts)


@pytest.mark.parametrize("arch", ["mlp-narrow", "mlp-wide", "lstm", "gru"])
def test_estimates_of_some_slots_are_those_of_the_whole_batch(arch: str) -> None:
    """``estimate(obs, rows)`` (an evaluation's running episodes) gives those slots' rows of
    ``estimate(obs)``, to the bit, down to a single row (padded to ``MIN_ROWS``), and carries the
    recurrent state of exactly those slots on."""
    torch.manual_seed(3)
    layout = HistoryLayout(8, 4, 4, True)
    model = build(EstimatorSpec(arch, layout.input_dim, 2))
    n = 40
    whole, some = EstimatorProvider(model, layout, n), EstimatorProvider(model, layout, n)
    for p in (whole, some):
        p.reset(np.ones(n, bool))
    rng = np.random.default_rng(5)
    rows = np.arange(n)
    for t in range(12):  # the running slots shrink, as episodes end, to one
        obs = rng.normal(size=(n, 8)).astype(np.float32)
        ref = whole.estimate(obs)
        got = some.estimate(obs, rows)
        assert got.shape == (len(rows), 2)
        assert np.array_equal(got, ref[rows]), (t, len(rows))
        acts = rng.integers(4, size=n)
        whole.observe(acts)
        some.observe(acts)
        rows = np.sort(rng.choice(rows, max(1, len(rows) * 2 // 3), replace=False))
    if arch in ("lstm", "gru"):  # a slot that stopped early kept the state of its last estimate
        assert not torch.equal(torch.as_tensor(whole._state[0] if arch == "lstm" else whole._state),
                               torch.as_tensor(some._state[0] if arch == "lstm" else some._state))
