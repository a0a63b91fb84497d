"""The round loop of Algorithm 1, one method per phase, each returning a typed report.

Per round ``r`` (:meth:`RoundLoop.round`):

1. :meth:`~RoundLoop.check`: the store finished round ``r - 1`` (its weights and its boundary);
2. :meth:`~RoundLoop.collect`: the rollout actors collect exactly the round's budget (true
   context in round 1, the estimator of version ``r - 1`` after) -> :class:`CollectReport`;
3. :meth:`~RoundLoop.train`: the learner trains on the store's contents and publishes weights
   version ``r`` (publication is timed inside the learner's call) -> :class:`TrainReport`;
4. :meth:`~RoundLoop.delete`: the store applies its declared deletion at the round boundary
   (``adaptive``: with the alpha the learner chose) -> the store's ``RoundDeletion``;

and the round's :class:`RoundReport`. After the last round, :meth:`~RoundLoop.deploy` scores the
final estimator on a fresh collection nobody trains on, and :meth:`~RoundLoop.evaluate` runs the
evaluation protocol (``evaluate/protocol.py``) with the rollout actors computing J_pi.

Every phase runs under the run's :class:`~forgetful.runtime.faults.FaultGuard` and is idempotent,
so the guard may run it again after a fault. Actor measurements reach the metrics endpoint
through this loop: actors return counts and timings with their results and it records them.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Callable

import numpy as np

from ..errors import ForgetfulError
from .config import RunConfig
from .faults import Actors, FaultGuard, FaultPolicy
from .reports import CollectReport, RoundReport, TrainReport, dumps
from .state import RunState

log = logging.getLogger("forgetful.run")


class RoundLoop:
    """The phases of one run's rounds (the actors, store and metrics are the run's)."""

    def __init__(self, cfg: RunConfig, store, table, actors: Actors, guard: FaultGuard, faults: FaultPolicy,
                 metrics, progress: Callable[[str], None]):
        from ..rollout.worker import split_budget

        self.cfg, self.store, self.table = cfg, store, table
        self.actors, self.guard, self.faults = actors, guard, faults
        self.metrics, self.progress = metrics, progress
        self.deletion = cfg.deletion_value
        self.shares = split_budget(cfg.samples_per_round, cfg.actors)
        self._pids = guard.pids()

    # -- one round -------------------------------------------------------------------------------
    def round(self, r: int, state: RunState) -> RoundReport:
        """Run round ``r`` and record it in ``state`` (the caller saves it)."""
        cfg, guard, metrics = self.cfg, self.guard, self.metrics
        guard.begin_round()
        guard.call(r, "check", lambda: self.check(r))
        metrics.round_started(r)
        self.progress(f"round {r}/{cfg.rounds}: collect {cfg.samples_per_round} steps")
        t0 = time.perf_counter()
        with metrics.phase("collect"):
            c = self.collect(r)
        metrics.trajectories_written(c.new_trajectories, c.steps)
        metrics.policy_lag(c.policy_lags())
        metrics.rollout_throughput(c.steps_per_second)
        # the round's new data are in the store from here on, before it trains on them
        metrics.store_composition(c.store_by_origin_round)

        self.progress(f"round {r}/{cfg.rounds}: train {cfg.estimator}")
        t1 = time.perf_counter()
        with metrics.phase("train"):
            t = guard.call(r, "train", lambda: self.train(r, state))
        metrics.observe_phase("publish", t.publish_seconds)
        if t.measured:
            metrics.losses(t.train_loss, t.val_loss)
            metrics.corrupt_entries_tally("learner", t.corrupt_skipped)
            metrics.learner_throughput(t.samples_per_second or 0.0)
            metrics.store_composition(t.store_by_origin_round)
        metrics.weights_version(r)
        tt = time.perf_counter() - t1

        self.progress(f"round {r}/{cfg.rounds}: delete ({self.deletion})")
        t2 = time.perf_counter()
        with metrics.phase("delete"):
            dl = self.delete(r, t)
        td = time.perf_counter() - t2
        metrics.trajectories_deleted(dl.deleted)
        metrics.store_composition(guard.call(r, "delete", self.store.count_by_round))
        now = guard.call(r, "delete", guard.pids)  # an actor Ray is restarting (its node died) answers late
        restarted = sum(1 for h, p in now.items() if h in self._pids and self._pids[h] != p)
        self._pids = now
        phases = {"collect": c.seconds, "train": tt - t.publish_seconds, "publish": t.publish_seconds, "delete": td}
        report = RoundReport.of(c, t, dl.deleted, phases, time.perf_counter() - t0,
                                {**guard.round_faults, "restarted_actors": restarted})
        # phi_{r-1} met this round's fresh data before training on it: its deployment loss
        state.set_deployment_loss(r - 1, t.deployment_loss_prev)
        state.complete(report)
        return report

    # -- phases ----------------------------------------------------------------------------------
    def check(self, r: int) -> None:
        """Before round ``r``: the store must have finished round ``r - 1`` (weights and boundary).

        Both can only be missing when Redis lost acknowledged writes (a crash inside the window of
        ``appendfsync everysec``/``no``) or the store was changed behind the run's back; going on
        would silently train or delete on the wrong data, so this stops with what to do.
        """
        if r == 1:
            return
        latest = self.table.latest_version()
        ended = max((e.round for e in self.store.round_reports()), default=0)
        if latest < r - 1 or ended < r - 1:
            raise ForgetfulError(
                f"round {r}: the store has weights version {latest} and last ended round {ended}, but round "
                f"{r - 1} was completed (Redis lost acknowledged writes: a crash with appendfsync other than "
                f"'always'?); rerun into a new --out with --appendfsync always")

    def collect(self, r: int) -> CollectReport:
        """Collect round ``r``'s budget and check the store holds all of it."""
        import ray

        t0 = time.perf_counter()
        reports = self.guard.call(r, "collect", lambda: ray.get(
            [w.collect.remote(r, s) for w, s in zip(self.actors.workers, self.shares)]))
        reports, counts = self.guard.call(r, "collect", lambda: self._verify_collect(r, reports))
        c = CollectReport.of(r, reports, time.perf_counter() - t0, counts)
        if c.steps != self.cfg.samples_per_round or len(set(c.ids)) != len(c.ids):
            raise ForgetfulError(f"round {r} collected {c.steps} steps in {len(c.ids)} trajectories "
                                 f"({len(set(c.ids))} distinct ids); expected exactly {self.cfg.samples_per_round}")
        return c

    def _verify_collect(self, r: int, reports) -> tuple[list, dict]:
        """The store must hold every trajectory the actors acknowledged for round ``r``.

        A Redis crash inside its fsync window can lose acknowledged writes; collection is
        deterministic and idempotent, so the missing ones are simply collected again (at most
        ``collect_attempts`` collections). A round whose boundary is already recorded (a resumed
        run) has had its deletion applied and is not compared. Returns the (possibly recollected)
        reports and the store's trajectories per origin round that the check read.
        """
        import ray

        ended = [e.round for e in self.store.round_reports()]
        if r in ended:
            return reports, self.store.count_by_round()
        if r > 1 and max(ended, default=0) < r - 1:
            # Redis lost round r-1's boundary while this round collected (fsync window).
            raise ForgetfulError(
                f"round {r}: the store no longer records round {r - 1}'s deletion (Redis lost acknowledged "
                f"writes: a crash with appendfsync other than 'always'?); rerun into a new --out, or use "
                f"--appendfsync always")
        attempts = self.faults.collect_attempts
        for attempt in range(1, attempts + 1):
            want = len({i for x in reports for i in x.ids})
            counts = self.store.count_by_round()
            have = int(counts.get(r, 0))
            if have == want:
                return reports, counts
            if attempt == attempts:
                break
            log.warning("round %d: the store holds %d of the %d trajectories the actors wrote (acknowledged "
                        "writes lost by a Redis restart?); collecting the round again (attempt %d of %d)",
                        r, have, want, attempt + 1, attempts)
            self.guard.round_faults["recollected"] += 1
            shares = [x.steps for x in reports]
            reports = ray.get([w.collect.remote(r, s) for w, s in zip(self.actors.workers, shares)])
        raise ForgetfulError(f"round {r}: the store holds {have} trajectories of the round, the actors wrote "
                             f"{want}, even after collecting again")

    def train(self, r: int, state: RunState) -> TrainReport:
        """Train round ``r`` and publish weights version ``r`` (once: a learner that already
        published ``r`` skips) and return its report.

        The report is kept beside the weights so that a resumed run (or a retried call after a
        learner restart) reports the round as the first attempt measured it.
        """
        import ray

        learner = self.actors.learner
        tr = ray.get(learner.train.remote(r))
        if self.table.latest_version() < r:
            # The learner published r, but Redis lost it (fsync window): restart the learner, which
            # warm-starts from the version that survived, and train the round again.
            log.warning("round %d: weights version %d is not in the store after training (lost by a Redis "
                        "restart?); restarting the learner and training again", r, r)
            self.guard.round_faults["retrained"] += 1
            ray.kill(learner, no_restart=False)
            tr = ray.get(learner.train.remote(r))
        if self.table.latest_version() != r:
            raise ForgetfulError(f"after round {r} the latest weights version is {self.table.latest_version()}")
        key = f"coordinator:round:{r}:train"
        if tr.get("skipped"):
            raw = self.store.get_meta(key)
            if raw is not None:
                tr = {**json.loads(raw), "skipped": True}
            else:
                before = state.report_of(r)
                tr = {**(before.train_figures() if before is not None else {}), **tr}
        else:
            self.store.put_meta(key, dumps(tr).encode())
        return TrainReport.from_dict(tr)

    def delete(self, r: int, t: TrainReport):
        """Apply round ``r``'s boundary (the store's declared deletion; ``adaptive``: the alpha
        the learner chose on round ``r``'s held-out data)."""
        d = self.deletion
        boundary = d.chosen(t.alpha_chosen) if d.name == "adaptive" else d
        return self.guard.call(r, "delete", lambda: self.store.end_round(r, boundary))

    def deploy(self) -> tuple[dict, float | None]:
        """The final estimator's deployment loss: a fresh collection that is never stored or
        trained on, scored by the learner. Returns ``({"steps", "trajectories", "seconds"}, loss)``."""
        import ray

        from ..rollout.worker import split_budget

        cfg, a = self.cfg, self.actors
        self.progress(f"deployment: collect {cfg.deployment_steps} steps with the final estimator")
        t0 = time.perf_counter()
        last = cfg.rounds
        kept = self.guard.call(last, "deployment", lambda: [
            t for x in ray.get([w.collect.remote(last + 1, s, False)
                                for w, s in zip(a.workers, split_budget(cfg.deployment_steps, cfg.actors))])
            for t in x.kept])
        loss = self.guard.call(last, "deployment", lambda: ray.get(a.learner.score.remote(last, kept)))
        return {"steps": sum(t.steps for t in kept), "trajectories": len(kept),
                "seconds": time.perf_counter() - t0}, loss

    def evaluate(self, policy, ident) -> tuple[dict, float]:
        """The evaluation protocol with the final estimator; returns (its result, seconds)."""
        import ray

        self.progress("evaluate")
        t0 = time.perf_counter()
        cfg = self.cfg
        with self.metrics.phase("evaluate"):
            ev = self.guard.call(cfg.rounds, "evaluate", lambda: evaluate_final(
                policy, cfg, self.table, ident,
                remote_j_pi(ray, self.actors.workers, cfg.rounds, cfg, policy.j_star_data().get("max_steps"))))
        return ev, time.perf_counter() - t0


