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
from ..estimator.training import Example, TrainConfig, is_validation, make_example, train_round
from ..estimator.weights import EstimatorIdentity, load_weights, serialise
from ..store import Deletion, TrajectoryStore, connect


@dataclass(frozen=True)
class LearnerConfig:
    """Settings of the learner.

    Attributes:
        run_id: run whose store it reads and whose weights it publishes.
        seed: run seed (validation split, minibatch order).
        deletion: the deletion strategy (uniform trains on a fresh alpha fraction each round).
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

    def train(self, round_: int) -> dict:
        """Train on the store's current contents for ``round_`` and publish weights ``round_``."""
        t0 = time.perf_counter()
        if round_ <= self.version:
            # Already trained and published (a retried call after a restart): report, do not redo.
            return {"round": round_, "weights_version": self.version, "skipped": True}
        by_round = self.store.count_by_round()
        trajs = self.store.training_set(round_, self.cfg.deletion)
        live = {t.id for t in trajs}
        self._cache = {k: v for k, v in self._cache.items() if k in live}
        train, val = [], []
        for t in trajs:
            (val if is_validation(t.id, self.cfg.seed, self.cfg.train.val_fraction) else train).append(self._example(t))
        read_s = time.perf_counter() - t0
        rep = train_round(self.model, self.ident.spec.recurrent, train, val, self.cfg.train,
                          round_seed=self.cfg.seed * 1000 + round_)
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
            "samples_per_second": rep.samples_per_second, "train_seconds": rep.seconds,
            "read_seconds": read_s, "publish_seconds": time.perf_counter() - t1,
            "corrupt_skipped": int(self.store.skipped_corrupt),
        }

    def close(self) -> None:
        self.client.close()


__all__ = ["Learner", "LearnerConfig"]
