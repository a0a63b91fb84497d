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
    from ..policy import read_manifest, shipped_policy_dir

    d = Path(cfg.policy) if cfg.policy else shipped_policy_dir(cfg.env, cfg.features)
    m = read_manifest(d)
    if m.get("env") != cfg.env or tuple(m.get("features", ())) != tuple(cfg.features):
        raise ForgetfulError(f"policy folder {d} is for env {m.get('env')!r} features "
                             f"{','.join(m.get('features', ()))!r}, not {cfg.env!r} {','.join(cfg.features)!r}")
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


class Run:
    """One run, start to finish (or from where a previous attempt stopped)."""

    def __init__(self, cfg: RunConfig, out: Path, progress: Callable[[str], None] | None = None):
        self.cfg = cfg.validated()
        self.out = Path(out)
        self.progress = progress or (lambda msg: None)
        self.state: dict = {"config": self.cfg.to_dict(), "completed_rounds": [], "rounds": []}

    @classmethod
    def resume(cls, out: Path, overrides: dict | None = None, progress=None) -> "Run":
        p = Path(out) / STATE_FILE
        if not p.exists():
            raise ForgetfulError(f"--resume {out}: no {STATE_FILE} there (nothing to resume)")
        state = json.loads(p.read_text())
        d = dict(state["config"])
        d.update({k: v for k, v in (overrides or {}).items() if v not in (None, "")})
        run = cls(RunConfig.from_dict(d), out, progress)
        if run.cfg.run_id != state["config"]["run_id"]:
            raise ForgetfulError("--resume: the settings given change the run's identity; drop them")
        run.state = state
        run.state["config"] = run.cfg.to_dict()
        return run

    # -- main ------------------------------------------------------------------------------------
    def execute(self) -> dict:
        from ..envs import normalise  # noqa: F401 - fail early on a broken install
        from ..metrics import RunMetrics
        from ..policy import UniversalPolicy
        from ..store import TrajectorySchema, TrajectoryStore, connect
        from ..estimator.table import WeightsTable
        from ..learner.learner import Learner, LearnerConfig
        from ..rollout.worker import RolloutWorker, WorkerConfig, estimator_identity, split_budget
        from ..estimator.training import TrainConfig

        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        policy_dir = resolve_policy_dir(cfg)
        policy = UniversalPolicy.load(policy_dir)
        train_ctx = policy.train_contexts().values
        t_start = time.perf_counter()

        with ExitStack() as stack:
            embedded_opts = None
            if not (cfg.redis or os.environ.get("FORGETFUL_REDIS_URL")):
                embedded_opts = {"appendonly": True, "tcp": True}
            client, embedded = connect(cfg.redis or None, embedded_options=embedded_opts)
            if embedded is not None:
                stack.callback(embedded.stop)
            stack.callback(client.close)
            redis_url = embedded.url if embedded is not None else (cfg.redis or os.environ["FORGETFUL_REDIS_URL"])
            store = TrajectoryStore(client, cfg.run_id, seed=cfg.seed)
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

            ray, owns = _ray_init(cfg)
            if owns:
                stack.callback(ray.shutdown)
            ident = estimator_identity(cfg.run_id, cfg.env, cfg.features, cfg.estimator, cfg.history, policy)
            tcfg = TrainConfig.for_arch(cfg.estimator, seed=cfg.seed,
                                        **({"max_epochs": cfg.max_epochs} if cfg.max_epochs else {}))
            deletion = cfg.deletion_value
            RemoteWorker = ray.remote(num_cpus=1, max_restarts=3, max_task_retries=3)(RolloutWorker)
            RemoteLearner = ray.remote(num_cpus=1, max_restarts=3, max_task_retries=3)(Learner)
            workers = [RemoteWorker.remote(
                WorkerConfig(run_id=cfg.run_id, actor=a, env=cfg.env, features=cfg.features,
                             policy_dir=str(policy_dir), estimator=cfg.estimator, history=cfg.history,
                             num_envs=cfg.envs_per_actor, seed=cfg.seed), redis_url, train_ctx)
                for a in range(cfg.actors)]
            learner = RemoteLearner.remote(LearnerConfig(run_id=cfg.run_id, seed=cfg.seed, deletion=deletion,
                                                         train=tcfg), ident, redis_url)
            self.workers, self.learner = workers, learner
            ray.get([w.ready.remote() for w in workers])  # start-up is not collection time
            shares = split_budget(cfg.samples_per_round, cfg.actors)
            table = WeightsTable(store)
            collect_s = collect_steps = 0.0
            learner_samples = learner_s = 0.0

            for r in range(1, cfg.rounds + 1):
                if r in completed:
                    continue
                metrics.round_started(r)
                self.progress(f"round {r}/{cfg.rounds}: collect {cfg.samples_per_round} steps")
                t0 = time.perf_counter()
                with metrics.phase("collect"):
                    reports = ray.get([w.collect.remote(r, s) for w, s in zip(workers, shares)])
                tc = time.perf_counter() - t0
                steps = sum(x.steps for x in reports)
                ntraj = sum(x.trajectories for x in reports)
                ids = [i for x in reports for i in x.ids]
                if steps != cfg.samples_per_round or len(set(ids)) != len(ids):
                    raise ForgetfulError(f"round {r} collected {steps} steps in {len(ids)} trajectories "
                                         f"({len(set(ids))} distinct ids); expected exactly {cfg.samples_per_round}")
                collect_s += tc
                collect_steps += steps
                metrics.trajectories_written(sum(x.new_trajectories for x in reports), steps)
                metrics.policy_lag([r - 1 - x.weights_version for x in reports for _ in range(x.trajectories)])
                metrics.rollout_throughput(steps / tc if tc > 0 else 0.0)

                self.progress(f"round {r}/{cfg.rounds}: train {cfg.estimator}")
                t1 = time.perf_counter()
                with metrics.phase("train"):
                    tr = ray.get(learner.train.remote(r))
                if tr.get("skipped"):
                    tr = self._previous_report(r) or tr
                metrics.observe_phase("publish", float(tr.get("publish_seconds", 0.0)))
                if "train_loss" in tr:
                    metrics.losses(tr["train_loss"], tr.get("val_loss"))
                    learner_samples += tr.get("samples_per_second", 0.0) * tr.get("train_seconds", 0.0)
                    learner_s += tr.get("train_seconds", 0.0)
                    metrics.learner_throughput(tr.get("samples_per_second", 0.0))
                    metrics.store_composition(tr["store_by_origin_round"])
                if table.latest_version() != r:
                    raise ForgetfulError(f"after round {r} the latest weights version is {table.latest_version()}")
                metrics.weights_version(r)
                tt = time.perf_counter() - t1

                self.progress(f"round {r}/{cfg.rounds}: delete ({deletion})")
                t2 = time.perf_counter()
                with metrics.phase("delete"):
                    dl = store.end_round(r, deletion)
                td = time.perf_counter() - t2
                metrics.trajectories_deleted(dl.deleted)
                metrics.store_composition(store.count_by_round())
                entry = {
                    "round": r, "collected_trajectories": ntraj, "collected_steps": steps,
                    "store_trajectories": tr.get("store_trajectories"),
                    "store_by_origin_round": {str(k): v for k, v in tr.get("store_by_origin_round", {}).items()},
                    "trained_trajectories": tr.get("trained_trajectories"),
                    "deleted_trajectories": dl.deleted, "train_loss": tr.get("train_loss"),
                    "val_loss": tr.get("val_loss"), "val_loss_predict_mean": tr.get("val_loss_predict_mean"),
                    "epochs": tr.get("epochs"), "weights_version": r,
                    "weights_versions_used": sorted({x.weights_version for x in reports}),
                    "seconds": time.perf_counter() - t0,
                    "phase_seconds": {"collect": tc, "train": tt - float(tr.get("publish_seconds", 0.0)),
                                      "publish": float(tr.get("publish_seconds", 0.0)), "delete": td},
                    "rollout_env_steps_per_second": steps / tc if tc > 0 else 0.0,
                    "learner_samples_per_second": tr.get("samples_per_second"),
                    "corrupt_skipped": tr.get("corrupt_skipped", 0),
                }
                self.state["rounds"] = [e for e in self.state["rounds"] if e["round"] != r] + [entry]
                self.state["completed_rounds"] = sorted(set(self.state["completed_rounds"]) | {r})
                _write_json(self.out / STATE_FILE, self.state)

            # -- evaluation with the final estimator ----------------------------------------------
            self.progress("evaluate")
            t3 = time.perf_counter()
            with metrics.phase("evaluate"):
                evaluation = evaluate_run(policy, cfg, table, ident)
            te = time.perf_counter() - t3
            metrics.robustness_gap(evaluation["robustness_gap"]["mean"],
                                   evaluation["baseline"]["robustness_gap"]["mean"])
            metrics.run_finished()
            for w in workers:
                ray.kill(w)
            ray.kill(learner)

        rounds = sorted(self.state["rounds"], key=lambda e: e["round"])
        total_collect_s = sum(e["phase_seconds"]["collect"] for e in rounds)
        total_steps = sum(e["collected_steps"] for e in rounds)
        train_s = sum(e["phase_seconds"]["train"] for e in rounds)
        result = {
            "config": self.cfg.to_dict(),
            "run_id": cfg.run_id,
            "policy": {"dir": str(policy_dir), "algo": policy.manifest.get("algo")},
            "robustness_gap": evaluation["robustness_gap"],
            "mean_gap": evaluation["mean_gap"],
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
            },
            "seconds": time.perf_counter() - t_start,
            "versions": package_versions(),
            "seed": cfg.seed,
        }
        _write_json(self.out / RESULT_FILE, result)
        return result

    def _previous_report(self, r: int) -> dict | None:
        for e in self.state.get("rounds", []):
            if e["round"] == r:
                return {k: e[k] for k in ("train_loss", "val_loss", "epochs") if k in e}
        return None


