"""``forgetful bench``: figures measured side by side in one process run, on the same cores.

Every figure is a ratio against a baseline measured in the same call:

* rollout: env steps/s of the real rollout actors (policy + estimator in the loop, trajectories
  written to a real Redis) against (a) the raw environment stepped with random actions in the same
  vectorised layout (the physical limit) and (b) a naive loop that steps one environment and calls
  the policy and the estimator once per step (the reference implementation's structure).
  Beside them, the ceilings those ratios can reach: the networks alone on the same batch (and their
  matrix products alone, the arithmetic floor of acting), and for MuJoCo the physics alone
  (``mj_step`` without gymnasium); an actor must at least step the env *and* run its networks, so
  its ratio against raw stepping is at most raw_time / (raw_time + network_time). The 2-actor
  figure comes with the cores' own 2-process scaling of raw stepping, timed in the same
  repetitions (shared vCPUs need not give a second process a whole core).
* learner: each estimator's training samples/s (``estimator.fused``) against the eager PyTorch
  loop on the same model, minibatches and Adam, and against the arithmetic ceiling (3x the forward's
  multiply-accumulates at the rate this core reaches on the same matrix products); beside it,
  ``train_round`` against a bare loop.
* store: trajectory ingest against raw redis-py pipelined SETs of the same bytes; deletion time.
* run: the default demo experiment end to end, split by phase.

It lives in the runtime because the multi-actor figures use the real Ray actors.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

MUJOCO_ENV = "halfcheetah"
#: env copies per rollout actor in the rollout figures (and their raw baseline), and the step budget
#: (full, quick) of one measurement. Every copy runs whole episodes (200 steps for Pendulum, 1000
#: for HalfCheetah) and an episode reserves its steps when it starts, so a share below copies x
#: episode length leaves copies idle: the full budgets are whole multiples of
#: 2 actors x copies x episode length, so that 1 and 2 actors both run full batches throughout
#: (Pendulum's is 8 of them: at ~300k steps/s a shorter window is mostly Ray call latency and noise).
LAYOUT = {"pendulum": (128, 409_600, 8_000), "halfcheetah": (32, 64_000, 2_000)}
BENCH_FEATURES = {"pendulum": ("g",), "halfcheetah": ("mass_torso", "friction")}


def _policy_dir(env: str, features: tuple[str, ...], work: Path) -> Path:
    """The shipped policy, or (for an environment without one) a minimally trained artifact.

    Inference cost does not depend on how well a network was trained, so a tiny training run is an
    honest stand-in for the speed figures.
    """
    from ..errors import ForgetfulError
    from ..policy import PolicyConfig, shipped_policy_dir, train_policy

    try:
        return shipped_policy_dir(env, features)
    except ForgetfulError:
        out = work / f"policy-{env}"
        if not (out / "manifest.json").exists():
            # one validation, at the end, on one context (the default 20 of them on 8 contexts
            # were most of this stand-in's time: 1000-step HalfCheetah episodes)
            train_policy(PolicyConfig(env=env, features=features, out=out, steps=300, n_eval_sets=1,
                                      eval_set_size=1, eval_episodes=1, baselines=False, progress=False,
                                      val_every=300, val_contexts=1,
                                      overrides={"learning_starts": 100} if env != "pendulum" else None))
        return out


def _setup_run(env: str, features: tuple[str, ...], arch: str, pdir: Path, url: str, run_id: str,
               num_envs: int):
    """A store with a schema and a published estimator version 1, so round 2 runs the estimator."""
    import torch

    from ..estimator.models import build
    from ..estimator.table import WeightsTable
    from ..estimator.weights import serialise
    from ..policy import UniversalPolicy
    from ..rollout.worker import WorkerConfig, estimator_identity
    from ..store import TrajectorySchema, TrajectoryStore, connect

    pol = UniversalPolicy.load(pdir)
    client, _ = connect(url)
    store = TrajectoryStore(client, run_id, seed=0)
    store.drop()
    store.declare_schema(TrajectorySchema(env, features, (pol.state_dim,), "float32",
                                          () if pol.discrete else tuple(pol.action_space.shape),
                                          "int64" if pol.discrete else "float32"))
    ident = estimator_identity(run_id, env, features, arch, 4, pol)
    torch.manual_seed(0)
    model = build(ident.spec)
    table = WeightsTable(store)
    for v in range(1, 7):  # rounds up to 7 can run with "the previous version"
        m, b = serialise(model, ident, v, v)
        table.publish(v, m, b)
    cfgs = [WorkerConfig(run_id=run_id, actor=a, env=env, features=features, policy_dir=str(pdir),
                         estimator=arch, num_envs=num_envs, seed=0) for a in range(2)]
    return pol, client, store, ident, cfgs


def _raw_venv(env: str, num_envs: int, seed: int = 0, gymnasium_copies: bool = False):
    """The vectorised layout the workers use, reset; ``gymnasium_copies`` asks for gymnasium's own
    copies in a ``SyncVectorEnv`` where ``make_vec`` would give a NumPy batch (Pendulum, Acrobot,
    MountainCar): the layout the reference steps, for comparison."""
    from ..envs import make_vec

    kw = {"gymnasium_copies": True} if gymnasium_copies else {}
    venv = make_vec(env, [None] * num_envs, seed=seed, **kw)
    venv.action_space.seed(seed)
    venv.reset(seed=seed)
    return venv


def _raw_run(venv, num_envs: int, steps: int = 0, seconds: float | None = None) -> tuple[int, float]:
    """Random-action stepping (resets included) for ``steps`` steps or ``seconds``: (steps, seconds)."""
    done_any = np.zeros(num_envs, bool)
    n = 0
    t0 = time.perf_counter()
    end = t0 + seconds if seconds is not None else None
    while (time.perf_counter() < end) if end is not None else (n < steps):
        if done_any.any():
            venv.reset(options={"reset_mask": done_any})
        _, _, term, trunc, _ = venv.step(venv.action_space.sample())
        done_any = np.asarray(term, bool) | np.asarray(trunc, bool)
        n += num_envs
    return n, time.perf_counter() - t0


def _raw_steps(env: str, num_envs: int, seconds: float, seed: int = 0, gymnasium_copies: bool = False) -> float:
    """Steps/s of random-action stepping in the workers' layout; construction and a short warm-up
    are outside the timed window."""
    venv = _raw_venv(env, num_envs, seed, gymnasium_copies)
    _raw_run(venv, num_envs, steps=num_envs * 4)
    n, dt = _raw_run(venv, num_envs, seconds=seconds)
    venv.close()
    return n / dt


def _raw_worker(env: str, num_envs: int, seconds: float, seed: int, barrier, queue) -> None:
    """One process of the 2-process raw figure: build and warm up, wait for the other, step.

    The barrier excludes process start-up and env construction and makes the two really run side
    by side; ``queue`` receives ``(steps, start, end)``.
    """
    import torch

    torch.set_num_threads(1)
    venv = _raw_venv(env, num_envs, seed)
    _raw_run(venv, num_envs, steps=num_envs * 4)  # warm-up: first allocations
    barrier.wait()
    t0 = time.time()
    n, dt = _raw_run(venv, num_envs, seconds=seconds)
    venv.close()
    queue.put((int(n), t0, t0 + dt))


def _raw_two_processes(env: str, num_envs: int, seconds: float) -> float:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_raw_worker, args=(env, num_envs, seconds, s, barrier, queue)) for s in (0, 1)]
    for p in procs:
        p.start()
    parts = [queue.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    # both processes' steps over the span from the first start to the last end
    return sum(p[0] for p in parts) / (max(p[2] for p in parts) - min(p[1] for p in parts))


def _inference_steps(pol, ident, num_envs: int, steps: int) -> float:
    """Steps/s if an actor did nothing but run the estimator and the policy on its batch."""
    from ..estimator.models import build
    from ..estimator.online import EstimatorProvider

    model = build(ident.spec)
    prov = EstimatorProvider(model, ident.layout, num_envs)
    obs = np.zeros((num_envs, ident.layout.obs_dim), np.float32)
    prov.reset(np.ones(num_envs, bool), obs)
    rng = np.random.default_rng(0)
    n = 0
    t0 = time.perf_counter()
    while n < steps:
        a = pol.act(obs, prov.estimate(obs), deterministic=False, rng=rng)
        prov.observe(a)
        n += num_envs
    return n / (time.perf_counter() - t0)


def _linear_layers(pol, ident) -> list | None:
    """The ``nn.Linear`` layers an acting step runs (the policy's, then the estimator's), or None
    where the policy is not a plain MLP (its arithmetic is then not a list of matrix products)."""
    from ..estimator.models import MLPEstimator, build
    from ..inference import MLPForward

    fast = getattr(pol._net, "_fast", None)
    est = build(ident.spec)
    if not isinstance(fast, MLPForward) or not isinstance(est, MLPEstimator):
        return None
    return fast.linears + MLPForward.of(est.net).linears


def _timed(fn, steps_per_call: int, seconds: float, calls_per_check: int = 1) -> float:
    """Steps/s of calling ``fn`` (``steps_per_call`` env steps a call) for ``seconds``; the clock
    is read every ``calls_per_check`` calls."""
    n = 0
    t0 = time.perf_counter()
    end = t0 + seconds
    while time.perf_counter() < end:
        for _ in range(calls_per_check):
            fn()
        n += steps_per_call * calls_per_check
    return n / (time.perf_counter() - t0)


def _matmul_steps(layers: list, num_envs: int, seconds: float) -> float:
    """Steps/s if an acting step were nothing but its networks' matrix products (``F.linear`` of
    every layer on a batch of ``num_envs`` rows, float32, one thread): the arithmetic floor of
    acting on this core, with no activation, no env, no Python around it."""
    import torch
    import torch.nn.functional as F

    gen = torch.Generator().manual_seed(0)
    pairs = [(torch.randn(num_envs, lin.in_features, generator=gen), lin) for lin in layers]

    def products() -> None:
        for x, lin in pairs:
            F.linear(x, lin.weight, lin.bias)

    with torch.inference_mode():
        products()  # warm-up
        return _timed(products, num_envs, seconds)


def _physics_steps(env: str, num_envs: int, seconds: float) -> float | None:
    """Steps/s of MuJoCo's own ``mj_step`` (``frame_skip`` substeps per env step) on each copy's
    model with random controls: the physics alone, without gymnasium's Python around it. None for
    an environment that is not a gymnasium MuJoCo env."""
    import mujoco

    venv = _raw_venv(env, num_envs)
    try:
        copies = [e.unwrapped for e in getattr(venv, "envs", [])]
        if not copies or not all(hasattr(u, "model") and hasattr(u, "frame_skip") for u in copies):
            return None
        rng = np.random.default_rng(0)
        lo, hi = copies[0].model.actuator_ctrlrange.T
        # random controls drawn beforehand (64 steps' worth, cycled) so that drawing them is not timed
        ctrls = rng.uniform(lo, hi, size=(64, len(copies), len(lo)))
        sims = [(u.model, u.data, int(u.frame_skip)) for u in copies]
        t = 0

        def step_all() -> None:
            nonlocal t
            for (m, d, fs), c in zip(sims, ctrls[t % 64]):
                d.ctrl[:] = c
                mujoco.mj_step(m, d, nstep=fs)
            t += 1

        step_all()  # warm-up
        return _timed(step_all, num_envs, seconds)
    finally:
        venv.close()


def _naive_steps(pol, ident, env: str, seconds: float, warmup: int = 200) -> float:
    """One environment; the policy and the estimator called once per step (batch 1). ``warmup``
    steps (first calls, allocations) run before the timed window of ``seconds``."""
    from ..envs import make
    from ..estimator.models import build
    from ..estimator.online import EstimatorProvider

    e = make(env, seed=0)
    model = build(ident.spec)
    prov = EstimatorProvider(model, ident.layout, 1)
    rng = np.random.default_rng(0)
    obs, _ = e.reset(seed=0)
    prov.reset(np.array([True]), obs[None])
    episode: list = []

    def step() -> None:
        nonlocal obs, episode
        o = np.asarray(obs, np.float32)[None]
        a = pol.act(o, prov.estimate(o), deterministic=False, rng=rng)
        prov.observe(a)
        obs, r, term, trunc, _ = e.step(a[0])
        episode.append((obs, a[0], r))  # what the reference keeps per step
        if term or trunc:
            obs, _ = e.reset()
            prov.reset(np.array([True]), np.asarray(obs, np.float32)[None])
            episode = []

    for _ in range(warmup):
        step()
    rate = _timed(step, 1, seconds, calls_per_check=64)
    e.close()
    return rate


#: repetitions of the paired rollout-vs-ceiling measurement in a full ``bench rollout`` (quick: 1)
ROLLOUT_REPS = 5


def bench_rollout(quick: bool = False, envs: tuple[str, ...] = ("pendulum", MUJOCO_ENV),
                  arch: str = "mlp-narrow") -> dict:
    import ray
    import torch

    from ..envs import get_spec
    from ..rollout.worker import RolloutWorker, split_budget
    from ..store import EmbeddedRedis

    torch.set_num_threads(1)
    out: dict = {"arch": arch, "per_env": {}}
    work = Path(tempfile.mkdtemp(prefix="fg-bench-"))
    with EmbeddedRedis(tcp=True) as server:
        owns = not ray.is_initialized()
        if owns:
            ray.init(num_cpus=max(2, os.cpu_count() or 2), include_dashboard=False, log_to_driver=False,
                     _temp_dir=os.environ.get("RAY_TMPDIR") or None)
        try:
            for env in envs:
                try:
                    feats = get_spec(env).resolve_features(BENCH_FEATURES.get(env) or get_spec(env).feature_names)
                    pdir = _policy_dir(env, feats, work)
                except Exception as exc:  # a policy for this env cannot be had: say so, not a number
                    out["per_env"][env] = {"error": str(exc)}
                    continue
                num_envs, full, small = LAYOUT.get(env, (32, 32_000, 2_000))
                budget = small if quick else full
                pol, client, store, ident, cfgs = _setup_run(env, feats, arch, pdir, server.url, f"bench-{env}",
                                                             num_envs)
                res: dict = {"features": list(feats), "num_envs_per_actor": num_envs, "budget": budget}
                # (a) raw random-action stepping, same layout: 1 process and 2 processes in
                # parallel, both in the paired repetitions below
                secs = 0.5 if quick else 3.0
                if env == "pendulum":  # gymnasium's Pendulum copies stepped one by one, for comparison
                    res["raw_gymnasium_copies_steps_per_second_1"] = _raw_steps(env, num_envs, secs,
                                                                                gymnasium_copies=True)
                # the networks' matrix products alone (the arithmetic floor of acting; the networks
                # as called, policy + estimator on the same batch: in the paired repetitions below)
                layers = _linear_layers(pol, ident)
                if layers is not None:
                    res["matmul_only_steps_per_second_1"] = _matmul_steps(layers, num_envs, secs)
                    res["macs_per_step"] = int(sum(lin.in_features * lin.out_features for lin in layers))
                physics = _physics_steps(env, num_envs, secs)
                if physics is not None:
                    res["physics_only_steps_per_second_1"] = physics
                # (b) naive loop
                res["naive_steps_per_second"] = _naive_steps(pol, ident, env, secs)
                # The real rollout actors (an estimator version in the loop), 1 then 2 of them,
                # alternated with the ceiling's two parts (raw stepping, the networks alone) and
                # with raw stepping in 2 processes in ROLLOUT_REPS repetitions: each repetition
                # gives its own 1-actor-vs-ceiling and 2-vs-1 ratios, and the machine's own
                # 2-process scaling of raw stepping, from windows seconds apart; the headline
                # figures are their medians (on these shared cores one unpaired window can land in
                # a burst of load).
                Remote = ray.remote(num_cpus=1)(RolloutWorker)
                train_ctx = pol.train_contexts().values
                actors = [Remote.remote(c, server.url, train_ctx) for c in cfgs[:2]]
                ray.get([a.ready.remote() for a in actors])
                ray.get([a.collect.remote(2, 200) for a in actors])  # warm-up (imports, first batches)

                def rollout(k: int) -> float:
                    t0 = time.perf_counter()
                    reps = ray.get([a.collect.remote(3 + k, s) for a, s in zip(actors[:k], split_budget(budget, k))])
                    return sum(r.steps for r in reps) / (time.perf_counter() - t0)

                paired: dict[str, list[float]] = {k: [] for k in ("raw_1", "raw_2", "inference_1", "actors_1",
                                                                  "actors_2")}
                for rep in range(1 if quick else ROLLOUT_REPS):
                    parts = [("raw_1", lambda: _raw_steps(env, num_envs, secs)),
                             ("raw_2", lambda: _raw_two_processes(env, num_envs, secs)),
                             ("inference_1", lambda: _inference_steps(pol, ident, num_envs, budget)),
                             ("actors_1", lambda: rollout(1)), ("actors_2", lambda: rollout(2))]
                    for key, fn in (parts if rep % 2 == 0 else parts[::-1]):
                        paired[key].append(fn())
                for a in actors:
                    ray.kill(a)
                r1 = np.array(paired["actors_1"])
                ceiling = 1.0 / (1.0 + np.array(paired["raw_1"]) / np.array(paired["inference_1"]))
                res["paired_reps"] = len(r1)
                res["ratio_1_actor_vs_ceiling_reps"] = (r1 / np.array(paired["raw_1"]) / ceiling).round(3).tolist()
                res["scaling_2_vs_1_reps"] = (np.array(paired["actors_2"]) / r1).round(3).tolist()
                # what two processes of plain stepping get over one on these cores, in the same
                # repetitions: the reference for the actors' 2-vs-1 (shared vCPUs need not give 2x)
                raw_scaling = np.array(paired["raw_2"]) / np.array(paired["raw_1"])
                res["raw_scaling_2_vs_1_reps"] = raw_scaling.round(3).tolist()
                res["raw_scaling_2_vs_1"] = float(np.median(raw_scaling))
                res["scaling_2_vs_1_vs_raw_scaling"] = float(np.median(np.array(paired["actors_2"]) / r1 / raw_scaling))
                res["raw_steps_per_second_1"] = float(np.median(paired["raw_1"]))
                res["raw_steps_per_second_2"] = float(np.median(paired["raw_2"]))
                res["inference_only_steps_per_second_1"] = float(np.median(paired["inference_1"]))
                res["steps_per_second_1"] = float(np.median(r1))
                res["steps_per_second_2"] = float(np.median(paired["actors_2"]))
                res["scaling_2_vs_1"] = float(np.median(res["scaling_2_vs_1_reps"]))
                best = max((1, 2), key=lambda k: res[f"steps_per_second_{k}"])
                res["best_actors"] = best
                res["steps_per_second"] = res[f"steps_per_second_{best}"]
                res["raw_steps_per_second"] = res[f"raw_steps_per_second_{best}"]
                res["ratio_vs_raw"] = res["steps_per_second"] / res["raw_steps_per_second"]
                res["ratio_vs_naive"] = res["steps_per_second"] / res["naive_steps_per_second"]
                res["ratio_1_actor_vs_inference_only"] = (res["steps_per_second_1"]
                                                          / res["inference_only_steps_per_second_1"])
                # Ceilings: an actor that did nothing but step the env and run the networks (or
                # only their matrix products) takes the sum of the two times per step, so its ratio
                # against raw stepping is at most raw_time / (raw_time + network_time). Two actors
                # scale both sides alike, so the 1-process ceiling holds for any actor count.
                raw1 = res["raw_steps_per_second_1"]
                for src, dst in (("inference_only_steps_per_second_1", "ceiling_ratio_vs_raw"),
                                 ("matmul_only_steps_per_second_1", "matmul_ceiling_ratio_vs_raw")):
                    if src in res:
                        res[dst] = 1.0 / (1.0 + raw1 / res[src])
                res["ratio_1_actor_vs_ceiling"] = float(np.median(res["ratio_1_actor_vs_ceiling_reps"]))
                if physics is not None:
                    # against the naive loop, with 2 cores: at most twice the physics alone, and at
                    # most twice (physics + networks) for an actor that steps MuJoCo with no gymnasium
                    naive = res["naive_steps_per_second"]
                    inf1 = res["inference_only_steps_per_second_1"]
                    res["physics_ceiling_ratio_vs_naive_2"] = 2 * physics / naive
                    res["physics_networks_ceiling_ratio_vs_naive_2"] = 2 / (1 / physics + 1 / inf1) / naive
                if "raw_gymnasium_copies_steps_per_second_1" in res:
                    res["ratio_1_actor_vs_raw_gymnasium_copies"] = (
                        res["steps_per_second_1"] / res["raw_gymnasium_copies_steps_per_second_1"])
                store.drop()
                client.close()
                out["per_env"][env] = res
        finally:
            if owns:
                ray.shutdown()
    p = out["per_env"].get("pendulum", {})
    for k in ("steps_per_second", "raw_steps_per_second", "naive_steps_per_second", "ratio_vs_raw",
              "ratio_vs_naive", "best_actors", "scaling_2_vs_1", "raw_scaling_2_vs_1",
              "scaling_2_vs_1_vs_raw_scaling", "inference_only_steps_per_second_1",
              "raw_gymnasium_copies_steps_per_second_1", "ceiling_ratio_vs_raw", "matmul_ceiling_ratio_vs_raw",
              "matmul_only_steps_per_second_1", "ratio_1_actor_vs_ceiling"):
        if k in p:
            out[k] = p[k]
    return out


#: minibatch of each estimator in the learner figures: the authors' protocols (64 windows for the
#: MLPs; 2 trajectories of 200 steps for the recurrent models)
LEARNER_BATCH = {"mlp-wide": 64, "mlp-narrow": 64, "lstm": 2, "gru": 2}
#: Adam steps of one timed call (full, quick): one authors' MLP round; 100 recurrent steps
LEARNER_STEPS = {"mlp": (200, 128), "rnn": (100, 16)}


def _learner_case(arch: str, quick: bool, rng) -> tuple:
    """(model, recurrent, data, batches, samples) of one estimator's learner figure: pendulum's
    history window (19 inputs), one context feature, minibatches drawn without replacement."""
    import torch

    from ..estimator.models import EstimatorSpec, build

    spec = EstimatorSpec(arch, 19, 1)
    torch.manual_seed(0)
    model = build(spec)
    steps = LEARNER_STEPS["rnn" if spec.recurrent else "mlp"][1 if quick else 0]
    B = LEARNER_BATCH[arch]
    n_traj, T = 100, 200
    y = rng.uniform(0.5, 1.5, size=(n_traj, 1)).astype(np.float32)
    x = rng.normal(size=(n_traj, T, 19)).astype(np.float32)
    if spec.recurrent:
        m = np.ones((n_traj, T), np.float32)
        order = np.concatenate([rng.permutation(n_traj) for _ in range(-(-steps * B // n_traj))])
        batches = order[:steps * B].reshape(steps, B)
        return model, True, (x, y, m), batches, steps * B * T
    X, Y = x.reshape(-1, 19), np.repeat(y, T, axis=0)
    batches = rng.permutation(len(X))[:steps * B].reshape(steps, B)
    return model, False, (X, Y), batches, steps * B


def _run(trainer, recurrent: bool, data: tuple, batches) -> None:
    if recurrent:
        trainer.run_seq(*data, batches)
    else:
        trainer.run_mlp(*data, batches)


def _eager_profile(model, recurrent: bool, data: tuple, batches, steps: int) -> dict:
    """Milliseconds per step of the eager loop's three parts (forward + loss, zero_grad + backward,
    Adam step), each timed on its own over ``steps`` steps: where the eager loop's time goes."""
    import copy

    import torch

    m = copy.deepcopy(model)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    parts = np.zeros(3)
    tensors = [torch.from_numpy(a) for a in data]
    for k in range(steps + 2):  # the first two are warm-up
        i = torch.from_numpy(np.asarray(batches[k % len(batches)]))
        t0 = time.perf_counter()
        if recurrent:
            x, y, mk = (t[i] for t in tensors)
            loss = ((((m(x) - y[:, None, :]) ** 2).mean(-1)) * mk).sum() / mk.sum()
        else:
            loss = torch.nn.functional.mse_loss(m(tensors[0][i]), tensors[1][i])
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        if k >= 2:
            parts += (t1 - t0, t2 - t1, t3 - t2)
    ms = parts / steps * 1e3
    return {"forward_loss": float(ms[0]), "backward": float(ms[1]), "adam_step": float(ms[2]),
            "total": float(ms.sum())}


