"""Resumable SB3 training: writing and reading a checkpoint folder that continues a run exactly.

A checkpoint folder holds ``checkpoint.json`` (plain data: the run's configuration, counters, RNG
states, the env copies' episode states, the validation history) and ``state.safetensors`` (every
tensor and array: the whole SB3 policy with critics and target networks, every optimiser's state,
the replay buffer of off-policy algorithms, the torch RNG state, the last observations, SB3's
``VecNormalize`` statistics when the run normalises). Nothing is
pickled. Nested state dicts are split into a JSON skeleton whose tensors are replaced by
``{"__tensor__": name}`` references into the safetensors file.

What is restored: see :data:`RESTORED`; what is not, and why, is in ``docs/policies.md``.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ForgetfulError

CHECKPOINT_FORMAT = "forgetful-policy-checkpoint/1"
STATE_FILE = "state.safetensors"
META_FILE = "checkpoint.json"

# Scalar attributes of an SB3 algorithm that the learning loop reads back (absent ones are skipped).
_COUNTERS = ("num_timesteps", "_episode_num", "_n_updates", "_n_calls", "exploration_rate",
             "_current_progress_remaining")
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")

RESTORED = ("policy and target networks", "optimiser states", "replay buffer", "algorithm counters",
            "torch, numpy and python RNG states", "action-space RNG", "env copies' context draws",
            "classic-control episodes in progress", "validation history and best weights",
            "VecNormalize statistics, return accumulator and settings")
# VecNormalize's settings, written down and set back (they are also rebuilt from the hyperparameters).
_VEC_NORMALIZE_FLAGS = ("training", "norm_obs", "norm_reward", "clip_obs", "clip_reward", "gamma", "epsilon")


class CheckpointError(ForgetfulError):
    """A folder that is not a usable checkpoint (the message names the folder and the reason)."""


# -- nested structures <-> (JSON skeleton, flat tensors) ---------------------------------------------

def _split(obj: Any, prefix: str, tensors: dict) -> Any:
    import torch

    if isinstance(obj, torch.Tensor):
        tensors[prefix] = obj.detach().cpu().contiguous().clone()
        return {"__tensor__": prefix}
    if isinstance(obj, np.ndarray):
        tensors[prefix] = torch.from_numpy(np.ascontiguousarray(obj).copy())
        return {"__tensor__": prefix, "numpy": True}
    if isinstance(obj, dict):
        if obj and all(isinstance(k, int) for k in obj):
            return {"__intdict__": [[k, _split(v, f"{prefix}/{k}", tensors)] for k, v in obj.items()]}
        if not all(isinstance(k, str) for k in obj):
            raise ForgetfulError(f"cannot store a dict with keys {list(obj)[:3]} at {prefix}")
        return {k: _split(v, f"{prefix}/{k}", tensors) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return {"__tuple__": [_split(v, f"{prefix}/{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_split(v, f"{prefix}/{i}", tensors) for i, v in enumerate(obj)]
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ForgetfulError(f"cannot store a {type(obj).__name__} at {prefix} in a checkpoint")


def _join(obj: Any, tensors: dict) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            t = tensors[obj["__tensor__"]]
            return t.numpy().copy() if obj.get("numpy") else t
        if "__intdict__" in obj:
            return {int(k): _join(v, tensors) for k, v in obj["__intdict__"]}
        if "__tuple__" in obj:
            return tuple(_join(v, tensors) for v in obj["__tuple__"])
        return {k: _join(v, tensors) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join(v, tensors) for v in obj]
    return obj


# -- env copies --------------------------------------------------------------------------------------

def _wrappers(env):
    e = env
    while True:
        yield e
        if not hasattr(e, "env"):
            return
        e = e.env


def episode_restorable(env, started: bool = True) -> bool:
    """Whether an episode in progress of this env copy can be written down and continued exactly:
    gymnasium's classic-control envs (the physics is the array or tuple ``state``), not Box2D or
    MuJoCo. ``started=False`` asks about a fresh copy that has no state yet."""
    u = env.unwrapped
    if not type(u).__module__.startswith("gymnasium.envs.classic_control"):
        return False
    return not started or isinstance(getattr(u, "state", None), (np.ndarray, tuple))


def _env_state(env) -> dict[str, Any]:
    from stable_baselines3.common.monitor import Monitor

    from .augment import ContextResamplingEnv

    out: dict[str, Any] = {"episode": None}
    for w in _wrappers(env):
        if isinstance(w, ContextResamplingEnv):
            out["draws"] = w._rng.bit_generator.state
            out["current"] = w._current.tolist()
        if isinstance(w, Monitor):
            out["monitor"] = {"rewards": [float(r) for r in w.rewards], "needs_reset": bool(w.needs_reset),
                              "total_steps": int(w.total_steps)}
    u = env.unwrapped
    out["np_random"] = u.np_random.bit_generator.state
    if episode_restorable(env):
        ctx_env = next(w for w in _wrappers(env) if hasattr(w, "set_context"))
        # MountainCar keeps a tuple of numpy floats, the others an array: both come back as they were.
        ep: dict[str, Any] = {"context": ctx_env.context, "state": np.asarray(u.state, np.float64).tolist(),
                              "state_dtype": str(np.asarray(u.state).dtype),
                              "state_tuple": isinstance(u.state, tuple)}
        for w in _wrappers(env):
            if hasattr(w, "_elapsed_steps"):
                ep["elapsed_steps"] = w._elapsed_steps
        if hasattr(u, "last_u"):
            ep["last_u"] = None if u.last_u is None else np.asarray(u.last_u, np.float64).tolist()
        out["episode"] = ep
    return out


def _set_env_state(env, st: dict[str, Any]) -> bool:
    """Restore one env copy; True when its episode in progress was restored (else it must reset)."""
    from stable_baselines3.common.monitor import Monitor

    from .augment import ContextResamplingEnv

    ep = st.get("episode")
    for w in _wrappers(env):
        if isinstance(w, ContextResamplingEnv):
            w._rng.bit_generator.state = st["draws"]
            w._current = np.asarray(st["current"], dtype=w._current.dtype)
        if isinstance(w, Monitor) and ep is not None:
            w.rewards = list(st["monitor"]["rewards"])
            w.needs_reset = bool(st["monitor"]["needs_reset"])
            w.total_steps = int(st["monitor"]["total_steps"])
    u = env.unwrapped
    u.np_random.bit_generator.state = st["np_random"]
    if ep is None or not episode_restorable(env, started=False):
        return False
    ctx_env = next(w for w in _wrappers(env) if hasattr(w, "set_context"))
    ctx_env.set_context(ep["context"])
    ctx_env._apply_before()
    state = np.asarray(ep["state"], dtype=ep["state_dtype"])
    u.state = tuple(state) if ep["state_tuple"] else state
    if "last_u" in ep:
        u.last_u = None if ep["last_u"] is None else np.asarray(ep["last_u"], dtype=np.float32)
    for w in _wrappers(env):
        if hasattr(w, "_elapsed_steps"):
            w._elapsed_steps = ep["elapsed_steps"]
        if hasattr(w, "_has_reset"):
            w._has_reset = True
        if hasattr(w, "checked_step"):  # gymnasium's passive checker: its checks ran in the first part
            w.checked_reset = w.checked_step = True
            w.checked_data_reuse = True
    return True


# -- VecNormalize -----------------------------------------------------------------------------------

def _rms(rms) -> dict[str, Any] | None:
    if rms is None:
        return None
    return {"mean": np.asarray(rms.mean, np.float64), "var": np.asarray(rms.var, np.float64),
            "count": float(rms.count)}


def _set_rms(rms, st: dict[str, Any]) -> None:
    rms.mean, rms.var, rms.count = st["mean"], st["var"], st["count"]


def _vec_normalize_state(vn) -> dict[str, Any]:
    """Running statistics (observations, discounted returns), the per-copy return accumulator, the
    last raw observations and the settings. ``old_reward`` is left out: every step sets it before
    anything reads it."""
    return {"flags": {k: getattr(vn, k) for k in _VEC_NORMALIZE_FLAGS},
            "obs_rms": _rms(getattr(vn, "obs_rms", None) if vn.norm_obs else None), "ret_rms": _rms(vn.ret_rms),
            "returns": np.asarray(vn.returns, np.float64),
            "old_obs": None if getattr(vn, "old_obs", None) is None else np.asarray(vn.old_obs)}


def _set_vec_normalize_state(vn, st: dict[str, Any]) -> None:
    for k, v in st["flags"].items():
        setattr(vn, k, v)
    if st["obs_rms"] is not None:
        _set_rms(vn.obs_rms, st["obs_rms"])
    _set_rms(vn.ret_rms, st["ret_rms"])
    vn.returns = st["returns"]
    if st["old_obs"] is not None:
        vn.old_obs = st["old_obs"]


# -- the whole algorithm -----------------------------------------------------------------------------

def algorithm_state(model) -> tuple[dict[str, Any], dict]:
    """``(plain data, tensors)`` of everything an SB3 algorithm needs to continue learning."""
    import torch

    tensors: dict = {}
    names, variables = model._get_torch_save_params()
    params = {n: _split(sd, f"params/{n}", tensors) for n, sd in model.get_parameters().items()}
    for v in variables:
        tensors[f"variables/{v}"] = getattr(model, v).detach().cpu().clone()
    data: dict[str, Any] = {
        "params": params, "variables": list(variables),
        "counters": {k: getattr(model, k) for k in _COUNTERS if hasattr(model, k)},
        "rng": {"numpy": _np_global_state(), "python": _py_state(),
                "action_space": model.action_space.np_random.bit_generator.state},
        "last_episode_starts": None if model._last_obs is None else
        np.asarray(model._last_episode_starts).astype(bool).tolist(),
    }
    data["counters"] = {k: (v.item() if hasattr(v, "item") else v) for k, v in data["counters"].items()}
    tensors["rng/torch"] = torch.get_rng_state()
    if model._last_obs is not None:  # None only between a resume that restarts episodes and learn()
        tensors["last_obs"] = torch.from_numpy(np.asarray(model._last_obs).copy())
    vn = model.get_vec_normalize_env()
    if vn is not None:
        data["vec_normalize"] = _split(_vec_normalize_state(vn), "vec_normalize", tensors)
        if model._last_original_obs is not None:  # raw observations (what off-policy replay stores next)
            tensors["last_original_obs"] = torch.from_numpy(np.asarray(model._last_original_obs).copy())
    rb = getattr(model, "replay_buffer", None)
    if rb is not None:
        data["replay_buffer"] = {"pos": int(rb.pos), "full": bool(rb.full), "class": type(rb).__name__,
                                 "arrays": [a for a in _BUFFER_ARRAYS if isinstance(getattr(rb, a, None), np.ndarray)]}
        for a in data["replay_buffer"]["arrays"]:
            tensors[f"replay/{a}"] = torch.from_numpy(np.ascontiguousarray(getattr(rb, a)))
    envs = model.get_env().unwrapped.envs  # the DummyVecEnv, under VecNormalize where there is one
    data["envs"] = [_env_state(e) for e in envs]
    return data, tensors


def set_algorithm_state(model, data: dict[str, Any], tensors: dict) -> list[int]:
    """Load :func:`algorithm_state`'s output into a freshly built model of the same run.

    Returns the indices of env copies whose episode in progress could not be restored (they start
    a new episode; an empty list means the continuation is exact)."""
    import torch

    params = {n: _join(sd, tensors) for n, sd in data["params"].items()}
    model.set_parameters(params, exact_match=True, device="cpu")
    for v in data["variables"]:
        getattr(model, v).data.copy_(tensors[f"variables/{v}"])
    for k, v in data["counters"].items():
        setattr(model, k, v)
    np.random.set_state(_np_global_from(data["rng"]["numpy"]))
    random.setstate(_py_from(data["rng"]["python"]))
    model.action_space.np_random.bit_generator.state = data["rng"]["action_space"]
    torch.set_rng_state(tensors["rng/torch"])
    rb = getattr(model, "replay_buffer", None)
    if "replay_buffer" in data:
        if rb is None:
            raise CheckpointError("the checkpoint holds a replay buffer but the algorithm has none")
        for a in data["replay_buffer"]["arrays"]:
            src = tensors[f"replay/{a}"].numpy()
            dst = getattr(rb, a)
            if dst.shape != src.shape:
                raise CheckpointError(f"replay buffer {a} has shape {src.shape} in the checkpoint, "
                                      f"{dst.shape} in the rebuilt algorithm")
            dst[...] = src
        rb.pos, rb.full = data["replay_buffer"]["pos"], data["replay_buffer"]["full"]
    vn = model.get_vec_normalize_env()
    if ("vec_normalize" in data) != (vn is not None):
        raise CheckpointError("the checkpoint and the rebuilt algorithm disagree on VecNormalize "
                              f"(checkpoint: {'vec_normalize' in data}, rebuilt: {vn is not None})")
    if vn is not None:
        _set_vec_normalize_state(vn, _join(data["vec_normalize"], tensors))
    venv = model.get_env().unwrapped
    venv._reset_seeds()  # construction stored first-reset seeds; the run is past its first reset
    cut = [i for i, (e, st) in enumerate(zip(venv.envs, data["envs"])) if not _set_env_state(e, st)]
    if cut:
        model._last_obs = None  # learn() resets every copy (their draw generators continue)
    else:
        model._last_obs = tensors["last_obs"].numpy().copy()
        model._last_episode_starts = np.asarray(data["last_episode_starts"], dtype=bool)
        if "last_original_obs" in tensors:
            model._last_original_obs = tensors["last_original_obs"].numpy().copy()
    return cut


def _np_global_state() -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"name": name, "keys": keys.tolist(), "pos": int(pos), "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached)}


def _np_global_from(d: dict[str, Any]):
    return (d["name"], np.asarray(d["keys"], dtype=np.uint32), d["pos"], d["has_gauss"], d["cached_gaussian"])


def _py_state() -> list:
    version, internal, gauss = random.getstate()
    return [version, list(internal), gauss]


def _py_from(d: list):
    return (d[0], tuple(d[1]), d[2])


# -- the folder --------------------------------------------------------------------------------------

def write_checkpoint(folder: str | Path, meta: dict[str, Any], tensors: dict) -> Path:
    """Write the folder atomically: a half-written checkpoint never replaces the last good one."""
    from safetensors.torch import save_file

    d = Path(folder)
    tmp = d.with_name(d.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp / STATE_FILE),
              metadata={"format": CHECKPOINT_FORMAT})
    (tmp / META_FILE).write_text(json.dumps({"format": CHECKPOINT_FORMAT, **meta}))
    old = d.with_name(d.name + ".old")
    if d.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(d, old)
    os.replace(tmp, d)
    if old.exists():
        shutil.rmtree(old)
    return d


def read_checkpoint_meta(folder: str | Path) -> dict[str, Any]:
    """The plain data of a checkpoint folder, or :class:`CheckpointError` naming what is wrong."""
    d = Path(folder)
    mf = d / META_FILE
    if not d.is_dir():
        raise CheckpointError(f"--resume {d}: no such folder")
    if not mf.is_file() or not (d / STATE_FILE).is_file():
        raise CheckpointError(f"--resume {d} is not a training checkpoint ({META_FILE} and {STATE_FILE} "
                              f"are written by --checkpoint-every)")
    try:
        meta = json.loads(mf.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"--resume {d}: {mf.name} is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointError(f"--resume {d}: format {got!r}; this version reads {CHECKPOINT_FORMAT!r}")
    return meta


def read_checkpoint_tensors(folder: str | Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(Path(folder) / STATE_FILE))
