"""Contextual gymnasium environments: a wrapper that owns the context and re-applies it on reset."""

from __future__ import annotations

import importlib
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np

from .registry import EnvSpec, get_spec


class ContextualEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """A gymnasium env whose dynamics follow ``context``.

    Invariants: the context is validated against the feature bounds when set; it is written into
    the *unwrapped instance* (never a class or module) before every inner ``reset()`` and, where
    reset rebuilds the physics (LunarLander), again right after it. A new context set between
    episodes takes effect at the next ``reset()``.
    """

    def __init__(self, env: gym.Env, spec: EnvSpec | str, context: Mapping[str, float] | None = None):
        spec = get_spec(spec) if isinstance(spec, str) else spec
        gym.utils.RecordConstructorArgs.__init__(self, spec=spec.name, context=dict(context or {}))
        gym.Wrapper.__init__(self, env)
        self.spec_ = spec
        self._context = spec.full_context(context)
        self._apply_before()

    @property
    def context(self) -> dict[str, float]:
        """The full context (every feature) this env uses from its next reset on."""
        return dict(self._context)

    def set_context(self, context: Mapping[str, float] | None) -> None:
        self._context = self.spec_.full_context(context)

    def _apply_before(self) -> None:
        if self.spec_.before_reset is not None:
            self.spec_.before_reset(self.env, self._context)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if options and "context" in options:
            self.set_context(options["context"])
        self._apply_before()
        obs, info = self.env.reset(seed=seed, options=options)
        if self.spec_.after_reset is not None:
            self.spec_.after_reset(self.env, self._context)
        info = dict(info)
        info["context"] = self.context
        return obs, info


def make(name: str, context: Mapping[str, float] | None = None, seed: int | None = None,
         **kwargs: Any) -> gym.Env:
    """A ``gymnasium.Env`` for registry environment ``name`` whose dynamics follow ``context``.

    ``context`` maps feature names to values; features left out stay at their defaults. An unknown
    name or feature, or a value outside the bounds, raises :class:`~forgetful.envs.ContextError`.
    ``seed`` seeds the first ``reset()`` and the action space.
    """
    spec = get_spec(name)
    if spec.backend == "brax":
        from .brax_env import BraxGymEnv

        env: gym.Env = BraxGymEnv(spec, context=context, **kwargs)
    else:
        env = ContextualEnv(gym.make(spec.env_id, **{**spec.make_kwargs, **kwargs}), spec, context)
    if seed is not None:
        env.action_space.seed(seed)
        env._forgetful_seed = seed  # type: ignore[attr-defined]
        env.reset(seed=seed)
    return env


#: environments stepped as one NumPy batch by :func:`make_vec`: name -> module.class (imported on use)
NUMPY_BATCHES: dict[str, str] = {
    "pendulum": ".pendulum_np.PendulumVectorEnv",
    "acrobot": ".acrobot_np.AcrobotVectorEnv",
    "mountaincar": ".mountaincar_np.MountainCarVectorEnv",
}

#: environments whose copies :func:`make_vec` builds with a leaner class of the same dynamics
#: (name -> module.function taking gymnasium's make kwargs; imported on use)
LEAN_COPIES: dict[str, str] = {
    "lunarlander": ".lunarlander_lean.make_lean",
}