def _learner_products(model, recurrent: bool) -> list[tuple[int, int]]:
    """(in, out) of every weight matrix one training sample passes through (for a recurrent model,
    its input, recurrent and head matrices at every time step)."""
    import torch

    if not recurrent:
        return [(lin.in_features, lin.out_features) for lin in model.net if isinstance(lin, torch.nn.Linear)]
    rnn, head = model.rnn, model.head
    g = rnn.weight_ih_l0.shape[0]
    return [(rnn.input_size, g), (rnn.hidden_size, g), (head.in_features, head.out_features)]


def _learner_ceiling(model, recurrent: bool, seconds: float, rows: int = 4096) -> dict:
    """The arithmetic ceiling of training: forward + backward cost about 3x the forward's
    multiply-accumulates, at the rate this core reaches on the same matrix products: ``F.linear``
    of every weight matrix a sample passes through, float32, one thread, timed now, on ``rows``
    rows per call so that the rate is the arithmetic's and not the per-call overhead's (at a
    minibatch of 64 rows the call overhead of these small layers dominates). For a recurrent
    model the time steps are counted as rows, as if they did not depend on each other, so its
    ceiling is an upper bound that ignores the recurrence and the gate arithmetic."""
    import torch
    import torch.nn.functional as F

    gen = torch.Generator().manual_seed(0)
    shapes = _learner_products(model, recurrent)
    pairs = [(torch.randn(rows, i, generator=gen), torch.randn(o, i, generator=gen), torch.randn(o, generator=gen))
             for i, o in shapes]

    def products() -> None:
        for x, w, b in pairs:
            F.linear(x, w, b)

    with torch.inference_mode():
        products()  # warm-up
        rate = _timed(products, rows, seconds)  # rows per second
    macs = int(sum(i * o for i, o in shapes))
    return {"macs_per_sample": macs, "gmacs_per_second": rate * macs / 1e9,
            "ceiling_samples_per_second": rate / 3.0}


