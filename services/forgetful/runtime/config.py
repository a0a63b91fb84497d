"""The configuration of one run (every setting, defaults filled in; written into result.json)."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, fields, replace

from ..envs import get_spec
from ..errors import ForgetfulError
from ..estimator.models import ARCHITECTURES
from ..store import STRATEGIES, Deletion


@dataclass(frozen=True)
class RunConfig:
    """One run of Algorithm 1.

    Attributes:
        env: registry environment.
        features: varied context features (estimator output order).
        estimator: ``mlp-wide``, ``mlp-narrow``, ``lstm`` or ``gru``.
        deletion: ``random``, ``stale``, ``uniform`` or ``none``.
        alpha: retention fraction in (0, 1] (ignored by ``none``).
        rounds: number of rounds R.
        samples_per_round: environment steps collected per round, met exactly in whole trajectories.
        seed: run seed (collection, deletion, training, evaluation order).
        policy: universal policy artifact folder; empty means the shipped one.
        actors: rollout actors.
        envs_per_actor: environment copies each actor steps as one batch.
        history: k, past state-action pairs in the estimator's window.
        eval_episodes: deterministic episodes per evaluation context (J* uses the same).
        eval_contexts_per_set: evaluation contexts used per set (0 = all of the artifact's sets).
        eval_seed: seed of the evaluation episodes (must match the artifact's J* to reuse it).
        max_epochs: cap on estimator training epochs per round (0 = the architecture default).
        redis: Redis URL; empty means an embedded private server.
        ray_address: Ray cluster address; empty means a local cluster.
        metrics_port: port of the Prometheus endpoint; -1 means none, 0 a free port.
        run_id: store namespace; empty means derived from the settings (stable across resumes).
    """

    env: str = "pendulum"
    features: tuple[str, ...] = ("g",)
    estimator: str = "mlp-narrow"
    deletion: str = "random"
    alpha: float = 0.8
    rounds: int = 6
    samples_per_round: int = 20000
    seed: int = 0
    policy: str = ""
    actors: int = 2
    envs_per_actor: int = 32
    history: int = 4
    eval_episodes: int = 10
    eval_contexts_per_set: int = 0
    eval_seed: int = 0
    max_epochs: int = 0
    redis: str = ""
    ray_address: str = ""
    metrics_port: int = -1
    run_id: str = ""
    extra: dict = field(default_factory=dict, compare=False)

    def validated(self) -> "RunConfig":
        spec = get_spec(self.env)
        feats = spec.resolve_features(self.features)
        if self.estimator not in ARCHITECTURES:
            raise ForgetfulError(f"unknown estimator {self.estimator!r}; valid: {', '.join(ARCHITECTURES)}")
        if self.deletion not in STRATEGIES:
            raise ForgetfulError(f"unknown deletion strategy {self.deletion!r}; valid: {', '.join(STRATEGIES)}")
        if not isinstance(self.alpha, (int, float)) or not math.isfinite(self.alpha) or not 0 < self.alpha <= 1:
            raise ForgetfulError(f"alpha={self.alpha!r} must be in (0, 1]")
        for name in ("rounds", "samples_per_round", "actors", "envs_per_actor", "eval_episodes"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                raise ForgetfulError(f"{name.replace('_', '-')}={v!r} must be a positive integer")
        for name in ("history", "eval_contexts_per_set", "max_epochs", "seed", "eval_seed"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ForgetfulError(f"{name.replace('_', '-')}={v!r} must be a non-negative integer")
        if self.samples_per_round < self.actors:
            raise ForgetfulError(f"samples-per-round={self.samples_per_round} is smaller than actors={self.actors}")
        cfg = replace(self, features=feats, alpha=float(self.alpha))
        if not cfg.run_id:
            cfg = replace(cfg, run_id=cfg.derived_run_id())
        return cfg

    @property
    def deletion_value(self) -> Deletion:
        return Deletion.parse(self.deletion, self.alpha if self.deletion != "none" else 1.0)

    def identity(self) -> dict:
        """The settings that decide the run's data (not where it runs)."""
        d = asdict(self)
        for k in ("redis", "ray_address", "metrics_port", "run_id", "extra", "policy"):
            d.pop(k)
        d["features"] = list(self.features)
        return d

    def derived_run_id(self) -> str:
        h = hashlib.sha256(json.dumps(self.identity(), sort_keys=True).encode()).hexdigest()[:10]
        feats = ".".join(self.features)
        return f"{self.env}-{feats}-{self.estimator}-{self.deletion}-a{self.alpha:g}-s{self.seed}-{h}"[:128]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["features"] = list(self.features)
        d.pop("extra")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ForgetfulError(f"unknown run settings: {', '.join(sorted(unknown))}")
        d = dict(d)
        if "features" in d:
            d["features"] = tuple(d["features"]) if not isinstance(d["features"], str) else d["features"]
        return cls(**d)
