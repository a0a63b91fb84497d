"""One run, start to finish (or from where a previous attempt stopped): :class:`Run`.

It resolves the policy, acquires the services (``services.py``: Redis, the metrics endpoint, Ray,
signal handling), declares the store's deletion and schema, starts the rollout actors and the
learner as Ray actors, drives the round loop (``round_loop.py``: collect, train and publish,
delete; then deployment and evaluation) under the run's fault handling (``faults.py``), keeps
``DIR/state.json`` (``state.py``) after every round and writes ``DIR/result.json``
(``reports.py``).

Progress lives in two places: the shared truth (trajectories, deletions, weights versions) in
Redis, and state.json on the driver's disk. Every step is idempotent (deterministic collection
with idempotent writes, a learner that skips a version already published, round ends that are
applied once), so ``--resume DIR`` simply re-runs from the first round that state.json does not
list as complete.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

from ..errors import ForgetfulError
from .config import DeployConfig, RunConfig, public_config
from .faults import Actors, FaultGuard, FaultPolicy
from .reports import RESULT_FILE, RunResult, package_versions
from .round_loop import RoundLoop, evaluate_final, remote_j_pi
from .services import ServiceOptions, Services
from .state import STATE_FILE, RunState


def resolve_policy_dir(cfg: RunConfig) -> Path:
    """The run's policy artifact folder, refused when it was trained for another env or features."""
    from ..policy import read_manifest

    d = cfg.policy_dir()
    m = read_manifest(d)
    if m.get("env") != cfg.env or tuple(m.get("features", ())) != tuple(cfg.features):
        raise ForgetfulError(f"policy folder {d} is for env {m.get('env')!r} features "
                             f"{','.join(m.get('features', ()))!r}, not {cfg.env!r} {','.join(cfg.features)!r}")
    return d


