"""Eight runs at once on one Redis: namespaces isolated, every count exact, memory and
connections bounded.

Each run is the round loop of the coordinator made of the same components (a RolloutWorker, a
Learner, the store's round boundary), run in its own thread of this process: on a two-core
machine eight Ray clusters' worth of actor processes would measure process start-up, not the
store. Runs come in pairs that share a seed under different run ids; a pair must end with the
same surviving ids and the same counts, which any cross-talk between namespaces would break.
Figures (peak used_memory, peak connected_clients, throughput) are printed with ``-s`` and
recorded in docs/reliability.md.
"""

from __future__ import annotations

import threading
import time

from faultkit import check_store_consistent, pendulum_policy
from forgetful.estimator.training import TrainConfig
from forgetful.learner.learner import Learner, LearnerConfig
from forgetful.policy import UniversalPolicy
from forgetful.rollout.worker import RolloutWorker, WorkerConfig
from forgetful.store import Deletion, EmbeddedRedis, TrajectorySchema, TrajectoryStore, connect, list_runs

RUNS, ROUNDS, BUDGET = 8, 2, 1000
_INIT = threading.Lock()


def _one_run(url: str, run_id: str, seed: int, pdir, feats, out: dict) -> None:
    pol = UniversalPolicy.load(pdir)
    client, _ = connect(url)
    store = TrajectoryStore(client, run_id, seed=seed)
    store.declare_schema(TrajectorySchema("pendulum", feats, (pol.state_dim,), "float32", (1,), "float32"))
    w = RolloutWorker(WorkerConfig(run_id=run_id, actor=0, env="pendulum", features=feats, policy_dir=str(pdir),
                                   estimator="mlp-narrow", num_envs=4, seed=seed), url, pol.train_contexts().values)
    with _INIT:  # the learner seeds torch's global generator for its initial weights: one at a time
        learner = Learner(LearnerConfig(run_id, seed, Deletion.random(0.8), TrainConfig(max_epochs=1)), w.ident, url)
    rec = {"collected": [], "losses": [], "deleted": [], "steps": 0}
    try:
        for r in range(1, ROUNDS + 1):
            rep = w.collect(r, BUDGET)
            rec["collected"].append((rep.trajectories, rep.steps, len(set(rep.ids))))
            rec["steps"] += rep.steps
            tr = learner.train(r)
            rec["losses"].append(tr["train_loss"])
            rec["deleted"].append(store.end_round(r, Deletion.random(0.8)).deleted)
        rec["ids"] = store.ids()
        rec["by_round"] = check_store_consistent(store)
        out[run_id] = rec
    except BaseException as e:  # noqa: BLE001 - reported by the test
        out[run_id] = {"error": repr(e)}
    finally:
        learner.close()
        w.close()
        client.close()


def test_eight_runs_at_once_on_one_redis() -> None:
    pdir, feats = pendulum_policy()
    with EmbeddedRedis(tcp=True) as server:
        mon = server.client()
        peak = {"used_memory": 0, "connected_clients": 0}
        stop = threading.Event()

        def monitor() -> None:
            while not stop.is_set():
                info = mon.info()
                peak["used_memory"] = max(peak["used_memory"], int(info["used_memory"]))
                peak["connected_clients"] = max(peak["connected_clients"], int(info["connected_clients"]))
                time.sleep(0.02)

        m = threading.Thread(target=monitor, daemon=True)
        m.start()
        results: dict = {}
        runs = [(f"load-{i}", i // 2) for i in range(RUNS)]  # pairs share a seed
        threads = [threading.Thread(target=_one_run, args=(server.url, rid, seed, pdir, feats, results))
                   for rid, seed in runs]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(240)
        wall = time.perf_counter() - t0
        stop.set()
        m.join(5)
        assert not any(t.is_alive() for t in threads), "a run did not finish in 240 s"
        errors = {k: v["error"] for k, v in results.items() if "error" in v}
        assert not errors, errors
        assert sorted(results) == sorted(r for r, _ in runs)
        assert list_runs(mon) == sorted(r for r, _ in runs)  # nothing else, nothing lost
        for rid, _ in runs:
            rec = results[rid]
            for n, steps, distinct in rec["collected"]:
                assert steps == BUDGET and distinct == n
            store = TrajectoryStore(mon, rid)
            assert store.count() == len(rec["ids"]) == sum(rec["by_round"].values())
            # The run's namespace holds exactly its own trajectories (run id inside every value).
            assert all(t.run_id == rid for t in store.read()) and store.skipped_corrupt == 0
            n1 = rec["collected"][0][0]
            assert rec["deleted"][0] == round(0.2 * n1)
            assert rec["deleted"][1] == round(0.2 * (n1 - rec["deleted"][0] + rec["collected"][1][0]))
        for i in range(0, RUNS, 2):
            a, b = results[runs[i][0]], results[runs[i + 1][0]]
            assert a["ids"] == b["ids"] and a["by_round"] == b["by_round"]
            # (Losses are not compared: torch's global generator is shared by the threads of one
            # process; in a real run each learner is its own process.)
            assert all(x == x and x >= 0 for x in a["losses"] + b["losses"])
        total_steps = sum(r["steps"] for r in results.values())
        trajs = sum(n for r in results.values() for n, _, _ in r["collected"])
        # Bounded: each run holds a few connections (worker, learner, their pools), nothing leaks.
        assert peak["connected_clients"] <= RUNS * 6 + 2, peak
        assert peak["used_memory"] < 256 << 20, peak
        mon.close()
    print(f"\nload: {RUNS} runs x {ROUNDS} rounds x {BUDGET} steps in {wall:.1f} s: "
          f"{total_steps / wall:.0f} env steps/s, {trajs / wall:.1f} trajectories/s written; "
          f"peak used_memory {peak['used_memory'] / 2**20:.2f} MiB, peak connected_clients "
          f"{peak['connected_clients']}")