def remote_j_pi(ray, workers, version: int, cfg: RunConfig, max_steps):
    """A ``j_pi_fn`` for :func:`evaluate_final` that splits the rows over the rollout actors."""

    def j_pi(rows: np.ndarray, seed_ids: np.ndarray) -> np.ndarray:
        parts = np.array_split(np.arange(len(rows)), len(workers))
        futs = [w.evaluate_estimator.remote(version, rows[p], seed_ids[p], cfg.eval_episodes, cfg.eval_seed,
                                            max_steps) for w, p in zip(workers, parts) if len(p)]
        return np.concatenate(ray.get(futs))

    return j_pi


def evaluate_final(policy, cfg: RunConfig, table, ident, j_pi_fn=None) -> dict:
    """The evaluation protocol (:func:`forgetful.evaluate.evaluate_run`) with the final estimator."""
    from ..estimator.models import build
    from ..estimator.weights import load_weights
    from ..evaluate import evaluate_run

    model = build(ident.spec)
    manifest, blob = table.get(cfg.rounds)
    load_weights(manifest, blob, ident, model)
    return evaluate_run(policy, model, ident.layout, cfg.eval_episodes, cfg.eval_seed, cfg.eval_contexts_per_set,
                        j_pi_fn)


__all__ = ["RoundLoop", "evaluate_final", "remote_j_pi"]
