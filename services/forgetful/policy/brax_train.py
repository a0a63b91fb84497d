"""Universal policies for the Brax environments, trained with Brax's own PPO trainer.

Brax's ``randomization_fn`` draws one system per env slot for the whole run and never shows the
context to the policy, so it cannot train K(s, c). Two wrappers replace it:

* :class:`ContextObsEnv` keeps the context of each episode in ``state.info["context"]``, builds the
  system from it (every backend's field, as the environment layer does) around the inner
  ``reset``/``step``, and prepends the normalised context to ``state.obs``. ``reset(rng)`` draws a
  training context uniformly with that key, so a new episode means a new context.
* :class:`ResamplingAutoReset` replaces Brax's ``AutoResetWrapper``, which restores a cached first
  state (and so would keep the first context forever): finished slots get a fresh ``reset`` with a
  new key, hence a newly drawn context.

Weights are stored as safetensors: the ``(normaliser, policy)`` parameter pytree flattened to
``/``-joined names; the manifest holds the network config (layer sizes, activation, distribution,
observation normalisation) to rebuild it. The value network is training state and is not stored.
"""

from __future__ import annotations

import contextlib
import functools
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..envs import ContextSet, get_spec
from ..errors import ForgetfulError
from .brax_net import _make_networks, _templates, flatten_params, unflatten_params

# Brax's published PPO settings for these tasks (its training notebook), for the full budget.
BRAX_PPO = {
    "brax-ant": dict(num_timesteps=50_000_000, num_evals=10, reward_scaling=10.0, episode_length=1000,
                     normalize_observations=True, action_repeat=1, unroll_length=5, num_minibatches=32,
                     num_updates_per_batch=4, discounting=0.97, learning_rate=3e-4, entropy_cost=1e-2,
                     num_envs=4096, batch_size=2048, num_eval_envs=128, run_evals=True),
    "brax-halfcheetah": dict(num_timesteps=50_000_000, num_evals=20, reward_scaling=1.0, episode_length=1000,
                             normalize_observations=True, action_repeat=1, unroll_length=20,
                             num_minibatches=32, num_updates_per_batch=8, discounting=0.95,
                             learning_rate=3e-4, entropy_cost=1e-3, num_envs=2048, batch_size=512,
                             num_eval_envs=128, run_evals=True),
}
NETWORK = {"policy_hidden_layer_sizes": [32, 32, 32, 32], "value_hidden_layer_sizes": [256, 256, 256, 256, 256],
           "activation": "swish", "distribution_type": "tanh_normal"}


def _imports():
    try:
        import jax
        import jax.numpy as jnp
        from brax import envs as brax_envs
        from brax.envs.base import Wrapper
    except ImportError as e:  # pragma: no cover
        raise ForgetfulError("Brax policies need the 'brax' extra: pip install 'forgetful[brax]'") from e
    return jax, jnp, brax_envs, Wrapper


