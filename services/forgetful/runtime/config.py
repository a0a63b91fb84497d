"""What a run is (:class:`RunConfig`, its identity) and where it runs (:class:`DeployConfig`).

Both are documented dataclasses: the ``forgetful run`` flags, their defaults and their help are
generated from them (``runtime/options.py``), and both are written into state.json and
result.json (``config``; a Redis password masked). Only :class:`RunConfig` decides the run's data
and its derived run id.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from ..envs import get_spec
from ..errors import ForgetfulError
from ..estimator.architectures import ARCHITECTURES
from ..estimator.protocol import PROTOCOLS, TrainConfig
from ..store import STRATEGIES, Deletion
from ..store.deletion import DEFAULT_ALPHA_SET


@dataclass(frozen=True)
class RunConfig:
    """One run of Algorithm 1.

    Attributes:
        env: registry environment.
        features: varied context features (estimator output order).
        estimator: ``mlp-wide``, ``mlp-narrow``, ``lstm`` or ``gru``.
        deletion: ``random``, ``stale``, ``uniform``, ``none``, ``age-weighted`` or ``adaptive``.
        alpha: retention fraction in (0, 1] (ignored by ``none``; for ``adaptive`` it is set to
            the largest of ``alpha_set``).
        alpha_set: the alphas ``adaptive`` chooses from at each boundary (None = 0.5, 0.8, 0.9,
            1.0); only for ``adaptive``.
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
        train_protocol: how each round trains the estimator: ``fixed-steps`` (the same number of
            gradient steps in every round, whatever alpha or strategy), ``authors`` (the reference
            implementation's protocol) or ``early-stopping`` (epochs until the validation loss
            stops improving: the amount of training then grows with the data kept).
        train_steps: gradient steps per round under ``fixed-steps`` (None = 200 for MLPs, 1000 for
            LSTM/GRU; see ``forgetful.estimator.training.DEFAULT_STEPS``).
        max_epochs: cap on estimator training epochs per round under ``early-stopping`` (0 = the
            architecture default).
        deployment_steps: environment steps of the fresh collection with the final estimator that
            scores its deployment loss (never stored or trained on).
        policy_digest: digest of the policy artifact's manifest and weights, part of the run's
            identity (filled in by :meth:`validated`; a resumed run whose policy changed is refused).
        run_id: store namespace; empty means derived from the settings (stable across resumes).
    """

    env: str = "pendulum"
    features: tuple[str, ...] = ("g",)
    estimator: str = "mlp-narrow"
    deletion: str = "random"
    alpha: float = 0.8
    alpha_set: tuple[float, ...] | None = None
    rounds: int = 6
    samples_per_round: int = 20000
    seed: int = 0
    policy: str = ""
    actors: int = 2
    envs_per_actor: int = 32
    history: int = 4
    eval_episodes: int = 10
    eval_contexts_per_set: int = field(default=0, metadata={"flag": "eval-contexts"})
    eval_seed: int = 0
    train_protocol: str = "fixed-steps"
    train_steps: int | None = None
    max_epochs: int = 0
    deployment_steps: int = 2000
    policy_digest: str = field(default="", metadata={"cli": False})
    run_id: str = ""

    def validated(self) -> "RunConfig":
        spec = get_spec(self.env)
        feats = spec.resolve_features(self.features)
        if self.estimator not in ARCHITECTURES:
            raise ForgetfulError(f"unknown estimator {self.estimator!r}; valid: {', '.join(ARCHITECTURES)}")
        if self.deletion not in STRATEGIES:
            raise ForgetfulError(f"unknown deletion strategy {self.deletion!r}; valid: {', '.join(STRATEGIES)}")
        if not isinstance(self.alpha, (int, float)) or not math.isfinite(self.alpha) or not 0 < self.alpha <= 1:
            raise ForgetfulError(f"alpha={self.alpha!r} must be in (0, 1]")
        if self.train_protocol not in PROTOCOLS:
            raise ForgetfulError(f"unknown train protocol {self.train_protocol!r}; valid: {', '.join(PROTOCOLS)}")
        for name in ("rounds", "samples_per_round", "actors", "envs_per_actor", "eval_episodes", "deployment_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                raise ForgetfulError(f"{name.replace('_', '-')}={v!r} must be a positive integer")
        for name in ("history", "eval_contexts_per_set", "max_epochs", "seed", "eval_seed"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ForgetfulError(f"{name.replace('_', '-')}={v!r} must be a non-negative integer")
        if self.samples_per_round < self.actors:
            raise ForgetfulError(f"samples-per-round={self.samples_per_round} is smaller than actors={self.actors}")
        tcfg = self.train_config()  # refuses train_steps / max_epochs that the protocol does not use
        digest = policy_digest(self.policy_dir(feats))
        if self.policy_digest and self.policy_digest != digest:
            raise ForgetfulError(f"the policy {self.policy_dir(feats)} changed since this run started (digest "
                                 f"{digest}, the run has {self.policy_digest}); rerun into a new --out")
        alpha, alpha_set = float(self.alpha), self.alpha_set
        if self.deletion == "adaptive":
            alpha_set = Deletion.adaptive(alpha_set or DEFAULT_ALPHA_SET).alpha_set
            alpha = max(alpha_set)
        elif alpha_set:
            raise ForgetfulError(f"alpha-set={','.join(map(str, alpha_set))} applies to --deletion adaptive only, "
                                 f"not {self.deletion!r}")
        cfg = replace(self, features=feats, alpha=alpha, alpha_set=alpha_set, policy_digest=digest,
                      train_steps=tcfg.steps if self.train_protocol == "fixed-steps" else None)
        if not cfg.run_id:
            cfg = replace(cfg, run_id=cfg.derived_run_id())
        return cfg

    def train_config(self) -> TrainConfig:
        """The estimator's per-round training settings under :attr:`train_protocol`."""
        return TrainConfig.for_run(self.train_protocol, self.estimator, self.train_steps,
                                   self.max_epochs or None, seed=self.seed)

    def policy_dir(self, features: tuple[str, ...] | None = None) -> Path:
        """The policy artifact folder: ``policy``, or the shipped one for (env, features)."""
        from ..policy import shipped_policy_dir

        return Path(self.policy) if self.policy else shipped_policy_dir(self.env, features or self.features)

    @property
    def deletion_value(self) -> Deletion:
        return Deletion.parse(self.deletion, self.alpha if self.deletion != "none" else 1.0,
                              self.alpha_set if self.deletion == "adaptive" else None)

    def identity(self) -> dict:
        """The settings that decide the run's data (not the policy's folder, not the run id)."""
        d = asdict(self)
        for k in ("run_id", "policy"):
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
        d["alpha_set"] = list(self.alpha_set) if self.alpha_set else None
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
        if d.get("alpha_set"):
            d["alpha_set"] = tuple(d["alpha_set"])
        return cls(**d)


