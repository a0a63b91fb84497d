"""MountainCar-v0 as one NumPy batch: gymnasium's car for every copy in a few array operations.

gymnasium's ``MountainCarEnv.step`` is a few scalar operations wrapped in about 17 microseconds of
Python a copy. This batch computes the same operations for all copies at once, so a copy
reproduces gymnasium's ``MountainCar-v0`` (under ``TimeLimit(200)``) bit for bit for the same reset
seed, context and actions: states, observations, rewards and flags (``tests/test_classic_np.py``).
gymnasium takes the slope's cosine with ``math.cos``; the batch does too, element by element
(NumPy's array cosine may round differently where it is vectorised). The limits, the goal and the
reset range are read from gymnasium's environment; the context sets ``gravity`` and ``force`` and
takes effect at a copy's next reset. Seeds, masks and contexts are
:class:`~forgetful.envs.numpy_batch.NumpyBatchEnv`'s.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

from .numpy_batch import NumpyBatchEnv
from .registry import EnvSpec

_RESET_LOW, _RESET_HIGH = -0.6, -0.4  # MountainCarEnv.reset's default bounds


class MountainCarVectorEnv(NumpyBatchEnv):
    """``len(contexts)`` MountainCar-v0 copies, copy ``i`` with ``contexts[i]``, stepped as one batch."""

    FEATURES = ("gravity", "force")

    def __init__(self, spec: EnvSpec, contexts: Sequence[Mapping[str, float]], max_episode_steps: int = 200):
        ref = MountainCarEnv()  # its limits (instance attributes) and spaces
        self._min_pos, self._max_pos = float(ref.min_position), float(ref.max_position)
        self._max_speed = float(ref.max_speed)
        self._goal_pos, self._goal_vel = float(ref.goal_position), float(ref.goal_velocity)
        super().__init__(spec, contexts, max_episode_steps, ref.observation_space, ref.action_space)
        ref.close()
        self._pos = np.zeros(self.num_envs)
        self._vel = np.zeros(self.num_envs)

    def _reset_copy(self, i: int, rng: np.random.Generator) -> None:
        self._pos[i] = rng.uniform(low=_RESET_LOW, high=_RESET_HIGH)
        self._vel[i] = 0.0

    def step(self, actions):
        a = self._discrete_actions(actions, 3)
        self._start_step()
        gravity, force = self._ctx[:, 0], self._ctx[:, 1]
        slope = np.fromiter(map(math.cos, (3 * self._pos).tolist()), np.float64, self.num_envs)
        vel = self._vel + ((a - 1) * force + slope * (-gravity))
        vel = np.clip(vel, -self._max_speed, self._max_speed)
        pos = np.clip(self._pos + vel, self._min_pos, self._max_pos)
        vel[(pos == self._min_pos) & (vel < 0)] = 0.0
        self._pos, self._vel = pos, vel
        terminated = (pos >= self._goal_pos) & (vel >= self._goal_vel)
        return self._obs(), np.full(self.num_envs, -1.0), terminated, self._truncated(), {}

    def _obs(self) -> np.ndarray:
        return np.stack([self._pos, self._vel], axis=1).astype(np.float32)
