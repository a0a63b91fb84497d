"""Acrobot-v1 as one NumPy batch: gymnasium's RK4 step for every copy in a few array operations.

gymnasium's ``AcrobotEnv.step`` integrates the two-link equations with four calls of ``_dsdt`` on
NumPy scalars (about 50 microseconds a copy here, most of it Python). This batch evaluates the same
expressions for all copies at once, in the same order and with the same roundings, so a copy
reproduces gymnasium's ``Acrobot-v1`` (under ``TimeLimit(500)``) bit for bit for the same reset
seed, context and actions: states, observations, rewards and the terminated and truncated flags
(``tests/test_classic_np.py`` checks them over thousands of steps). What that takes:

- the sub-expressions gymnasium computes from Python floats alone (``-m2 * l1 * lc2``, ``l1**2``,
  ...) are computed once per copy from Python floats, left to right as gymnasium's expressions go;
- squares of NumPy scalars (``dtheta2**2``, ``d2**2``) go through
  :func:`~forgetful.envs.numpy_batch.scalar_square`, libm's ``pow`` as gymnasium's scalars use it;
- the state drawn at reset is float32 and the first observation is computed from it in float32
  (gymnasium's ``cos`` of a float32 scalar); from the first step on the state is float64;
- ``wrap`` and ``bound`` of the angles and velocities as gymnasium's loops and ``min``/``max``.

The constants (masses, lengths, centres of mass, inertia, velocity limits, ``dt``) are read from
gymnasium's ``AcrobotEnv``; the context sets ``LINK_MASS_1`` and ``LINK_LENGTH_1`` and takes effect
at a copy's next reset. gymnasium's defaults are assumed and checked: no torque noise, the "book"
dynamics. Seeds, masks and contexts are :class:`~forgetful.envs.numpy_batch.NumpyBatchEnv`'s.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.acrobot import AcrobotEnv

from .numpy_batch import NumpyBatchEnv, scalar_square
from .registry import EnvSpec

_PI = np.pi
_G = 9.8  # AcrobotEnv._dsdt's gravity
_DT = float(AcrobotEnv.dt)
_DT2 = (_DT - 0.0) / 2.0  # rk4's dt2 over gymnasium's time points [0, dt]
_DT6 = (_DT - 0.0) / 6.0


class AcrobotVectorEnv(NumpyBatchEnv):
    """``len(contexts)`` Acrobot-v1 copies, copy ``i`` with ``contexts[i]``, stepped as one batch."""

    FEATURES = ("LINK_MASS_1", "LINK_LENGTH_1")

    def __init__(self, spec: EnvSpec, contexts: Sequence[Mapping[str, float]], max_episode_steps: int = 500):
        if AcrobotEnv.torque_noise_max != 0.0 or AcrobotEnv.book_or_nips != "book":
            raise RuntimeError("the Acrobot batch reproduces gymnasium's noiseless 'book' dynamics only")
        high = np.array([1.0, 1.0, 1.0, 1.0, AcrobotEnv.MAX_VEL_1, AcrobotEnv.MAX_VEL_2], dtype=np.float32)
        n = len(contexts)
        super().__init__(spec, contexts, max_episode_steps, gym.spaces.Box(-high, high, dtype=np.float32),
                         gym.spaces.Discrete(3))
        self._s = np.zeros((4, n))  # theta1, theta2, dtheta1, dtheta2 (float64 from the first step)
        self._s32 = np.zeros((4, n), dtype=np.float32)  # the float32 state drawn at reset
        self._fresh = np.zeros(n, dtype=bool)  # reset and not stepped since: the state is float32
        self._c = {name: np.zeros(n) for name in ("t1", "A", "B", "E", "G", "H", "K", "L")}
        self._m2, self._moi = float(AcrobotEnv.LINK_MASS_2), float(AcrobotEnv.LINK_MOI)
        lc2 = float(AcrobotEnv.LINK_COM_POS_2)
        self._lc2sq = lc2**2
        self._phi2_k = self._m2 * lc2 * _G
        self._den_k = self._m2 * lc2**2 + self._moi

    def _contexts_in_force(self, idx: np.ndarray) -> None:
        # gymnasium's sub-expressions of Python floats alone, per copy, in its order of evaluation
        m2, lc1, lc2 = self._m2, float(AcrobotEnv.LINK_COM_POS_1), float(AcrobotEnv.LINK_COM_POS_2)
        c = self._c
        for i in idx:
            m1, l1 = (float(v) for v in self._ctx[i])
            c["t1"][i] = m1 * lc1**2                      # d1 = t1 + m2 * (A + B * cos(theta2)) + I1 + I2
            c["A"][i] = l1**2 + lc2**2
            c["B"][i] = 2 * l1 * lc2
            c["E"][i] = l1 * lc2                          # d2 = m2 * (lc2**2 + E * cos(theta2)) + I2
            c["G"][i] = -m2 * l1 * lc2                    # phi1 = G * dtheta2**2 * sin(theta2)
            c["H"][i] = 2 * m2 * l1 * lc2                 #   - H * dtheta2 * dtheta1 * sin(theta2)
            c["K"][i] = (m1 * lc1 + m2 * l1) * _G         #   + K * cos(theta1 - pi / 2) + phi2
            c["L"][i] = m2 * l1 * lc2                     # ddtheta2's L * dtheta1**2 * sin(theta2)

    def _reset_copy(self, i: int, rng: np.random.Generator) -> None:
        self._s32[:, i] = rng.uniform(low=-0.1, high=0.1, size=(4,)).astype(np.float32)
        self._s[:, i] = self._s32[:, i]
        self._fresh[i] = True

    def _dsdt(self, th1, th2, dth1, dth2, a):
        """gymnasium's ``_dsdt`` for every copy: (dtheta1, dtheta2, ddtheta1, ddtheta2)."""
        c = self._c
        m2, I1, I2 = self._m2, self._moi, self._moi
        cos2, sin2 = np.cos(th2), np.sin(th2)
        d1 = c["t1"] + m2 * (c["A"] + c["B"] * cos2) + I1 + I2
        d2 = m2 * (self._lc2sq + c["E"] * cos2) + I2
        phi2 = self._phi2_k * np.cos(th1 + th2 - _PI / 2.0)
        phi1 = (c["G"] * scalar_square(dth2) * sin2 - c["H"] * dth2 * dth1 * sin2
                + c["K"] * np.cos(th1 - _PI / 2) + phi2)
        ddth2 = ((a + d2 / d1 * phi1 - c["L"] * scalar_square(dth1) * sin2 - phi2)
                 / (self._den_k - scalar_square(d2) / d1))
        ddth1 = -(d2 * ddth2 + phi1) / d1
        return dth1, dth2, ddth1, ddth2

    def step(self, actions):
        a = self._discrete_actions(actions, 3) - 1.0  # AVAIL_TORQUE = [-1, 0, +1]
        self._start_step()
        y0 = tuple(self._s)
        k1 = self._dsdt(*y0, a)
        k2 = self._dsdt(*(y + _DT2 * k for y, k in zip(y0, k1)), a)
        k3 = self._dsdt(*(y + _DT2 * k for y, k in zip(y0, k2)), a)
        k4 = self._dsdt(*(y + _DT * k for y, k in zip(y0, k3)), a)
        ns = [y + _DT6 * (q1 + 2 * q2 + 2 * q3 + q4) for y, q1, q2, q3, q4 in zip(y0, k1, k2, k3, k4)]
        ns[0], ns[1] = _wrap(ns[0]), _wrap(ns[1])
        ns[2] = np.minimum(np.maximum(ns[2], -AcrobotEnv.MAX_VEL_1), AcrobotEnv.MAX_VEL_1)
        ns[3] = np.minimum(np.maximum(ns[3], -AcrobotEnv.MAX_VEL_2), AcrobotEnv.MAX_VEL_2)
        self._s = np.stack(ns)
        self._fresh[:] = False
        terminated = -np.cos(self._s[0]) - np.cos(self._s[1] + self._s[0]) > 1.0
        reward = np.where(terminated, 0.0, -1.0)
        return self._obs(), reward, terminated, self._truncated(), {}

    def _obs(self) -> np.ndarray:
        s = self._s
        obs = np.stack([np.cos(s[0]), np.sin(s[0]), np.cos(s[1]), np.sin(s[1]), s[2], s[3]], axis=1)
        obs = obs.astype(np.float32)
        if self._fresh.any():  # gymnasium's first observation: cos and sin of float32 scalars
            f, s32 = self._fresh, self._s32[:, self._fresh]
            obs[f] = np.stack([np.cos(s32[0]), np.sin(s32[0]), np.cos(s32[1]), np.sin(s32[1]), s32[2], s32[3]],
                              axis=1)
        return obs


def _wrap(x: np.ndarray) -> np.ndarray:
    """gymnasium's ``wrap(x, -pi, pi)``: subtract or add 2 pi until inside, copy by copy."""
    lo, hi = -_PI, _PI
    diff = hi - lo
    while (over := x > hi).any():
        x = np.where(over, x - diff, x)
    while (under := x < lo).any():
        x = np.where(under, x + diff, x)
    return x
