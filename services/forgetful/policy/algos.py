"""Algorithm defaults per environment and the rebuilding of SB3 policies from plain data.

The defaults follow the reference implementation (rl-zoo settings; see
``shared/reference/original-implementation.md``). ``steps`` defaults are the rl-zoo budgets times
``2 * F + 1`` as the paper did; the shipped policies were trained with smaller budgets (recorded in
each manifest and in ``docs/policies.md``).

Everything needed to rebuild a policy is JSON: the policy class is chosen from the algorithm name,
``net_arch`` is a list (or a dict for SAC/TD3 actor/critic), the activation is a name from
:data:`ACTIVATIONS`. No pickle is involved at any point.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ..errors import ForgetfulError

SB3_ALGOS = ("ppo", "ddpg", "td3", "sac", "dqn")
BRAX_ALGOS = ("brax-ppo",)

ACTIVATIONS = ("relu", "tanh", "elu", "leaky_relu")

# rl-zoo budget (steps for the un-augmented env) per environment; multiplied by 2F+1 for the default.
ZOO_STEPS = {"pendulum": 20_000, "acrobot": 1_000_000, "mountaincar": 120_000, "lunarlander": 1_000_000,
             "ant": 1_000_000, "halfcheetah": 1_000_000, "brax-ant": 50_000_000,
             "brax-halfcheetah": 50_000_000}

DEFAULT_ALGO = {"pendulum": "ddpg", "acrobot": "ppo", "mountaincar": "dqn", "lunarlander": "ppo",
                "ant": "sac", "halfcheetah": "sac", "brax-ant": "brax-ppo", "brax-halfcheetah": "brax-ppo"}

# Hyperparameters by (env, algo). ``n_envs`` and ``action_noise_sigma`` are ours (not SB3 keywords);
# ``policy_kwargs`` holds JSON-able net_arch/activation; everything else goes to the SB3 constructor.
_HP: dict[tuple[str, str], dict[str, Any]] = {
    ("pendulum", "ddpg"): dict(n_envs=1, learning_rate=1e-3, gamma=0.98, buffer_size=200_000,
                               learning_starts=10_000, train_freq=1, gradient_steps=1, batch_size=256,
                               action_noise_sigma=0.1,
                               policy_kwargs=dict(net_arch=[400, 300], activation="relu")),
    ("pendulum", "td3"): dict(n_envs=1, learning_rate=1e-3, gamma=0.98, buffer_size=200_000,
                              learning_starts=10_000, train_freq=1, gradient_steps=1, batch_size=256,
                              action_noise_sigma=0.1,
                              policy_kwargs=dict(net_arch=[400, 300], activation="relu")),
    ("acrobot", "ppo"): dict(n_envs=16, n_steps=256, gae_lambda=0.94, gamma=0.99, n_epochs=4,
                             ent_coef=0.0, batch_size=64,
                             policy_kwargs=dict(net_arch=[64, 64], activation="tanh")),
    ("lunarlander", "ppo"): dict(n_envs=16, n_steps=1024, batch_size=64, gae_lambda=0.98, gamma=0.999,
                                 n_epochs=4, ent_coef=0.01,
                                 policy_kwargs=dict(net_arch=[64, 64], activation="tanh")),
    ("mountaincar", "ppo"): dict(n_envs=16, n_steps=16, gae_lambda=0.98, gamma=0.99, n_epochs=4,
                                 ent_coef=0.0, batch_size=64,
                                 policy_kwargs=dict(net_arch=[64, 64], activation="tanh")),
    ("mountaincar", "dqn"): dict(n_envs=1, learning_rate=4e-3, batch_size=128, buffer_size=10_000,
                                 learning_starts=1_000, gamma=0.98, target_update_interval=600,
                                 train_freq=16, gradient_steps=8, exploration_fraction=0.2,
                                 exploration_final_eps=0.07,
                                 policy_kwargs=dict(net_arch=[256, 256], activation="relu")),
    ("ant", "sac"): dict(n_envs=1, learning_starts=10_000, buffer_size=1_000_000, batch_size=256,
                         policy_kwargs=dict(net_arch=[256, 256], activation="relu")),
    ("halfcheetah", "sac"): dict(n_envs=1, learning_starts=10_000, buffer_size=1_000_000, batch_size=256,
                                 policy_kwargs=dict(net_arch=[256, 256], activation="relu")),
    ("ant", "td3"): dict(n_envs=1, learning_starts=10_000, buffer_size=1_000_000, batch_size=256,
                         action_noise_sigma=0.1, policy_kwargs=dict(net_arch=[400, 300], activation="relu")),
    ("halfcheetah", "td3"): dict(n_envs=1, learning_starts=10_000, buffer_size=1_000_000, batch_size=256,
                                 action_noise_sigma=0.1,
                                 policy_kwargs=dict(net_arch=[400, 300], activation="relu")),
}

# Generic fallbacks for (env, algo) pairs the reference did not tune (SB3 defaults, small nets).
_GENERIC: dict[str, dict[str, Any]] = {
    "ppo": dict(n_envs=8, n_steps=256, batch_size=64, policy_kwargs=dict(net_arch=[64, 64], activation="tanh")),
    "ddpg": dict(n_envs=1, learning_starts=1_000, buffer_size=200_000, action_noise_sigma=0.1,
                 policy_kwargs=dict(net_arch=[400, 300], activation="relu")),
    "td3": dict(n_envs=1, learning_starts=1_000, buffer_size=200_000, action_noise_sigma=0.1,
                policy_kwargs=dict(net_arch=[400, 300], activation="relu")),
    "sac": dict(n_envs=1, learning_starts=1_000, buffer_size=200_000,
                policy_kwargs=dict(net_arch=[256, 256], activation="relu")),
    "dqn": dict(n_envs=1, learning_starts=1_000, buffer_size=50_000,
                policy_kwargs=dict(net_arch=[64, 64], activation="relu")),
}


def default_algo(env: str) -> str:
    if env not in DEFAULT_ALGO:
        raise ForgetfulError(f"no default algorithm for environment {env!r}; valid: {', '.join(DEFAULT_ALGO)}")
    return DEFAULT_ALGO[env]


def default_steps(env: str, n_features: int) -> int:
    return int(ZOO_STEPS[env] * (2 * n_features + 1))


def hyperparameters(env: str, algo: str) -> dict[str, Any]:
    """A fresh copy of the defaults for ``(env, algo)`` (tuned pair, else the algorithm's generic set)."""
    import copy

    if algo not in SB3_ALGOS:
        raise ForgetfulError(f"unknown SB3 algorithm {algo!r}; valid: {', '.join(SB3_ALGOS)}")
    return copy.deepcopy(_HP.get((env, algo), _GENERIC[algo]))


#: hyperparameters that may be a linear schedule, written as rl-zoo writes it: ``"lin_3e-4"`` starts
#: at 3e-4 and falls linearly to 0 at the last requested step (over the whole run, resumed parts
#: included, for as long as the requested steps stay the same)
SCHEDULED = ("learning_rate", "clip_range")


def schedules(hp: dict[str, Any]) -> dict[str, Any]:
    """``hp`` with every ``"lin_<start>"`` value of :data:`SCHEDULED` made an SB3 schedule (a
    function of the remaining progress); a malformed one is an error naming it."""
    from stable_baselines3.common.utils import LinearSchedule

    out = dict(hp)
    for k in SCHEDULED:
        v = out.get(k)
        if not isinstance(v, str):
            continue
        try:
            if not v.startswith("lin_"):
                raise ValueError
            start = float(v[len("lin_"):])
        except ValueError:
            raise ForgetfulError(f"hyperparameter {k}={v!r}: a schedule is written lin_<start>, e.g. lin_3e-4") from None
        if not start > 0:
            raise ForgetfulError(f"hyperparameter {k}={v!r}: the schedule's start must be positive")
        out[k] = LinearSchedule(start, 0.0, 1.0)
    return out


def check_action_space(algo: str, space: gym.Space, env: str) -> None:
    discrete = isinstance(space, gym.spaces.Discrete)
    if algo == "dqn" and not discrete:
        raise ForgetfulError(f"algorithm 'dqn' needs discrete actions; {env!r} has {space}")
    if algo in ("ddpg", "td3", "sac") and discrete:
        raise ForgetfulError(f"algorithm {algo!r} needs continuous actions; {env!r} has {space}; use ppo or dqn")


def torch_policy_kwargs(pk: dict[str, Any]) -> dict[str, Any]:
    """JSON policy kwargs (activation by name) to the SB3 keywords (activation class)."""
    import torch.nn as nn

    classes = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
    out = dict(pk)
    act = out.pop("activation", None)
    if act is not None:
        if act not in classes:
            raise ForgetfulError(f"unknown activation {act!r}; valid: {', '.join(ACTIVATIONS)}")
        out["activation_fn"] = classes[act]
    return out


def policy_class(algo: str):
    """The SB3 policy class an algorithm's ``"MlpPolicy"`` resolves to."""
    if algo == "ppo":
        from stable_baselines3.common.policies import ActorCriticPolicy

        return ActorCriticPolicy
    if algo in ("ddpg", "td3"):
        from stable_baselines3.td3.policies import TD3Policy

        return TD3Policy
    if algo == "sac":
        from stable_baselines3.sac.policies import SACPolicy

        return SACPolicy
    if algo == "dqn":
        from stable_baselines3.dqn.policies import DQNPolicy

        return DQNPolicy
    raise ForgetfulError(f"unknown SB3 algorithm {algo!r}; valid: {', '.join(SB3_ALGOS)}")


# Parts of each policy's state_dict that inference needs; the rest (critics, target networks) is
# training state and is not shipped, which keeps the artifacts small.
INFERENCE_PREFIXES = {"ppo": ("",), "ddpg": ("actor.",), "td3": ("actor.",), "sac": ("actor.",),
                      "dqn": ("q_net.",)}


def inference_state(algo: str, state: dict) -> dict:
    pre = INFERENCE_PREFIXES[algo]
    return {k: v for k, v in state.items() if k.startswith(pre)}


class ActingOnly:
    """The optimiser a rebuilt policy holds: none. SB3's policies build one in their constructor,
    but a rebuilt policy only acts (training continues from policy/checkpoint.py's state, never from
    an artifact), and constructing any torch optimiser imports ``torch._dynamo``, about 2 s of every
    process that loads a policy (a sweep's run child and its rollout actor, docs/benchmarks.md)."""

    def __init__(self, params, **_):
        pass

    def step(self, *_, **__):
        raise ForgetfulError("a policy rebuilt from an artifact acts only; it has no optimiser to step")

    zero_grad = step


def build_policy(algo: str, observation_space: gym.Space, action_space: gym.Space, policy_kwargs: dict[str, Any]):
    """A fresh SB3 policy (random weights) for the given spaces and JSON policy kwargs, for acting:
    its optimiser is :class:`ActingOnly`."""
    cls = policy_class(algo)
    return cls(observation_space, action_space, lambda _: 0.0, optimizer_class=ActingOnly,
               **torch_policy_kwargs(policy_kwargs))


def space_to_json(space: gym.Space) -> dict[str, Any]:
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "discrete", "n": int(space.n)}
    if isinstance(space, gym.spaces.Box):
        return {"type": "box", "shape": list(space.shape), "low": _nums(space.low), "high": _nums(space.high)}
    raise ForgetfulError(f"unsupported space {space}")


def space_from_json(d: dict[str, Any]) -> gym.Space:
    if d["type"] == "discrete":
        return gym.spaces.Discrete(int(d["n"]))
    if d["type"] == "box":
        low = np.array([float(x) for x in d["low"]], dtype=np.float32).reshape(d["shape"])
        high = np.array([float(x) for x in d["high"]], dtype=np.float32).reshape(d["shape"])
        return gym.spaces.Box(low, high, dtype=np.float32)
    raise ForgetfulError(f"unsupported space type {d.get('type')!r} in manifest")


def _nums(a: np.ndarray) -> list:
    # JSON has no infinity: write the strings float() reads back.
    return [("inf" if x > 0 else "-inf") if np.isinf(x) else float(x) for x in np.asarray(a, np.float64).ravel()]
