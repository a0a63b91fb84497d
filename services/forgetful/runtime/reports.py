"""What each phase of a run reports, as frozen dataclasses, and their one serialisation to JSON.

* :class:`CollectReport`: one round's collection, summed over the rollout actors (each actor's own
  report is :class:`forgetful.rollout.worker.CollectReport`).
* :class:`TrainReport`: one round's training and publication, as the learner measured it
  (``learner/learner.py``; kept beside the weights in Redis so a resumed run reports the first
  attempt's figures).
* :class:`RoundReport`: one round as ``state.json`` and ``result.json`` list it.
* :class:`RunResult`: ``DIR/result.json``. :meth:`RunResult.to_dict` is the only place its layout
  is written; :func:`write_json` the only writer (atomic: a temp file renamed into place).
"""

from __future__ import annotations

import json
import os
import platform
from dataclasses import asdict, dataclass, field, fields
from importlib import metadata
from pathlib import Path

import numpy as np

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


def _jsonable(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON: {type(o).__name__}")


def dumps(data) -> str:
    return json.dumps(data, indent=1, default=_jsonable)


def write_json(path: Path, data: dict) -> None:
    """Write ``data`` to ``path`` atomically (readers see the old file or the new one, never half)."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(dumps(data))
    os.replace(tmp, path)


def _int_keys(d) -> dict:
    return {int(k): v for k, v in (d or {}).items()}


def _str_keys(d) -> dict:
    return {str(k): v for k, v in (d or {}).items()}


def _known(cls, d: dict) -> dict:
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in d.items() if k in names}


@dataclass(frozen=True)
class CollectReport:
    """One round's collection over every rollout actor.

    Attributes:
        round: the round.
        steps: environment steps collected (exactly the round's budget).
        trajectories: whole trajectories collected.
        new_trajectories: of those, the ones not already in the store (a retried call rewrites
            the same ids).
        ids: the trajectory ids.
        weights_versions: estimator version each actor acted with (one entry per actor).
        actor_trajectories: trajectories of each actor.
        seconds: wall time of the phase (the store's verification included).
        store_by_origin_round: the store's trajectories per origin round once the round's data
            were in (the read that verified the collection).
    """

    round: int
    steps: int
    trajectories: int
    new_trajectories: int
    ids: tuple[str, ...]
    weights_versions: tuple[int, ...]
    actor_trajectories: tuple[int, ...]
    seconds: float
    store_by_origin_round: dict = field(default_factory=dict)

    @classmethod
    def of(cls, r: int, actor_reports, seconds: float, store_by_origin_round: dict | None = None) -> "CollectReport":
        return cls(round=r, steps=sum(x.steps for x in actor_reports),
                   trajectories=sum(x.trajectories for x in actor_reports),
                   new_trajectories=sum(x.new_trajectories for x in actor_reports),
                   ids=tuple(i for x in actor_reports for i in x.ids),
                   weights_versions=tuple(x.weights_version for x in actor_reports),
                   actor_trajectories=tuple(x.trajectories for x in actor_reports), seconds=seconds,
                   store_by_origin_round=dict(store_by_origin_round or {}))

    def policy_lags(self) -> list[int]:
        """Per trajectory: how many versions behind the round's latest (``round - 1``) it acted."""
        return [self.round - 1 - v for v, n in zip(self.weights_versions, self.actor_trajectories) for _ in range(n)]

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else 0.0


@dataclass(frozen=True)
class TrainReport:
    """One round's training and publication of weights version ``round`` (``Learner.train``).

    ``measured`` is False for a round the learner had already published when no report of it was
    kept (then only ``round``, ``weights_version`` and ``skipped`` are known). Maps are keyed by
    origin round (ints). See :meth:`forgetful.learner.learner.Learner.train` for each figure.
    """

    round: int
    weights_version: int
    skipped: bool = False
    measured: bool = True
    store_trajectories: int | None = None
    store_by_origin_round: dict = field(default_factory=dict)
    trained_trajectories: int | None = None
    train_samples: int | None = None
    val_samples: int | None = None
    train_loss: float | None = None
    val_loss: float | None = None
    val_loss_predict_mean: float | None = None
    epochs: int | None = None
    gradient_steps: int | None = None
    train_backend: str | None = None
    deployment_loss_prev: float | None = None
    loss_by_origin_round: dict = field(default_factory=dict)
    alpha_chosen: float | None = None
    alpha_losses: dict | None = None
    samples_per_second: float | None = None
    train_seconds: float | None = None
    read_seconds: float | None = None
    publish_seconds: float = 0.0
    corrupt_skipped: int = 0

    @classmethod
    def from_dict(cls, d: dict) -> "TrainReport":
        d = _known(cls, d)
        measured = "train_loss" in d
        d["store_by_origin_round"] = _int_keys(d.get("store_by_origin_round"))
        d["loss_by_origin_round"] = _int_keys(d.get("loss_by_origin_round"))
        d["publish_seconds"] = float(d.get("publish_seconds") or 0.0)
        d["corrupt_skipped"] = int(d.get("corrupt_skipped") or 0)
        return cls(**{"measured": measured, **d})

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("measured")
        return d


@dataclass(frozen=True)
class RoundReport:
    """One completed round (an entry of ``rounds`` in state.json and result.json).

    ``deployment_loss`` is filled in later: the loss of this round's weights on the next round's
    fresh collection (the last round's: on the deployment collection). ``faults`` counts what
    :class:`~forgetful.runtime.faults.FaultGuard` did during the round.
    """

    round: int
    collected_trajectories: int | None = None
    collected_steps: int | None = None
    store_trajectories: int | None = None
    store_by_origin_round: dict = field(default_factory=dict)
    trained_trajectories: int | None = None
    deleted_trajectories: int | None = None
    alpha_chosen: float | None = None
    alpha_losses: dict | None = None
    train_loss: float | None = None
    val_loss: float | None = None
    val_loss_predict_mean: float | None = None
    epochs: int | None = None
    gradient_steps: int | None = None
    train_backend: str | None = None
    deployment_loss: float | None = None
    loss_by_origin_round: dict = field(default_factory=dict)
    weights_version: int | None = None
    weights_versions_used: tuple[int, ...] = ()
    seconds: float = 0.0
    phase_seconds: dict = field(default_factory=dict)
    rollout_env_steps_per_second: float = 0.0
    learner_samples_per_second: float | None = None
    corrupt_skipped: int = 0
    faults: dict = field(default_factory=dict)

    @classmethod
    def of(cls, c: CollectReport, t: TrainReport, deleted: int, phase_seconds: dict, seconds: float,
           faults: dict) -> "RoundReport":
        return cls(round=c.round, collected_trajectories=c.trajectories, collected_steps=c.steps,
                   store_trajectories=t.store_trajectories, store_by_origin_round=_str_keys(t.store_by_origin_round),
                   trained_trajectories=t.trained_trajectories, deleted_trajectories=deleted,
                   alpha_chosen=t.alpha_chosen, alpha_losses=t.alpha_losses, train_loss=t.train_loss,
                   val_loss=t.val_loss, val_loss_predict_mean=t.val_loss_predict_mean, epochs=t.epochs,
                   gradient_steps=t.gradient_steps, train_backend=t.train_backend, deployment_loss=None,
                   loss_by_origin_round=_str_keys(t.loss_by_origin_round), weights_version=c.round,
                   weights_versions_used=tuple(sorted(set(c.weights_versions))), seconds=seconds,
                   phase_seconds=dict(phase_seconds), rollout_env_steps_per_second=c.steps_per_second,
                   learner_samples_per_second=t.samples_per_second, corrupt_skipped=t.corrupt_skipped,
                   faults=dict(faults))

    @classmethod
    def from_dict(cls, d: dict) -> "RoundReport":
        d = _known(cls, d)
        d["weights_versions_used"] = tuple(d.get("weights_versions_used") or ())
        return cls(**d)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["weights_versions_used"] = list(self.weights_versions_used)
        return d

    def train_figures(self) -> dict:
        """What a :class:`TrainReport` of a round trained before can be rebuilt with."""
        return {k: getattr(self, k) for k in ("store_trajectories", "store_by_origin_round", "trained_trajectories",
                                              "train_loss", "val_loss", "val_loss_predict_mean", "epochs",
                                              "gradient_steps", "train_backend", "alpha_chosen", "alpha_losses",
                                              "loss_by_origin_round", "corrupt_skipped")}


@dataclass(frozen=True)
class RunResult:
    """A finished run: ``DIR/result.json`` (its layout: :meth:`to_dict`).

    Attributes:
        config: the run's settings (password in the Redis URL masked).
        run_id: the store namespace.
        policy: ``{"dir", "algo", "digest"}`` of the policy artifact.
        evaluation: what :func:`forgetful.evaluate.evaluate_run` returned for the final estimator.
        rounds: every round, in order.
        deployment_seconds: wall time of the final estimator's deployment collection and scoring.
        evaluate_seconds: wall time of the evaluation.
        seconds: wall time of the whole run (this attempt).
        store_durability: the Redis server's AOF settings.
        placement: ``{rollout actor name: Ray node id}`` of this attempt's rollout actors.
        seed: the run seed.
    """

    config: dict
    run_id: str
    policy: dict
    evaluation: dict
    rounds: tuple[RoundReport, ...]
    deployment_seconds: float
    evaluate_seconds: float
    seconds: float
    store_durability: dict | None
    placement: dict
    seed: int
    versions: dict = field(default_factory=package_versions)

    def to_dict(self) -> dict:
        rounds = [r.to_dict() for r in self.rounds]
        ev = self.evaluation
        collect_s = sum(e["phase_seconds"]["collect"] for e in rounds)
        steps = sum(e["collected_steps"] for e in rounds)
        train_s = sum(e["phase_seconds"]["train"] for e in rounds)
        return {
            "config": self.config,
            "run_id": self.run_id,
            "policy": self.policy,
            "robustness_gap": ev["robustness_gap"],
            "mean_gap": ev["mean_gap"],
            "normalised_gap": ev["normalised_gap"],
            "baseline": ev["baseline"],
            "eval": ev["eval"],
            "eval_protocol": ev["protocol"],
            "rounds": rounds,
            "throughput": {
                "rollout_env_steps_per_second": steps / collect_s if collect_s else 0.0,
                "learner_samples_per_second": (sum((e.get("learner_samples_per_second") or 0) *
                                                   e["phase_seconds"]["train"] for e in rounds) / train_s)
                if train_s else 0.0,
            },
            "phase_seconds": {
                "collect": collect_s, "train": train_s,
                "publish": sum(e["phase_seconds"]["publish"] for e in rounds),
                "delete": sum(e["phase_seconds"]["delete"] for e in rounds), "evaluate": self.evaluate_seconds,
                "deployment": self.deployment_seconds,
            },
            "seconds": self.seconds,
            "versions": self.versions,
            "store_durability": self.store_durability,
            "placement": self.placement,
            "seed": self.seed,
        }

    def write(self, out: Path) -> dict:
        """Write ``out/result.json``; returns what was written (as plain JSON values)."""
        d = self.to_dict()
        write_json(Path(out) / RESULT_FILE, d)
        return json.loads(dumps(d))


__all__ = ["RESULT_FILE", "CollectReport", "RoundReport", "RunResult", "TrainReport", "package_versions",
           "write_json"]
