"""Mirrored universal policies: one side of a context feature's range, acted on the other through the
task's reflection.

LunarLander is symmetric under reflection about the vertical line through the helipad. The lander,
its legs and engines, the helipad and the distributions of the terrain, the initial push and the
engine dispersion are all left-right symmetric, so an episode at sideways gravity ``gx`` reflected
is an episode at ``-gx``: the state ``(x, y, vx, vy, angle, omega, leg 1, leg 2)`` becomes
``(-x, y, -vx, vy, -angle, -omega, leg 2, leg 1)``, and the left orientation engine (action 1)
trades places with the right one (action 3). ``tests/test_policy_mirror.py`` checks this on the real
environment: a world built from reflected draws follows the reflected actions to Box2D's float32
round-off.

A policy trained on all contexts need not be as good on both sides. :class:`Mirror` makes K act on
one side only: where the context's feature lies on the *kept* side (or is 0), K(s, c) acts as it is;
elsewhere the state and context are reflected, K acts on them and its action is reflected back.
The mirrored policy is still a universal policy K'(s, c), given the same context (true, default or
estimated) and nothing else. A manifest's ``"mirror"`` block turns it on
(:meth:`~forgetful.policy.universal.UniversalPolicy.act` applies it, so J*, the baselines,
validation and the rollout actors all act the same way). :func:`mirror_artifact` writes such an
artifact from another, choosing the kept side on contexts held out from the evaluation sets, and
``train-policy --mirror SIDE`` trains one on the kept side only (:func:`fold`).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..envs import ContextSet, get_spec, sample_train
from .artifact import PolicyArtifactError, read_manifest

#: the two sides a mirror can keep: where the feature is <= 0, or >= 0
SIDES = ("negative", "positive")
#: seed offset of the contexts the kept side is chosen on (training draws from 0, validation from
#: 10,000, the evaluation sets are 100-104): uniform over the evaluation range, never an evaluation set
CHOICE_SEED_OFFSET = 20_000


@dataclass(frozen=True)
class Reflection:
    """A symmetry of one environment: the feature whose sign flips, and how states and actions map.

    Attributes:
        feature: the context feature negated by the reflection (its default must be 0).
        state_sign: per state entry, +1 or -1.
        state_swap: pairs of state entries that trade places (after the signs).
        action_map: discrete action ``a`` becomes ``action_map[a]`` (an involution).
    """

    feature: str
    state_sign: tuple[float, ...]
    state_swap: tuple[tuple[int, int], ...]
    action_map: tuple[int, ...]

    def states(self, s: np.ndarray) -> np.ndarray:
        """Reflected copies of (N, state_dim) rows."""
        out = np.asarray(s, dtype=np.float32) * np.asarray(self.state_sign, dtype=np.float32)
        for i, j in self.state_swap:
            out[:, [i, j]] = out[:, [j, i]]
        return out

    def actions(self, a: np.ndarray) -> np.ndarray:
        """Reflected discrete actions."""
        return np.asarray(self.action_map, dtype=np.int64)[np.asarray(a, dtype=np.int64)]


#: environment -> its reflection (LunarLander's discrete actions: 0 none, 1 left engine, 2 main, 3 right)
REFLECTIONS: dict[str, Reflection] = {
    "lunarlander": Reflection("GRAVITY_X", (-1, 1, -1, 1, -1, -1, 1, 1), ((6, 7),), (0, 3, 2, 1)),
}


def reflection_of(env: str) -> Reflection:
    r = REFLECTIONS.get(get_spec(env).name)
    if r is None:
        raise PolicyArtifactError(f"environment {env!r} has no known reflection (mirrors exist for "
                                  f"{', '.join(sorted(REFLECTIONS))})")
    return r


class Mirror:
    """Acting on the kept side of one feature and on the other through the reflection."""

    def __init__(self, reflection: Reflection, feature_index: int, kept: str):
        if kept not in SIDES:
            raise PolicyArtifactError(f"mirror side {kept!r} is not one of {', '.join(SIDES)}")
        self.reflection, self.index, self.kept = reflection, feature_index, kept

    def act(self, act: Callable[[np.ndarray, np.ndarray], np.ndarray], states: np.ndarray,
            contexts_norm: np.ndarray) -> np.ndarray:
        """``act(states, contexts)`` on the rows of the kept side, reflected on the others: one call."""
        v = contexts_norm[:, self.index]
        flip = v > 0 if self.kept == "negative" else v < 0
        if not flip.any():
            return act(states, contexts_norm)
        s, c = states.copy(), contexts_norm.copy()
        s[flip] = self.reflection.states(s[flip])
        c[flip, self.index] = -c[flip, self.index]
        a = np.asarray(act(s, c)).copy()
        a[flip] = self.reflection.actions(a[flip])
        return a


def from_manifest(manifest: dict[str, Any]) -> Mirror | None:
    """The manifest's mirror, or None when it has no ``"mirror"`` block."""
    block = manifest.get("mirror")
    if block is None:
        return None
    r = reflection_of(manifest["env"])
    if block.get("feature") != r.feature:
        raise PolicyArtifactError(f"mirror feature {block.get('feature')!r} is not {manifest['env']}'s "
                                  f"reflection ({r.feature})")
    if r.feature not in manifest["features"]:
        raise PolicyArtifactError(f"a mirror of {r.feature} needs it among the features, not "
                                  f"{','.join(manifest['features'])}")
    return Mirror(r, list(manifest["features"]).index(r.feature), block.get("kept"))