def _train_round_vs_bare(quick: bool) -> dict:
    """``train_round`` (mlp-narrow) against a bare eager loop on the same model, batch and data."""
    import torch

    from ..estimator.features import HistoryLayout
    from ..estimator.models import EstimatorSpec, build
    from ..estimator.training import TrainConfig, make_example, train_round

    rng = np.random.default_rng(0)
    layout = HistoryLayout(3, 1, 4, False)
    n_traj = 50 if quick else 400
    exs = [make_example(layout, rng.normal(size=(201, 3)).astype(np.float32),
                        rng.normal(size=(200, 1)).astype(np.float32), rng.uniform(0.5, 1.5, size=1))
           for _ in range(n_traj)]
    epochs, reps = (1, 3) if quick else (3, 5)
    cfg = TrainConfig.for_arch("mlp-narrow", max_epochs=epochs, min_epochs=epochs, patience=epochs, val_fraction=0.0)
    X = torch.from_numpy(np.concatenate([e.x for e in exs]))
    Y = torch.from_numpy(np.concatenate([np.broadcast_to(e.y, (len(e.x), 1)) for e in exs]).astype(np.float32))

    def ours() -> float:
        torch.manual_seed(0)
        return train_round(build(EstimatorSpec("mlp-narrow", layout.input_dim, 1)), False, exs, [], cfg,
                           0).samples_per_second

    def bare() -> float:
        torch.manual_seed(0)
        model = build(EstimatorSpec("mlp-narrow", layout.input_dim, 1))
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        gen = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        for _ in range(epochs):
            perm = torch.randperm(X.shape[0], generator=gen)
            for i in range(0, X.shape[0], cfg.batch_size):
                idx = perm[i:i + cfg.batch_size]
                loss = torch.nn.functional.mse_loss(model(X[idx]), Y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
        return X.shape[0] * epochs / (time.perf_counter() - t0)

    o, b = _alternate(ours, bare, reps)
    return {"train_round_samples_per_second": o, "bare_samples_per_second": b, "ratio_vs_bare": o / b}


def _alternate(first, second, reps: int) -> tuple[float, float]:
    """Medians of ``reps`` alternating calls of two rate functions (which goes first alternates too),
    after one warm-up call of each, so that a burst of load on the shared machine does not land on
    one side only."""
    first(), second()
    a, b = [], []
    for r in range(reps):
        if r % 2:
            b.append(second())
            a.append(first())
        else:
            a.append(first())
            b.append(second())
    return float(np.median(a)), float(np.median(b))


#: recurrent models trained together in the group figure (several runs' estimators in one call)
GROUP_RUNS = 4


def _group_figures(model, data: tuple, batches, samples: int, eager_rate, reps: int) -> dict:
    """``GROUP_RUNS`` copies of a recurrent estimator (as if of as many runs, each with its own
    minibatches) trained together by ``fused.GroupTrainer``, against the eager loop training one."""
    import copy

    from ..estimator.fused import GroupTrainer

    rng = np.random.default_rng(1)
    group = GroupTrainer([copy.deepcopy(model) for _ in range(GROUP_RUNS)], True)
    own = [batches] + [rng.permutation(batches.reshape(-1)).reshape(batches.shape) for _ in range(GROUP_RUNS - 1)]

    def timed() -> float:
        t0 = time.perf_counter()
        group.run_seq([data] * GROUP_RUNS, own)
        return GROUP_RUNS * samples / (time.perf_counter() - t0)

    g, e = _alternate(timed, eager_rate, reps)
    return {"group_runs": GROUP_RUNS, "group_samples_per_second": g, "group_eager_samples_per_second": e,
            "group_ratio_vs_eager": g / e}


#: the adaptive figure: alphas of the candidate set, and its fixed steps per candidate (full, quick)
ADAPTIVE_ALPHAS = (0.5, 0.8, 0.9, 1.0)
ADAPTIVE_STEPS = {"mlp-narrow": (200, 16), "lstm": (200, 16)}


def _adaptive_candidates(quick: bool) -> dict:
    """The adaptive rule's training phase: one candidate per alpha of ``ADAPTIVE_ALPHAS`` trained
    from the same start on nested survivor sets (fixed steps), one by one (``train_round`` each,
    what ``learner/adaptive.py`` did before for every estimator) against together (``train_rounds_together``, one
    compiled call per chunk for all); seconds per round, median of alternating repetitions. (The
    rule groups only recurrent candidates; the MLP figure is the measurement behind that.)"""
    import torch

    from ..estimator.features import HistoryLayout
    from ..estimator.models import EstimatorSpec, build
    from ..estimator.training import TrainConfig, make_example, train_round, train_rounds_together

    rng = np.random.default_rng(0)
    layout = HistoryLayout(3, 1, 4, False)
    pool = [make_example(layout, rng.normal(size=(201, 3)).astype(np.float32),
                         rng.normal(size=(200, 1)).astype(np.float32), rng.uniform(0.5, 1.5, size=1))
            for _ in range(100)]
    out: dict = {}
    for arch, (full, short) in ADAPTIVE_STEPS.items():
        spec = EstimatorSpec(arch, layout.input_dim, 1)
        torch.manual_seed(0)
        start = build(spec).state_dict()
        trains = [pool[:int(round(a * len(pool)))] for a in ADAPTIVE_ALPHAS]
        cfg = TrainConfig.for_run("fixed-steps", arch, steps=short if quick else full)

        def models() -> list:
            ms = [build(spec) for _ in trains]
            for m in ms:
                m.load_state_dict(start)
            return ms

        def one_by_one() -> float:
            ms, t0 = models(), time.perf_counter()
            backend = {train_round(m, spec.recurrent, t, [], cfg, round_seed=1).backend for m, t in zip(ms, trains)}
            out.setdefault(arch, {})["one_by_one_backend"] = backend.pop()
            return 1.0 / (time.perf_counter() - t0)

        def together() -> float:
            ms, t0 = models(), time.perf_counter()
            reps = train_rounds_together(ms, spec.recurrent, trains, [[] for _ in trains], cfg, round_seed=1)
            out.setdefault(arch, {})["together_backend"] = reps[0].backend
            return 1.0 / (time.perf_counter() - t0)

        t, o = _alternate(together, one_by_one, 3)
        out[arch].update({"candidates": len(trains), "steps_per_candidate": cfg.steps,
                          "batch_size": cfg.batch_size, "one_by_one_seconds": 1.0 / o,
                          "together_seconds": 1.0 / t, "speedup": t / o})
    return out


def bench_learner(quick: bool = False, archs: tuple[str, ...] = ("mlp-wide", "mlp-narrow", "lstm", "gru")) -> dict:
    """Each estimator's training steps (``estimator.fused``: the compiled loop, or the eager one
    where JAX is missing) against the eager PyTorch loop on the same model, minibatches and Adam,
    and against the arithmetic ceiling; all measured in this call. The top-level figures are
    mlp-narrow's (the demo's estimator)."""
    import copy

    import torch

    from ..estimator.fused import EagerTrainer, make_trainer

    torch.set_num_threads(1)
    reps = 3 if quick else 5
    per: dict = {}
    for arch in archs:
        rng = np.random.default_rng(0)
        model, recurrent, data, batches, samples = _learner_case(arch, quick, rng)
        eager = EagerTrainer(copy.deepcopy(model), recurrent)
        fast = make_trainer(copy.deepcopy(model), recurrent)

        def rate(trainer):
            def timed() -> float:
                t0 = time.perf_counter()
                _run(trainer, recurrent, data, batches)
                return samples / (time.perf_counter() - t0)
            return timed

        t0 = time.perf_counter()
        _run(fast, recurrent, data, batches)  # compiles (not timed below; _alternate warms up again)
        first_call = time.perf_counter() - t0
        f, e = _alternate(rate(fast), rate(eager), reps)
        ceiling = _learner_ceiling(model, recurrent, 0.3 if quick else 1.0)
        group = {}
        if recurrent and fast.backend == "jax":
            group = _group_figures(model, data, batches, samples, rate(eager), reps)
            # against the compiled loop training one (its rate from this call's alternation above)
            group["group_ratio_vs_compiled"] = group["group_samples_per_second"] / f
        per[arch] = {
            "backend": fast.backend, "batch_size": LEARNER_BATCH[arch], "steps_per_call": len(batches),
            "samples_per_call": samples, "repetitions": reps,
            "samples_per_second": f, "eager_samples_per_second": e, "ratio_vs_eager": f / e,
            **ceiling, "ratio_vs_ceiling": f / ceiling["ceiling_samples_per_second"],
            "eager_ratio_vs_ceiling": e / ceiling["ceiling_samples_per_second"],
            # the most any executor could gain over the eager loop here: a ratio_vs_eager target
            # above this one cannot be met on this core
            "ceiling_ratio_vs_eager": ceiling["ceiling_samples_per_second"] / e,
            "first_call_seconds": first_call,
            "eager_profile_ms_per_step": _eager_profile(model, recurrent, data, batches, 3 if quick else 20),
            **group,
        }
    out: dict = {"per_estimator": per}
    top = per.get("mlp-narrow") or next(iter(per.values()))
    for k in ("backend", "samples_per_second", "eager_samples_per_second", "ratio_vs_eager",
              "ceiling_samples_per_second", "ratio_vs_ceiling"):
        out[k] = top[k]
    out["train_round"] = _train_round_vs_bare(quick)
    out["adaptive_candidates"] = _adaptive_candidates(quick)
    if top["backend"] == "jax":
        out["first_round_seconds"] = _first_round_cold_vs_cached()
    return out


_FIRST_ROUND = """
import sys, time
import numpy as np
from forgetful.estimator.models import EstimatorSpec, build
from forgetful.estimator.training import Example, TrainConfig, train_round
rng = np.random.default_rng(0)
ex = [Example(rng.normal(size=(200, 23)).astype(np.float32), rng.normal(size=2).astype(np.float32)) for _ in range(50)]
t0 = time.perf_counter()
train_round(build(EstimatorSpec("mlp-narrow", 23, 2)), False, ex, [], TrainConfig.for_run("fixed-steps", "mlp-narrow"), 0)
print(time.perf_counter() - t0)
"""


def _first_round_cold_vs_cached() -> dict:
    """The first ``train_round`` (mlp-narrow, 200 fixed steps) of a fresh process with an empty
    compilation cache and then with the cache the first process filled: what a run's new learner
    process pays to compile, and what the persistent cache saves it."""
    import subprocess
    import sys

    with tempfile.TemporaryDirectory(prefix="fg-jax-cache-") as d:
        env = {**os.environ, "FORGETFUL_JAX_CACHE": d}
        got = [float(subprocess.run([sys.executable, "-c", _FIRST_ROUND], env=env, capture_output=True, text=True,
                                    check=True, timeout=600).stdout.split()[-1]) for _ in range(2)]
    return {"cold": got[0], "cached": got[1]}


def bench_store(quick: bool = False) -> dict:
    from ..store.bench import run_store_bench

    return run_store_bench(quick)


def bench_run(quick: bool = False) -> dict:
    """The default demo experiment end to end (``--quick``: 2 rounds x 4,000 steps, 10 contexts per set)."""
    from .config import RunConfig
    from .coordinator import Run

    cfg = RunConfig() if not quick else RunConfig(rounds=2, samples_per_round=4000, eval_contexts_per_set=10)
    out = Path(tempfile.mkdtemp(prefix="fg-bench-run-"))
    t0 = time.perf_counter()
    res = Run(cfg, out).execute()
    total = time.perf_counter() - t0
    d = {"seconds": total, **{k: float(v) for k, v in res["phase_seconds"].items()},
         "rounds": cfg.rounds, "samples_per_round": cfg.samples_per_round,
         "eval_contexts_per_set": res["eval_protocol"]["contexts_per_set"],
         "robustness_gap": res["robustness_gap"]["mean"], "baseline_gap": res["baseline"]["robustness_gap"]["mean"]}
    d["other"] = total - sum(float(v) for v in res["phase_seconds"].values())
    return d


PARTS = {"rollout": bench_rollout, "learner": bench_learner, "store": bench_store, "run": bench_run}


def parts_of(names: list[str]) -> list[str]:
    """The parts that ``names`` asks for, in PARTS order ("all": every part); an unknown name is a
    one-line error naming it."""
    from ..errors import ForgetfulError

    for n in names:
        if n not in (*PARTS, "all"):
            raise ForgetfulError(f"unknown benchmark {n!r}; valid: {', '.join(PARTS)}, all")
    return [k for k in PARTS if k in names or "all" in names]


def run_bench(parts: list[str], quick: bool) -> dict:
    return {k: PARTS[k](quick) for k in parts}
