"""The predicted wall time of a sweep, from a cost model measured on this machine before anything runs.

For every distinct (environment, features, policy, estimator, protocol) of the grid, a few seconds
of the real code are timed in this process, without Redis or Ray (a detached rollout worker):

- acting: steps per second of one round's budget over ``envs_per_actor`` copies (``store=False``),
  on the true context (round 1) and with the estimator in the loop (the later rounds and the
  deployment), and the mean episode length of round 1's trajectories;
- training: seconds per gradient step of the run's protocol on round 1's trajectories (the faster
  of two short ``train_round`` calls on the minibatches of one that compiled it first: a run's
  learner loads compiled loops from the disk cache, estimator/fused.py), and the windows per
  second of scoring the store (deployment loss and loss by origin round read every stored window
  once per round); the adaptive rule trains one more copy per candidate alpha at each round;
- evaluation: seconds per deterministic episode of the evaluation protocol, timed on one wave of
  episodes as wide as a run's actor evaluates at once, with the estimator's networks run at every
  step and the policy told the true context (J* and the baselines from the artifact where the
  protocol matches its table; else three more passes).

A run's phases are then its budgets divided by those rates: collection of ``rounds x
samples_per_round`` steps (the first round's at its own rate) over ``actors`` actors plus the
deployment collection, ``rounds x train_steps`` gradient steps (the epochs protocols: their cap,
so an upper bound; the adaptive rule's candidates as many again each), the stored
windows scored each round (random deletion's expected survivors), and the evaluation episodes;
plus a run's start-up (the child's imports, joining the cluster, starting its actors, loading the
policy and the compiled steps) and its learner's first loading of the compiled loops, the two
constants of the model: :data:`START_UP_SECONDS` and :data:`LEARNER_LOAD_SECONDS`, measured by
sweeps on the development machine, not in this process (it needs a Ray cluster).
The sweep's wall time is the work of all runs over the cores (``min(parallel, cores)`` runs at
once, each busy on about one core), never less than its longest run. Not modelled (said in the
output): the store's writes and round boundaries (under 1% of a round in docs/benchmarks.md).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from ..runtime.config import RunConfig

#: Steps timed per acting measurement and gradient steps per training measurement (64 + 8: the
#: chunk lengths a 200-step round compiles, so the timed call runs already-compiled code).
ACT_STEPS = 2000
TRAIN_STEPS = 72
PHASES = ("start-up", "collect", "train", "score", "evaluate")
#: Seconds from a run child's start to its first round, two runs at once: configs/bench-sweep-cores.yaml
#: on the 2-vCPU development machine, 2026-12-24, 7.0 and 7.5 s (medians of two calls; 11-14 s
#: before the children were forked with their modules loaded; docs/benchmarks.md, "Run children
#: forked with their modules loaded")
START_UP_SECONDS = 7.5
#: Seconds a run's learner spends once, in its first round, loading its compiled loops from the
#: disk cache: round 1's training minus a later round's, 1.5-1.9 s for every estimator in the
#: MountainCar and Acrobot grids of 2026-12-23 (docs/benchmarks.md); this process has them loaded.
LEARNER_LOAD_SECONDS = 1.8


@dataclass(frozen=True)
class Rates:
    """What one measurement of an (environment, estimator, protocol) found."""

    act_steps_per_second: float
    """Collection with the estimator in the loop (rounds after the first, the deployment)."""
    true_context_steps_per_second: float
    """Round 1's collection, on the true context."""
    mean_episode_steps: float
    seconds_per_gradient_step: float
    score_windows_per_second: float
    eval_seconds_per_episode: float


def _key(cfg: RunConfig) -> tuple:
    return (cfg.env, cfg.features, cfg.policy_digest, cfg.estimator, cfg.history, cfg.envs_per_actor,
            cfg.train_protocol, cfg.train_steps, cfg.actors, cfg.eval_episodes, cfg.eval_contexts_per_set)


