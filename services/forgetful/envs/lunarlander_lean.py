"""LunarLander with a leaner ``step``: gymnasium's arithmetic and Box2D calls, less Python around them.

LunarLander cannot be a NumPy batch like Pendulum's (its contacts and joints are Box2D's), and a
profile of a run's evaluation put 71-78% of it in gymnasium's ``LunarLander.step``, about half of
that the Python around ``b2World.Step``: the action check through ``Discrete.contains``, two scalar
draws from the generator, NumPy scalar square roots, and repeated attribute reads through SWIG.
:class:`LeanLunarLander` is gymnasium's class with ``step`` written again for the case the
experiments use (discrete actions as integers, no wind, no rendering); any other case runs
gymnasium's own.

It computes the same numbers in the same order, so every observation, reward and flag is
gymnasium's to the bit (``tests/test_lunarlander_lean.py`` compares whole episodes with
gymnasium's environment). Four details keep it so:

- the two dispersion draws come from one ``random(2)`` call: ``Generator.uniform(-1, 1)`` is
  ``-1 + 2 * next_double``, and ``random`` returns the same ``next_double`` values in the same order;
- ``math.sqrt`` replaces ``np.sqrt`` on Python floats: both are IEEE 754's correctly rounded root;
- every product and sum keeps gymnasium's operand order (``-ox * POWER * power`` is
  ``((-ox) * POWER) * power``, ``tip * 17 / SCALE`` is ``(tip * 17) / SCALE``);
- the side engine's direction is ``action - 2`` in the action's own type, as in gymnasium.

:func:`make_lean` builds it through gymnasium's registered spec (so ``TimeLimit``, ``spec`` and
the order check are gymnasium's), without the passive environment checker, which checks only
the first step of an environment.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d import lunar_lander as ll

_MAIN_Y = ll.MAIN_ENGINE_Y_LOCATION / ll.SCALE
_AWAY = ll.SIDE_ENGINE_AWAY
_SCALE = ll.SCALE
_MAIN_POWER = ll.MAIN_ENGINE_POWER
_SIDE_POWER = ll.SIDE_ENGINE_POWER
_SIDE_HEIGHT = ll.SIDE_ENGINE_HEIGHT
_HALF_W = ll.VIEWPORT_W / ll.SCALE / 2
_HALF_H = ll.VIEWPORT_H / ll.SCALE / 2
_LEG_DOWN = ll.LEG_DOWN / ll.SCALE
_FPS = ll.FPS
_DT = 1.0 / ll.FPS


class LeanLunarLander(ll.LunarLander):
    """gymnasium's ``LunarLander`` whose ``step`` does the same with less overhead (module doc)."""

    def step(self, action):
        if self.continuous or self.enable_wind or self.render_mode is not None or isinstance(action, np.ndarray):
            return super().step(action)
        if not (isinstance(action, (int, np.integer)) and 0 <= action < 4):
            raise ValueError(f"LunarLander action must be an integer in [0, 4), got {action!r} ({type(action)})")
        lander = self.lander
        if lander is None:
            raise RuntimeError("LunarLander.step before reset()")
        angle = lander.angle
        tip0, tip1 = math.sin(angle), math.cos(angle)
        side0, side1 = -tip1, tip0
        u = self.np_random.random(2)
        d0 = (-1.0 + 2.0 * float(u[0])) / _SCALE
        d1 = (-1.0 + 2.0 * float(u[1])) / _SCALE
        m_power = 0.0
        s_power = 0.0
        if action == 2:
            m_power = 1.0
            ox = tip0 * (_MAIN_Y + 2 * d0) + side0 * d1
            oy = -tip1 * (_MAIN_Y + 2 * d0) - side1 * d1
            pos = lander.position
            lander.ApplyLinearImpulse((-ox * _MAIN_POWER * m_power, -oy * _MAIN_POWER * m_power),
                                      (pos[0] + ox, pos[1] + oy), True)
        elif action != 0:  # 1 is the left engine, 3 the right one
            direction = action - 2
            s_power = 1.0
            ox = tip0 * d0 + side0 * (3 * d1 + direction * _AWAY / _SCALE)
            oy = -tip1 * d0 - side1 * (3 * d1 + direction * _AWAY / _SCALE)
            pos = lander.position
            lander.ApplyLinearImpulse((-ox * _SIDE_POWER * s_power, -oy * _SIDE_POWER * s_power),
                                      (pos[0] + ox - tip0 * 17 / _SCALE, pos[1] + oy + tip1 * _SIDE_HEIGHT / _SCALE),
                                      True)
        self.world.Step(_DT, 6 * 30, 2 * 30)

        pos = lander.position
        vel = lander.linearVelocity
        s0 = (pos.x - _HALF_W) / _HALF_W
        s1 = (pos.y - (self.helipad_y + _LEG_DOWN)) / _HALF_H
        s2 = vel.x * _HALF_W / _FPS
        s3 = vel.y * _HALF_H / _FPS
        s4 = lander.angle
        s5 = 20.0 * lander.angularVelocity / _FPS
        s6 = 1.0 if self.legs[0].ground_contact else 0.0
        s7 = 1.0 if self.legs[1].ground_contact else 0.0
        shaping = (-100 * math.sqrt(s0 * s0 + s1 * s1) - 100 * math.sqrt(s2 * s2 + s3 * s3)
                   - 100 * abs(s4) + 10 * s6 + 10 * s7)
        reward = 0 if self.prev_shaping is None else shaping - self.prev_shaping
        self.prev_shaping = shaping
        reward -= m_power * 0.30
        reward -= s_power * 0.03
        terminated = False
        if self.game_over or abs(s0) >= 1.0:
            terminated, reward = True, -100
        if not lander.awake:
            terminated, reward = True, +100
        return np.array((s0, s1, s2, s3, s4, s5, s6, s7), dtype=np.float32), reward, terminated, False, {}


def make_lean(**kwargs) -> gym.Env:
    """``gym.make("LunarLander-v3", **kwargs)`` with :class:`LeanLunarLander` as its environment."""
    spec = dataclasses.replace(gym.spec("LunarLander-v3"), entry_point=LeanLunarLander)
    return gym.make(spec, disable_env_checker=True, **kwargs)


__all__ = ["LeanLunarLander", "make_lean"]