@contextlib.contextmanager
def jax_compat():
    """Give brax 0.14's trainers the ``jax.device_put_replicated`` that jax 0.10 removed.

    brax 0.14.2 still calls it (google/brax#671). Inside this block only, and only where jax lacks
    it, it is the drop-in replacement from JAX's pmap migration guide: the value stacked once per
    device and placed with a sharding over those devices.
    """
    import jax

    try:
        jax.device_put_replicated  # noqa: B018 - the deprecation machinery raises when removed
        yield
        return
    except AttributeError:
        pass
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    def device_put_replicated(x, devices):
        sharding = NamedSharding(Mesh(np.array(devices), ("d",)), PartitionSpec("d"))
        return jax.tree.map(lambda y: jax.device_put(jnp.stack([y] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def traced_system(base_sys: Any, features: tuple[str, ...], ctx: Any) -> Any:
    """``base_sys`` with the (traced) raw context vector ``ctx`` written into every backend's fields."""
    import jax.numpy as jnp

    col = {f: i for i, f in enumerate(features)}
    repl: dict[str, Any] = {}
    if "gravity" in col:
        g = jnp.zeros(3, dtype=base_sys.gravity.dtype).at[2].set(ctx[col["gravity"]])
        repl["gravity"] = g
        repl["opt.gravity"] = g
    if "friction" in col:
        fr = base_sys.geom_friction
        repl["geom_friction"] = fr.at[:, 0].set(fr[:, 0] * ctx[col["friction"]])
    if "mass_torso" in col:
        m = ctx[col["mass_torso"]]
        repl["body_mass"] = base_sys.body_mass.at[1].set(m)  # body 0 is the world
        repl["link.inertia.mass"] = base_sys.link.inertia.mass.at[0].set(m)
    return base_sys.tree_replace(repl) if repl else base_sys


def make_wrappers():
    """The two wrapper classes (built lazily so importing this module needs no JAX)."""
    jax, jnp, _, Wrapper = _imports()

    class ContextObsEnv(Wrapper):
        """One Brax env whose episode context is drawn from ``table`` at reset and shown in ``obs``."""

        def __init__(self, env, features: tuple[str, ...], table: np.ndarray, norms: np.ndarray):
            super().__init__(env)
            self.features = features
            self.table = jnp.asarray(table, dtype=jnp.float32)
            self.norms = jnp.asarray(norms, dtype=jnp.float32)
            self.base_sys = env.unwrapped.sys
            # Brax's own observation_size runs a whole reset eagerly, one primitive at a time
            # (minutes on CPU); the shape alone needs only a trace
            self._obs_size = int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1]) + len(features)

        @property
        def observation_size(self):
            return self._obs_size

        def _call(self, ctx, fn, *args):
            # The system is read at trace time: set it for this call only, and never leave a
            # tracer behind on the env (a later untraced call would see it).
            u = self.env.unwrapped
            old = u.sys
            u.sys = traced_system(self.base_sys, self.features, ctx)
            try:
                return fn(*args)
            finally:
                u.sys = old

        def _obs(self, ctx, obs):
            return jnp.concatenate([ctx / self.norms, obs])

        def reset(self, rng):
            rng, k = jax.random.split(rng)
            ctx = self.table[jax.random.randint(k, (), 0, self.table.shape[0])]
            st = self._call(ctx, self.env.reset, rng)
            st.info["context"] = ctx
            return st.replace(obs=self._obs(ctx, st.obs))

        def step(self, state, action):
            ctx = state.info["context"]
            inner = state.replace(obs=state.obs[len(self.features):])
            st = self._call(ctx, self.env.step, inner, action)
            return st.replace(obs=self._obs(ctx, st.obs))

    class ResamplingAutoReset(Wrapper):
        """Auto-reset of a batch by a *fresh* reset (new key, so a new context) of finished slots."""

        def reset(self, rng):
            st = self.env.reset(rng)
            st.info["reset_key"] = jax.vmap(lambda k: jax.random.fold_in(k, 1))(rng)
            return st

        def step(self, state, action):
            if "steps" in state.info:
                state.info.update(steps=jnp.where(state.done, jnp.zeros_like(state.info["steps"]),
                                                  state.info["steps"]))
            state = state.replace(done=jnp.zeros_like(state.done))
            state = self.env.step(state, action)
            keys = jax.vmap(jax.random.split)(state.info["reset_key"])
            nxt, sub = keys[:, 0], keys[:, 1]

            def fresh(st):
                new = self.env.reset(sub)
                done = st.done

                def sel(a, b):
                    if not hasattr(a, "shape") or not a.shape or a.shape[0] != done.shape[0]:
                        return b
                    return jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)) > 0, a, b)

                info = dict(st.info)
                info["context"] = sel(new.info["context"], st.info["context"])
                return st.replace(pipeline_state=jax.tree.map(sel, new.pipeline_state, st.pipeline_state),
                                  obs=sel(new.obs, st.obs), info=info)

            state = jax.lax.cond(jnp.any(state.done > 0), fresh, lambda s: s, state)
            state.info["reset_key"] = nxt
            return state

    return ContextObsEnv, ResamplingAutoReset


def brax_hyperparameters(env: str, steps: int, overrides: dict[str, Any]) -> dict[str, Any]:
    if env not in BRAX_PPO:
        raise ForgetfulError(f"no Brax PPO settings for {env!r}; valid: {', '.join(BRAX_PPO)}")
    hp = dict(BRAX_PPO[env])
    for k, v in overrides.items():
        if k not in hp:
            raise ForgetfulError(f"hyperparameter override {k!r} is not a Brax PPO setting here "
                                 f"(known: {', '.join(sorted(hp))})")
        hp[k] = v
    hp["num_timesteps"] = int(steps)
    return hp


