"""The ``adaptive`` deletion rule: choose each boundary's alpha on the freshest round's held-out data.

At the end of round i the store holds every surviving trajectory; which alpha of the declared set
to delete with is decided by what it would do to the next training: for each candidate alpha,
the survivors that random deletion at alpha would leave (the store's own plan,
:func:`~forgetful.store.deletion.plan_deletion`, so the same ids) train a copy of the estimator from
the weights round i started from, under the run's protocol (a recurrent estimator's copies in one
compiled call where the protocol takes a fixed number of steps), and the copy is scored on round i's
held-out trajectories - the data collected with the estimator closest to the one that will be
deployed. The alpha with the lowest loss is chosen (ties: the larger alpha, which keeps more).

Only the store's trajectories are read here: evaluation contexts are never seen (the learner has
no access to them), so the choice cannot be tuned on what the run is scored on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

from ..estimator.models import build
from ..estimator.training import (Example, TrainConfig, is_validation, loss_on, train_round,
                                  train_rounds_together)
from ..store import Deletion, Trajectory
from ..store.deletion import plan_deletion

#: Share of the freshest round's trajectories held out to score the candidates.
HELD_OUT_FRACTION = 0.2


@dataclass(frozen=True)
class AlphaChoice:
    """The outcome of one boundary's choice."""

    alpha: float
    """The alpha chosen."""
    losses: dict
    """{alpha: the candidate's loss on the held-out fresh trajectories}."""
    held_out: int
    """Trajectories held out."""


def held_out(fresh: Sequence[Trajectory], seed: int) -> list[Trajectory]:
    """The freshest round's held-out trajectories (a seeded hash of the id; at least one)."""
    out = [t for t in fresh if is_validation("adaptive:" + t.id, seed, HELD_OUT_FRACTION)]
    return out or sorted(fresh, key=lambda t: t.id)[:1]


def choose_alpha(deletion: Deletion, stored: Sequence[Trajectory], round_: int, seed: int, spec,
                 start_state: dict, train_cfg: TrainConfig, example: Callable[[Trajectory], Example],
                 round_seed: int) -> AlphaChoice:
    """Choose the alpha of ``deletion`` (a declared adaptive) for the boundary at the end of ``round_``."""
    if deletion.name != "adaptive" or not deletion.alpha_set:
        raise ValueError(f"choose_alpha needs a declared adaptive deletion, got {deletion}")
    fresh = [t for t in stored if t.round == round_]
    if not fresh:
        raise ValueError(f"round {round_} has no trajectories to hold out")
    held = held_out(fresh, seed)
    held_ids = {t.id for t in held}
    held_ex = [example(t) for t in held]
    members = [(t.id, t.round, t.steps) for t in stored]
    candidates = []  # (alpha, train, val) of every alpha that leaves training data
    for a in deletion.alpha_set:
        gone = set(plan_deletion(members, deletion.chosen(a), seed, round_))
        keep = [t for t in stored if t.id not in gone and t.id not in held_ids]
        train, val = [], []
        for t in keep:
            (val if train_cfg.validation_side(t.id, t.round, round_, seed) else train).append(example(t))
        if train:
            candidates.append((a, train, val))
    models = []
    for _ in candidates:
        models.append(build(spec))
        models[-1].load_state_dict(start_state)
    # recurrent candidates are trained together where that takes the same steps (fixed steps: one
    # compiled call for all of them), else one after the other; each as its own train_round. MLP
    # candidates one after the other: together they were 0.80-1.16x as fast (three paired
    # `bench learner` calls, docs/benchmarks.md), recurrent ones 1.09-2.05x
    trains, vals = [c[1] for c in candidates], [c[2] for c in candidates]
    if spec.recurrent:
        train_rounds_together(models, True, trains, vals, train_cfg, round_seed=round_seed)
    else:
        for model, train, val in zip(models, trains, vals):
            train_round(model, False, train, val, train_cfg, round_seed=round_seed)
    losses = {a: loss_on(model, spec.recurrent, held_ex) for (a, _, _), model in zip(candidates, models)}
    if not losses:
        raise ValueError(f"round {round_}: no candidate alpha leaves training data")
    best = min(losses, key=lambda a: (losses[a], -a))
    return AlphaChoice(alpha=best, losses=losses, held_out=len(held))


__all__ = ["AlphaChoice", "HELD_OUT_FRACTION", "choose_alpha", "held_out"]
