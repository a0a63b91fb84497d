"""The learner: trains the estimator on what the store holds and publishes weights version i.

A plain class; the runtime makes it a Ray actor. Its only durable state is the published weights:
on start it warm-starts from the latest published version, so a learner that died mid-round and
was restarted retrains that round from the previous version's weights on the same data with the
same seed, reaching the same weights, and publishes the version exactly once (the weights table
refuses skips and accepts an identical re-publish as a no-op).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from ..envs import get_spec, normalise
from ..estimator.models import build
from ..estimator.table import WeightsTable
from ..estimator.training import Example, TrainConfig, loss_on, make_example, train_round
from ..estimator.weights import EstimatorIdentity, load_weights, serialise
from ..store import Deletion, TrajectoryStore, connect
from .adaptive import choose_alpha


@dataclass(frozen=True)
class LearnerConfig:
    """Settings of the learner.

    Attributes:
        run_id: run whose store it reads and whose weights it publishes.
        seed: run seed (validation split, minibatch order).
        deletion: the deletion strategy (uniform trains on a fresh sample each round, matched in
            size to random deletion).
        train: per-round training settings.
        threads: torch intra-op threads.
    """

    run_id: str
    seed: int
    deletion: Deletion
    train: TrainConfig
    threads: int = 1


class Learner:
    def __init__(self, cfg: LearnerConfig, ident: EstimatorIdentity, redis_url: str):
        torch.set_num_threads(max(1, int(cfg.threads)))
        torch.manual_seed(cfg.seed)
        self.cfg = cfg
        self.ident = ident
        self.env_spec = get_spec(ident.env)
        self.client, _ = connect(redis_url)
        self.store = TrajectoryStore(self.client, cfg.run_id, seed=cfg.seed)
        self.store.declare_deletion(cfg.deletion)  # refused if the run was declared with another
        self.table = WeightsTable(self.store)
        self.model = build(ident.spec)  # seeded init: the same run seed gives the same start
        self.version = self.table.latest_version()
        if self.version > 0:
            manifest, blob = self.table.get(self.version)
            load_weights(manifest, blob, ident, self.model)
        self._cache: dict[str, Example] = {}

    def _example(self, t) -> Example:
        ex = self._cache.get(t.id)
        if ex is None:
            target = normalise(self.env_spec, self.ident.features, t.context[None, :])[0]
            ex = make_example(self.ident.layout, t.observations, t.actions, target)
            self._cache[t.id] = ex
        return ex

    def _examples(self, trajs) -> list[Example]:
        return [self._example(t) for t in trajs]

    def train(self, round_: int) -> dict:
        """Train on the store's current contents for ``round_`` and publish weights ``round_``.

        Besides the training figures the report carries two measurements of the mechanism the
        deletion is meant to act on: ``deployment_loss_prev``, the loss of the weights this round
        starts from (version ``round_ - 1``) on the trajectories collected with them in this round,
        scored before any training on them; and ``loss_by_origin_round``, the trained weights'
        loss on what survives of each origin round.
        """
        t0 = time.perf_counter()
        if round_ <= self.version:
            # Already trained and published (a retried call after a restart): report, do not redo.
            return {"round": round_, "weights_version": self.version, "skipped": True}
        by_round = self.store.count_by_round()
        trajs = self.store.training_set(round_, self.cfg.deletion)
        # everything stored (for the losses by origin round): the training set itself, except
        # under uniform, which trains on a sample
        stored = self.store.read() if self.cfg.deletion.name == "uniform" else trajs
        live = {t.id for t in stored}
        self._cache = {k: v for k, v in self._cache.items() if k in live}
        recurrent = self.ident.spec.recurrent
        fresh = [t for t in stored if t.round == round_]
        deployment_prev = loss_on(self.model, recurrent, self._examples(fresh)) if round_ > 1 else None
        deletion = self.cfg.deletion
        train, val, weights = [], [], []
        for t in trajs:
            held = self.cfg.train.validation_side(t.id, t.round, round_, self.cfg.seed)
            (val if held else train).append(self._example(t))
            if not held:
                weights.append(deletion.age_weight(round_ - t.round))
        read_s = time.perf_counter() - t0
        start_state = ({k: v.detach().clone() for k, v in self.model.state_dict().items()}
                       if deletion.name == "adaptive" else None)
        round_seed = self.cfg.seed * 1000 + round_
        rep = train_round(self.model, recurrent, train, val, self.cfg.train, round_seed=round_seed,
                          weights=weights if deletion.name == "age-weighted" else None)
        by_origin = {}
        for r in sorted({t.round for t in stored}):
            by_origin[int(r)] = loss_on(self.model, recurrent, self._examples([t for t in stored if t.round == r]))
        choice = None
        if deletion.name == "adaptive":
            choice = choose_alpha(deletion, stored, round_, self.cfg.seed, self.ident.spec, start_state,
                                  self.cfg.train, self._example, round_seed)
        t1 = time.perf_counter()
        manifest, blob = serialise(self.model, self.ident, version=round_, round_=round_,
                                   train_loss=rep.train_loss, val_loss=rep.val_loss)
        self.table.publish(round_, manifest, blob)
        self.version = round_
        return {
            "round": round_, "weights_version": round_, "skipped": False,
            "store_trajectories": int(sum(by_round.values())),
            "store_by_origin_round": {int(k): int(v) for k, v in sorted(by_round.items())},
            "trained_trajectories": len(trajs), "train_samples": rep.train_samples,
            "val_samples": rep.val_samples, "train_loss": rep.train_loss, "val_loss": rep.val_loss,
            "val_loss_predict_mean": rep.val_loss_predict_mean, "epochs": rep.epochs,
            "gradient_steps": rep.gradient_steps, "train_backend": rep.backend,
            "deployment_loss_prev": deployment_prev,
            "loss_by_origin_round": by_origin,
            "alpha_chosen": choice.alpha if choice else None,
            "alpha_losses": {repr(a): v for a, v in choice.losses.items()} if choice else None,
            "samples_per_second": rep.samples_per_second, "train_seconds": rep.seconds,
            "read_seconds": read_s, "publish_seconds": time.perf_counter() - t1,
            "corrupt_skipped": int(self.store.skipped_corrupt),
        }

    def score(self, version: int, trajectories) -> float | None:
        """The loss of weights ``version`` (the latest this learner holds) on ``trajectories``.

        Used for the last round's deployment loss, on a fresh collection that is never stored.
        """
        if version != self.version:
            raise ValueError(f"score asked for weights version {version}, the learner holds {self.version}")
        ex = []
        for t in trajectories:
            target = normalise(self.env_spec, self.ident.features, t.context[None, :])[0]
            ex.append(make_example(self.ident.layout, t.observations, t.actions, target))
        return loss_on(self.model, self.ident.spec.recurrent, ex)

    def close(self) -> None:
        self.client.close()


__all__ = ["Learner", "LearnerConfig"]
