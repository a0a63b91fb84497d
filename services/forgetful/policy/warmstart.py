"""Warm starts (``train-policy --init-from ARTIFACT``): a finished policy's weights as a new training's start.

A warm start is not a resume: the optimiser, the learning-rate schedule, the step counter, the
rollout state and the training contexts are the new run's own, and only the network's weights come
from the artifact. It needs every parameter the algorithm trains, so it takes PPO artifacts (whose
``policy.safetensors`` is the whole actor-critic state); the other algorithms' artifacts hold the
actor or the online Q-network only, without the critics or target networks they were trained with.
An artifact trained with observation normalisation is refused too: it keeps the observation
statistics of its best step but not the running return statistics its reward scaling used.

:func:`check_init_from` refuses a bad artifact before anything is written; :func:`load_into` sets
the weights on the new model; :func:`provenance` is what the manifest records of the start.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from .artifact import PolicyArtifactError, read_manifest

WARM_START_ALGOS = ("ppo",)
WEIGHTS_FILE = "policy.safetensors"


def check_init_from(folder: str | Path, env: str, feats: tuple[str, ...], algo: str,
                    policy_kwargs: dict[str, Any], normalize: Any) -> dict[str, Any]:
    """The artifact's manifest, after checking it can start this training; else one-line error."""
    d = Path(folder)
    try:
        m = read_manifest(d)
    except PolicyArtifactError as e:
        raise PolicyArtifactError(f"--init-from {d}: {e}") from None
    if not (d / WEIGHTS_FILE).is_file():
        raise PolicyArtifactError(f"--init-from {d}: {d / WEIGHTS_FILE} is missing")
    if m["env"] != env:
        raise PolicyArtifactError(f"--init-from {d} is a policy of environment {m['env']!r}, not {env!r}")
    if "mirror" in m:
        src = m["mirror"].get("source", {}).get("folder")
        raise PolicyArtifactError(f"--init-from {d} is a mirrored policy (its network acts on one side of "
                                  f"{m['mirror'].get('feature')} only); "
                                  + (f"start from its source, {src}" if src else "warm starts take unmirrored artifacts"))
    if tuple(m["features"]) != tuple(feats):
        raise PolicyArtifactError(f"--init-from {d} is a policy with features {','.join(m['features'])!r}, "
                                  f"not {','.join(feats)!r}")
    if m["algorithm"] != algo:
        raise PolicyArtifactError(f"--init-from {d} is a policy of algorithm {m['algorithm']!r}, not {algo!r}")
    if algo not in WARM_START_ALGOS:
        raise PolicyArtifactError(f"--init-from {d}: a {algo} artifact holds its inference network only, "
                                  f"not the critics or target networks it trained with; warm starts take "
                                  f"{', '.join(WARM_START_ALGOS)} artifacts")
    if m["policy_kwargs"] != policy_kwargs:
        raise PolicyArtifactError(f"--init-from {d} has the network {m['policy_kwargs']}, not this "
                                  f"training's {policy_kwargs}")
    if "normalisation" in m["observation"] or normalize:
        raise PolicyArtifactError(f"--init-from {d}: warm starts are for runs without observation "
                                  f"normalisation (an artifact keeps no return statistics)")
    return m


def load_into(policy: Any, folder: str | Path) -> None:
    """Set an SB3 policy's whole state from the artifact's weights (every key, every shape)."""
    from safetensors.torch import load_file

    state = load_file(str(Path(folder) / WEIGHTS_FILE))
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        raise PolicyArtifactError(f"--init-from {folder}: its weights do not fit this network "
                                  f"({first[0] if first else e})") from None


def provenance(folder: str | Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """What the new manifest records of the start: where, which file, and how it was trained."""
    wf = Path(folder) / WEIGHTS_FILE
    return {"folder": str(Path(folder).resolve()), "sha256": hashlib.sha256(wf.read_bytes()).hexdigest(),
            "steps": manifest["steps"], "best_step": manifest.get("checkpoint", {}).get("best_step"),
            "context_sampling": manifest.get("context_sampling", "authors"),
            "command": manifest.get("command")}


__all__ = ["WARM_START_ALGOS", "check_init_from", "load_into", "provenance"]
