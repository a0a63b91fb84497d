"""Brax environments behind the gymnasium API, with contexts that really reach the physics.

Two traps are avoided here (see the reference notes on CARL): the new ``System`` is written onto the
*Brax* env's ``unwrapped`` (not onto a gym wrapper), and it is passed into the jitted functions as
an argument, so that changing the context never hits a function that baked the old system in at
trace time. Both members of each backend pair are written (mjx reads ``opt.gravity`` and
``body_mass``; the generalized/spring/positional pipelines read ``gravity`` and
``link.inertia.mass``), so the context is real whichever backend is chosen.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np

from .registry import EnvSpec

DEFAULT_BACKEND = "mjx"
DEFAULT_EPISODE_LENGTH = 1000


def _brax():
    try:
        import jax
        from brax import envs as brax_envs
    except ImportError as e:  # pragma: no cover - depends on the optional extra
        raise RuntimeError("Brax environments need the 'brax' extra: pip install 'forgetful[brax]'") from e
    return jax, brax_envs


def context_system(base_sys: Any, spec: EnvSpec, ctx: Mapping[str, float]) -> Any:
    """``base_sys`` with the context written into every field any backend reads."""
    import jax.numpy as jp

    repl: dict[str, Any] = {}
    if "gravity" in ctx:
        g = jp.array([0.0, 0.0, float(ctx["gravity"])], dtype=base_sys.gravity.dtype)
        repl["gravity"] = g
        repl["opt.gravity"] = g
    if "friction" in ctx:
        fr = base_sys.geom_friction
        repl["geom_friction"] = fr.at[:, 0].set(fr[:, 0] * float(ctx["friction"]))
    if "mass_torso" in ctx:
        m = float(ctx["mass_torso"])
        repl["body_mass"] = base_sys.body_mass.at[1].set(m)  # body 0 is the world
        repl["link.inertia.mass"] = base_sys.link.inertia.mass.at[0].set(m)
    return base_sys.tree_replace(repl)


def _changed_paths(spec: EnvSpec) -> list[str]:
    paths: list[str] = []
    names = spec.feature_names
    if "gravity" in names:
        paths += ["gravity", "opt.gravity"]
    if "friction" in names:
        paths += ["geom_friction"]
    if "mass_torso" in names:
        paths += ["body_mass", "link.inertia.mass"]
    return paths


class _BraxCore:
    """Jitted reset/step that take the system as an argument (one trace serves every context)."""

    def __init__(self, spec: EnvSpec, backend: str, batch: int | None):
        jax, brax_envs = _brax()
        self.jax = jax
        self.env = brax_envs.get_environment(spec.env_id, backend=backend)
        self.base_sys = self.env.sys
        self.spec = spec
        inner = self.env
        # Brax's own ``observation_size`` runs a whole reset eagerly, one primitive (and one XLA
        # compilation) at a time: minutes of CPU for an MJX model. Its abstract evaluation gives
        # the same size without computing anything.
        self.observation_size = int(jax.eval_shape(self.env.reset, jax.random.PRNGKey(0)).obs.shape[-1])

        def reset(sys, rng):
            inner.unwrapped.sys = sys
            return inner.reset(rng)

        def step(sys, state, action):
            inner.unwrapped.sys = sys
            return inner.step(state, action)

        if batch is None:
            self.reset = jax.jit(reset)
            self.step = jax.jit(step)
        else:
            axes = jax.tree.map(lambda _: None, self.base_sys)
            axes = axes.tree_replace({p: 0 for p in _changed_paths(spec)})
            self.sys_axes = axes
            self.reset = jax.jit(jax.vmap(reset, in_axes=(axes, 0)))
            self.step = jax.jit(jax.vmap(step, in_axes=(axes, 0, 0)))

            def keep(mask, new, old):
                """``new`` for the copies in ``mask``, ``old`` for the others (per-copy leaves)."""
                return jax.tree.map(
                    lambda a, b: jax.numpy.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
                    if a.ndim >= 1 and a.shape[0] == batch else a, new, old)

            self.keep = jax.jit(keep)  # one compilation, not one per leaf shape

    def batched_system(self, ctxs: Sequence[Mapping[str, float]]) -> Any:
        jax = self.jax
        systems = [context_system(self.base_sys, self.spec, c) for c in ctxs]
        paths = _changed_paths(self.spec)

        def get(sys, path):
            for part in path.split("."):
                sys = getattr(sys, part)
            return sys

        stacked = {p: jax.numpy.stack([get(s, p) for s in systems]) for p in paths}
        return self.base_sys.tree_replace(stacked)


class BraxGymEnv(gym.Env):
    """One Brax environment as a ``gymnasium.Env`` (float32 observations, Box actions in [-1, 1])."""

    metadata = {"render_modes": []}

    def __init__(self, spec: EnvSpec, context: Mapping[str, float] | None = None,
                 backend: str = DEFAULT_BACKEND, max_episode_steps: int = DEFAULT_EPISODE_LENGTH):
        self.spec_ = spec
        self._core = _BraxCore(spec, backend, batch=None)
        n_obs, n_act = self._core.observation_size, self._core.env.action_size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n_obs,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self.max_episode_steps = max_episode_steps
        self._context = spec.full_context(context)
        self._sys = context_system(self._core.base_sys, spec, self._context)
        self._state = None
        self._t = 0

    @property
    def context(self) -> dict[str, float]:
        return dict(self._context)

    def set_context(self, context: Mapping[str, float] | None) -> None:
        self._context = self.spec_.full_context(context)
        self._sys = context_system(self._core.base_sys, self.spec_, self._context)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "context" in options:
            self.set_context(options["context"])
        key = self._core.jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._state = self._core.reset(self._sys, key)
        self._t = 0
        return np.asarray(self._state.obs, dtype=np.float32), {"context": self.context}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("step() before reset()")
        a = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        self._state = self._core.step(self._sys, self._state, a)
        self._t += 1
        obs = np.asarray(self._state.obs, dtype=np.float32)
        terminated = bool(self._state.done)
        truncated = (not terminated) and self._t >= self.max_episode_steps
        return obs, float(self._state.reward), terminated, truncated, {}


class BraxVectorEnv(gym.vector.VectorEnv):
    """A vmapped Brax batch, copy ``i`` with its own system built from ``contexts[i]``.

    Autoreset is disabled: finished copies are reset with ``reset(options={"reset_mask": mask})``,
    like gymnasium's ``SyncVectorEnv`` in ``AutoresetMode.DISABLED``.
    """

    def __init__(self, spec: EnvSpec, contexts: Sequence[Mapping[str, float]],
                 backend: str = DEFAULT_BACKEND, max_episode_steps: int = DEFAULT_EPISODE_LENGTH):
        self.spec_ = spec
        self.num_envs = len(contexts)
        self._core = _BraxCore(spec, backend, batch=self.num_envs)
        n_obs, n_act = self._core.observation_size, self._core.env.action_size
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (n_obs,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.max_episode_steps = max_episode_steps
        self.metadata = {"autoreset_mode": gym.vector.AutoresetMode.DISABLED}
        self._contexts = [spec.full_context(c) for c in contexts]
        self._sys = self._core.batched_system(self._contexts)
        self._state = None
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._rng = np.random.default_rng()

    def set_contexts(self, contexts: Sequence[Mapping[str, float] | None], indices: Sequence[int] | None = None) -> None:
        idx = list(range(self.num_envs)) if indices is None else list(indices)
        for i, c in zip(idx, contexts, strict=True):
            self._contexts[i] = self.spec_.full_context(c)
        self._sys = self._core.batched_system(self._contexts)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        jax = self._core.jax
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        keys = jax.numpy.asarray(
            np.stack([np.asarray(jax.random.PRNGKey(int(s))) for s in self._rng.integers(0, 2**31 - 1, self.num_envs)]))
        fresh = self._core.reset(self._sys, keys)
        mask = None if not options or options.get("reset_mask") is None else np.asarray(options["reset_mask"], bool)
        if self._state is None or mask is None:
            self._state = fresh
            self._t[:] = 0
        else:
            self._state = self._core.keep(jax.numpy.asarray(mask), fresh, self._state)
            self._t[mask] = 0
        return np.asarray(self._state.obs, dtype=np.float32), {}

    def step(self, actions):
        a = np.clip(np.asarray(actions, dtype=np.float32), -1.0, 1.0)
        self._state = self._core.step(self._sys, self._state, a)
        self._t += 1
        obs = np.asarray(self._state.obs, dtype=np.float32)
        terminated = np.asarray(self._state.done).astype(bool)
        truncated = (~terminated) & (self._t >= self.max_episode_steps)
        return obs, np.asarray(self._state.reward, dtype=np.float64), terminated, truncated, {}
