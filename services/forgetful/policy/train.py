"""Training a universal policy and writing its artifact folder.

``train_policy`` trains on the context-augmented observation (a new training context every
episode), keeps the best weights by periodic deterministic evaluation on a few *validation*
contexts (drawn from the training distribution with a seed of their own, never the evaluation
sets), then writes the folder and computes J*(c) for every evaluation context (plus the
default-context and random baselines, and the value of information they give). The ``normalize``
hyperparameter wraps the env copies in SB3's ``VecNormalize`` (:mod:`forgetful.policy.normalize`). With
``checkpoint_every`` it also writes a resumable checkpoint (:mod:`forgetful.policy.checkpoint`)
that ``resume`` continues.
"""

from __future__ import annotations

import json
import time
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..envs import (TRAIN_SAMPLING, ContextSet, get_spec, make, sample_eval_sets, sample_train, save_contexts)
from ..errors import ForgetfulError
from . import algos, mirror, warmstart
from .checkpoint import CheckpointError, read_checkpoint_meta
from .artifact import MANIFEST_FORMAT, SB3Net, base_manifest, config_dict, package_versions
from .normalize import ObsNormalizer, resolve_normalize
from .progress import progress_bar
from .universal import UniversalPolicy

VALIDATION_SEED_OFFSET = 10_000


@dataclass(frozen=True)
class PolicyConfig:
    """One universal-policy training run.

    Attributes:
        env: registry environment name.
        features: the varied context features (``"g,l"`` or a tuple), in observation order.
        out: the artifact folder to write (created; an existing manifest there is refused unless
            ``overwrite``).
        algo: ``ppo``, ``ddpg``, ``td3``, ``sac``, ``dqn`` (SB3) or ``brax-ppo`` (Brax);
            ``None`` picks the environment's reference algorithm.
        steps: environment steps; ``None`` is the rl-zoo budget times ``2F + 1`` (the paper's).
        seed: seeds the training contexts, the networks, the env copies and the context draws.
        n_train_contexts: how many training contexts are sampled (300 as in the reference).
        context_sampling: how the training and validation contexts are drawn: ``"authors"`` (the
            reference's normal around the default), ``"uniform"`` (uniform over the evaluation
            range, from the training seeds) or ``"edges"`` (the arcsine density over that range);
            see :func:`forgetful.envs.sample_train`.
        val_every: steps between validation evaluations (best weights kept); ``None`` means about 20
            per run. (Called ``checkpoint_every`` before resumable checkpoints existed.)
        val_contexts: validation contexts per evaluation.
        val_episodes: episodes per validation context.
        eval_episodes: episodes per evaluation context for J* (10 as in the reference).
        eval_seed: reset-seed base for J* (see ``forgetful.evaluate.episode_seed``).
        n_eval_sets: evaluation sets (5 as in the reference; seeds 100, 101, ...).
        eval_set_size: contexts per evaluation set (100 as in the reference).
        eval_max_steps: cut every evaluation episode after this many steps (``None``: the env's own
            limit); recorded in ``j_star.json`` and reused by every later evaluation.
        baselines: also record the default-context and random-policy returns in ``j_star.json``.
        threads: torch intra-op threads (1 keeps a shared machine usable).
        progress: show a progress bar.
        overwrite: replace an existing artifact in ``out``.
        overrides: hyperparameters replacing the defaults (each key must be one the algorithm has;
            an unknown key is an error, never ignored).
        command: the command line recorded in the manifest (the CLI fills it in).
        checkpoint_every: steps between resumable checkpoints written to ``out/checkpoint``
            (``None``: none; SB3 algorithms only). The last one is kept after the run.
        resume: a checkpoint folder to continue from; every setting except those in
            :data:`RESUME_MAY_CHANGE` must equal the checkpoint's.
        init_from: a finished PPO artifact whose weights start this training (a warm start: a new
            optimiser, schedule and step count; :mod:`forgetful.policy.warmstart`). Its weights also
            compete in validation, at step 0.
        mirror: ``"negative"`` or ``"positive"``: train on one side of the environment's reflected
            feature only (every training and validation context folded onto it) and write a mirrored
            artifact, which acts on the other side through the reflection
            (:mod:`forgetful.policy.mirror`); ``None``: the whole range.
    """

    env: str
    features: tuple[str, ...] | str
    out: Path
    algo: str | None = None
    steps: int | None = None
    seed: int = 0
    n_train_contexts: int = 300
    context_sampling: str = "authors"
    val_every: int | None = None
    val_contexts: int = 8
    val_episodes: int = 1
    eval_episodes: int = 10
    eval_seed: int = 0
    n_eval_sets: int = 5
    eval_set_size: int = 100
    eval_max_steps: int | None = None
    baselines: bool = True
    threads: int = 1
    progress: bool = True
    overwrite: bool = False
    overrides: dict[str, Any] = field(default_factory=dict)
    command: str | None = None
    checkpoint_every: int | None = None
    resume: Path | None = None
    init_from: Path | None = None
    mirror: str | None = None