class Run:
    """One run, start to finish (or from where a previous attempt stopped).

    ``cfg`` is what the run is, ``deploy`` where it runs (default: an embedded Redis, a local Ray
    cluster, no metrics endpoint), ``state`` a resumed run's progress (:meth:`resume`).
    """

    def __init__(self, cfg: RunConfig, out: Path, progress: Callable[[str], None] | None = None,
                 deploy: DeployConfig | None = None, state: RunState | None = None):
        self.cfg = cfg.validated()
        self.deploy = (deploy or DeployConfig()).validated()
        self.out = Path(out)
        self.progress = progress or (lambda msg: None)
        self.state = state or RunState(config={})
        self.state.config = public_config(self.cfg, self.deploy)
        self.faults = FaultPolicy(redis_wait_s=float(self.deploy.redis_wait_s))

    @classmethod
    def resume(cls, out: Path, deploy: DeployConfig | None = None, progress=None) -> "Run":
        """The run whose state.json is in ``out``, to continue; ``deploy``'s settings (where they
        are not the defaults) replace the saved ones."""
        state = RunState.load(out)
        cfg, where = state.resume_config(out, deploy)
        # The store may hold part of a round the previous attempt did not finish: that is expected
        # (collection is deterministic and writes are idempotent), not a clash with another run.
        state.resumed_from_store = True
        return cls(cfg, out, progress, where, state)

    def execute(self) -> dict:
        from ..estimator.table import WeightsTable
        from ..learner.learner import Learner, LearnerConfig
        from ..metrics import RunMetrics
        from ..policy import UniversalPolicy
        from ..rollout.worker import RolloutWorker, WorkerConfig, estimator_identity
        from ..store import TrajectorySchema, TrajectoryStore

        cfg, state = self.cfg, self.state
        self.out.mkdir(parents=True, exist_ok=True)
        policy_dir = resolve_policy_dir(cfg)
        policy = UniversalPolicy.load(policy_dir)
        train_ctx = policy.train_contexts().values
        t_start = time.perf_counter()
        metrics = RunMetrics(cfg.run_id, cfg.env, cfg.estimator, cfg.deletion)
        dep = self.deploy
        opts = ServiceOptions(redis=dep.redis, appendfsync=dep.appendfsync, ray_address=dep.ray_address,
                              num_cpus=max(os.cpu_count() or 1, cfg.actors + 1), metrics_port=dep.metrics_port)
        with Services(opts, metrics) as svc:
            store = TrajectoryStore(svc.client, cfg.run_id, seed=cfg.seed)
            state.store_durability = svc.durability
            store.declare_deletion(cfg.deletion_value)  # once per run; a resume must agree
            store.declare_schema(TrajectorySchema(
                env=cfg.env, features=cfg.features, obs_shape=(int(policy.state_dim),), obs_dtype="float32",
                action_shape=() if policy.discrete else tuple(policy.action_space.shape),
                action_dtype="int64" if policy.discrete else "float32"))
            completed = set(state.completed_rounds)
            if not completed and svc.embedded is None and store.count() > 0 and not state.resumed_from_store:
                # A fresh run on a store that already holds this run id: refuse rather than mix data.
                raise ForgetfulError(f"the store already holds run {cfg.run_id!r} "
                                     f"({store.count()} trajectories); use --resume {self.out} or another seed/run id")
            if svc.embedded is not None and completed:
                raise ForgetfulError(f"--resume {self.out}: this run used an embedded Redis, whose data ended with "
                                     "the previous process; resume needs the run's external --redis server")
            if svc.metrics_port is not None:
                state.metrics_port = svc.metrics_port
                self.progress(f"metrics on http://127.0.0.1:{svc.metrics_port}/metrics")
            metrics.planned(cfg.rounds, cfg.samples_per_round)
            if completed:  # a resumed run: what the store already holds, before its first new round
                metrics.store_composition(store.count_by_round())

            import ray

            ident = estimator_identity(cfg.run_id, cfg.env, cfg.features, cfg.estimator, cfg.history, policy)
            tcfg = cfg.train_config()
            # Ray restarts a dead actor (max_restarts) and re-sends its unfinished call
            # (max_task_retries); both are safe because collection is deterministic per (seed,
            # round, actor) with idempotent writes, and the learner re-trains from the last
            # published version. Past those budgets the fault guard replaces the actor itself.
            # One CPU per actor and for the learner where the cluster has them; on a smaller cluster
            # an equal share each, so that every actor can be placed (a whole-CPU request beyond
            # the cluster's size would leave the learner pending forever).
            cpus = float(ray.cluster_resources().get("CPU", 1.0))
            per_actor = min(1.0, cpus / (cfg.actors + 1))
            state.cpus_per_actor = per_actor
            restarts = self.faults.actor_restarts
            RemoteWorker = ray.remote(num_cpus=per_actor, max_restarts=restarts,
                                      max_task_retries=restarts)(RolloutWorker)
            RemoteLearner = ray.remote(num_cpus=per_actor, max_restarts=restarts,
                                       max_task_retries=restarts)(Learner)
            redis_url = svc.redis_url

            def new_worker(a: int):
                return RemoteWorker.remote(
                    WorkerConfig(run_id=cfg.run_id, actor=a, env=cfg.env, features=cfg.features,
                                 policy_dir=str(policy_dir), estimator=cfg.estimator, history=cfg.history,
                                 num_envs=cfg.envs_per_actor, seed=cfg.seed), redis_url, train_ctx)

            def new_learner():
                return RemoteLearner.remote(LearnerConfig(run_id=cfg.run_id, seed=cfg.seed,
                                                          deletion=cfg.deletion_value, train=tcfg), ident, redis_url)

            actors = Actors(new_worker, new_learner, cfg.actors)
            svc.callback(actors.kill)  # on every exit: a joined cluster keeps no actor of this run
            guard = FaultGuard(self.faults, actors, redis_url, self.out)
            guard.call(0, "start", lambda: ray.get([w.ready.remote() for w in actors.workers]))  # not collection time
            # where each rollout actor runs (Ray node ids; on one machine all the same)
            placement = guard.call(0, "start", lambda: {name: i.node_id for name, i in actors.info().items()
                                                        if name != "learner"})
            table = WeightsTable(store)
            loop = RoundLoop(cfg, store, table, actors, guard, self.faults, metrics, self.progress)
            state.save(self.out)  # resumable from the first round on

            for r in range(1, cfg.rounds + 1):
                if r in completed:
                    continue
                loop.round(r, state)
                state.save(self.out)

            deployment, loss = loop.deploy()
            state.set_deployment_loss(cfg.rounds, loss)
            state.deployment = deployment
            state.save(self.out)

            evaluation, evaluate_s = loop.evaluate(policy, ident)
            metrics.robustness_gap(evaluation["robustness_gap"]["mean"],
                                   evaluation["baseline"]["robustness_gap"]["mean"])
            metrics.run_finished()
            if svc.metrics_port is not None and metrics.await_final_scrape():
                self.progress("metrics: the final values were scraped")

        result = RunResult(
            config=public_config(cfg, self.deploy), run_id=cfg.run_id,
            policy={"dir": str(policy_dir), "algo": policy.manifest.get("algorithm"), "digest": cfg.policy_digest},
            evaluation=evaluation, rounds=tuple(sorted(state.rounds, key=lambda e: e.round)),
            deployment_seconds=state.deployment["seconds"], evaluate_seconds=evaluate_s,
            seconds=time.perf_counter() - t_start, store_durability=state.store_durability, placement=placement,
            seed=cfg.seed)
        return result.write(self.out)


def run(cfg: RunConfig, out: Path, progress=None) -> dict:
    return Run(cfg, out, progress).execute()


__all__ = ["RESULT_FILE", "STATE_FILE", "Run", "RunConfig", "evaluate_final", "package_versions", "remote_j_pi",
           "resolve_policy_dir", "run"]