def make_vec(name: str, contexts: Sequence[Mapping[str, float] | None], seed: int | None = None,
             autoreset_mode: gym.vector.AutoresetMode = gym.vector.AutoresetMode.DISABLED,
             **kwargs: Any) -> gym.vector.VectorEnv:
    """Many copies of one environment, copy ``i`` with ``contexts[i]``, stepped as one batch.

    gymnasium environments become a ``SyncVectorEnv`` (autoreset disabled by default: the caller
    resets finished copies with ``options={"reset_mask": mask}`` and may give each a new context
    first with :func:`set_contexts`); Brax environments become one vmapped batch with a per-copy
    system (:class:`~forgetful.envs.brax_env.BraxVectorEnv`). Pendulum, Acrobot and MountainCar
    become one NumPy batch (:data:`NUMPY_BATCHES`), LunarLander's copies a leaner class
    (:data:`LEAN_COPIES`), each gymnasium's dynamics bit for bit; ``gymnasium_copies=True`` asks
    for gymnasium's own environments instead.
    """
    ours = not bool(kwargs.pop("gymnasium_copies", False))
    spec = get_spec(name)
    ctxs = [spec.full_context(c) for c in contexts]
    if not ctxs:
        raise ValueError("make_vec needs at least one context")
    if spec.backend == "brax":
        from .brax_env import BraxVectorEnv

        venv: gym.vector.VectorEnv = BraxVectorEnv(spec, ctxs, **kwargs)
    elif (spec.name in NUMPY_BATCHES and ours and not kwargs and not spec.make_kwargs
          and autoreset_mode == gym.vector.AutoresetMode.DISABLED):
        batch = _imported(NUMPY_BATCHES[spec.name])
        venv = batch(spec, ctxs, max_episode_steps=int(gym.spec(spec.env_id).max_episode_steps))
    else:
        make_one = (_imported(LEAN_COPIES[spec.name]) if spec.name in LEAN_COPIES and ours
                    else lambda **kw: gym.make(spec.env_id, **kw))
        fns = [(lambda c=c: ContextualEnv(make_one(**{**spec.make_kwargs, **kwargs}), spec, c)) for c in ctxs]
        venv = gym.vector.SyncVectorEnv(fns, autoreset_mode=autoreset_mode)
    if seed is not None:
        venv.action_space.seed(seed)
        venv.reset(seed=seed)
    return venv


def _imported(path: str):
    module, attr = path.rsplit(".", 1)
    return getattr(importlib.import_module(module, __package__), attr)


def set_contexts(venv: gym.vector.VectorEnv, contexts: Sequence[Mapping[str, float] | None],
                 indices: Sequence[int] | None = None) -> None:
    """Give copies ``indices`` (all by default) new contexts; each takes effect at its next reset."""
    if hasattr(venv, "set_contexts"):
        venv.set_contexts(contexts, indices)  # Brax or NumPy batch
        return
    envs = venv.envs  # SyncVectorEnv
    idx = list(range(len(envs))) if indices is None else list(indices)
    if len(idx) != len(contexts):
        raise ValueError(f"{len(contexts)} contexts for {len(idx)} copies")
    for i, c in zip(idx, contexts):
        envs[i].set_context(c)


def context_array(spec: EnvSpec, features: Sequence[str], contexts: Sequence[Mapping[str, float]]) -> np.ndarray:
    """Contexts as an (N, F) float64 array in ``features`` order."""
    return np.array([[float(spec.full_context(c)[f]) for f in features] for c in contexts],
                    dtype=np.float64).reshape(len(contexts), len(features))


def steps_one_by_one(venv: gym.vector.VectorEnv) -> bool:
    """True for a ``SyncVectorEnv`` (copies stepped one by one, so idle copies can be skipped);
    False for a batch stepped whole in one call (Brax, the NumPy batches)."""
    return hasattr(venv, "envs")


def seeds_per_copy(venv: gym.vector.VectorEnv) -> bool:
    """True when ``reset(seed=[...])`` takes one seed per copy (so an episode's start depends only
    on its own seed; SyncVectorEnv, the NumPy batches); the Brax batch draws its copies' keys from
    one seed instead."""
    return steps_one_by_one(venv) or bool(getattr(venv, "per_copy_seeds", False))


def max_episode_steps(venv: gym.vector.VectorEnv) -> int:
    """The episode length limit of the copies (their TimeLimit)."""
    if steps_one_by_one(venv):
        return int(venv.envs[0].spec.max_episode_steps or 1000)
    return int(venv.max_episode_steps)
