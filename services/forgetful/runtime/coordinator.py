"""The round coordinator: Algorithm 1 on Ray, with the store and weights in Redis.

Per round i: rollout actors collect exactly the round's budget (true context in round 1, the
estimator of version i-1 after), the learner trains on the store's contents and publishes weights
version i, then the store applies the deletion strategy. After R rounds the final estimator is
evaluated with the policy's protocol and ``DIR/result.json`` is written.

Progress lives in two places: the shared truth (trajectories, deletions, weights versions) in
Redis, and ``DIR/state.json`` (config, completed rounds, their reports) on the driver's disk.
Every step is idempotent (deterministic collection with idempotent writes, a learner that skips a
version already published, round ends that are applied once), so ``--resume DIR`` simply re-runs
from the first round that ``state.json`` does not list as complete.

Actor measurements reach the metrics endpoint through the coordinator: actors return counts and
timings with their results and the coordinator records them.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import signal
import threading
import time
from contextlib import ExitStack
from importlib import metadata
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import ForgetfulError
from .config import RunConfig

log = logging.getLogger("forgetful.run")

STATE_FILE = "state.json"
RESULT_FILE = "result.json"
VERSION_PACKAGES = ("forgetful", "torch", "numpy", "gymnasium", "stable-baselines3", "ray", "redis",
                    "protobuf", "safetensors", "mujoco", "prometheus-client")


def package_versions() -> dict:
    out = {"python": platform.python_version()}
    for p in VERSION_PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def resolve_policy_dir(cfg: RunConfig) -> Path:
    from ..policy import read_manifest

    d = cfg.policy_dir()
    m = read_manifest(d)
    if m.get("env") != cfg.env or tuple(m.get("features", ())) != tuple(cfg.features):
        raise ForgetfulError(f"policy folder {d} is for env {m.get('env')!r} features "
                             f"{','.join(m.get('features', ()))!r}, not {cfg.env!r} {','.join(cfg.features)!r}")
    return d


def _public_config(cfg: RunConfig) -> dict:
    """The config as written to state.json and result.json: a password in the Redis URL is masked
    (files on disk get copied around; secrets belong in the environment)."""
    from ..store import redact_url

    d = cfg.to_dict()
    if d.get("redis"):
        d["redis"] = redact_url(d["redis"])
    return d


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_jsonable))
    os.replace(tmp, path)


def _jsonable(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON: {type(o).__name__}")


def _ray_init(cfg: RunConfig):
    import ray

    if ray.is_initialized():
        return ray, False
    address = cfg.ray_address or os.environ.get("RAY_ADDRESS") or None
    kwargs = dict(log_to_driver=False, logging_level=logging.WARNING)
    if address:
        ray.init(address=address, **kwargs)
    else:
        # A private local cluster. Logical CPUs cover every actor plus the learner; collection and
        # training alternate, so they do not compete for the physical cores at the same time.
        tmp = os.environ.get("RAY_TMPDIR") or None
        ray.init(num_cpus=max(os.cpu_count() or 1, cfg.actors + 1), include_dashboard=False,
                 _temp_dir=tmp, **kwargs)
    return ray, True


def _durability(client) -> dict:
    """The server's AOF settings (None where CONFIG is not permitted), recorded in result.json:
    they decide what a Redis crash can lose (docs/reliability.md)."""
    import redis

    out = {"appendonly": None, "appendfsync": None}
    try:
        got = client.config_get("append*")
        for k in out:
            v = got.get(k.encode(), got.get(k))
            out[k] = v.decode() if isinstance(v, bytes) else v
    except redis.exceptions.ResponseError:  # CONFIG renamed or not granted to this ACL user
        pass
    return out


class Run:
    """One run, start to finish (or from where a previous attempt stopped)."""

    def __init__(self, cfg: RunConfig, out: Path, progress: Callable[[str], None] | None = None):
        self.cfg = cfg.validated()
        self.out = Path(out)
        self.progress = progress or (lambda msg: None)
        self.state: dict = {"config": _public_config(self.cfg), "completed_rounds": [], "rounds": []}

    @classmethod
    def resume(cls, out: Path, overrides: dict | None = None, progress=None) -> "Run":
        p = Path(out) / STATE_FILE
        if not p.exists():
            raise ForgetfulError(f"--resume {out}: no {STATE_FILE} there (nothing to resume)")
        state = json.loads(p.read_text())
        d = dict(state["config"])
        # state.json written before training protocols were declared: those runs trained with
        # early stopping (and named no policy digest; it is taken from the artifact now).
        d.setdefault("train_protocol", "early-stopping")
        d.update({k: v for k, v in (overrides or {}).items() if v not in (None, "")})
        if "***" in str(d.get("redis", "")):
            raise ForgetfulError(f"--resume {out}: the run's Redis URL was saved without its password "
                                 f"({d['redis']}); give it again with --redis URL (or $FORGETFUL_REDIS_URL)")
        run = cls(RunConfig.from_dict(d), out, progress)
        if run.cfg.run_id != state["config"]["run_id"]:
            raise ForgetfulError("--resume: the settings given change the run's identity; drop them")
        run.state = state
        run.state["config"] = _public_config(run.cfg)
        # The store may hold part of a round the previous attempt did not finish: that is expected
        # (collection is deterministic and writes are idempotent), not a clash with another run.
        run.state["resumed_from_store"] = True
        return run

    # -- main ------------------------------------------------------------------------------------
    def execute(self) -> dict:
        from ..metrics import RunMetrics
        from ..policy import UniversalPolicy
        from ..store import TrajectorySchema, TrajectoryStore, connect
        from ..estimator.table import WeightsTable
        from ..learner.learner import Learner, LearnerConfig
        from ..rollout.worker import RolloutWorker, WorkerConfig, estimator_identity, split_budget

        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        policy_dir = resolve_policy_dir(cfg)
        policy = UniversalPolicy.load(policy_dir)
        train_ctx = policy.train_contexts().values
        t_start = time.perf_counter()

        with ExitStack() as stack:
            embedded_opts = None
            if not (cfg.redis or os.environ.get("FORGETFUL_REDIS_URL")):
                fsync = os.environ.get(APPENDFSYNC_ENV) or "everysec"
                embedded_opts = {"appendonly": True, "tcp": True, "appendfsync": fsync}
            client, embedded = connect(cfg.redis or None, embedded_options=embedded_opts)
            if embedded is not None:
                stack.callback(embedded.stop)
            stack.callback(client.close)
            redis_url = embedded.url if embedded is not None else (cfg.redis or os.environ["FORGETFUL_REDIS_URL"])
            store = TrajectoryStore(client, cfg.run_id, seed=cfg.seed)
            self.state["store_durability"] = durability = _durability(client)
            want = os.environ.get(APPENDFSYNC_ENV)
            if embedded is None and want and durability.get("appendfsync") not in (None, want):
                raise ForgetfulError(
                    f"{APPENDFSYNC_ENV}={want} (--appendfsync) asks for appendfsync {want!r}, but the Redis at "
                    f"the given URL runs appendonly={durability.get('appendonly')} appendfsync="
                    f"{durability.get('appendfsync')}; configure the server (CONFIG SET appendonly yes; "
                    f"CONFIG SET appendfsync {want}) or drop the option")
            store.declare_deletion(cfg.deletion_value)  # once per run; a resume must agree
            store.declare_schema(TrajectorySchema(
                env=cfg.env, features=cfg.features, obs_shape=(int(policy.state_dim),), obs_dtype="float32",
                action_shape=() if policy.discrete else tuple(policy.action_space.shape),
                action_dtype="int64" if policy.discrete else "float32"))
            completed = set(self.state["completed_rounds"])
            if not completed and embedded is None and store.count() > 0 and not self.state.get("resumed_from_store"):
                # A fresh run on a store that already holds this run id: refuse rather than mix data.
                raise ForgetfulError(f"the store already holds run {cfg.run_id!r} "
                                     f"({store.count()} trajectories); use --resume {self.out} or another seed/run id")
            if embedded is not None and completed:
                raise ForgetfulError(f"--resume {self.out}: this run used an embedded Redis, whose data ended with "
                                     "the previous process; resume needs the run's external --redis server")
            metrics = RunMetrics(cfg.run_id, cfg.env, cfg.estimator, cfg.deletion)
            stack.callback(metrics.stop)
            if cfg.metrics_port >= 0:
                port = metrics.serve(cfg.metrics_port)
                self.state["metrics_port"] = port
                self.progress(f"metrics on http://127.0.0.1:{port}/metrics")
            metrics.planned(cfg.rounds, cfg.samples_per_round)

            before = signal.getsignal(signal.SIGTERM) if _main_thread() else None
            ray, owns = _ray_init(cfg)
            if owns:
                stack.callback(ray.shutdown)
            if before is not None:
                # ray.init makes SIGTERM a bare sys.exit; a run treats it like Ctrl-C instead (a
                # KeyboardInterrupt: the phase is abandoned, actors and cluster shut down, state.json
                # keeps the completed rounds for --resume), and restores the handler it found.
                signal.signal(signal.SIGTERM, _sigterm_interrupt)
                stack.callback(signal.signal, signal.SIGTERM, before)
            ident = estimator_identity(cfg.run_id, cfg.env, cfg.features, cfg.estimator, cfg.history, policy)
            tcfg = cfg.train_config()
            deletion = cfg.deletion_value
            # Ray restarts a dead actor (max_restarts) and re-sends its unfinished call
            # (max_task_retries); both are safe because collection is deterministic per (seed,
            # round, actor) with idempotent writes, and the learner re-trains from the last
            # published version. Past those budgets the coordinator replaces the actor itself.
            # One CPU per actor and for the learner where the cluster has them; on a smaller cluster
            # an equal share each, so that every actor can be placed (a whole-CPU request beyond
            # the cluster's size would leave the learner pending forever).
            cpus = float(ray.cluster_resources().get("CPU", 1.0))
            per_actor = min(1.0, cpus / (cfg.actors + 1))
            self.state["cpus_per_actor"] = per_actor
            RemoteWorker = ray.remote(num_cpus=per_actor, max_restarts=3, max_task_retries=3)(RolloutWorker)
            RemoteLearner = ray.remote(num_cpus=per_actor, max_restarts=3, max_task_retries=3)(Learner)

            def new_worker(a: int):
                return RemoteWorker.remote(
                    WorkerConfig(run_id=cfg.run_id, actor=a, env=cfg.env, features=cfg.features,
                                 policy_dir=str(policy_dir), estimator=cfg.estimator, history=cfg.history,
                                 num_envs=cfg.envs_per_actor, seed=cfg.seed), redis_url, train_ctx)

            def new_learner():
                return RemoteLearner.remote(LearnerConfig(run_id=cfg.run_id, seed=cfg.seed, deletion=deletion,
                                                          train=tcfg), ident, redis_url)

            self._guard = _FaultGuard(self, redis_url, new_worker, new_learner)
            self.workers = [new_worker(a) for a in range(cfg.actors)]
            self.learner = new_learner()
            guard = self._guard
            guard.call(0, "start", lambda: ray.get([w.ready.remote() for w in self.workers]))  # not collection time
            shares = split_budget(cfg.samples_per_round, cfg.actors)
            table = WeightsTable(store)
            pids = guard.pids()
            _write_json(self.out / STATE_FILE, self.state)  # resumable from the first round on

            for r in range(1, cfg.rounds + 1):
                if r in completed:
                    continue
                guard.begin_round()
                guard.call(r, "check", lambda: self._check_progress(r, store, table))
                metrics.round_started(r)
                self.progress(f"round {r}/{cfg.rounds}: collect {cfg.samples_per_round} steps")
                t0 = time.perf_counter()
                with metrics.phase("collect"):
                    reports = guard.call(r, "collect", lambda: ray.get(
                        [w.collect.remote(r, s) for w, s in zip(self.workers, shares)]))
                    reports = guard.call(r, "collect", lambda: self._verify_collect(r, store, reports))
                tc = time.perf_counter() - t0
                steps = sum(x.steps for x in reports)
                ntraj = sum(x.trajectories for x in reports)
                ids = [i for x in reports for i in x.ids]
                if steps != cfg.samples_per_round or len(set(ids)) != len(ids):
                    raise ForgetfulError(f"round {r} collected {steps} steps in {len(ids)} trajectories "
                                         f"({len(set(ids))} distinct ids); expected exactly {cfg.samples_per_round}")
                metrics.trajectories_written(sum(x.new_trajectories for x in reports), steps)
                metrics.policy_lag([r - 1 - x.weights_version for x in reports for _ in range(x.trajectories)])
                metrics.rollout_throughput(steps / tc if tc > 0 else 0.0)

                self.progress(f"round {r}/{cfg.rounds}: train {cfg.estimator}")
                t1 = time.perf_counter()
                with metrics.phase("train"):
                    tr = guard.call(r, "train", lambda: self._train(r, store, table))
                metrics.observe_phase("publish", float(tr.get("publish_seconds", 0.0)))
                if "train_loss" in tr:
                    metrics.losses(tr["train_loss"], tr.get("val_loss"))
                    metrics.corrupt_entries_tally("learner", int(tr.get("corrupt_skipped", 0)))
                    metrics.learner_throughput(tr.get("samples_per_second", 0.0))
                    metrics.store_composition({int(k): v for k, v in tr["store_by_origin_round"].items()})
                metrics.weights_version(r)
                tt = time.perf_counter() - t1

                self.progress(f"round {r}/{cfg.rounds}: delete ({deletion})")
                t2 = time.perf_counter()
                # adaptive: the alpha the learner chose for this boundary (on round r's held-out data)
                boundary = deletion.chosen(tr["alpha_chosen"]) if deletion.name == "adaptive" else deletion
                with metrics.phase("delete"):
                    dl = guard.call(r, "delete", lambda: store.end_round(r, boundary))
                td = time.perf_counter() - t2
                metrics.trajectories_deleted(dl.deleted)
                metrics.store_composition(guard.call(r, "delete", store.count_by_round))
                now = guard.pids()
                restarted = sum(1 for h, p in now.items() if h in pids and pids[h] != p)
                pids = now
                entry = {
                    "round": r, "collected_trajectories": ntraj, "collected_steps": steps,
                    "store_trajectories": tr.get("store_trajectories"),
                    "store_by_origin_round": {str(k): v for k, v in tr.get("store_by_origin_round", {}).items()},
                    "trained_trajectories": tr.get("trained_trajectories"),
                    "deleted_trajectories": dl.deleted, "alpha_chosen": tr.get("alpha_chosen"),
                    "alpha_losses": tr.get("alpha_losses"), "train_loss": tr.get("train_loss"),
                    "val_loss": tr.get("val_loss"), "val_loss_predict_mean": tr.get("val_loss_predict_mean"),
                    "epochs": tr.get("epochs"), "gradient_steps": tr.get("gradient_steps"),
                    "train_backend": tr.get("train_backend"),
                    "deployment_loss": None,
                    "loss_by_origin_round": {str(k): v for k, v in tr.get("loss_by_origin_round", {}).items()},
                    "weights_version": r,
                    "weights_versions_used": sorted({x.weights_version for x in reports}),
                    "seconds": time.perf_counter() - t0,
                    "phase_seconds": {"collect": tc, "train": tt - float(tr.get("publish_seconds", 0.0)),
                                      "publish": float(tr.get("publish_seconds", 0.0)), "delete": td},
                    "rollout_env_steps_per_second": steps / tc if tc > 0 else 0.0,
                    "learner_samples_per_second": tr.get("samples_per_second"),
                    "corrupt_skipped": tr.get("corrupt_skipped", 0),
                    "faults": {**guard.round_faults, "restarted_actors": restarted},
                }
                # phi_{r-1} met this round's fresh data before training on it: its deployment loss
                for e in self.state["rounds"]:
                    if e["round"] == r - 1:
                        e["deployment_loss"] = tr.get("deployment_loss_prev")
                self.state["rounds"] = [e for e in self.state["rounds"] if e["round"] != r] + [entry]
                self.state["completed_rounds"] = sorted(set(self.state["completed_rounds"]) | {r})
                _write_json(self.out / STATE_FILE, self.state)

            # -- deployment loss of the final estimator: a fresh collection nobody trains on ---------
            self.progress(f"deployment: collect {cfg.deployment_steps} steps with the final estimator")
            t_dep = time.perf_counter()
            last = cfg.rounds
            kept = guard.call(last, "deployment", lambda: [
                t for x in ray.get([w.collect.remote(last + 1, s, False)
                                    for w, s in zip(self.workers, split_budget(cfg.deployment_steps, cfg.actors))])
                for t in x.kept])
            dep = guard.call(last, "deployment", lambda: ray.get(self.learner.score.remote(last, kept)))
            for e in self.state["rounds"]:
                if e["round"] == last:
                    e["deployment_loss"] = dep
            self.state["deployment"] = {"steps": sum(t.steps for t in kept), "trajectories": len(kept),
                                        "seconds": time.perf_counter() - t_dep}
            _write_json(self.out / STATE_FILE, self.state)

            # -- evaluation with the final estimator ----------------------------------------------
            self.progress("evaluate")
            t3 = time.perf_counter()
            with metrics.phase("evaluate"):
                evaluation = guard.call(cfg.rounds, "evaluate", lambda: evaluate_final(
                    policy, cfg, table, ident,
                    remote_j_pi(ray, self.workers, cfg.rounds, cfg, policy.j_star_data().get("max_steps"))))
            te = time.perf_counter() - t3
            metrics.robustness_gap(evaluation["robustness_gap"]["mean"],
                                   evaluation["baseline"]["robustness_gap"]["mean"])
            metrics.run_finished()
            for w in self.workers:
                ray.kill(w)
            ray.kill(self.learner)

        rounds = sorted(self.state["rounds"], key=lambda e: e["round"])
        total_collect_s = sum(e["phase_seconds"]["collect"] for e in rounds)
        total_steps = sum(e["collected_steps"] for e in rounds)
        train_s = sum(e["phase_seconds"]["train"] for e in rounds)
        result = {
            "config": _public_config(self.cfg),
            "run_id": cfg.run_id,
            "policy": {"dir": str(policy_dir), "algo": policy.manifest.get("algorithm"),
                       "digest": cfg.policy_digest},
            "robustness_gap": evaluation["robustness_gap"],
            "mean_gap": evaluation["mean_gap"],
            "normalised_gap": evaluation["normalised_gap"],
            "baseline": evaluation["baseline"],
            "eval": evaluation["eval"],
            "eval_protocol": evaluation["protocol"],
            "rounds": rounds,
            "throughput": {
                "rollout_env_steps_per_second": total_steps / total_collect_s if total_collect_s else 0.0,
                "learner_samples_per_second": (sum((e.get("learner_samples_per_second") or 0) *
                                                   e["phase_seconds"]["train"] for e in rounds) / train_s)
                if train_s else 0.0,
            },
            "phase_seconds": {
                "collect": total_collect_s, "train": train_s,
                "publish": sum(e["phase_seconds"]["publish"] for e in rounds),
                "delete": sum(e["phase_seconds"]["delete"] for e in rounds), "evaluate": te,
                "deployment": self.state["deployment"]["seconds"],
            },
            "seconds": time.perf_counter() - t_start,
            "versions": package_versions(),
            "store_durability": self.state.get("store_durability"),
            "seed": cfg.seed,
        }
        _write_json(self.out / RESULT_FILE, result)
        return result

    # -- phases with their consistency checks ----------------------------------------------------
    def _check_progress(self, r: int, store, table) -> None:
        """Before round ``r``: the store must have finished round ``r - 1`` (weights and boundary).

        Both can only be missing when Redis lost acknowledged writes (a crash inside the window of
        ``appendfsync everysec``/``no``) or the store was changed behind the run's back; going on
        would silently train or delete on the wrong data, so this stops with what to do.
        """
        if r == 1:
            return
        latest = table.latest_version()
        ended = max((e.round for e in store.round_reports()), default=0)
        if latest < r - 1 or ended < r - 1:
            raise ForgetfulError(
                f"round {r}: the store has weights version {latest} and last ended round {ended}, but round "
                f"{r - 1} was completed (Redis lost acknowledged writes: a crash with appendfsync other than "
                f"'always'?); rerun into a new --out, or set {APPENDFSYNC_ENV}=always / --appendfsync always")

    def _verify_collect(self, r: int, store, reports) -> list:
        """The store must hold every trajectory the actors acknowledged for round ``r``.

        A Redis crash inside its fsync window can lose acknowledged writes; collection is
        deterministic and idempotent, so the missing ones are simply collected again (bounded).
        A round whose boundary is already recorded (a resumed run) has had its deletion applied
        and is not compared.
        """
        ended = [e.round for e in store.round_reports()]
        if r in ended:
            return reports
        if r > 1 and max(ended, default=0) < r - 1:
            # Redis lost round r-1's boundary while this round collected (fsync window).
            raise ForgetfulError(
                f"round {r}: the store no longer records round {r - 1}'s deletion (Redis lost acknowledged "
                f"writes: a crash with appendfsync other than 'always'?); rerun into a new --out, or use "
                f"--appendfsync always")
        for attempt in range(1, COLLECT_ATTEMPTS + 1):
            want = len({i for x in reports for i in x.ids})
            have = int(store.count_by_round().get(r, 0))
            if have == want:
                return reports
            if attempt == COLLECT_ATTEMPTS:
                break
            log.warning("round %d: the store holds %d of the %d trajectories the actors wrote (acknowledged "
                        "writes lost by a Redis restart?); collecting the round again (attempt %d of %d)",
                        r, have, want, attempt + 1, COLLECT_ATTEMPTS)
            self._guard.round_faults["recollected"] += 1
            import ray

            shares = [x.steps for x in reports]
            reports = ray.get([w.collect.remote(r, s) for w, s in zip(self.workers, shares)])
        raise ForgetfulError(f"round {r}: the store holds {have} trajectories of the round, the actors wrote "
                             f"{want}, even after collecting again")

    def _train(self, r: int, store, table) -> dict:
        """Train round ``r`` (once: a learner that already published ``r`` skips) and return its report.

        The report is kept beside the weights so that a resumed run (or a retried call after a
        learner restart) reports the round as the first attempt measured it.
        """
        import ray

        tr = ray.get(self.learner.train.remote(r))
        if table.latest_version() < r:
            # The learner published r, but Redis lost it (fsync window): restart the learner, which
            # warm-starts from the version that survived, and train the round again.
            log.warning("round %d: weights version %d is not in the store after training (lost by a Redis "
                        "restart?); restarting the learner and training again", r, r)
            self._guard.round_faults["retrained"] += 1
            ray.kill(self.learner, no_restart=False)
            tr = ray.get(self.learner.train.remote(r))
        if table.latest_version() != r:
            raise ForgetfulError(f"after round {r} the latest weights version is {table.latest_version()}")
        key = f"coordinator:round:{r}:train"
        if tr.get("skipped"):
            raw = store.get_meta(key)
            if raw is not None:
                tr = {**json.loads(raw), "skipped": True}
            else:
                tr = {**(self._previous_report(r) or {}), **tr}
        else:
            store.put_meta(key, json.dumps(tr, default=_jsonable).encode())
        return tr

    def _previous_report(self, r: int) -> dict | None:
        for e in self.state.get("rounds", []):
            if e["round"] == r:
                return {k: e[k] for k in ("train_loss", "val_loss", "epochs", "gradient_steps", "alpha_chosen",
                                          "alpha_losses", "loss_by_origin_round") if k in e}
        return None


#: Environment variable: appendfsync of the embedded Redis (``always``: no acknowledged write is
#: ever lost; ``everysec``, the default: up to about one second of writes on a crash; ``no``).
APPENDFSYNC_ENV = "FORGETFUL_REDIS_APPENDFSYNC"
#: Environment variable: how long (seconds) the coordinator waits in all for an unreachable Redis
#: to come back before it stops the run (default 120); each attempt is logged.
REDIS_WAIT_ENV = "FORGETFUL_REDIS_WAIT_S"
#: Attempts of one phase after Redis outages or actor deaths (the first try included).
PHASE_ATTEMPTS = 4
#: Collections of one round when the store lost acknowledged writes (the first included).
COLLECT_ATTEMPTS = 3
#: Replacements of dead actors in one run (beyond Ray's own restarts of each).
MAX_REPLACEMENTS = 4


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _sigterm_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _root_cause(e: BaseException) -> BaseException:
    """The exception raised inside an actor (Ray wraps it), else ``e`` itself."""
    try:
        from ray.exceptions import RayTaskError
    except ImportError:  # pragma: no cover - Ray is a dependency
        return e
    seen = 0
    while isinstance(e, RayTaskError) and getattr(e, "cause", None) is not None and seen < 8:
        e, seen = e.cause, seen + 1
    return e


def _kind(e: BaseException) -> str:
    import redis

    try:
        from ray.exceptions import GetTimeoutError, RayActorError
    except ImportError:  # pragma: no cover
        RayActorError = GetTimeoutError = ()  # type: ignore[assignment]
    text = str(e)
    if isinstance(e, redis.exceptions.OutOfMemoryError) or "OOM command not allowed" in text \
            or "out of memory" in text:
        return "oom"
    if isinstance(e, (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError,
                      redis.exceptions.ClusterDownError)):  # a Redis Cluster slot without a master
        return "redis"
    if isinstance(e, (RayActorError, GetTimeoutError)):
        return "actor"
    if isinstance(e, ForgetfulError):
        return "refused"
    return "bug"


class _FaultGuard:
    """Runs the coordinator's phases with bounded, logged handling of faults.

    * Redis unreachable (a restart, a network cut) after the clients' own retries: wait for it
      (pinging with backoff, every attempt logged, at most ``$FORGETFUL_REDIS_WAIT_S`` seconds in
      all, default 120), then run the phase again. Phases are idempotent, so a re-run adds nothing.
    * An actor dead beyond Ray's restarts: replace it with a new one of the same configuration
      (at most ``MAX_REPLACEMENTS`` per run) and run the phase again.
    * Out of memory under ``noeviction``, or a refusal (a ForgetfulError inside an actor): stop the
      run with one line naming the round, the phase and the cause; nothing is retried.
    Anything else is a bug and keeps its traceback.
    """

    def __init__(self, run: "Run", redis_url: str, new_worker, new_learner):
        from ..store import redact_url

        self.run = run
        self.redis_url = redis_url
        self.shown = redact_url(redis_url)
        self.new_worker, self.new_learner = new_worker, new_learner
        self.replaced = 0
        self.wait_s = float(os.environ.get(REDIS_WAIT_ENV, "120"))
        self.round_faults: dict = {}
        self.begin_round()

    def begin_round(self) -> None:
        self.round_faults = {"redis_waits": 0, "replaced_actors": 0, "phase_retries": 0, "recollected": 0,
                             "retrained": 0}

    def call(self, r: int, phase: str, fn):
        attempt = 0
        while True:
            attempt += 1
            try:
                return fn()
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001 - classified below; bugs are re-raised as they are
                cause = _root_cause(exc)
                kind = _kind(cause)
                where = f"round {r} {phase}" if r else phase
                if kind == "bug":
                    raise
                if kind == "oom":
                    raise ForgetfulError(
                        f"{where}: Redis at {self.shown} is full (maxmemory reached with noeviction; nothing "
                        f"was evicted, the batch was not stored): {_one_line(cause)}; raise maxmemory or free "
                        f"space, then forgetful run --resume {self.run.out}") from None
                if kind == "refused":
                    raise ForgetfulError(f"{where}: {_one_line(cause)}") from None
                if attempt >= PHASE_ATTEMPTS:
                    raise ForgetfulError(
                        f"{where}: gave up after {attempt} attempts ({type(cause).__name__}: {_one_line(cause)}); "
                        f"the run can continue with forgetful run --resume {self.run.out}") from None
                self.round_faults["phase_retries"] += 1
                log.warning("%s failed (%s: %s); attempt %d of %d", where, type(cause).__name__,
                            _one_line(cause)[:300], attempt + 1, PHASE_ATTEMPTS)
                if kind == "redis":
                    self.wait_for_redis(where)
                else:
                    self.replace_dead(where)

    def wait_for_redis(self, where: str) -> None:
        """Block until Redis answers a PING again; ForgetfulError after ``wait_s`` seconds."""
        import redis

        from ..store.server import client_options, open_client

        deadline = time.monotonic() + self.wait_s
        delay, n = 0.25, 0
        while True:
            n += 1
            self.round_faults["redis_waits"] += 1
            try:
                c = open_client(self.redis_url, **client_options(0), **self._auth())  # a cluster URL too
                try:
                    c.ping()
                    log.warning("%s: Redis at %s answers again (after %d checks)", where, self.shown, n)
                    return
                finally:
                    c.close()
            except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, OSError) as e:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ForgetfulError(f"{where}: Redis at {self.shown} unreachable for {self.wait_s:g} s "
                                         f"({_one_line(e)}); start it again and run forgetful run --resume "
                                         f"{self.run.out}") from None
                log.warning("%s: waiting for Redis at %s (check %d, %s; %.0f s left)", where, self.shown, n,
                            type(e).__name__, left)
                time.sleep(min(delay, max(left, 0.0)))
                delay = min(delay * 2, 5.0)

    def _auth(self) -> dict:
        from ..store.server import PASSWORD_ENV

        pw = os.environ.get(PASSWORD_ENV)
        return {"password": pw} if pw and "@" not in self.redis_url else {}

    def replace_dead(self, where: str) -> None:
        """Replace every actor that no longer answers (bounded per run)."""
        import ray
        from ray.exceptions import GetTimeoutError, RayActorError

        def alive(h) -> bool:
            try:
                ray.get(h.__ray_call__.remote(_actor_pid), timeout=120)
                return True
            except (RayActorError, GetTimeoutError):
                return False

        for i, w in enumerate(self.run.workers):
            if not alive(w):
                self._count_replacement(where, f"rollout actor {i}")
                self.run.workers[i] = self.new_worker(i)
                ray.get(self.run.workers[i].ready.remote())
        if not alive(self.run.learner):
            self._count_replacement(where, "learner")
            self.run.learner = self.new_learner()

    def _count_replacement(self, where: str, what: str) -> None:
        self.replaced += 1
        self.round_faults["replaced_actors"] += 1
        if self.replaced > MAX_REPLACEMENTS:
            raise ForgetfulError(f"{where}: {what} died again after {MAX_REPLACEMENTS} replacements; stopping "
                                 f"(continue with forgetful run --resume {self.run.out})")
        log.warning("%s: %s is dead beyond its restarts; replacing it (%d of %d)", where, what, self.replaced,
                    MAX_REPLACEMENTS)

    def pids(self) -> dict:
        """{actor handle id: process id} of every actor; a changed pid means Ray restarted it."""
        import ray

        handles = [*self.run.workers, self.run.learner]
        got = ray.get([h.__ray_call__.remote(_actor_pid) for h in handles])
        return {h._actor_id.hex(): p for h, p in zip(handles, got)}


def _actor_pid(_self) -> int:
    return os.getpid()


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


def run(cfg: RunConfig, out: Path, progress=None) -> dict:
    return Run(cfg, out, progress).execute()


__all__ = ["Run", "RunConfig", "evaluate_final", "package_versions", "run"]
