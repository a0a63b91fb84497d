"""A policy artifact folder as plain data: the manifest (reading, validating, the keys every trainer
writes) and the rebuilding of its network from the manifest and the safetensors weights.

Loading a policy imports this module and :mod:`forgetful.policy.universal` only, never a training
module; the Brax network is rebuilt by :mod:`forgetful.policy.brax_net`, imported when a Brax
artifact is loaded.
"""

from __future__ import annotations

import json
import platform
from dataclasses import asdict
from importlib import metadata
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ..envs import get_spec
from ..errors import ForgetfulError
from . import algos
from .normalize import PREFIX as NORM_PREFIX
from .normalize import ObsNormalizer

MANIFEST_FORMAT = "forgetful-policy/1"
_REQUIRED = ("format", "env", "features", "algorithm", "backend", "policy_kwargs", "observation",
             "action_space", "steps", "seed")


class PolicyArtifactError(ForgetfulError):
    """A policy folder that is missing, incomplete or inconsistent (the message names the file)."""


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The validated manifest of a policy folder, or :class:`PolicyArtifactError` naming what is wrong."""
    d = Path(path)
    mf = d / "manifest.json"
    if not mf.is_file():
        raise PolicyArtifactError(f"{d} is not a policy folder: {mf} is missing")
    try:
        m = json.loads(mf.read_text())
    except json.JSONDecodeError as e:
        raise PolicyArtifactError(f"{mf} is not valid JSON: {e}") from None
    if not isinstance(m, dict):
        raise PolicyArtifactError(f"{mf} must hold a JSON object")
    missing = [k for k in _REQUIRED if k not in m]
    if missing:
        raise PolicyArtifactError(f"{mf} lacks the keys {', '.join(missing)}")
    if m["format"] != MANIFEST_FORMAT:
        raise PolicyArtifactError(f"{mf} has format {m['format']!r}; this version reads {MANIFEST_FORMAT!r}")
    spec = get_spec(m["env"])
    spec.resolve_features(m["features"])
    return m


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("forgetful", "stable-baselines3", "torch", "gymnasium", "numpy", "safetensors",
                 "box2d", "mujoco", "brax", "jax", "flax"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def machine() -> dict[str, Any]:
    """The machine a training ran on: CPU model, core count, OS (no host name)."""
    import os

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "os": platform.platform()}


def base_manifest(cfg: Any, env: str, feats: tuple[str, ...], algo: str, backend: str) -> dict[str, Any]:
    """The manifest keys every backend writes (format, env, features, context scale, versions, command)."""
    spec = get_spec(env)
    return {
        "format": MANIFEST_FORMAT, "env": env, "env_id": spec.env_id, "features": list(feats),
        "algorithm": algo, "backend": backend, "seed": cfg.seed,
        "context": {"normalisation": "value / norm", "norms": {f: spec.feature(f).norm for f in feats},
                    "defaults": {f: spec.feature(f).default for f in feats},
                    "resampled": "uniformly from the training contexts at every episode reset"},
        "n_train_contexts": cfg.n_train_contexts,
        "context_sampling": cfg.context_sampling,
        "versions": package_versions(), "machine": machine(),
        "command": cfg.command or ("python: forgetful.policy.train_policy(" + repr(config_dict(cfg)) + ")"),
    }


def config_dict(cfg: Any) -> dict[str, Any]:
    """A training configuration (a ``PolicyConfig`` dataclass) as plain JSON data, without the command."""
    d = asdict(cfg)
    d["out"] = str(d["out"])
    d["resume"] = None if d["resume"] is None else str(d["resume"])
    d["init_from"] = None if d.get("init_from") is None else str(d["init_from"])
    if not isinstance(d["features"], str):
        d["features"] = list(d["features"])
    d.pop("command")
    return d


def load_net(manifest: dict[str, Any], wf: Path) -> Any:
    """The network of a validated manifest with its weights ``wf`` (SB3 or Brax), ready to ``act``."""
    if manifest["backend"] == "sb3":
        return load_sb3_net(manifest, wf)
    if manifest["backend"] == "brax":
        from .brax_net import load_brax_net

        return load_brax_net(manifest, wf)
    raise PolicyArtifactError(f"{wf.parent / 'manifest.json'}: unknown backend {manifest['backend']!r}; "
                              f"valid: sb3, brax")


# -- SB3 networks ------------------------------------------------------------------------------------

class SB3Net:
    """Batched inference over an SB3 policy module (no SB3 algorithm object, no env needed).

    ``obs_norm``: the frozen observation statistics of a policy trained with ``normalize``, applied
    to every observation before the network (``None``: the network sees the raw observation)."""

    def __init__(self, algo: str, policy: Any, manifest: dict[str, Any], obs_norm: ObsNormalizer | None = None):
        self.algo = algo
        self.policy = policy.eval()
        self.obs_norm = obs_norm
        hp = manifest.get("hyperparameters", {})
        self.eps = float(hp.get("exploration_final_eps", 0.05))
        self.noise = float(hp.get("action_noise_sigma", 0.1))
        space = policy.action_space
        self.discrete = isinstance(space, gym.spaces.Discrete)
        if not self.discrete:
            self.low = space.low.astype(np.float32)
            self.high = space.high.astype(np.float32)
        self._fast = _fast_forward(algo, self.policy)

    def _unscale(self, a: np.ndarray) -> np.ndarray:
        # SB3's squashed actors (SAC, TD3/DDPG) work in [-1, 1].
        return self.low + 0.5 * (a + 1.0) * (self.high - self.low)

    def act(self, obs: np.ndarray, deterministic: bool, rng: np.random.Generator | None) -> np.ndarray:
        import torch

        if self.obs_norm is not None:
            obs = self.obs_norm(obs)
        x = torch.as_tensor(obs, dtype=torch.float32)
        if self._fast is not None and x.dim() == 2:
            out = self._fast(x)
            if self.algo == "dqn":
                return self._dqn_actions(out.numpy(), deterministic, rng)
            if self.algo == "ppo":  # discrete: the categorical distribution's probabilities
                probs = out.numpy().astype(np.float64)
                return probs.argmax(axis=1).astype(np.int64) if deterministic else _sample_categorical(probs, rng)
            if self.algo in ("ddpg", "td3"):
                return self._ddpg_actions(out.numpy(), deterministic, rng)
            return self._sac_actions(out[0].numpy(), out[1].numpy(), deterministic, rng)
        with torch.no_grad():
            p = self.policy
            if self.algo == "ppo":
                dist = p.get_distribution(x)
                if self.discrete:
                    probs = dist.distribution.probs.numpy().astype(np.float64)
                    if deterministic:
                        return probs.argmax(axis=1).astype(np.int64)
                    return _sample_categorical(probs, rng)
                mean = dist.distribution.mean.numpy()
                if not deterministic:
                    std = dist.distribution.stddev.numpy()
                    mean = mean + std * rng.standard_normal(mean.shape)
                return np.clip(mean, self.low, self.high).astype(np.float32)
            if self.algo == "dqn":
                return self._dqn_actions(p.q_net(x).numpy(), deterministic, rng)
            if self.algo in ("ddpg", "td3"):
                return self._ddpg_actions(p.actor(x).numpy(), deterministic, rng)
            if self.algo == "sac":
                mean, log_std, _ = p.actor.get_action_dist_params(x)
                return self._sac_actions(mean.numpy(), log_std.numpy(), deterministic, rng)
        raise ForgetfulError(f"unknown SB3 algorithm {self.algo!r}")

    def _dqn_actions(self, q: np.ndarray, deterministic: bool, rng: np.random.Generator | None) -> np.ndarray:
        a = q.argmax(axis=1).astype(np.int64)
        if not deterministic:
            explore = rng.random(len(a)) < self.eps
            a = np.where(explore, rng.integers(q.shape[1], size=len(a)), a).astype(np.int64)
        return a

    def _ddpg_actions(self, a: np.ndarray, deterministic: bool, rng: np.random.Generator | None) -> np.ndarray:
        if not deterministic:
            a = a + self.noise * rng.standard_normal(a.shape)
        return np.clip(self._unscale(np.clip(a, -1.0, 1.0)), self.low, self.high).astype(np.float32)

    def _sac_actions(self, u: np.ndarray, log_std: np.ndarray, deterministic: bool,
                     rng: np.random.Generator | None) -> np.ndarray:
        if not deterministic:
            u = u + np.exp(log_std) * rng.standard_normal(u.shape)
        return np.clip(self._unscale(np.tanh(u)), self.low, self.high).astype(np.float32)


def _fast_forward(algo: str, policy: Any):
    """The network's output for a (N, D) float32 batch through :class:`~forgetful.inference.MLPForward`
    (bit-identical to the SB3 module), or None where the network is not a plain MLP on flat input.

    DDPG/TD3: the actor's tanh output; DQN: the Q-values; SAC: ``(mean, clamped log_std)``; PPO with
    discrete actions: the action probabilities, as ``torch.distributions.Categorical(logits=...)``
    computes them (the logits less their log-sum-exp, then a softmax). PPO with continuous actions
    keeps SB3's distribution code.
    """
    import torch
    import torch.nn.functional as F
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from ..inference import MLPForward

    if algo == "ppo":
        return _ppo_probs(policy)
    if algo in ("ddpg", "td3", "sac"):
        net = policy.actor
    elif algo == "dqn":
        net = policy.q_net
    else:
        return None
    if not isinstance(net.features_extractor, FlattenExtractor):
        return None
    if algo in ("ddpg", "td3"):
        return MLPForward.of(net.mu)
    if algo == "dqn":
        return MLPForward.of(net.q_net)
    if net.use_sde or not isinstance(net.mu, torch.nn.Linear) or not isinstance(net.log_std, torch.nn.Linear):
        return None
    latent = MLPForward.of(net.latent_pi)
    if latent is None:
        return None
    from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN

    mu, ls = net.mu, net.log_std

    def sac(x):
        with torch.inference_mode():
            h = latent(x)
            return F.linear(h, mu.weight, mu.bias), torch.clamp(F.linear(h, ls.weight, ls.bias),
                                                                 LOG_STD_MIN, LOG_STD_MAX)
    return sac


def _ppo_probs(policy: Any):
    """A discrete PPO policy's action probabilities for a (N, D) float32 batch, bit-identical to
    ``policy.get_distribution(x).distribution.probs``, or None where that is not a plain MLP."""
    import torch
    import torch.nn.functional as F
    from stable_baselines3.common.distributions import CategoricalDistribution
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from ..inference import MLPForward

    if not isinstance(policy.action_dist, CategoricalDistribution) or \
            not isinstance(policy.pi_features_extractor, FlattenExtractor) or \
            not isinstance(policy.action_net, torch.nn.Linear):
        return None
    latent = MLPForward.of(policy.mlp_extractor.policy_net)
    if latent is None:
        return None
    head = policy.action_net

    def ppo(x):
        with torch.inference_mode():
            logits = F.linear(latent(x), head.weight, head.bias)
            return F.softmax(logits - logits.logsumexp(dim=-1, keepdim=True), dim=-1)
    return ppo


def _sample_categorical(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    cdf = np.cumsum(probs, axis=1)
    cdf[:, -1] = 1.0
    u = rng.random((probs.shape[0], 1))
    return (u > cdf).sum(axis=1).astype(np.int64)


def sb3_from_state(manifest: dict[str, Any], state: dict) -> SB3Net:
    """Rebuild the SB3 policy described by ``manifest`` and load ``state`` (inference part, and the
    ``obs_norm/*`` statistics where the manifest has observation normalisation) into it."""
    algo = manifest["algorithm"]
    state = dict(state)
    norm_t = {k: state.pop(k) for k in [k for k in state if k.startswith(NORM_PREFIX)]}
    obs_norm = _obs_normalizer(manifest, norm_t)
    obs_space = algos.space_from_json(manifest["observation"]["space"])
    act_space = algos.space_from_json(manifest["action_space"])
    policy = algos.build_policy(algo, obs_space, act_space, manifest["policy_kwargs"])
    missing, unexpected = policy.load_state_dict(state, strict=False)
    keep = algos.INFERENCE_PREFIXES[algo]
    bad_missing = [k for k in missing if k.startswith(keep) and not _is_training_only(algo, k)]
    if unexpected or bad_missing:
        raise PolicyArtifactError(f"policy.safetensors does not match the network in the manifest: "
                                  f"missing {bad_missing[:5]}, unexpected {list(unexpected)[:5]}")
    return SB3Net(algo, policy, manifest, obs_norm)


def _obs_normalizer(manifest: dict[str, Any], tensors: dict) -> ObsNormalizer | None:
    settings = manifest["observation"].get("normalisation")
    if settings is None:
        if tensors:
            raise PolicyArtifactError(f"policy.safetensors holds {', '.join(sorted(tensors))} but the manifest "
                                      f"has no observation normalisation")
        return None
    dim = (int(np.prod(manifest["observation"]["space"]["shape"])),)
    want = {NORM_PREFIX + "mean": dim, NORM_PREFIX + "var": dim, NORM_PREFIX + "count": ()}
    bad = [f"{k} {tuple(tensors[k].shape) if k in tensors else 'missing'}" for k, shape in want.items()
           if k not in tensors or tuple(tensors[k].shape) != shape]
    if bad:
        raise PolicyArtifactError(f"policy.safetensors does not match the manifest's observation normalisation "
                                  f"(expected shapes {want}): {', '.join(bad)}")
    return ObsNormalizer.from_artifact(settings, tensors)


def _is_training_only(algo: str, key: str) -> bool:
    return key.startswith(("actor_target.", "critic.", "critic_target.", "q_net_target."))


def load_sb3_net(manifest: dict[str, Any], wf: Path) -> SB3Net:
    from safetensors.torch import load_file

    # The env is built only to check that the spaces the manifest describes are the env's own.
    spec = get_spec(manifest["env"])
    if spec.backend == "gymnasium":
        from ..envs import make

        e = make(manifest["env"])
        try:
            want = algos.space_to_json(e.action_space)
            if want != manifest["action_space"]:
                raise PolicyArtifactError(f"manifest action space {manifest['action_space']} differs from "
                                          f"the env's {want}")
            if int(manifest["observation"]["state_dim"]) != int(np.prod(e.observation_space.shape)):
                raise PolicyArtifactError("manifest state_dim differs from the env's observation size")
        finally:
            e.close()
    return sb3_from_state(manifest, load_file(str(wf)))
