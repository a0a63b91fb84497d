"""Context providers: what feeds the universal policy its context during an evaluation rollout.

A provider serves N env slots at once. The evaluator calls ``reset(mask, obs)`` when the masked
slots start a fresh episode (a recurrent estimator must zero its state for exactly those slots),
``estimate(obs, rows)`` before every action, and ``observe(actions)`` right after it. Every value in
and out is a *normalised* context (value / feature norm), shape (N, F); ``rows`` (sorted slot
indices, or None for all) names the slots whose estimates are used (the episodes still running), and
the provider returns those slots' estimates only, (len(rows), F).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..envs import EnvSpec, normalise


@runtime_checkable
class ContextProvider(Protocol):
    def reset(self, mask: np.ndarray, obs: np.ndarray) -> None: ...

    def estimate(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray: ...

    def observe(self, actions: np.ndarray) -> None: ...


class TrueContext:
    """UP-true: always the slot's real context (J*)."""

    def __init__(self, contexts_norm: np.ndarray):
        self._c = np.asarray(contexts_norm, dtype=np.float32)
        if self._c.ndim != 2:
            raise ValueError(f"contexts must be (N, F); got {self._c.shape}")

    def reset(self, mask: np.ndarray, obs: np.ndarray) -> None:
        pass

    def estimate(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        return self._c if rows is None else self._c[rows]

    def observe(self, actions: np.ndarray) -> None:
        pass


class DefaultContext(TrueContext):
    """The non-adaptive baseline: every slot is told the default context, whatever its real one."""

    def __init__(self, spec: EnvSpec, features: tuple[str, ...], n: int):
        default = np.array([[spec.feature(f).default for f in features]], dtype=np.float64)
        super().__init__(np.repeat(normalise(spec, tuple(features), default), n, axis=0))


def true_context_factory(spec: EnvSpec, features: tuple[str, ...]):
    """Provider factory for UP-true: raw contexts (N, F) to a :class:`TrueContext`."""
    return lambda raw: TrueContext(normalise(spec, tuple(features), raw))


def default_context_factory(spec: EnvSpec, features: tuple[str, ...]):
    """Provider factory for the default-context baseline."""
    return lambda raw: DefaultContext(spec, tuple(features), len(raw))