def check_side(env: str, features: tuple[str, ...], side: str) -> Reflection:
    """The environment's reflection, after checking ``side`` and that its feature is varied."""
    r = reflection_of(env)
    if side not in SIDES:
        raise PolicyArtifactError(f"--mirror {side!r} is not one of {', '.join(SIDES)}")
    if r.feature not in features:
        raise PolicyArtifactError(f"--mirror {side} flips {r.feature}, which is not among the features "
                                  f"{','.join(features)}")
    return r


def fold(contexts: ContextSet, side: str | None) -> ContextSet:
    """``contexts`` with the reflected feature moved onto ``side`` (its sign set, its size kept);
    unchanged for ``side=None``. A context and its reflection are the same task seen in a mirror, so
    a folded set trains the kept side on the whole set's draws."""
    if side is None:
        return contexts
    r = check_side(contexts.env, tuple(contexts.features), side)
    vals = contexts.values.copy()
    i = list(contexts.features).index(r.feature)
    vals[:, i] = -np.abs(vals[:, i]) if side == "negative" else np.abs(vals[:, i])
    return ContextSet(contexts.env, contexts.features, vals, contexts.seed, contexts.kind)


def training_block(env: str, side: str) -> dict[str, Any]:
    """The manifest's ``"mirror"`` block of a policy trained on one side (``train-policy --mirror``)."""
    return {"feature": reflection_of(env).feature, "kept": side,
            "trained": "on the kept side only: training and validation contexts folded onto it"}


def choice_contexts(env: str, features: tuple[str, ...], n: int, seed: int) -> ContextSet:
    """The contexts the kept side is chosen on: uniform over the evaluation range, held out."""
    return sample_train(env, features, n, seed + CHOICE_SEED_OFFSET, "uniform")


def mirror_artifact(src: str | Path, out: str | Path, kept: str | None = None, contexts: int = 200,
                    episodes: int = 5, seed: int = 0, overwrite: bool = False) -> dict[str, Any]:
    """Write a mirrored copy of artifact ``src`` to ``out`` and compute its J* tables; the manifest's
    ``"mirror"`` block as written.

    The weights, training and evaluation contexts are ``src``'s. With ``kept=None`` both sides are
    scored on :func:`choice_contexts` (``contexts`` of them, ``episodes`` each, episode seeds from
    ``seed + CHOICE_SEED_OFFSET``) and the higher mean return is kept; ``src`` itself is scored there
    too, for the record. J* and the baselines use ``src``'s own episodes, seed and step limit, so the
    two artifacts compare on the same contexts and initial states (``scripts/paired_policies.py``).
    """
    from ..evaluate.providers import true_context_factory
    from ..evaluate.returns import evaluate_returns
    from ..runtime.config import policy_digest
    from .train import compute_j_star
    from .universal import UniversalPolicy  # imported here: universal.py imports this module

    src, out = Path(src), Path(out)
    m = read_manifest(src)
    if "mirror" in m:
        raise PolicyArtifactError(f"{src} is already a mirrored policy (its manifest has a 'mirror' block)")
    r = reflection_of(m["env"])
    if r.feature not in m["features"]:
        raise PolicyArtifactError(f"{src} does not vary {r.feature} (features {','.join(m['features'])}); "
                                  f"the mirror flips it")
    if kept is not None and kept not in SIDES:
        raise PolicyArtifactError(f"--keep {kept!r} is not one of {', '.join(SIDES)}")
    if contexts <= 0 or episodes <= 0:
        raise PolicyArtifactError(f"--choice-contexts and --choice-episodes must be positive, got "
                                  f"{contexts} and {episodes}")
    if out.resolve() == src.resolve():
        raise PolicyArtifactError(f"--out {out} is the source artifact itself")
    if (out / "manifest.json").exists() and not overwrite:
        raise PolicyArtifactError(f"{out} already holds a policy (manifest.json); choose another --out or overwrite")
    stored = json.loads((src / "j_star.json").read_text()) if (src / "j_star.json").is_file() else {}
    base = UniversalPolicy.load(src)
    feats = base.features
    spec = get_spec(base.env)
    choice = choice_contexts(base.env, feats, contexts, seed)
    t0 = time.perf_counter()
    means: dict[str, float] = {}
    for side in ("source", *SIDES):
        pol = base if side == "source" else base.mirrored(side)
        j = evaluate_returns(pol, choice, true_context_factory(spec, feats), episodes, seed + CHOICE_SEED_OFFSET)
        means[side] = round(float(np.mean(j)), 4)
    chosen = kept if kept is not None else max(SIDES, key=lambda s: means[s])
    block = {"feature": r.feature, "kept": chosen,
             "source": {"folder": str(src), "digest": policy_digest(src)},
             "choice": {"by": "given (--keep)" if kept is not None else "higher mean return",
                        "contexts": contexts, "contexts_seed": seed + CHOICE_SEED_OFFSET,
                        "sampling": "uniform over the evaluation range", "episodes": episodes,
                        "episode_seed": seed + CHOICE_SEED_OFFSET, "mean_return": means,
                        "seconds": round(time.perf_counter() - t0, 2)}}
    out.mkdir(parents=True, exist_ok=True)
    for name in ("policy.safetensors", "train_contexts.json", "eval_contexts.json"):
        shutil.copyfile(src / name, out / name)
    (out / "manifest.json").write_text(json.dumps({**m, "mirror": block}, indent=1))
    compute_j_star(out, episodes=int(stored.get("episodes", 10)), seed=int(stored.get("seed", 0)),
                   baselines=True, max_steps=stored.get("max_steps"))
    return block


__all__ = ["CHOICE_SEED_OFFSET", "Mirror", "REFLECTIONS", "Reflection", "SIDES", "check_side", "choice_contexts",
           "fold", "from_manifest", "mirror_artifact", "reflection_of", "training_block"]
