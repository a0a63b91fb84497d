"""Observation normalisation of SB3 policies: the ``normalize`` hyperparameter and the frozen
VecNormalize statistics an artifact carries.

Training wraps the env copies in SB3's ``VecNormalize`` (running statistics are SB3's, never ours).
An artifact stores the observation statistics of its best-weights step as tensors
``obs_norm/mean``, ``obs_norm/var``, ``obs_norm/count`` in ``policy.safetensors`` and
``epsilon``/``clip_obs`` in ``manifest["observation"]["normalisation"]``; :class:`ObsNormalizer`
applies them at inference with VecNormalize's own arithmetic, and never updates them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ForgetfulError

PREFIX = "obs_norm/"
# VecNormalize's keyword arguments a run may set, with SB3's defaults (``gamma`` defaults to the
# algorithm's discount, as rl-zoo does).
_DEFAULTS: dict[str, Any] = {"norm_obs": True, "norm_reward": True, "clip_obs": 10.0, "clip_reward": 10.0,
                             "epsilon": 1e-8}


def resolve_normalize(value: Any, gamma: float) -> dict[str, Any] | bool:
    """The ``normalize`` hyperparameter as used: ``False``, or every VecNormalize setting.

    ``true`` is rl-zoo's ``normalize: true`` (observations and rewards, SB3's clips and epsilon,
    the algorithm's ``gamma``); an object sets some of ``norm_obs``, ``norm_reward``, ``clip_obs``,
    ``clip_reward``, ``epsilon``, ``gamma`` and takes the rest from that."""
    if value is False:
        return False
    if value is True:
        value = {}
    if not isinstance(value, dict):
        raise ForgetfulError(f"hyperparameter normalize must be true, false or an object with keys "
                             f"{', '.join([*_DEFAULTS, 'gamma'])}; got {value!r}")
    out: dict[str, Any] = {**_DEFAULTS, "gamma": float(gamma)}
    for k, v in value.items():
        if k not in out:
            raise ForgetfulError(f"normalize key {k!r} is not a VecNormalize setting "
                                 f"(known: {', '.join(out)})")
        if k in ("norm_obs", "norm_reward"):
            if not isinstance(v, bool):
                raise ForgetfulError(f"normalize {k} must be true or false, got {v!r}")
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 \
                or (k == "gamma" and v > 1) or not np.isfinite(v):
            raise ForgetfulError(f"normalize {k} must be a positive number{' <= 1' if k == 'gamma' else ''}, "
                                 f"got {v!r}")
        out[k] = v if k in ("norm_obs", "norm_reward") else float(v)
    return out


class ObsNormalizer:
    """Frozen observation statistics: ``clip((obs - mean) / sqrt(var + epsilon), +-clip_obs)`` as
    float32, the arithmetic of ``VecNormalize.normalize_obs`` (float64 statistics)."""

    def __init__(self, mean: np.ndarray, var: np.ndarray, count: float, epsilon: float, clip_obs: float):
        self.mean = np.array(mean, dtype=np.float64)
        self.var = np.array(var, dtype=np.float64)
        self.mean.flags.writeable = self.var.flags.writeable = False
        self.count, self.epsilon, self.clip_obs = float(count), float(epsilon), float(clip_obs)

    @classmethod
    def of(cls, vec_normalize: Any) -> "ObsNormalizer | None":
        """A snapshot of a live ``VecNormalize``'s observation statistics (None where it has none)."""
        if vec_normalize is None or not vec_normalize.norm_obs:
            return None
        rms = vec_normalize.obs_rms
        return cls(rms.mean, rms.var, rms.count, vec_normalize.epsilon, vec_normalize.clip_obs)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs,
                       self.clip_obs).astype(np.float32)

    # -- in an artifact ----------------------------------------------------------------------------
    def tensors(self) -> dict:
        import torch

        return {PREFIX + "mean": torch.from_numpy(self.mean.copy()), PREFIX + "var": torch.from_numpy(self.var.copy()),
                PREFIX + "count": torch.tensor(self.count, dtype=torch.float64)}

    def manifest(self) -> dict[str, Any]:
        return {"by": "stable_baselines3 VecNormalize (observation statistics, frozen)",
                "formula": "clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs), obs = [context_norm, state]",
                "tensors": [PREFIX + "mean", PREFIX + "var", PREFIX + "count"],
                "epsilon": self.epsilon, "clip_obs": self.clip_obs}

    @classmethod
    def from_artifact(cls, settings: dict[str, Any], tensors: dict) -> "ObsNormalizer":
        """From the manifest's ``normalisation`` settings and the ``obs_norm/*`` tensors (checked by
        the caller, :func:`forgetful.policy.artifact.sb3_from_state`)."""
        return cls(tensors[PREFIX + "mean"].numpy(), tensors[PREFIX + "var"].numpy(),
                   float(tensors[PREFIX + "count"]), settings["epsilon"], settings["clip_obs"])