def train_brax(cfg, env: str, feats: tuple[str, ...], algo: str, steps: int, train_set: ContextSet,
               out: Path) -> dict[str, Any]:
    """Train with ``brax.training.agents.ppo``; writes ``policy.safetensors``; returns the manifest."""
    if algo != "brax-ppo":
        raise ForgetfulError(f"Brax algorithm {algo!r} is not implemented; valid: brax-ppo")
    _, _, brax_envs, _ = _imports()
    from brax.training.agents.ppo import train as ppo

    import gymnasium as gym
    from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
    from safetensors.numpy import save_file

    from ..envs.brax_env import DEFAULT_BACKEND
    from .algos import space_to_json
    from .artifact import base_manifest
    from .progress import progress_bar

    spec = get_spec(env)
    hp = brax_hyperparameters(env, steps, dict(cfg.overrides))
    ContextObsEnv, ResamplingAutoReset = make_wrappers()
    norms = np.array([spec.feature(f).norm for f in feats])
    base = brax_envs.get_environment(spec.env_id, backend=DEFAULT_BACKEND)
    import jax

    state_dim = int(jax.eval_shape(base.reset, jax.random.PRNGKey(0)).obs.shape[-1])  # not Brax's eager reset
    act_dim = int(base.action_size)

    def wrap_fn(e, episode_length, action_repeat, randomization_fn=None):
        if randomization_fn is not None:  # pragma: no cover - never passed by us
            raise ForgetfulError("randomization_fn is replaced by the context wrapper")
        w = ContextObsEnv(e, feats, train_set.values, norms)
        return ResamplingAutoReset(EpisodeWrapper(VmapWrapper(w), episode_length, action_repeat))

    bar = progress_bar(steps, cfg.progress, f"{env} {algo}")
    best: dict[str, Any] = {"reward": -np.inf, "params": None, "step": 0}
    pending: dict[str, Any] = {}
    history: list[tuple[int, float]] = []

    def params_fn(step, make_policy, params):
        pending["params"], pending["step"] = params, int(step)

    def progress_fn(step, metrics):
        bar.update(max(0, int(step) - bar.n))
        r = float(metrics.get("eval/episode_reward", np.nan))
        history.append((int(step), round(r, 3) if np.isfinite(r) else None))  # None: no eval ran
        if np.isfinite(r) and r > best["reward"] and "params" in pending:
            best.update(reward=r, params=pending["params"], step=pending["step"])
        bar.set_postfix(eval=f"{r:.1f}")

    net_cfg = dict(NETWORK)
    train_kwargs = dict(hp)
    t0 = time.perf_counter()
    with jax_compat():
        _, params, _ = ppo.train(
            environment=base, wrap_env_fn=wrap_fn, seed=cfg.seed, progress_fn=progress_fn,
            policy_params_fn=params_fn,
            network_factory=functools.partial(_make_networks, net=net_cfg),
            **train_kwargs)
    seconds = time.perf_counter() - t0
    bar.close()
    chosen = best["params"] if best["params"] is not None else params
    flat = {**flatten_params(chosen[0], "normalizer/"), **flatten_params(chosen[1], "policy/")}
    # Store exactly the shapes a rebuilt network has (no per-device axes left by the trainer).
    _, norm_t, pol_t = _templates(len(feats) + state_dim, act_dim, net_cfg, bool(hp["normalize_observations"]))
    flat = {**flatten_params(unflatten_params(norm_t, flat, "normalizer/"), "normalizer/"),
            **flatten_params(unflatten_params(pol_t, flat, "policy/"), "policy/")}
    save_file(flat, str(out / "policy.safetensors"), metadata={"format": "forgetful-policy/1", "algorithm": algo})
    (out / "policy.safetensors").chmod(0o644)
    aug_low = np.full(len(feats) + state_dim, -np.inf, np.float32)
    manifest = base_manifest(cfg, env, feats, algo, "brax")
    manifest.update({
        "backend_physics": DEFAULT_BACKEND,
        "network": net_cfg,
        "policy_kwargs": net_cfg,
        "hyperparameters": hp,
        "observation": {"layout": "[context_norm (F), state (obs_dim)]", "context_dim": len(feats),
                        "state_dim": state_dim,
                        "space": space_to_json(gym.spaces.Box(aug_low, -aug_low, dtype=np.float32))},
        "action_space": space_to_json(gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)),
        "weights": "flattened (normaliser, policy) parameter pytree of brax PPO; names 'normalizer/...', 'policy/...'",
        "steps": int(pending.get("step", steps)), "steps_requested": steps, "train_seconds": round(seconds, 1),
        "checkpoint": {"by": "brax eval/episode_reward", "best_step": best["step"],
                       "best_return": None if not np.isfinite(best["reward"]) else round(best["reward"], 3),
                       "history": history},
    })
    return manifest