@dataclass(frozen=True)
class DeployConfig:
    """Where a run runs (none of it changes the run's data or its run id).

    Attributes:
        redis: Redis URL (redis://, rediss:// or unix://); empty: $FORGETFUL_REDIS_URL, else an
            embedded private server.
        ray_address: Ray cluster to join; empty: $RAY_ADDRESS, else a private local cluster.
        metrics_port: port of the Prometheus metrics endpoint; -1: none, 0: any free port.
        appendfsync: AOF fsync of the embedded Redis: always (no acknowledged write lost on a
            crash), everysec (up to about 1 s; the default when empty) or no; with --redis, the
            server must already use it.
        redis_wait_s: how long, in all, a phase waits for an unreachable Redis to come back
            before the run stops (each check is logged).
    """

    redis: str = ""
    ray_address: str = ""
    metrics_port: int = -1
    appendfsync: str = field(default="", metadata={"envvar": "FORGETFUL_REDIS_APPENDFSYNC"})
    redis_wait_s: float = field(default=120.0, metadata={"envvar": "FORGETFUL_REDIS_WAIT_S"})

    #: The fields written into state.json's and result.json's ``config`` (the others are not
    #: saved: a resume takes them from its own command line).
    SAVED = ("redis", "ray_address", "metrics_port")

    def validated(self) -> "DeployConfig":
        from ..store.server import APPENDFSYNC_CHOICES

        if self.appendfsync and self.appendfsync not in APPENDFSYNC_CHOICES:
            raise ForgetfulError(f"--appendfsync {self.appendfsync!r} is not one of {', '.join(APPENDFSYNC_CHOICES)}")
        if not isinstance(self.metrics_port, int) or not -1 <= self.metrics_port <= 65535:
            raise ForgetfulError(f"metrics-port={self.metrics_port!r} must be -1 (none), 0 (any) or a port number")
        if not isinstance(self.redis_wait_s, (int, float)) or not math.isfinite(self.redis_wait_s) \
                or self.redis_wait_s < 0:
            raise ForgetfulError(f"redis-wait-s={self.redis_wait_s!r} must be a non-negative number of seconds")
        return self

    def over(self, saved: dict) -> "DeployConfig":
        """These settings where they differ from the defaults, else those ``saved`` (a resume)."""
        base = DeployConfig()
        return replace(self, **{k: saved[k] for k in self.SAVED
                                if k in saved and getattr(self, k) == getattr(base, k)})


def public_config(cfg: RunConfig, deploy: DeployConfig) -> dict:
    """``config`` of state.json and result.json: the run's settings and where it ran (its Redis
    URL with any password masked: files on disk get copied around; secrets belong in the
    environment)."""
    from ..store import redact_url

    d = cfg.to_dict()
    run_id = d.pop("run_id")
    d.update({k: getattr(deploy, k) for k in DeployConfig.SAVED})
    if d["redis"]:
        d["redis"] = redact_url(d["redis"])
    d["run_id"] = run_id
    return d


def split_saved(d: dict) -> tuple[RunConfig, dict]:
    """A saved ``config`` (state.json, a sweep's config.json) as its RunConfig and the
    where-it-ran part (``DeployConfig.SAVED`` keys)."""
    d = dict(d)
    where = {k: d.pop(k) for k in DeployConfig.SAVED if k in d}
    d.pop("extra", None)  # written by versions that had it (never read)
    return RunConfig.from_dict(d), where


def policy_digest(folder: Path) -> str:
    """A digest of a policy artifact: its manifest and every weights file (16 hex digits).

    A retrained policy changes it, so the runs of a sweep rerun after retraining are new runs.
    """
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.name == "manifest.json" or p.suffix == ".safetensors") \
        if folder.is_dir() else []
    if not any(p.name == "manifest.json" for p in files):
        raise ForgetfulError(f"policy folder {folder} has no manifest.json (not a policy artifact)")
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest()[:16]
