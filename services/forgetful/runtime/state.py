"""``DIR/state.json``: a run's progress on the driver's disk, and the one way to resume from it.

The shared truth of a run (trajectories, deletions, weights versions) lives in Redis; state.json
keeps the run's settings and the reports of its completed rounds. Every step of the round loop is
idempotent, so resuming is re-running from the first round that state.json does not list as
complete. ``forgetful run --resume DIR`` and a sweep's child runs both resume through
:meth:`RunState.load` and :meth:`RunState.resume_config`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ForgetfulError
from .config import RunConfig
from .reports import RoundReport, write_json

STATE_FILE = "state.json"


def public_config(cfg: RunConfig) -> dict:
    """The config as written to state.json and result.json: a password in the Redis URL is masked
    (files on disk get copied around; secrets belong in the environment)."""
    from ..store import redact_url

    d = cfg.to_dict()
    if d.get("redis"):
        d["redis"] = redact_url(d["redis"])
    return d


@dataclass
class RunState:
    """The content of state.json.

    Attributes:
        config: the run's settings (:func:`public_config`).
        completed_rounds: rounds whose boundary is applied and whose report is saved.
        rounds: their reports.
        deployment: ``{"steps", "trajectories", "seconds"}`` of the final estimator's deployment
            collection, once done.
        store_durability: the Redis server's AOF settings.
        metrics_port: port of this attempt's metrics endpoint, if served.
        cpus_per_actor: Ray CPUs each actor asked for.
        resumed_from_store: this attempt continues an earlier one (the store may hold part of a
            round it did not finish: expected, not a clash with another run).
    """

    config: dict
    completed_rounds: list[int] = field(default_factory=list)
    rounds: list[RoundReport] = field(default_factory=list)
    deployment: dict | None = None
    store_durability: dict | None = None
    metrics_port: int | None = None
    cpus_per_actor: float | None = None
    resumed_from_store: bool = False

    # -- file ------------------------------------------------------------------------------------
    @staticmethod
    def exists(out: Path) -> bool:
        return (Path(out) / STATE_FILE).exists()

    @classmethod
    def load(cls, out: Path) -> "RunState":
        p = Path(out) / STATE_FILE
        if not p.exists():
            raise ForgetfulError(f"--resume {out}: no {STATE_FILE} there (nothing to resume)")
        try:
            d = json.loads(p.read_text())
            return cls(config=dict(d["config"]), completed_rounds=[int(r) for r in d.get("completed_rounds", [])],
                       rounds=[RoundReport.from_dict(e) for e in d.get("rounds", [])],
                       deployment=d.get("deployment"), store_durability=d.get("store_durability"),
                       metrics_port=d.get("metrics_port"), cpus_per_actor=d.get("cpus_per_actor"),
                       resumed_from_store=bool(d.get("resumed_from_store", False)))
        except (ValueError, KeyError, TypeError) as e:
            raise ForgetfulError(f"--resume {out}: {STATE_FILE} is unreadable ({type(e).__name__}: {e})") from None

    def to_dict(self) -> dict:
        d = {"config": self.config, "completed_rounds": sorted(self.completed_rounds),
             "rounds": [r.to_dict() for r in self.rounds]}
        for k in ("store_durability", "metrics_port", "cpus_per_actor", "deployment"):
            v = getattr(self, k)
            if v is not None:
                d[k] = v
        if self.resumed_from_store:
            d["resumed_from_store"] = True
        return d

    def save(self, out: Path) -> None:
        write_json(Path(out) / STATE_FILE, self.to_dict())

    # -- resume ----------------------------------------------------------------------------------
    def resume_config(self, out: Path, overrides: dict | None = None) -> RunConfig:
        """The run's :class:`RunConfig` again, with where-it-runs ``overrides`` (empty values are
        ignored); refused when they would change the run's identity."""
        d = dict(self.config)
        # state.json written before training protocols were declared: those runs trained with
        # early stopping (and named no policy digest; it is taken from the artifact now).
        d.setdefault("train_protocol", "early-stopping")
        d.update({k: v for k, v in (overrides or {}).items() if v not in (None, "")})
        if "***" in str(d.get("redis", "")):
            raise ForgetfulError(f"--resume {out}: the run's Redis URL was saved without its password "
                                 f"({d['redis']}); give it again with --redis URL (or $FORGETFUL_REDIS_URL)")
        cfg = RunConfig.from_dict(d).validated()
        if cfg.run_id != self.config["run_id"]:
            raise ForgetfulError("--resume: the settings given change the run's identity; drop them")
        return cfg

    # -- progress --------------------------------------------------------------------------------
    def report_of(self, r: int) -> RoundReport | None:
        return next((e for e in self.rounds if e.round == r), None)

    def complete(self, report: RoundReport) -> None:
        self.rounds = [e for e in self.rounds if e.round != report.round] + [report]
        self.completed_rounds = sorted(set(self.completed_rounds) | {report.round})

    def set_deployment_loss(self, r: int, loss) -> None:
        from dataclasses import replace

        self.rounds = [replace(e, deployment_loss=loss) if e.round == r else e for e in self.rounds]


__all__ = ["STATE_FILE", "RunState", "public_config"]
