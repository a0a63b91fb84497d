"""The Brax PPO policy network rebuilt from plain data: the network config in the manifest, the
``(normaliser, policy)`` parameter pytree flattened to ``/``-joined names for safetensors, and
batched inference. Used by loading (:mod:`forgetful.policy.artifact`) and by the Brax trainer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ForgetfulError


def _activation(name: str):
    from flax import linen

    acts = {"swish": linen.swish, "relu": linen.relu, "tanh": linen.tanh, "elu": linen.elu}
    if name not in acts:
        raise ForgetfulError(f"unknown Brax activation {name!r}; valid: {', '.join(acts)}")
    return acts[name]


def _make_networks(obs_size: int, act_size: int, preprocess_observations_fn, net: dict[str, Any]):
    """Brax PPO networks from the JSON network config (the trainer's ``network_factory``)."""
    from brax.training.agents.ppo import networks as ppo_networks

    return ppo_networks.make_ppo_networks(
        obs_size, act_size, preprocess_observations_fn=preprocess_observations_fn,
        policy_hidden_layer_sizes=tuple(net["policy_hidden_layer_sizes"]),
        value_hidden_layer_sizes=tuple(net["value_hidden_layer_sizes"]),
        activation=_activation(net["activation"]), distribution_type=net["distribution_type"])


def _networks(obs_size: int, act_size: int, net: dict[str, Any], normalize: bool):
    from brax.training.acme import running_statistics
    from brax.training.types import identity_observation_preprocessor

    pre = running_statistics.normalize if normalize else identity_observation_preprocessor
    return _make_networks(obs_size, act_size, pre, net)


def flatten_params(tree: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """A pytree's array leaves as ``{"a/b/c": array}`` (names from the tree paths)."""
    import jax

    out: dict[str, np.ndarray] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = "/".join(_key(p) for p in path)
        out[prefix + name] = np.ascontiguousarray(np.asarray(leaf))
    return out


def _key(p: Any) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(p, attr):
            return str(getattr(p, attr))
    return str(p)


def unflatten_params(template: Any, flat: dict[str, np.ndarray], prefix: str = "") -> Any:
    """Fill ``template``'s leaves from ``flat`` by name; a missing or mis-shaped entry is an error."""
    import jax
    import jax.numpy as jnp

    def fill(path, leaf):
        name = prefix + "/".join(_key(p) for p in path)
        if name not in flat:
            raise ForgetfulError(f"policy.safetensors lacks parameter {name!r}")
        a = flat[name]
        if tuple(a.shape) != tuple(np.shape(leaf)) and a.size == np.size(leaf) and a.ndim == np.ndim(leaf) + 1:
            a = a.reshape(np.shape(leaf))  # a leftover per-device axis of 1 (pmap output)
        if tuple(a.shape) != tuple(np.shape(leaf)):
            raise ForgetfulError(f"parameter {name!r} has shape {a.shape}, the network needs {np.shape(leaf)}")
        return jnp.asarray(a, dtype=getattr(leaf, "dtype", None))

    return jax.tree_util.tree_map_with_path(fill, template)


def _templates(obs_size: int, act_size: int, net: dict[str, Any], normalize: bool):
    import jax
    import jax.numpy as jnp
    from brax.training.acme import running_statistics, specs

    nets = _networks(obs_size, act_size, net, normalize)
    policy = nets.policy_network.init(jax.random.PRNGKey(0))
    norm = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")))
    return nets, norm, policy


class BraxNet:
    """Batched inference of a stored Brax PPO policy (jitted once per batch shape)."""

    def __init__(self, manifest: dict[str, Any], flat: dict[str, np.ndarray]):
        import jax

        from brax.training.agents.ppo import networks as ppo_networks

        obs = manifest["observation"]
        obs_size = int(obs["context_dim"]) + int(obs["state_dim"])
        act_size = int(manifest["action_space"]["shape"][0])
        net = manifest["network"]
        nets, norm_t, pol_t = _templates(obs_size, act_size, net, bool(manifest["hyperparameters"]["normalize_observations"]))
        params = (unflatten_params(norm_t, flat, "normalizer/"), unflatten_params(pol_t, flat, "policy/"))
        make = ppo_networks.make_inference_fn(nets)
        self._det = jax.jit(make(params, deterministic=True))
        self._sto = jax.jit(make(params, deterministic=False))
        self._jax = jax

    def act(self, obs: np.ndarray, deterministic: bool, rng: np.random.Generator | None) -> np.ndarray:
        jax = self._jax
        if deterministic:
            a, _ = self._det(obs, jax.random.PRNGKey(0))
        else:
            a, _ = self._sto(obs, jax.random.PRNGKey(int(rng.integers(0, 2**31 - 1))))
        return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)


def load_brax_net(manifest: dict[str, Any], weights: Path) -> BraxNet:
    from safetensors.numpy import load_file

    return BraxNet(manifest, load_file(str(weights)))
