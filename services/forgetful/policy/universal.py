"""The universal policy K(s, c): loading an artifact folder and batched, seeded action selection.

An artifact folder holds ``manifest.json`` (plain data: how to rebuild the network),
``policy.safetensors`` (its weights), ``train_contexts.json``, ``eval_contexts.json`` and
``j_star.json``. Nothing is unpickled: the SB3 ``.zip`` format is never written or read. The
manifest and the network rebuild live in :mod:`forgetful.policy.artifact` (re-exported here).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ..envs import ContextSet, get_spec, load_contexts
from ..errors import ForgetfulError
from . import algos
from .artifact import (MANIFEST_FORMAT, PolicyArtifactError, SB3Net, load_net, read_manifest,  # noqa: F401
                       sb3_from_state)
from .augment import augment
from .mirror import from_manifest as _mirror_of


class UniversalPolicy:
    """K(s, c) for one environment and feature list.

    Attributes:
        env: registry name of the environment.
        features: the context features, in the column order of every context array.
        manifest: the folder's manifest (plain data).
        dir: the folder it was loaded from (``None`` for a policy held in memory during training).
        discrete: whether actions are integers.
        obs_normalizer: the frozen observation statistics of a policy trained with ``normalize``
            (:class:`~forgetful.policy.normalize.ObsNormalizer`), else ``None``.
        mirror: the manifest's :class:`~forgetful.policy.mirror.Mirror` (one side of a feature's
            range acted through the task's reflection), else ``None``.

    Invariant: ``act`` sees the *normalised* context (value / feature norm) and the raw state and
    builds ``[context, state]`` itself, so callers never lay out the observation by hand; the
    network applies the training's observation statistics (if any) to that row, and a mirrored
    artifact's reflection is applied here too, so every caller (J*, validation, evaluation, rollout
    actors) sees the same policy.
    """

    def __init__(self, manifest: dict[str, Any], net: Any, directory: Path | None = None):
        self.manifest = manifest
        self.env: str = manifest["env"]
        self.features: tuple[str, ...] = tuple(manifest["features"])
        self.algorithm: str = manifest["algorithm"]
        self.dir = directory
        self._net = net
        self.action_space = algos.space_from_json(manifest["action_space"])
        self.discrete = isinstance(self.action_space, gym.spaces.Discrete)
        self.state_dim = int(manifest["observation"]["state_dim"])
        self.spec = get_spec(self.env)
        self.obs_normalizer = getattr(net, "obs_norm", None)
        self.mirror = _mirror_of(manifest)

    # -- loading ---------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> "UniversalPolicy":
        d = Path(path)
        m = read_manifest(d)
        wf = d / "policy.safetensors"
        if not wf.is_file():
            raise PolicyArtifactError(f"{d} has a manifest but no policy.safetensors")
        net = load_net(m, wf)
        return cls(m, net, d)

    def mirrored(self, kept: str) -> "UniversalPolicy":
        """This policy acting on the ``kept`` side of its environment's reflected feature and through
        the reflection on the other (:mod:`forgetful.policy.mirror`); the same network, not a copy."""
        from .mirror import reflection_of

        block = {"feature": reflection_of(self.env).feature, "kept": kept}
        return UniversalPolicy({**self.manifest, "mirror": block}, self._net, self.dir)

    # -- artifact contents -----------------------------------------------------------------------
    def _need_dir(self) -> Path:
        if self.dir is None:
            raise ForgetfulError("this policy is held in memory (not loaded from a folder)")
        return self.dir

    def eval_sets(self) -> list[ContextSet]:
        sets = load_contexts(self._need_dir() / "eval_contexts.json")
        return sets if isinstance(sets, list) else [sets]

    def train_contexts(self) -> ContextSet:
        s = load_contexts(self._need_dir() / "train_contexts.json")
        if isinstance(s, list):
            raise PolicyArtifactError(f"{self.dir}/train_contexts.json holds a list; expected one set")
        return s

    def j_star_data(self) -> dict[str, Any]:
        f = self._need_dir() / "j_star.json"
        if not f.is_file():
            raise PolicyArtifactError(f"{self.dir} has no j_star.json (train-policy writes it)")
        return json.loads(f.read_text())

    def j_star(self) -> np.ndarray:
        """J*(c) per evaluation set and context, (n_sets, n_ctx)."""
        return np.asarray(self.j_star_data()["j_star"], dtype=np.float64)

    # -- acting ----------------------------------------------------------------------------------
    def act(self, states: np.ndarray, contexts_norm: np.ndarray, deterministic: bool = True,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """Actions for N rows: (N,) int64 for discrete envs, (N, act_dim) float32 otherwise.

        Stochastic actions (``deterministic=False``) draw all randomness from ``rng`` (required), so
        a seeded generator reproduces them: discrete PPO samples its action probabilities, DQN is
        epsilon-greedy with its final exploration rate, DDPG/TD3 add Gaussian noise of
        ``0.1 * (high - low) / 2``, PPO/SAC sample their Gaussian (SAC through its tanh squashing);
        continuous actions are clipped to the action bounds. A mirrored policy reflects the rows on
        its other side before the network and their actions after it (:mod:`forgetful.policy.mirror`).
        """
        s = np.asarray(states, dtype=np.float32)
        c = np.asarray(contexts_norm, dtype=np.float32)
        if s.ndim != 2 or s.shape[1] != self.state_dim:
            raise ForgetfulError(f"states must be (N, {self.state_dim}) for {self.env}; got {s.shape}")
        if c.ndim != 2 or c.shape != (s.shape[0], len(self.features)):
            raise ForgetfulError(f"contexts must be (N, {len(self.features)}) matching {s.shape[0]} states; got {c.shape}")
        if not deterministic and rng is None:
            raise ForgetfulError("stochastic actions need a numpy Generator `rng` (so they are seeded)")
        if self.mirror is not None:
            return self.mirror.act(lambda s2, c2: self._net.act(augment(s2, c2), deterministic, rng), s, c)
        return self._net.act(augment(s, c), deterministic, rng)