# What a resumed run may set differently from the run that wrote the checkpoint.
RESUME_MAY_CHANGE = ("steps", "out", "threads", "progress", "overwrite", "command", "checkpoint_every", "resume")
CHECKPOINT_DIR = "checkpoint"


def _resolve(cfg: PolicyConfig) -> tuple[str, tuple[str, ...], str, int]:
    spec = get_spec(cfg.env)
    feats = spec.resolve_features(cfg.features)
    algo = cfg.algo or algos.default_algo(spec.name)
    if spec.backend == "brax":
        if algo not in algos.BRAX_ALGOS:
            raise ForgetfulError(f"algorithm {algo!r} cannot train Brax env {spec.name!r}; valid: "
                                 f"{', '.join(algos.BRAX_ALGOS)}")
    elif algo not in algos.SB3_ALGOS:
        raise ForgetfulError(f"unknown algorithm {algo!r} for {spec.name!r}; valid: {', '.join(algos.SB3_ALGOS)}")
    steps = cfg.steps if cfg.steps is not None else algos.default_steps(spec.name, len(feats))
    if steps <= 0:
        raise ForgetfulError(f"--steps must be positive, got {steps}")
    if cfg.seed < 0:
        raise ForgetfulError(f"--seed must be non-negative, got {cfg.seed}")
    if cfg.context_sampling not in TRAIN_SAMPLING:
        raise ForgetfulError(f"--context-sampling {cfg.context_sampling!r} is not one of {', '.join(TRAIN_SAMPLING)}")
    for name, v in (("--checkpoint-every", cfg.checkpoint_every), ("--val-every", cfg.val_every)):
        if v is not None and v <= 0:
            raise ForgetfulError(f"{name} must be a positive number of steps, got {v}")
    if cfg.init_from is not None and algo in algos.BRAX_ALGOS:
        raise ForgetfulError(f"--init-from {cfg.init_from}: warm starts exist for SB3 PPO, not {algo!r}")
    if cfg.mirror is not None:
        if algo in algos.BRAX_ALGOS:
            raise ForgetfulError(f"--mirror {cfg.mirror}: mirrored training exists for the SB3 algorithms, not {algo!r}")
        mirror.check_side(spec.name, feats, cfg.mirror)
    if cfg.checkpoint_every is not None and algo in algos.BRAX_ALGOS:
        raise ForgetfulError(f"--checkpoint-every {cfg.checkpoint_every}: resumable checkpoints exist for the "
                             f"SB3 algorithms ({', '.join(algos.SB3_ALGOS)}), not {algo!r}")
    return spec.name, feats, algo, int(steps)


def config_from_checkpoint(folder: str | Path, **changes: Any) -> PolicyConfig:
    """The configuration of the run that wrote checkpoint ``folder``, with ``changes`` applied
    (any field; :func:`train_policy` refuses changes outside :data:`RESUME_MAY_CHANGE`)."""
    meta = read_checkpoint_meta(folder)
    base = dict(meta["config"])
    base["out"] = Path(base["out"])
    base["features"] = tuple(base["features"])
    if "steps" not in changes:
        base["steps"] = meta["steps_requested"]
    return PolicyConfig(**{**base, **changes, "resume": Path(folder)})


