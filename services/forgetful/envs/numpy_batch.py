"""The part every NumPy batch environment shares: per-copy seeds, masked resets, pending contexts.

A NumPy batch (``pendulum_np``, ``acrobot_np``, ``mountaincar_np``) steps all its copies with a
handful of array operations instead of one Python ``step`` per copy, and reproduces gymnasium's
environment copy by copy. This base class holds what is not physics, with the conventions of
gymnasium's ``SyncVectorEnv`` under autoreset disabled, so the evaluation and the rollout workers
drive either the same way:

- ``reset(seed=s)`` seeds copy ``i`` with ``s + i``; ``reset(seed=[s0, None, ...])`` seeds copies one
  by one, and ``None`` continues a copy's generator (created unseeded at its first reset), as
  ``gym.Env.reset`` does with ``gymnasium.utils.seeding.np_random``;
- ``options={"reset_mask": mask}`` resets only the masked copies;
- a context given with :meth:`set_contexts` takes effect at the copy's next reset, like
  :class:`~forgetful.envs.ContextualEnv`; contexts are checked against the spec's bounds;
- copies are truncated at the registered ``TimeLimit``; stepping before every copy was reset raises
  ``gymnasium.error.ResetNeeded``.

A subclass names the context features it reads (``FEATURES``), draws a copy's initial state in
``_reset_copy`` from the copy's generator, and implements ``step`` and ``_obs``; it may derive
per-copy constants from a new context in ``_contexts_in_force``.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from .registry import EnvSpec


def _array_power_is_scalar_power() -> bool:
    """Whether ``np.power`` over arrays with an array exponent rounds ``x ** 2`` as a NumPy float64
    scalar does (both libm's ``pow`` with a scalar loop; a SIMD ``pow`` would not), on probe values."""
    x = np.random.default_rng(0).standard_normal(4096) * np.logspace(-3, 3, 4096)
    return bool(np.array_equal(np.power(x, np.full_like(x, 2.0)), [np.float64(v) ** 2 for v in x]))


_POW_EXACT = _array_power_is_scalar_power()


def scalar_square(x: np.ndarray) -> np.ndarray:
    """``x ** 2`` element by element, rounded as gymnasium's ``x ** 2`` of a NumPy float64 scalar is.

    The scalar power is libm's ``pow``, which rounds differently from ``x * x`` (and from the array
    power, which NumPy turns into ``x * x``) in about 1 case in 1,300; in a chaotic system such as
    Acrobot one last-bit difference grows into another trajectory. An array exponent keeps NumPy's
    ``pow`` loop, which is the scalar ``pow`` where the probe above says so; elsewhere each element
    goes through ``math.pow``, the same libm function, about 5x slower.
    """
    x = np.asarray(x, dtype=np.float64)
    if _POW_EXACT:
        return np.power(x, np.full_like(x, 2.0))
    return np.fromiter(map(math.pow, x.ravel().tolist(), [2.0] * x.size), np.float64, x.size).reshape(x.shape)


class NumpyBatchEnv(gym.vector.VectorEnv):
    """``len(contexts)`` copies of one environment, copy ``i`` with ``contexts[i]``, as one batch."""

    #: reset accepts one seed per copy (``seed=[s0, None, s2, ...]``), like ``SyncVectorEnv``.
    per_copy_seeds = True
    #: the context features the physics reads, the columns of ``_ctx`` and ``_next``.
    FEATURES: tuple[str, ...] = ()

    def __init__(self, spec: EnvSpec, contexts: Sequence[Mapping[str, float]], max_episode_steps: int,
                 single_observation_space: gym.Space, single_action_space: gym.Space):
        self.spec_ = spec
        self.num_envs = n = len(contexts)
        self.single_observation_space = single_observation_space
        self.single_action_space = single_action_space
        self.observation_space = gym.vector.utils.batch_space(single_observation_space, n)
        self.action_space = gym.vector.utils.batch_space(single_action_space, n)
        self.max_episode_steps = int(max_episode_steps)
        self.metadata = {"autoreset_mode": gym.vector.AutoresetMode.DISABLED}
        self._next = np.zeros((n, len(self.FEATURES)))  # contexts from each copy's next reset on
        self.set_contexts(contexts)
        self._ctx = self._next.copy()  # the contexts in force (taken from _next at reset)
        self._t = np.zeros(n, dtype=np.int64)
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._reset_once = np.zeros(n, dtype=bool)

    # -- contexts --------------------------------------------------------------------------------
    def set_contexts(self, contexts: Sequence[Mapping[str, float] | None],
                     indices: Sequence[int] | None = None) -> None:
        """Give copies ``indices`` (all by default) new contexts; each takes effect at its next reset."""
        idx = list(range(self.num_envs)) if indices is None else list(indices)
        if len(idx) != len(contexts):
            raise ValueError(f"{len(contexts)} contexts for {len(idx)} copies")
        for i, c in zip(idx, contexts):
            full = self.spec_.full_context(c)
            self._next[i] = [float(full[f]) for f in self.FEATURES]

    @property
    def contexts(self) -> list[dict[str, float]]:
        """The context each copy will use from its next reset on."""
        return [dict(zip(self.FEATURES, map(float, row))) for row in self._next]

    # -- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None):
        n = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(n)]  # SyncVectorEnv's convention
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"{len(seeds)} seeds for {n} copies")
        mask = np.ones(n, bool)
        if options and options.get("reset_mask") is not None:
            mask = np.asarray(options["reset_mask"], dtype=bool)
            if mask.shape != (n,):
                raise ValueError(f"reset_mask has shape {mask.shape}; expected ({n},)")
        idx = np.flatnonzero(mask)
        for i in idx:
            s = seeds[i]
            if s is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(None if s is None else int(s))
            self._reset_copy(int(i), self._rngs[i])
        self._ctx[idx] = self._next[idx]
        self._contexts_in_force(idx)
        self._t[idx] = 0
        self._reset_once[idx] = True
        return self._obs(), {}

    def _reset_copy(self, i: int, rng: np.random.Generator) -> None:
        """Draw copy ``i``'s initial state from its generator, as gymnasium's ``reset`` does."""
        raise NotImplementedError

    def _contexts_in_force(self, idx: np.ndarray) -> None:
        """Hook: copies ``idx`` were reset and ``_ctx[idx]`` holds their new contexts."""

    def _obs(self) -> np.ndarray:
        raise NotImplementedError

    def _start_step(self) -> None:
        """Refuse a step before every copy was reset; count the step."""
        if not self._reset_once.all():
            raise gym.error.ResetNeeded("every copy must be reset before the first step")
        self._t += 1

    def _truncated(self) -> np.ndarray:
        return self._t >= self.max_episode_steps

    def _discrete_actions(self, actions: Any, n_actions: int) -> np.ndarray:
        """Actions as int64 indices, one per copy; any value outside ``range(n_actions)`` refused."""
        a = np.asarray(actions).reshape(self.num_envs)
        ai = a.astype(np.int64)
        bad = (ai != a) | (ai < 0) | (ai >= n_actions)
        if bad.any():
            raise ValueError(f"action {a[np.flatnonzero(bad)[0]].item()!r} is not one of 0..{n_actions - 1}")
        return ai

    def close(self, **kwargs: Any) -> None:  # nothing to release
        return None
