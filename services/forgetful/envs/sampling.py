"""Seeded context samplers and their plain-data (JSON) files.

Training contexts follow the reference protocol: per feature ``sign(d) * |Normal(d, 0.25 * s)|``
where ``d`` is the default and ``s`` its spread (|d|). Evaluation sets are uniform over
``[d - 0.5 s, d + 0.5 s]`` (0.5x to 1.5x of the default), 5 sets of 100 with seeds 100 to 104.

Features whose default is 0 (LunarLander ``GRAVITY_X``) would never vary under a relative scale,
so for them ``s`` is the feature's stated reference magnitude (10 for ``GRAVITY_X``, the magnitude
of gravity): training draws ``Normal(0, 2.5)`` (no sign folding, as the sign is the point) and
evaluation draws ``Uniform(-5, 5)``. Every draw is clipped to the feature's bounds.

A policy may instead be trained on contexts drawn like the evaluation's (``sampling="uniform"`` of
:func:`sample_train`: uniform over the evaluation range, from the training seeds, never the
evaluation seeds), which holds the edges of that range as often as the evaluation does, or
(``sampling="edges"``) over the same range with the arcsine density, Beta(0.5, 0.5) per feature,
which holds the edges more often than the evaluation does: the outer fifth at each end of a feature's
range (LunarLander's ``|GRAVITY_X| >= 3``) has 59% of the draws against 40% under the uniform.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .registry import ContextError, EnvSpec, get_spec

TRAIN_CONTEXTS = 300
#: how training (and validation) contexts may be drawn: the reference's normal around the default,
#: uniform over the evaluation range, or the arcsine density over it (more draws near its edges)
TRAIN_SAMPLING = ("authors", "uniform", "edges")
EVAL_SETS = 5
EVAL_SET_SIZE = 100
EVAL_SEEDS = tuple(range(100, 105))


@dataclass(frozen=True)
class ContextSet:
    """Contexts of one environment for a fixed feature list: ``values[i, j]`` is feature ``j``.

    Attributes:
        env: registry name.
        features: the varied features, in column order.
        values: float64 array (N, F) of raw (not normalised) values.
        seed: the sampler seed that produced it.
        kind: ``"train"`` or ``"eval"``.
    """

    env: str
    features: tuple[str, ...]
    values: np.ndarray
    seed: int
    kind: str

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def context(self, i: int) -> dict[str, float]:
        return {f: float(v) for f, v in zip(self.features, self.values[i])}

    def as_dict(self) -> dict:
        return {"env": self.env, "features": list(self.features), "seed": self.seed,
                "kind": self.kind, "values": self.values.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "ContextSet":
        spec = get_spec(d["env"])
        feats = spec.resolve_features(d["features"])
        vals = np.asarray(d["values"], dtype=np.float64).reshape(-1, len(feats))
        for row in vals:
            spec.full_context(dict(zip(feats, row)))  # bounds check
        return cls(spec.name, feats, vals, int(d["seed"]), str(d["kind"]))


def _clip(spec: EnvSpec, features: Sequence[str], vals: np.ndarray) -> np.ndarray:
    lo = np.array([spec.feature(f).lower for f in features])
    hi = np.array([spec.feature(f).upper for f in features])
    return np.clip(vals, lo, hi)


def sample_train(env: str, features: Sequence[str] | str, n: int = TRAIN_CONTEXTS, seed: int = 0,
                 sampling: str = "authors") -> ContextSet:
    """``n`` training contexts, reproducible from ``seed``: the reference's normal around the
    default (``sampling="authors"``), uniform over the evaluation range (``"uniform"``) or the
    arcsine density over that range (``"edges"``)."""
    if sampling not in TRAIN_SAMPLING:
        raise ContextError(f"unknown context sampling {sampling!r}; valid: {', '.join(TRAIN_SAMPLING)}")
    spec = get_spec(env)
    feats = spec.resolve_features(features)
    if n <= 0:
        raise ContextError(f"number of training contexts must be positive, got {n}")
    if sampling == "uniform":
        return ContextSet(spec.name, feats, _uniform(spec, feats, n, seed), seed, "train")
    if sampling == "edges":
        return ContextSet(spec.name, feats, _edges(spec, feats, n, seed), seed, "train")
    rng = np.random.default_rng(seed)
    cols = []
    for f in feats:
        ft = spec.feature(f)
        draw = rng.normal(ft.default, 0.25 * ft.spread, size=n)
        if ft.default != 0:
            draw = np.sign(ft.default) * np.abs(draw)
        cols.append(draw)
    vals = _clip(spec, feats, np.stack(cols, axis=1))
    return ContextSet(spec.name, feats, vals, seed, "train")


def _over_range(spec: EnvSpec, feats: Sequence[str], n: int, seed: int, draw) -> np.ndarray:
    """``n`` draws over ``[d - 0.5 s, d + 0.5 s]`` per feature, ``draw(rng, feature, n)`` each,
    feature after feature from one generator, clipped to the features' bounds."""
    rng = np.random.default_rng(seed)
    cols = [draw(rng, spec.feature(f), n) for f in feats]
    return _clip(spec, feats, np.stack(cols, axis=1))


def _uniform(spec: EnvSpec, feats: Sequence[str], n: int, seed: int) -> np.ndarray:
    """Uniform over the evaluation range (the evaluation sets' own sampler)."""
    return _over_range(spec, feats, n, seed, lambda rng, ft, k: rng.uniform(
        ft.default - 0.5 * ft.spread, ft.default + 0.5 * ft.spread, size=k))


def _edges(spec: EnvSpec, feats: Sequence[str], n: int, seed: int) -> np.ndarray:
    """The arcsine density over the evaluation range: Beta(0.5, 0.5) scaled to it."""
    return _over_range(spec, feats, n, seed, lambda rng, ft, k: (
        ft.default - 0.5 * ft.spread + ft.spread * rng.beta(0.5, 0.5, size=k)))


def sample_eval(env: str, features: Sequence[str] | str, n: int = EVAL_SET_SIZE, seed: int = 100) -> ContextSet:
    """One evaluation set of ``n`` contexts, uniform over 0.5x..1.5x of the default."""
    spec = get_spec(env)
    feats = spec.resolve_features(features)
    if n <= 0:
        raise ContextError(f"evaluation set size must be positive, got {n}")
    return ContextSet(spec.name, feats, _uniform(spec, feats, n, seed), seed, "eval")


def sample_eval_sets(env: str, features: Sequence[str] | str, n_sets: int = EVAL_SETS,
                     size: int = EVAL_SET_SIZE, first_seed: int = EVAL_SEEDS[0]) -> list[ContextSet]:
    if n_sets <= 0:
        raise ContextError(f"number of evaluation sets must be positive, got {n_sets}")
    return [sample_eval(env, features, size, first_seed + i) for i in range(n_sets)]


def save_contexts(path: str | Path, sets: ContextSet | list[ContextSet]) -> None:
    """Write one set or a list of sets as JSON (plain data, never pickle)."""
    data = sets.as_dict() if isinstance(sets, ContextSet) else [s.as_dict() for s in sets]
    Path(path).write_text(json.dumps(data, indent=1))


def load_contexts(path: str | Path) -> ContextSet | list[ContextSet]:
    data = json.loads(Path(path).read_text())
    if isinstance(data, list):
        return [ContextSet.from_dict(d) for d in data]
    return ContextSet.from_dict(data)