def _check_resume(cfg: PolicyConfig, env: str, feats: tuple[str, ...], algo: str, steps: int) -> dict[str, Any]:
    meta = read_checkpoint_meta(cfg.resume)
    ck = meta["config"]
    if ck["env"] != env:
        raise CheckpointError(f"--resume {cfg.resume} is a checkpoint of environment {ck['env']!r}, not {env!r}")
    if tuple(ck["features"]) != feats:
        raise CheckpointError(f"--resume {cfg.resume} is a checkpoint with features {','.join(ck['features'])!r}, "
                              f"not {','.join(feats)!r}")
    if meta["algorithm"] != algo:
        raise CheckpointError(f"--resume {cfg.resume} is a checkpoint of algorithm {meta['algorithm']!r}, not {algo!r}")
    mine = config_dict(cfg)
    # a setting added after a checkpoint was written has its default there
    defaults = {f.name: f.default for f in fields(PolicyConfig) if f.default is not MISSING}
    for k, v in mine.items():
        if k in RESUME_MAY_CHANGE or k in ("env", "features", "algo"):
            continue
        theirs = ck.get(k, defaults.get(k))
        if json.loads(json.dumps(v)) != theirs:
            raise CheckpointError(f"--resume {cfg.resume}: {k} is {theirs!r} in the checkpoint, got {v!r} "
                                  f"(only {', '.join(RESUME_MAY_CHANGE[:5])} and checkpoint_every may change)")
    if steps < meta["num_timesteps"]:
        raise CheckpointError(f"--steps {steps} is below the {meta['num_timesteps']} steps the checkpoint "
                              f"{cfg.resume} has already trained")
    return meta


def _prepare_out(cfg: PolicyConfig) -> Path:
    out = Path(cfg.out)
    if (out / "manifest.json").exists() and not cfg.overwrite:
        raise ForgetfulError(f"{out} already holds a policy (manifest.json); choose another --out or overwrite")
    out.mkdir(parents=True, exist_ok=True)
    return out


def train_policy(cfg: PolicyConfig) -> Path:
    """Train, write the artifact folder ``cfg.out``, compute J*; returns the folder."""
    if cfg.resume is not None:  # the environment first: another env's features would be refused first
        ck_env = read_checkpoint_meta(cfg.resume)["env"]
        if get_spec(cfg.env).name != ck_env:
            raise CheckpointError(f"--resume {cfg.resume} is a checkpoint of environment {ck_env!r}, not {cfg.env!r}")
    env, feats, algo, steps = _resolve(cfg)
    resume = _check_resume(cfg, env, feats, algo, steps) if cfg.resume is not None else None
    init = None  # the --init-from artifact's manifest, checked against this run's network
    if resume is None and algo in algos.SB3_ALGOS:
        hp = _sb3_hparams(env, algo, steps, dict(cfg.overrides))  # bad overrides are refused before --out is made
        if cfg.init_from is not None:
            init = warmstart.check_init_from(cfg.init_from, env, feats, algo, hp["policy_kwargs"], hp.get("normalize"))
    out = _prepare_out(cfg)
    train_set = mirror.fold(sample_train(env, feats, cfg.n_train_contexts, cfg.seed, cfg.context_sampling), cfg.mirror)
    if algo in algos.BRAX_ALGOS:
        from .brax_train import train_brax

        manifest = train_brax(cfg, env, feats, algo, steps, train_set, out)
    else:
        manifest = _train_sb3(cfg, env, feats, algo, steps, train_set, out, resume, init)
    save_contexts(out / "train_contexts.json", train_set)
    save_contexts(out / "eval_contexts.json", sample_eval_sets(env, feats, cfg.n_eval_sets, cfg.eval_set_size))
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    compute_j_star(out, episodes=cfg.eval_episodes, seed=cfg.eval_seed, baselines=cfg.baselines,
                   max_steps=cfg.eval_max_steps)
    return out


def compute_j_star(folder: str | Path, episodes: int = 10, seed: int = 0, baselines: bool = True,
                   batch: int | None = None, max_steps: int | None = None) -> dict[str, Any]:
    """(Re)compute ``j_star.json`` of a policy folder: J* per eval set and context, and baselines."""
    from ..evaluate.providers import default_context_factory, true_context_factory
    from ..evaluate.returns import RandomPolicy, evaluate_sets

    pol = UniversalPolicy.load(folder)
    sets = pol.eval_sets()
    t0 = time.perf_counter()
    spec = get_spec(pol.env)
    js = evaluate_sets(pol, sets, true_context_factory(spec, pol.features), episodes, seed, batch,
                       max_steps).tolist()
    data: dict[str, Any] = {"episodes": episodes, "seed": seed, "max_steps": max_steps, "deterministic": True,
                            "sets": [s.seed for s in sets], "j_star": js}
    data["j_star_seconds"] = round(time.perf_counter() - t0, 2)
    if baselines:
        t1 = time.perf_counter()
        data["j_default"] = evaluate_sets(pol, sets, default_context_factory(spec, pol.features), episodes,
                                          seed, batch, max_steps).tolist()
        data["j_random"] = evaluate_sets(RandomPolicy(pol.env, pol.features, seed), sets,
                                         true_context_factory(spec, pol.features), episodes, seed, batch,
                                         max_steps).tolist()
        data["baseline_seconds"] = round(time.perf_counter() - t1, 2)
    data["summary"] = {k: float(np.mean(data[k])) for k in ("j_star", "j_default", "j_random") if k in data}
    if baselines:
        from .value import value_of_information

        data["summary"]["value_of_information"] = value_of_information(data["j_star"], data["j_default"],
                                                                       data["j_random"])
    Path(folder, "j_star.json").write_text(json.dumps(data))
    return data


