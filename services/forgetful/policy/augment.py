"""The context-augmented observation ``[context, state]`` and the training wrapper that produces it.

The context a policy sees is always *normalised*: each feature's raw value divided by the feature's
``norm`` (its default, or a stated reference magnitude where the default is 0; see
``forgetful.envs.registry``). So the default context reads ``1`` for every feature with a non-zero
default, and LunarLander's ``GRAVITY_X`` reads ``gx / 10``. The context comes first, then the
state, exactly as the reference implementation laid it out.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ..envs import ContextSet, get_spec, normalise
from ..errors import ForgetfulError


def augment(states: np.ndarray, contexts_norm: np.ndarray) -> np.ndarray:
    """``[context, state]`` rows: (N, obs_dim) and (N, F) to (N, F + obs_dim) float32.

    A single row (1-d inputs) is accepted and returned 1-d. Row counts must agree.
    """
    s = np.asarray(states, dtype=np.float32)
    c = np.asarray(contexts_norm, dtype=np.float32)
    if s.ndim == 1 and c.ndim == 1:
        return np.concatenate([c, s]).astype(np.float32, copy=False)
    if s.ndim != 2 or c.ndim != 2 or s.shape[0] != c.shape[0]:
        raise ForgetfulError(f"augment needs states (N, obs_dim) and contexts (N, F) with the same N; "
                             f"got {s.shape} and {c.shape}")
    return np.concatenate([c, s], axis=1)


def augmented_space(state_space: gym.spaces.Box, n_features: int) -> gym.spaces.Box:
    """The Box of ``[context, state]``; context bounds are unbounded (a normalised scale has no hard edge)."""
    low = np.concatenate([np.full(n_features, -np.inf, np.float32), state_space.low.astype(np.float32)])
    high = np.concatenate([np.full(n_features, np.inf, np.float32), state_space.high.astype(np.float32)])
    return gym.spaces.Box(low, high, dtype=np.float32)


class ContextResamplingEnv(gym.Wrapper):
    """Training view of one contextual env: a new training context every episode, shown to the agent.

    Invariants: at every ``reset()`` a context is drawn uniformly from ``contexts`` with this
    wrapper's own generator (seeded by ``seed``, so a run is reproducible and copies differ only by
    their seed), written into the wrapped :class:`~forgetful.envs.ContextualEnv` before the inner
    reset, and its normalised value is prepended to every observation of that episode.
    """

    def __init__(self, env: gym.Env, contexts: ContextSet, seed: int):
        super().__init__(env)
        if not hasattr(env, "set_context"):
            raise ForgetfulError("ContextResamplingEnv wraps a forgetful contextual env (forgetful.envs.make)")
        self.contexts = contexts
        spec = get_spec(contexts.env)
        self._norm = normalise(spec, contexts.features, contexts.values)  # (M, F)
        self._rng = np.random.default_rng(seed)
        self._current = self._norm[0]
        self.observation_space = augmented_space(env.observation_space, len(contexts.features))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        i = int(self._rng.integers(len(self.contexts)))
        self.env.set_context(self.contexts.context(i))
        self._current = self._norm[i]
        obs, info = self.env.reset(seed=seed, options=options)
        return augment(obs, self._current), info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return augment(obs, self._current), r, term, trunc, info
