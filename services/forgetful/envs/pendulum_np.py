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
finished copies are reset with ``reset(seed=[...], options={"reset_mask": mask})``. Seeds, masks and
contexts are :class:`~forgetful.envs.numpy_batch.NumpyBatchEnv`'s.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import gymnasium as gym
import numpy as np

from .numpy_batch import NumpyBatchEnv
from .registry import EnvSpec

MAX_SPEED = 8.0
MAX_TORQUE = 2.0
DT = 0.05
MASS = 1.0
MAX_EPISODE_STEPS = 200  # Pendulum-v1's registered TimeLimit
_HIGH = np.array([np.pi, 1.0])


class PendulumVectorEnv(NumpyBatchEnv):
    """``len(contexts)`` Pendulum-v1 copies, copy ``i`` with ``contexts[i]``, stepped as one batch."""

    FEATURES = ("g", "l")

    def __init__(self, spec: EnvSpec, contexts: Sequence[Mapping[str, float]],
                 max_episode_steps: int = MAX_EPISODE_STEPS):
        high = np.array([1.0, 1.0, MAX_SPEED], dtype=np.float32)
        super().__init__(spec, contexts, max_episode_steps, gym.spaces.Box(-high, high, dtype=np.float32),
                         gym.spaces.Box(-MAX_TORQUE, MAX_TORQUE, (1,), np.float32))
        self._th = np.zeros(self.num_envs)
        self._thdot = np.zeros(self.num_envs)

    @property
    def _g(self) -> np.ndarray:  # the contexts in force, by feature
        return self._ctx[:, 0]

    @property
    def _l(self) -> np.ndarray:
        return self._ctx[:, 1]

    def _reset_copy(self, i: int, rng: np.random.Generator) -> None:
        self._th[i], self._thdot[i] = rng.uniform(low=-_HIGH, high=_HIGH)

    def step(self, actions):
        self._start_step()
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
        return self._obs(), -costs, np.zeros(self.num_envs, bool), self._truncated(), {}

    def _obs(self) -> np.ndarray:
        return np.stack([np.cos(self._th), np.sin(self._th), self._thdot], axis=1).astype(np.float32)
