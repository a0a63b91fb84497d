"""Pendulum-v1 as one NumPy batch: every copy stepped by a handful of array operations.

gymnasium's ``SyncVectorEnv`` steps copies one by one through Python (``Pendulum.step`` plus four
wrappers, ~30 microseconds a copy here); the physics itself is a few multiply-adds. This batch
computes the same equations for all copies at once, with the same floating-point types in the same
order, so a copy reproduces gymnasium's ``Pendulum-v1`` (under ``TimeLimit(200)``) bit for bit for
the same reset seed, context and actions: states, observations and truncation flags are identical.
Rewards agree to within one rounding step of the cost terms (a few 1e-10 per step): gymnasium
squares NumPy *scalars* with ``x ** 2``, whose scalar power rounds differently from the array
product in about 1 case in 1000. ``tests/test_pendulum_np.py`` checks both.

Details kept from gymnasium 1.x: each copy owns a generator that ``reset(seed=s)`` re-creates with
``gymnasium.utils.seeding.np_random(s)`` and the initial state is ``uniform(-[pi, 1], [pi, 1])``;
the torque is clipped to +-2 and stays float32 where gymnasium's scalar arithmetic keeps it float32;
``m`` is 1; the context (``g``, ``l``) of a copy takes effect at its next reset, like
:class:`~forgetful.envs.ContextualEnv`. Autoreset is disabled, as in the other vector envs here:
finished copies are reset with ``reset(seed=[...], options={"reset_mask": mask})``.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from .registry import EnvSpec

MAX_SPEED = 8.0
MAX_TORQUE = 2.0
DT = 0.05
MASS = 1.0
MAX_EPISODE_STEPS = 200  # Pendulum-v1's registered TimeLimit
_HIGH = np.array([np.pi, 1.0])


class PendulumVectorEnv(gym.vector.VectorEnv):
    """``len(contexts)`` Pendulum-v1 copies, copy ``i`` with ``contexts[i]``, stepped as one batch."""

    #: reset accepts one seed per copy (``seed=[s0, None, s2, ...]``), like ``SyncVectorEnv``.
    per_copy_seeds = True

    def __init__(self, spec: EnvSpec, contexts: Sequence[Mapping[str, float]],
                 max_episode_steps: int = MAX_EPISODE_STEPS):
        self.spec_ = spec
        self.num_envs = len(contexts)
        high = np.array([1.0, 1.0, MAX_SPEED], dtype=np.float32)
        self.single_observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-MAX_TORQUE, MAX_TORQUE, (1,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.max_episode_steps = int(max_episode_steps)
        self.metadata = {"autoreset_mode": gym.vector.AutoresetMode.DISABLED}
        n = self.num_envs
        self._next_g = np.zeros(n)
        self._next_l = np.zeros(n)
        self.set_contexts(contexts)
        self._g = self._next_g.copy()  # the contexts in force (taken from _next_* at reset)
        self._l = self._next_l.copy()
        self._th = np.zeros(n)
        self._thdot = np.zeros(n)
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
            self._next_g[i] = float(full["g"])
            self._next_l[i] = float(full["l"])

    @property
    def contexts(self) -> list[dict[str, float]]:
        """The context each copy will use from its next reset on."""
        return [{"g": float(g), "l": float(l)} for g, l in zip(self._next_g, self._next_l)]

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
            self._th[i], self._thdot[i] = self._rngs[i].uniform(low=-_HIGH, high=_HIGH)
        self._g[idx] = self._next_g[idx]
        self._l[idx] = self._next_l[idx]
        self._t[idx] = 0
        self._reset_once[idx] = True
        return self._obs(), {}

    def step(self, actions):
        if not self._reset_once.all():
            raise gym.error.ResetNeeded("every copy must be reset before the first step")
        a = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)
        u = np.clip(a, -MAX_TORQUE, MAX_TORQUE)[:, 0]
        th, thdot, g, l = self._th, self._thdot, self._g, self._l
        # gymnasium: angle_normalize(th)**2 + .1 * thdot**2 + .001 * (u**2), u a float32 scalar
        ang = ((th + np.pi) % (2 * np.pi)) - np.pi
        costs = ang * ang + 0.1 * (thdot * thdot) + 0.001 * (u * u)
        # gymnasium computes 3.0 / (m * l**2) in float64, then multiplies the float32 torque in float32
        torque_term = (3.0 / (MASS * (l * l))).astype(np.float32) * u
        newthdot = thdot + (3 * g / (2 * l) * np.sin(th) + torque_term) * DT
        newthdot = np.clip(newthdot, -MAX_SPEED, MAX_SPEED)
        self._th = th + newthdot * DT
        self._thdot = newthdot
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        return self._obs(), -costs, np.zeros(self.num_envs, bool), truncated, {}

    def _obs(self) -> np.ndarray:
        return np.stack([np.cos(self._th), np.sin(self._th), self._thdot], axis=1).astype(np.float32)

    def close(self, **kwargs: Any) -> None:  # nothing to release
        return None
