"""The rollout worker: weights and contexts in, whole tagged trajectories into the store.

A plain class; the runtime makes it a Ray actor with ``ray.remote(RolloutWorker)``. It never sees
the learner: it pulls ``(version, weights)`` from a :class:`~forgetful.estimator.table.WeightsTable`.
Round ``r`` acts with exactly version ``r - 1``, never with the latest published one: a run resumed
after its learner published round ``r``'s weights but before round ``r`` was recorded collects
round ``r`` again, and must collect the same trajectories as the first time. Weights pushed with
:meth:`RolloutWorker.apply_weights` only move forward.

Budget. A round's budget B is split over K actors as ``B // K`` each, the first ``B % K`` actors
taking one step more. Inside an actor, N environment copies run episodes side by side; an episode
*reserves* ``min(max_episode_steps, unreserved budget)`` steps when it starts, and an episode that
ends early returns the unused part. An episode is therefore cut short (marked truncated) only when
the budget left at its start is smaller than a full episode, and the actor's steps add up to its
share exactly, in whole trajectories (each from its own reset to its own end or cut).

Every episode's data stays in its own slot: the observation after a terminal step is the last
row of *that* trajectory and the next episode starts from a fresh ``reset()`` (the reference code
wrote the terminal step into the next trajectory).

Determinism: everything random (contexts, reset seeds, stochastic actions) comes from one numpy
generator seeded with (run seed, round, actor), so a restarted actor reproduces the same
trajectories with the same ids, and the store's idempotent writes make the retry harmless.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..envs import get_spec, make_vec, max_episode_steps, normalise, set_contexts, steps_one_by_one
from ..estimator.features import HistoryLayout
from ..estimator.models import EstimatorSpec, build
from ..estimator.online import EstimatorProvider
from ..estimator.table import WeightsTable
from ..estimator.weights import EstimatorIdentity, WeightsError, load_weights
from ..policy import UniversalPolicy
from ..store import Trajectory, TrajectoryStore, connect


def split_budget(budget: int, actors: int) -> list[int]:
    """Per-actor step shares that add up to ``budget`` exactly."""
    base, extra = divmod(int(budget), int(actors))
    return [base + (1 if i < extra else 0) for i in range(actors)]


@dataclass(frozen=True)
class WorkerConfig:
    """Settings of one rollout worker.

    Attributes:
        run_id: the run whose store and weights it uses.
        actor: this worker's index (part of every trajectory id).
        env: registry environment name.
        features: the varied context features (estimator output order).
        policy_dir: the universal policy artifact.
        estimator: estimator architecture (``mlp-narrow``, ...).
        history: k, the number of past state-action pairs the estimator reads.
        num_envs: environment copies stepped as one batch.
        seed: run seed.
        deterministic: act with the policy's mean action instead of sampling (collection samples by
            default, as the reference implementation did).
        write_batch: trajectories per pipelined store write.
    """

    run_id: str
    actor: int
    env: str
    features: tuple[str, ...]
    policy_dir: str
    estimator: str
    history: int = 4
    num_envs: int = 16
    seed: int = 0
    deterministic: bool = False
    write_batch: int = 32


@dataclass
class CollectReport:
    actor: int
    round: int
    weights_version: int
    trajectories: int
    steps: int
    new_trajectories: int
    seconds: float
    ids: list[str] = field(default_factory=list)
    kept: list = field(default_factory=list)
    """The trajectories themselves, for a collection that is not stored (``store=False``)."""

    @property
    def env_steps_per_second(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else 0.0


def estimator_identity(run_id: str, env: str, features: tuple[str, ...], arch: str, k: int,
                       policy: UniversalPolicy) -> EstimatorIdentity:
    spec = get_spec(env)
    discrete = bool(policy.discrete)
    act_dim = int(policy.action_space.n) if discrete else int(np.prod(policy.action_space.shape))
    layout = HistoryLayout(obs_dim=int(policy.state_dim), act_dim=act_dim, k=int(k), discrete=discrete)
    return EstimatorIdentity(run_id=run_id, spec=EstimatorSpec(arch, layout.input_dim, len(features)),
                             layout=layout, env=env, features=tuple(features),
                             norms=tuple(float(spec.feature(f).norm) for f in features))


class RolloutWorker:
    """Collects trajectories for a run; see the module docstring for budget and determinism rules."""

    def __init__(self, cfg: WorkerConfig, redis_url: str | None, train_contexts: np.ndarray):
        """``redis_url`` None makes a detached worker (no store: it collects with ``store=False``
        only and acts with weights given to :meth:`apply_weights`), as the sweep's cost model uses."""
        torch.set_num_threads(1)
        self.cfg = cfg
        self.spec = get_spec(cfg.env)
        self.features = tuple(cfg.features)
        self.policy = UniversalPolicy.load(cfg.policy_dir)
        if self.policy.env != cfg.env or tuple(self.policy.features) != self.features:
            raise WeightsError(f"policy {cfg.policy_dir} is for {self.policy.env} {self.policy.features}, "
                               f"not {cfg.env} {self.features}")
        self.client = self.store = self.weights = None
        if redis_url is not None:
            self.client, _ = connect(redis_url)
            self.store = TrajectoryStore(self.client, cfg.run_id, seed=cfg.seed)
            self.weights = WeightsTable(self.store)
        self.ident = estimator_identity(cfg.run_id, cfg.env, self.features, cfg.estimator, cfg.history,
                                        self.policy)
        self.model = build(self.ident.spec)
        self.version = 0
        self.train_contexts = np.asarray(train_contexts, dtype=np.float64).reshape(-1, len(self.features))
        default = {f.name: f.default for f in self.spec.features}
        self.venv = make_vec(cfg.env, [default] * cfg.num_envs)
        self.max_len = max_episode_steps(self.venv)

    def ready(self) -> int:
        """Returns once the worker is constructed (policy loaded, store connected)."""
        return self.cfg.actor

    # -- weights ---------------------------------------------------------------------------------
    def apply_weights(self, version: int, manifest: bytes, blob: bytes) -> bool:
        """Load weights ``version`` if it is newer than the held one; refuse a version going back."""
        if version < self.version:
            raise WeightsError(f"weights version went backwards: holding {self.version}, offered {version}")
        if version == self.version:
            return False
        self._load(version, manifest, blob)
        return True

    def _load(self, version: int, manifest: bytes, blob: bytes) -> None:
        _, m = load_weights(manifest, blob, self.ident, self.model)
        if int(m.version) != int(version):
            raise WeightsError(f"weights manifest says version {m.version}, published as {version}")
        self.version = int(version)

    def pull_weights(self, version: int) -> int:
        """Hold exactly weights ``version`` (from the table; a detached worker must already hold it)."""
        if version == self.version:
            return version
        if self.weights is None:  # detached: only what apply_weights gave it
            raise WeightsError(f"detached worker holds weights version {self.version}, not {version}")
        latest = self.weights.latest_version()
        if latest < version:
            raise WeightsError(f"weights version {version} is not published (latest is {latest})")
        if version == 0:  # the estimator's initial weights are never published
            raise WeightsError(f"weights version 0 is the unpublished initial estimator (holding {self.version})")
        self._load(version, *self.weights.get(version))
        return self.version

    # -- collection ------------------------------------------------------------------------------
    def collect(self, round_: int, budget: int, store: bool = True) -> CollectReport:
        """Collect exactly ``budget`` steps for ``round_`` in whole trajectories into the store.

        Round 1 acts with the true context; round i > 1 with the estimator of version i - 1.
        With ``store=False`` nothing is written: the trajectories come back in the report's
        ``kept`` (the deployment collection after the last round, which no round trains on).
        """
        t0 = time.perf_counter()
        cfg = self.cfg
        if store and self.store is None:
            raise WeightsError("a detached worker (no Redis) collects with store=False only")
        use_true = round_ == 1
        if not use_true:
            self.pull_weights(round_ - 1)  # exactly: a later version may be published (a resume)
        n, F = cfg.num_envs, len(self.features)
        rng = np.random.default_rng([cfg.seed, round_, cfg.actor])
        obs_dim = self.ident.layout.obs_dim
        act_shape = () if self.policy.discrete else tuple(self.policy.action_space.shape)
        act_dtype = np.int64 if self.policy.discrete else np.float32
        L = self.max_len
        obs_buf = np.zeros((n, L + 1, obs_dim), np.float32)
        act_buf = np.zeros((n, L, *act_shape), act_dtype)
        rew_buf = np.zeros((n, L), np.float32)
        est_buf = np.zeros((n, L, F), np.float32)
        ctx_raw = np.zeros((n, F), np.float64)
        ctx_norm = np.zeros((n, F), np.float32)
        seeds = np.zeros(n, np.int64)
        episode_of = np.full(n, -1, np.int64)
        cap = np.zeros(n, np.int64)
        t = np.zeros(n, np.int64)
        active = np.zeros(n, bool)
        provider = None if use_true else EstimatorProvider(self.model, self.ident.layout, n)
        unreserved = int(budget)
        next_episode = 0
        pending: list[Trajectory] = []
        ids: list[str] = []
        new = steps_total = 0
        obs = np.zeros((n, obs_dim), np.float32)
        tc: int | None = None  # the common step of all copies, when every copy is active at it

        def start(mask: np.ndarray) -> None:
            nonlocal unreserved, next_episode, obs, tc
            idx = []
            for i in np.flatnonzero(mask):
                if unreserved <= 0:
                    break
                c = min(L, unreserved)
                unreserved -= c
                cap[i], t[i], active[i] = c, 0, True
                episode_of[i] = next_episode
                next_episode += 1
                ctx_raw[i] = self.train_contexts[rng.integers(len(self.train_contexts))]
                seeds[i] = int(rng.integers(0, 2**31 - 1))
                idx.append(i)
            m = np.zeros(n, bool)
            m[idx] = True
            if idx:
                set_contexts(self.venv, [dict(zip(self.features, ctx_raw[i])) for i in idx], idx)
                ctx_norm[idx] = normalise(self.spec, self.features, ctx_raw[idx])
            # Copies left without budget are reset too (and stay idle): a finished copy may not be
            # stepped again before its reset. Their seed is irrelevant: nothing of them is recorded.
            seed_list = [int(seeds[i]) if m[i] else None for i in range(n)]
            o, _ = self.venv.reset(seed=seed_list, options={"reset_mask": np.asarray(mask, bool)})
            obs[m] = np.asarray(o, np.float32).reshape(n, obs_dim)[m]
            obs_buf[m, 0] = obs[m]
            if provider is not None:
                provider.reset(m, obs)
            # every copy active at the same step (Pendulum's copies always are): the loop below
            # writes its buffers through slices at that step instead of gathering rows
            tc = int(t[0]) if active.all() and bool((t == t[0]).all()) else None

        def finish(i: int, terminated: bool) -> None:
            nonlocal unreserved, new
            T = int(t[i])
            unreserved += int(cap[i]) - T
            active[i] = False
            traj = Trajectory(
                run_id=cfg.run_id, round=round_, actor=cfg.actor, episode=int(episode_of[i]),
                weights_version=0 if use_true else self.version, env=cfg.env, features=self.features,
                context=ctx_raw[i].copy(), seed=int(seeds[i]),
                observations=obs_buf[i, :T + 1].copy(), actions=act_buf[i, :T].copy(),
                rewards=rew_buf[i, :T].copy(), terminated=bool(terminated), truncated=not terminated,
                context_estimates=est_buf[i, :T].copy())
            pending.append(traj)
            ids.append(traj.id)
            if not store:
                return
            if len(pending) >= cfg.write_batch:
                new += self.store.add(pending)
                pending.clear()

        every = np.arange(n)
        start(np.ones(n, bool))
        while active.any():
            feed = ctx_norm if use_true else provider.estimate(obs)
            if active.all():  # most steps: no gathering of the active rows
                a = every
                actions = self.policy.act(obs, feed, deterministic=cfg.deterministic, rng=rng)
                act_a, feed_a = actions, feed
            else:
                a = np.flatnonzero(active)
                # the policy (the costliest network) acts for the active copies only; idle ones get 0
                actions = np.zeros((n, *act_shape), act_dtype)
                actions[a] = self.policy.act(obs[a], feed[a], deterministic=cfg.deterministic, rng=rng)
                act_a, feed_a = actions[a], feed[a]
            if provider is not None:
                provider.observe(actions)
            if tc is not None:  # the same writes as below, as slices
                act_buf[:, tc] = act_a
                est_buf[:, tc] = feed_a
                nobs, rew, term, trunc = self._step(a, actions, obs)
                rew_buf[:, tc] = rew
                t += 1
                tc += 1
                obs_buf[:, tc] = nobs
            else:
                ti = t[a]
                act_buf[a, ti] = act_a
                est_buf[a, ti] = feed_a
                nobs, rew, term, trunc = self._step(a, actions, obs)
                rew_buf[a, ti] = np.asarray(rew, np.float32)[a]
                t[a] += 1
                obs_buf[a, t[a]] = nobs[a]
            steps_total += len(a)
            obs = nobs
            term = np.asarray(term, bool)
            done = active & (term | np.asarray(trunc, bool) | (t >= cap))
            for i in np.flatnonzero(done):
                finish(int(i), bool(term[i]))
            if done.any():
                start(done)
        if pending and store:
            new += self.store.add(pending)
        return CollectReport(actor=cfg.actor, round=round_, weights_version=0 if use_true else self.version,
                             trajectories=len(ids), steps=steps_total, new_trajectories=new,
                             seconds=time.perf_counter() - t0, ids=ids, kept=[] if store else pending)

    def evaluate_estimator(self, version: int, contexts: np.ndarray, seed_ids: np.ndarray, episodes: int,
                           seed: int, max_steps: int | None = None) -> np.ndarray:
        """J_pi (mean deterministic return) per context row with the estimator of ``version``.

        ``seed_ids`` are the rows' context indices within their evaluation sets, so that a share of
        a set evaluated here starts from the same initial states as J* did.
        """
        from ..evaluate import evaluate_returns

        self.pull_weights(version)
        layout = self.ident.layout
        return evaluate_returns(self.policy, np.asarray(contexts, np.float64),
                                lambda c: EstimatorProvider(self.model, layout, len(c)), episodes, seed,
                                max_steps=max_steps, seed_ids=np.asarray(seed_ids, np.int64))

    def _step(self, active_idx: np.ndarray, actions: np.ndarray, obs: np.ndarray):
        """Step the copies in ``active_idx``; idle copies (no budget left) are not stepped.

        gymnasium copies are stepped one by one (what ``SyncVectorEnv.step`` does inside, minus the
        idle ones); a Brax or NumPy batch is stepped whole (one call either way: an idle copy's
        results are ignored, and it is reset before it records again).
        """
        n = self.cfg.num_envs
        if not steps_one_by_one(self.venv):
            o, r, te, tr, _ = self.venv.step(actions)
            return np.asarray(o, np.float32).reshape(n, -1), np.asarray(r), np.asarray(te, bool), np.asarray(tr, bool)
        nobs = obs.copy()
        rew = np.zeros(n, np.float64)
        term = np.zeros(n, bool)
        trunc = np.zeros(n, bool)
        envs = self.venv.envs
        for i in active_idx:
            o, r, te, tr, _ = envs[i].step(actions[i])
            nobs[i] = o
            rew[i], term[i], trunc[i] = r, te, tr
        return nobs, rew, term, trunc

    def close(self) -> None:
        try:
            self.venv.close()
        finally:
            if self.client is not None:
                self.client.close()
