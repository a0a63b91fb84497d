"""Universal policies K(s, c): the context-augmented observation, training, artifacts, loading.

Loading a policy (``UniversalPolicy.load``) imports no training module: ``PolicyConfig``,
``train_policy`` and ``compute_j_star`` are imported from :mod:`forgetful.policy.train` on first use.
"""

from .augment import ContextResamplingEnv, augment, augmented_space
from .shipped import SHIPPED, shipped_policies, shipped_policy_dir
from .universal import PolicyArtifactError, UniversalPolicy, read_manifest

_TRAINING = ("PolicyConfig", "compute_j_star", "train_policy")

__all__ = [
    "SHIPPED", "ContextResamplingEnv", "PolicyArtifactError", "PolicyConfig", "UniversalPolicy", "augment",
    "augmented_space", "compute_j_star", "read_manifest", "shipped_policies", "shipped_policy_dir",
    "train_policy",
]


def __getattr__(name: str):
    if name in _TRAINING:
        from . import train

        return getattr(train, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
