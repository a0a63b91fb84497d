"""Universal policies K(s, c): the context-augmented observation, training, artifacts, loading."""

from .augment import ContextResamplingEnv, augment, augmented_space
from .shipped import SHIPPED, shipped_policies, shipped_policy_dir
from .train import PolicyConfig, compute_j_star, train_policy
from .universal import PolicyArtifactError, UniversalPolicy, read_manifest

__all__ = [
    "SHIPPED", "ContextResamplingEnv", "PolicyArtifactError", "PolicyConfig", "UniversalPolicy", "augment",
    "augmented_space", "compute_j_star", "read_manifest", "shipped_policies", "shipped_policy_dir",
    "train_policy",
]