def evaluate_run(policy, cfg: RunConfig, table, ident) -> dict:
    """J_pi with the final estimator, J* and the default-context baseline on the evaluation sets.

    With ``eval_contexts_per_set`` smaller than the artifact's sets, the first contexts of every
    set are used (their episode seeds do not depend on the set size, so the artifact's J* for them
    stays valid). J* is recomputed only when the episodes or seed differ from the artifact's.
    """
    from ..estimator.models import build
    from ..estimator.online import EstimatorProvider
    from ..estimator.weights import load_weights
    from ..evaluate import default_baseline, mean_gap, robustness_gap, true_returns, evaluate_returns

    model = build(ident.spec)
    manifest, blob = table.get(cfg.rounds)
    load_weights(manifest, blob, ident, model)
    sets = policy.eval_sets()
    data = policy.j_star_data()
    m = min([len(s) for s in sets] + ([cfg.eval_contexts_per_set] if cfg.eval_contexts_per_set else []))
    same = int(data["episodes"]) == cfg.eval_episodes and int(data["seed"]) == cfg.eval_seed
    max_steps = data.get("max_steps")
    js, jp, jd, ctxs = [], [], [], []
    for si, s in enumerate(sets):
        raw = s.values[:m]
        if same:
            j_star = np.asarray(data["j_star"][si][:m], dtype=np.float64)
            j_def = (np.asarray(data["j_default"][si][:m], dtype=np.float64) if "j_default" in data
                     else default_baseline(policy, raw, cfg.eval_episodes, cfg.eval_seed, max_steps=max_steps))
        else:
            j_star = true_returns(policy, raw, cfg.eval_episodes, cfg.eval_seed, max_steps=max_steps)
            j_def = default_baseline(policy, raw, cfg.eval_episodes, cfg.eval_seed, max_steps=max_steps)
        j_pi = evaluate_returns(policy, raw, lambda c: EstimatorProvider(model, ident.layout, len(c)),
                                cfg.eval_episodes, cfg.eval_seed, max_steps=max_steps)
        js.append(j_star), jp.append(j_pi), jd.append(j_def), ctxs.append(raw)
    JS, JP, JD = np.stack(js), np.stack(jp), np.stack(jd)
    feats = tuple(policy.features)
    ev = [{"set": si, "context": dict(zip(feats, map(float, ctxs[si][i]))), "j_star": float(JS[si, i]),
           "j_pi": float(JP[si, i]), "j_default": float(JD[si, i])}
          for si in range(len(sets)) for i in range(m)]
    return {
        "robustness_gap": robustness_gap(JS, JP), "mean_gap": mean_gap(JS, JP),
        "baseline": {"robustness_gap": robustness_gap(JS, JD), "mean_gap": mean_gap(JS, JD)},
        "eval": ev,
        "protocol": {"sets": len(sets), "contexts_per_set": m, "episodes": cfg.eval_episodes,
                     "seed": cfg.eval_seed, "j_star_from_artifact": same, "max_steps": max_steps},
    }


def run(cfg: RunConfig, out: Path, progress=None) -> dict:
    return Run(cfg, out, progress).execute()


__all__ = ["Run", "RunConfig", "evaluate_run", "package_versions", "run"]
