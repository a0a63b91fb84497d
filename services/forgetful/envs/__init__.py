"""Contextual environments: registry, context application, seeded sampling, vectorised stepping."""

from .contextual import (ContextualEnv, context_array, make, make_vec, max_episode_steps, seeds_per_copy,
                         set_contexts, steps_one_by_one)
from .registry import REGISTRY, ContextError, EnvSpec, Feature, denormalise, get_spec, list_envs, normalise
from .sampling import (TRAIN_SAMPLING, ContextSet, load_contexts, sample_eval, sample_eval_sets, sample_train,
                       save_contexts)

__all__ = [
    "REGISTRY", "TRAIN_SAMPLING", "ContextError", "ContextSet", "ContextualEnv", "EnvSpec", "Feature", "context_array",
    "denormalise", "get_spec", "list_envs", "load_contexts", "make", "make_vec",
    "max_episode_steps", "normalise", "sample_eval", "sample_eval_sets", "sample_train", "save_contexts",
    "seeds_per_copy", "set_contexts", "steps_one_by_one",
]