def measure(cfg: RunConfig) -> Rates:
    """Time the real acting, training and scoring code for ``cfg`` (a few seconds)."""
    import torch

    from ..envs import get_spec, normalise
    from ..estimator.training import loss_on, make_example, train_round
    from ..estimator.weights import serialise
    from ..policy import UniversalPolicy
    from ..rollout.worker import RolloutWorker, WorkerConfig

    policy_dir = cfg.policy_dir()
    policy = UniversalPolicy.load(policy_dir)
    worker = RolloutWorker(WorkerConfig(run_id="estimate", actor=0, env=cfg.env, features=cfg.features,
                                        policy_dir=str(policy_dir), estimator=cfg.estimator, history=cfg.history,
                                        num_envs=cfg.envs_per_actor, seed=cfg.seed), None,
                           policy.train_contexts().values)
    try:
        worker.apply_weights(1, *serialise(worker.model, worker.ident, version=1, round_=1))
        worker.collect(2, ACT_STEPS // 2, store=False)  # warm-up: first calls allocate
        # A round's own budget, or enough to fill every copy: a copy starts only with a whole
        # episode's steps reserved, so a short budget acts with few copies (LunarLander's 2,000
        # steps ran 2 of 32 copies, and the collect term came out 3.5x the grid's; a batch is
        # stepped whole, idle copies too: Acrobot's 2,000 steps filled 4 of 32), and its few, cut
        # trajectories priced a recurrent step at 0.2-0.6x a run's from call to call (a step
        # pads to its chunk's longest trajectory; docs/benchmarks.md, "The paper-scale sweep").
        steps = max(ACT_STEPS, min(cfg.samples_per_round, cfg.envs_per_actor * worker.max_len))
        # Round 1 acts on the true context: its rate is round 1's, and its trajectories (seeded,
        # the same at every call) are as long as a good estimator's, where the untrained
        # estimator's of round 2 (a random initialisation) changed from call to call.
        first = worker.collect(1, steps, store=False)
        rep = worker.collect(2, steps, store=False)  # the estimator in the loop: the later rounds
    finally:
        worker.close()
    trajs = first.kept
    spec = get_spec(cfg.env)
    ex = [make_example(worker.ident.layout, t.observations, t.actions,
                       normalise(spec, cfg.features, t.context[None, :])[0]) for t in trajs]
    model = worker.model
    tcfg = cfg.train_config()
    short = type(tcfg)(**{**tcfg.__dict__, "steps": TRAIN_STEPS})
    torch.set_num_threads(1)
    train_round(model, worker.ident.spec.recurrent, ex, [], short, round_seed=0)  # compiles (once per process)
    # Timed on the warm-up's own minibatches, so that no timed call can compile: another order may
    # pad recurrent chunks to other lengths, and a shape not compiled yet would compile inside the
    # clock. Twice on 2026-12-23 the first estimate's train term was 8-12x a later one's (the cause
    # was not reproduced). The faster of two calls is kept.
    step_s = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        train_round(model, worker.ident.spec.recurrent, ex, [], short, round_seed=0)
        step_s = min(step_s, (time.perf_counter() - t0) / TRAIN_STEPS)
    t1 = time.perf_counter()
    loss_on(model, worker.ident.spec.recurrent, ex)
    score_rate = sum(len(e.x) for e in ex) / max(time.perf_counter() - t1, 1e-9)
    full = [t for t in trajs if not t.truncated or t.terminated] or trajs
    # one evaluation wave as wide as an actor's share of the protocol's episodes
    from ..estimator.online import EstimatorProvider
    from ..evaluate import evaluate_returns
    from ..evaluate.returns import DEFAULT_BATCH

    rows = np.concatenate([s.values for s in policy.eval_sets()])
    slots = _eval_episodes(cfg, policy) // cfg.actors
    width = max(1, min(DEFAULT_BATCH, slots))
    k = min(len(rows), width)
    episodes = max(1, width // k)
    layout = worker.ident.layout
    norm = lambda c: normalise(spec, cfg.features, c)  # noqa: E731
    t2 = time.perf_counter()
    evaluate_returns(policy, rows[:k], lambda c: _PricedTrueContext(EstimatorProvider(model, layout, len(c)), norm(c)),
                     episodes, cfg.eval_seed, max_steps=policy.j_star_data().get("max_steps"))
    per_episode = (time.perf_counter() - t2) / (k * episodes)
    return Rates(act_steps_per_second=rep.steps / max(rep.seconds, 1e-9),
                 true_context_steps_per_second=first.steps / max(first.seconds, 1e-9),
                 mean_episode_steps=float(np.mean([t.steps for t in full])),
                 seconds_per_gradient_step=step_s, score_windows_per_second=score_rate,
                 eval_seconds_per_episode=per_episode)


class _PricedTrueContext:
    """The estimator's whole cost, the true context's episodes: every estimate is computed and
    dropped, and the policy acts on the slot's real context. An evaluation's time follows its
    episodes' lengths; the measurement's own estimator (randomly initialised, barely trained) acts
    otherwise than a run's trained one and otherwise in every call, while J*'s episodes are the
    same in every call and the ones a good estimator's come near."""

    def __init__(self, provider, contexts_norm: np.ndarray):
        self._p, self._c = provider, np.asarray(contexts_norm, np.float32)

    def reset(self, mask: np.ndarray, obs: np.ndarray) -> None:
        self._p.reset(mask, obs)

    def estimate(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        self._p.estimate(obs, rows)
        return self._c if rows is None else self._c[rows]

    def observe(self, actions: np.ndarray) -> None:
        self._p.observe(actions)


def _eval_episodes(cfg: RunConfig, policy) -> int:
    """Deterministic episodes of the run's evaluation (J_pi; J*, J_default, J_random too when the
    artifact's table was measured with other episodes or seed)."""
    sets = policy.eval_sets()
    per_set = min([len(s) for s in sets] + ([cfg.eval_contexts_per_set] if cfg.eval_contexts_per_set else []))
    data = policy.j_star_data()
    same = int(data["episodes"]) == cfg.eval_episodes and int(data["seed"]) == cfg.eval_seed
    return len(sets) * per_set * cfg.eval_episodes * (1 if same else 4)


def run_cost(cfg: RunConfig, rates: Rates) -> dict[str, float]:
    """Seconds per phase of one run under the measured ``rates`` (see the module docstring)."""
    from ..policy import UniversalPolicy

    collect = (cfg.samples_per_round / rates.true_context_steps_per_second
               + ((cfg.rounds - 1) * cfg.samples_per_round + cfg.deployment_steps) / rates.act_steps_per_second
               ) / cfg.actors
    a = 1.0 if cfg.deletion in ("uniform", "none", "age-weighted") else cfg.alpha
    # windows the store holds when round i trains (random deletion's expected survivors)
    held = [sum(a ** (i - r) for r in range(1, i + 1)) * cfg.samples_per_round for i in range(1, cfg.rounds + 1)]
    tcfg = cfg.train_config()
    if tcfg.steps:
        steps = cfg.rounds * tcfg.steps
    else:  # epochs: every epoch up to the cap over the training split (an upper bound)
        per_item = rates.mean_episode_steps if cfg.estimator in ("lstm", "gru") else 1.0  # trajectories or windows
        steps = sum(tcfg.max_epochs * (1 - tcfg.val_fraction) * h / per_item / tcfg.batch_size for h in held)
    train = steps * rates.seconds_per_gradient_step
    if cfg.deletion == "adaptive":  # one more training per candidate alpha and round
        train *= 1 + len(cfg.alpha_set or ())
    train += LEARNER_LOAD_SECONDS
    score = 2 * sum(held) / rates.score_windows_per_second  # deployment loss + loss by origin round
    policy = UniversalPolicy.load(cfg.policy_dir())
    evaluate = _eval_episodes(cfg, policy) * rates.eval_seconds_per_episode / cfg.actors
    return {"start-up": START_UP_SECONDS, "collect": collect, "train": train, "score": score, "evaluate": evaluate}


def estimate(runs, parallel: int, cores: int | None = None, measure_fn=measure) -> dict:
    """The predicted wall time of ``runs`` (validated RunConfigs), per phase and environment."""
    cores = cores or os.cpu_count() or 1
    rates: dict[tuple, Rates] = {}
    per_run = []
    for cfg in runs:
        k = _key(cfg)
        if k not in rates:
            rates[k] = measure_fn(cfg)
        per_run.append((cfg, run_cost(cfg, rates[k])))
    at_once = max(1, min(parallel, cores))
    by_phase = {p: sum(c[p] for _, c in per_run) / at_once for p in PHASES}
    by_env: dict[str, float] = {}
    for cfg, c in per_run:
        by_env[cfg.env] = by_env.get(cfg.env, 0.0) + sum(c.values()) / at_once
    longest = max((sum(c.values()) for _, c in per_run), default=0.0)
    total = max(sum(by_phase.values()), longest)
    return {"runs": len(per_run), "runs_at_once": at_once, "cores": cores, "seconds_by_phase": by_phase,
            "seconds_by_env": by_env, "longest_run_seconds": longest, "total_seconds": total,
            "measured": {"/".join(map(str, k[:2])) + f" {k[3]} {k[6]}": r.__dict__ for k, r in rates.items()},
            "not_modelled": "store writes and round boundaries"}


__all__ = ["PHASES", "START_UP_SECONDS", "Rates", "estimate", "measure", "run_cost"]