# -- SB3 ---------------------------------------------------------------------------------------------

def _sb3_class(algo: str):
    import stable_baselines3 as sb3

    return {"ppo": sb3.PPO, "ddpg": sb3.DDPG, "td3": sb3.TD3, "sac": sb3.SAC, "dqn": sb3.DQN}[algo]


def _sb3_hparams(env: str, algo: str, steps: int, overrides: dict[str, Any]) -> dict[str, Any]:
    hp = algos.hyperparameters(env, algo)
    for k, v in overrides.items():
        if k not in hp and k not in _SB3_ACCEPTED.get(algo, ()):
            raise ForgetfulError(f"hyperparameter override {k!r} is not a setting of {algo} "
                                 f"(known: {', '.join(sorted(set(hp) | set(_SB3_ACCEPTED.get(algo, ()))))})")
        hp[k] = v
    algos.schedules(hp)  # a malformed schedule is refused here, before anything is written
    if "normalize" in hp:  # recorded as used: every VecNormalize setting (0.99: SB3's default gamma)
        hp["normalize"] = resolve_normalize(hp["normalize"], hp.get("gamma", 0.99))
    # A replay buffer or warm-up longer than the run is never used: cap both (recorded as used).
    if "buffer_size" in hp:
        hp["buffer_size"] = int(min(hp["buffer_size"], max(steps, 1)))
    if "learning_starts" in hp:
        hp["learning_starts"] = int(min(hp["learning_starts"], steps // 2))
    return hp


_SB3_ACCEPTED = {
    "ppo": ("learning_rate", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "clip_range",
            "ent_coef", "vf_coef", "max_grad_norm", "n_envs", "policy_kwargs", "normalize"),
    "ddpg": ("learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
             "gradient_steps", "action_noise_sigma", "n_envs", "policy_kwargs", "normalize"),
    "td3": ("learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
            "gradient_steps", "action_noise_sigma", "policy_delay", "n_envs", "policy_kwargs", "normalize"),
    "sac": ("learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
            "gradient_steps", "ent_coef", "n_envs", "policy_kwargs", "normalize"),
    "dqn": ("learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq",
            "gradient_steps", "target_update_interval", "exploration_fraction", "exploration_final_eps",
            "n_envs", "policy_kwargs", "normalize"),
}


class _Validator:
    """Evaluates the live policy on validation contexts and keeps the best inference weights (with
    the observation statistics of that moment, when the run normalises observations)."""

    def __init__(self, env: str, feats: tuple[str, ...], algo: str, val: ContextSet, episodes: int,
                 manifest: dict[str, Any], vec_normalize: Any = None):
        self.env, self.feats, self.algo, self.val, self.episodes = env, feats, algo, val, episodes
        self.manifest = manifest
        self.vec_normalize = vec_normalize
        self.best = -np.inf
        self.best_state: dict | None = None
        self.best_step = 0
        self.history: list[tuple[int, float]] = []

    def __call__(self, policy, step: int) -> float:
        from ..evaluate.returns import true_returns

        was_training = policy.training
        obs_norm = ObsNormalizer.of(self.vec_normalize)  # frozen at this step, as an artifact holds it
        up = UniversalPolicy(self.manifest, SB3Net(self.algo, policy, self.manifest, obs_norm))
        score = float(np.mean(true_returns(up, self.val, self.episodes, seed=7)))
        policy.train(was_training)
        self.history.append((int(step), round(score, 3)))
        if score > self.best:
            self.best, self.best_step = score, int(step)
            self.best_state = {k: v.detach().clone() for k, v in
                               algos.inference_state(self.algo, policy.state_dict()).items()}
            if obs_norm is not None:
                self.best_state.update(obs_norm.tensors())
        return score

    # -- checkpointing: plain data + tensors -------------------------------------------------------
    def state(self) -> tuple[dict[str, Any], dict]:
        tensors = {f"best/{k}": v for k, v in (self.best_state or {}).items()}
        return {"best": None if self.best == -np.inf else self.best, "best_step": self.best_step,
                "history": [list(h) for h in self.history]}, tensors

    def load(self, data: dict[str, Any], tensors: dict) -> None:
        self.best = -np.inf if data["best"] is None else float(data["best"])
        self.best_step = int(data["best_step"])
        self.history = [(int(s), float(v)) for s, v in data["history"]]
        best = {k[len("best/"):]: v for k, v in tensors.items() if k.startswith("best/")}
        self.best_state = best or None


def _train_sb3(cfg: PolicyConfig, env: str, feats: tuple[str, ...], algo: str, steps: int,
               train_set: ContextSet, out: Path, resume: dict[str, Any] | None = None,
               init: dict[str, Any] | None = None) -> dict[str, Any]:
    import torch
    from safetensors.torch import save_file
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from . import checkpoint as ck
    from .augment import ContextResamplingEnv

    torch.set_num_threads(max(1, int(cfg.threads)))
    # A resumed run uses the hyperparameters as the first part resolved them (the caps below depend
    # on the requested steps, which a resumed run may change).
    hp = dict(resume["hyperparameters"]) if resume else _sb3_hparams(env, algo, steps, dict(cfg.overrides))
    recorded = json.loads(json.dumps(hp))
    n_envs = int(hp.pop("n_envs", 1))
    sigma = hp.pop("action_noise_sigma", None)
    pk = hp.pop("policy_kwargs")
    normalize = hp.pop("normalize", False)

    probe = make(env)
    algos.check_action_space(algo, probe.action_space, env)
    state_space, action_space = probe.observation_space, probe.action_space
    probe.close()

    def factory(i: int):
        return lambda: Monitor(ContextResamplingEnv(make(env), train_set, seed=cfg.seed * 1000 + i))

    venv = DummyVecEnv([factory(i) for i in range(n_envs)])
    venv.seed(cfg.seed)
    if normalize:
        venv = VecNormalize(venv, **normalize)
    kwargs: dict[str, Any] = algos.schedules(hp)
    if sigma is not None:
        a_dim = int(np.prod(action_space.shape))
        kwargs["action_noise"] = NormalActionNoise(np.zeros(a_dim), float(sigma) * np.ones(a_dim))
    model = _sb3_class(algo)("MlpPolicy", venv, policy_kwargs=algos.torch_policy_kwargs(pk), seed=cfg.seed,
                             device="cpu", verbose=0, **kwargs)

    manifest = base_manifest(cfg, env, feats, algo, "sb3")
    from .augment import augmented_space

    manifest.update({
        "policy_class": algos.policy_class(algo).__name__,
        "policy_kwargs": pk,
        "hyperparameters": recorded,
        "observation": {"layout": "[context_norm (F), state (obs_dim)]", "context_dim": len(feats),
                        "state_dim": int(np.prod(state_space.shape)),
                        "space": algos.space_to_json(augmented_space(state_space, len(feats)))},
        "action_space": algos.space_to_json(action_space),
        "weights": "inference part of the SB3 policy state_dict (prefixes "
                   + ", ".join(repr(p) for p in algos.INFERENCE_PREFIXES[algo]) + ")",
    })
    obs_norm = ObsNormalizer.of(model.get_vec_normalize_env())
    if obs_norm is not None:
        manifest["observation"]["normalisation"] = obs_norm.manifest()
        manifest["weights"] += "; the observation statistics of the best-weights step (obs_norm/...)"
    if cfg.mirror is not None:  # validation acts as the artifact will, on contexts of the kept side
        manifest["mirror"] = mirror.training_block(env, cfg.mirror)
    val = mirror.fold(sample_train(env, feats, cfg.val_contexts, cfg.seed + VALIDATION_SEED_OFFSET,
                                   cfg.context_sampling), cfg.mirror)
    validator = _Validator(env, feats, algo, val, cfg.val_episodes, manifest, model.get_vec_normalize_env())
    every = int(resume["val_every_used"]) if resume else int(cfg.val_every or max(steps // 20, 1))
    ck_dir = Path(cfg.resume) if cfg.resume is not None else out / CHECKPOINT_DIR
    ck_every = cfg.checkpoint_every
    counters = {"last_val": 0, "last_checkpoint": 0}
    parts: list[dict[str, Any]] = []
    cut: list[int] = []
    if resume:
        tensors = ck.read_checkpoint_tensors(cfg.resume)
        cut = ck.set_algorithm_state(model, resume["algorithm_state"], tensors)
        validator.load(resume["validation"], tensors)
        counters.update(resume["counters"])
        parts = list(resume["parts"])
        manifest["command"] = resume["command"]
        manifest["resume_commands"] = list(resume["resume_commands"]) + [cfg.command or "python: resume"]
        if ck_every is None:
            ck_every = resume["config"].get("checkpoint_every")
    elif init is not None:
        warmstart.load_into(model.policy, cfg.init_from)
        validator(model.policy, 0)  # the starting weights compete too
    if cfg.init_from is not None:  # a resumed warm start records the start it was checked against
        manifest["init_from"] = (resume.get("init_from") if resume
                                 else warmstart.provenance(cfg.init_from, init))
    start_step = int(model.num_timesteps)
    t0 = time.perf_counter()

    def part() -> dict[str, Any]:
        return {"from_step": start_step, "to_step": int(model.num_timesteps),
                "seconds": round(time.perf_counter() - t0, 1), "envs_restarted": cut}

    def save_checkpoint() -> None:
        counters["last_checkpoint"] = int(model.num_timesteps)
        data, tensors = ck.algorithm_state(model)
        vdata, vt = validator.state()
        tensors.update(vt)
        config = config_dict(cfg)
        config.update({"features": list(feats), "algo": algo, "checkpoint_every": ck_every, "resume": None,
                       "out": str(Path(cfg.out).resolve())})  # a resume from another directory finds it
        meta = {"env": env, "features": list(feats), "algorithm": algo, "num_timesteps": int(model.num_timesteps),
                "steps_requested": steps, "hyperparameters": recorded, "val_every_used": every,
                "config": config, "counters": dict(counters), "validation": vdata,
                "parts": parts + [part()], "algorithm_state": data, "versions": package_versions(),
                "command": manifest["command"], "resume_commands": manifest.get("resume_commands", []),
                "init_from": manifest.get("init_from")}
        ck.write_checkpoint(ck_dir, meta, tensors)

    class _Cb(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = progress_bar(steps, cfg.progress, f"{env} {algo}")
            self.bar.update(self.model.num_timesteps)

        def _on_step(self) -> bool:
            self.bar.update(self.model.num_timesteps - self.bar.n)
            if self.model.num_timesteps - counters["last_val"] >= every:
                counters["last_val"] = self.model.num_timesteps
                s = validator(self.model.policy, self.model.num_timesteps)
                self.bar.set_postfix(val=f"{s:.1f}", best=f"{validator.best:.1f}")
            return True

        def _on_rollout_start(self) -> None:
            # Between a training update and the next collection nothing is half done: the state
            # written here continues exactly (a rollout buffer, if any, is empty).
            if ck_every and self.model.num_timesteps - counters["last_checkpoint"] >= ck_every:
                save_checkpoint()

        def _on_training_end(self) -> None:
            self.bar.close()

    model.learn(total_timesteps=steps - start_step, callback=_Cb(), reset_num_timesteps=resume is None)
    if ck_every:
        save_checkpoint()  # the finished training: the artifact can be rewritten from it
    validator(model.policy, model.num_timesteps)  # the final weights compete too
    parts.append(part())
    venv.close()
    state = {k: v.contiguous() for k, v in validator.best_state.items()}
    save_file(state, str(out / "policy.safetensors"), metadata={"format": MANIFEST_FORMAT, "algorithm": algo})
    (out / "policy.safetensors").chmod(0o644)  # package data: readable by everyone, like the JSON files
    manifest.update({
        "steps": int(model.num_timesteps), "steps_requested": steps,
        "train_seconds": round(sum(p["seconds"] for p in parts), 1),
        "checkpoint": {"every": every, "contexts": cfg.val_contexts, "episodes": cfg.val_episodes,
                       "validation_seed": cfg.seed + VALIDATION_SEED_OFFSET, "best_step": validator.best_step,
                       "best_return": round(validator.best, 3), "history": validator.history},
        "threads": cfg.threads,
    })
    if ck_every or resume:
        manifest["training_parts"] = parts
        manifest["resumable_checkpoint"] = {"every": ck_every, "folder": str(ck_dir)}
    return manifest
