"""Store benchmark: ingest against raw redis-py, read rate, and the cost of a round boundary.

``run_store_bench(quick)`` measures, in one process on one server (an embedded one unless a URL
is given): trajectory ingest through ``TrajectoryStore.add`` (encode + schema check + pipelined
SETs + index script) against raw redis-py pipelined SETs of the very same payload bytes in the
same batch size, alternating over ``reps`` pairs (the ratio is the median of the pairs' ratios);
reading everything back (decode + checks); and ``end_round`` deleting 50% (and 10%) of 100,000
stored trajectories (10,000 in quick mode).
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from .deletion import Deletion
from .redis_store import TrajectoryStore
from .server import connect
from .trajectory import Trajectory, TrajectorySchema, encode


def _trajs(run_id: str, n: int, T: int, obs_dim: int, act_dim: int, round: int = 1, seed: int = 0) -> list[Trajectory]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        out.append(Trajectory(run_id=run_id, round=round, actor=i % 8, episode=i // 8, weights_version=0,
                              env="HalfCheetah-v5", features=("mass", "friction"), context=np.array([1.0, 0.5]),
                              seed=i, observations=rng.standard_normal((T + 1, obs_dim), dtype=np.float32),
                              actions=rng.standard_normal((T, act_dim), dtype=np.float32),
                              rewards=rng.standard_normal(T, dtype=np.float32), terminated=False, truncated=True))
    return out


def run_store_bench(quick: bool = False, url: str | None = None, reps: int = 7, binary: str | None = None) -> dict:
    """Measure the store; returns a JSON-ready dict of figures (see the module docstring).

    ``url``: an external server (default: a new embedded one, from ``binary`` if given).
    """
    client, embedded = connect(url, embedded_options={"binary": binary} if binary else None)
    server_proc = None
    if embedded is not None:
        try:
            import psutil

            server_proc = psutil.Process(embedded.pid)
        except Exception:  # psutil missing: CPU figures are left out
            server_proc = None

    def cpu() -> tuple[float, float | None]:
        """(this process's CPU seconds, the embedded server's CPU seconds or None)."""
        srv = None
        if server_proc is not None:
            t = server_proc.cpu_times()
            srv = t.user + t.system
        return time.process_time(), srv

    def cpu_delta(a, b) -> tuple[float, float | None]:
        return b[0] - a[0], (b[1] - a[1]) if a[1] is not None else None

    try:
        info = client.info("server")
        n_ingest = 300 if quick else 2000
        batch = 32
        T, obs_dim, act_dim = 1000, 17, 6  # HalfCheetah-sized episodes: about 92 KB each
        trajs = _trajs("bench-ingest", n_ingest, T, obs_dim, act_dim)
        payloads = [encode(t) for t in trajs]
        mb = sum(len(p) for p in payloads) / 1e6

        raw_times, ingest_times, raw_cpu, ingest_cpu = [], [], [], []
        store = TrajectoryStore(client, "bench-ingest", seed=0, batch_size=batch)
        for _ in range(reps):
            client.delete("bench-raw")
            keys = [f"bench-raw:{i}" for i in range(n_ingest)]
            c0 = cpu()
            t0 = time.perf_counter()
            for a in range(0, n_ingest, batch):
                pipe = client.pipeline(transaction=False)
                for k, p in zip(keys[a:a + batch], payloads[a:a + batch]):
                    pipe.set(k, p)
                pipe.execute()
            raw_times.append(time.perf_counter() - t0)
            raw_cpu.append(cpu_delta(c0, cpu()))
            for a in range(0, n_ingest, 500):
                client.delete(*keys[a:a + 500])

            store.drop()
            store.declare_schema(TrajectorySchema.of(trajs[0]))
            c0 = cpu()
            t0 = time.perf_counter()
            store.add(trajs)  # batches of `batch`, as the raw loop above
            ingest_times.append(time.perf_counter() - t0)
            ingest_cpu.append(cpu_delta(c0, cpu()))
        t_raw, t_ing = statistics.median(raw_times), statistics.median(ingest_times)
        # Raw and store ingest alternate, so each pair shares the machine's state of the moment:
        # the ratio is the median over the pairs (load bursts on the shared cores hit both sides).
        pair_ratios = sorted(r / i for r, i in zip(raw_times, ingest_times))

        read_times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            got = store.read()
            read_times.append(time.perf_counter() - t0)
            assert len(got) == n_ingest
        t_read = statistics.median(read_times)
        store.drop()
        del trajs, payloads, got

        n_del = 10_000 if quick else 100_000
        small_T = 50
        small = _trajs("bench-delete", n_del, small_T, 3, 1)
        deletion = {}
        for frac, label in ((0.5, "half"), (0.1, "tenth")):
            ds = TrajectoryStore(client, f"bench-delete-{label}", seed=0, batch_size=256)
            ds.drop()
            ds.declare_schema(TrajectorySchema.of(small[0]))
            for t in small:
                t.run_id = ds.run_id
            t0 = time.perf_counter()
            ds.add(small)
            fill = time.perf_counter() - t0
            c0 = cpu()
            t0 = time.perf_counter()
            rep = ds.end_round(1, Deletion.random(1.0 - frac))
            deletion[label] = (time.perf_counter() - t0, rep.deleted, fill, cpu_delta(c0, cpu()))
            assert ds.count() == n_del - rep.deleted
            if label == "half":
                t0 = time.perf_counter()
                rep2 = ds.end_round(2, Deletion.stale(0.5))
                deletion["stale_half_of_remaining"] = (time.perf_counter() - t0, rep2.deleted, 0.0, None)
            ds.drop()

        label = "100k" if not quick else "10k"
        return {
            "quick": bool(quick),
            "note": ("quick mode: small counts (deletion over 10,000 trajectories, not 100,000)" if quick
                     else "full mode"),
            "server": f"redis {_s(info.get('redis_version'))} ({'embedded ' + embedded.binary if embedded else 'external'})",
            "cpus": os.cpu_count(),
            "ingest_trajectories": n_ingest,
            "ingest_batch": batch,
            "trajectory_bytes": round(mb * 1e6 / n_ingest),
            "ingest_mb_per_second": mb / t_ing,
            "raw_mb_per_second": mb / t_raw,
            "ratio_vs_raw": statistics.median(pair_ratios),
            "ratio_vs_raw_pairs": pair_ratios,
            "ingest_repetitions": reps,
            "ingest_trajectories_per_second": n_ingest / t_ing,
            "read_trajectories_per_second": n_ingest / t_read,
            "read_mb_per_second": mb / t_read,
            "delete_trajectories_stored": n_del,
            "delete_fill_trajectories_per_second": n_del / deletion["half"][2],
            "delete_half_of_100k_seconds": deletion["half"][0],
            "delete_half_of_100k_count": deletion["half"][1],
            "delete_tenth_of_100k_seconds": deletion["tenth"][0],
            "delete_tenth_of_100k_count": deletion["tenth"][1],
            "stale_delete_half_of_remaining_seconds": deletion["stale_half_of_remaining"][0],
            "stale_delete_half_of_remaining_count": deletion["stale_half_of_remaining"][1],
            "delete_population": label,
            "delete_microseconds_per_deleted_trajectory": 1e6 * deletion["half"][0] / max(1, deletion["half"][1]),
            "load_average_1min": os.getloadavg()[0],
            # CPU seconds (client process + embedded server), which oversubscribed cores do not
            # inflate the way they inflate wall-clock time: what the work costs on idle cores.
            "ingest_cpu_microseconds_per_trajectory": _per(ingest_cpu, n_ingest),
            "raw_cpu_microseconds_per_trajectory": _per(raw_cpu, n_ingest),
            "delete_half_cpu_seconds": _sum_cpu(deletion["half"][3]),
            "delete_tenth_cpu_seconds": _sum_cpu(deletion["tenth"][3]),
        }
    finally:
        if embedded is not None:
            embedded.stop()


def _sum_cpu(d) -> dict:
    client, server = d
    return {"client": client, "server": server}


def _per(samples, n) -> dict:
    client = statistics.median(c for c, _ in samples) * 1e6 / n
    servers = [s for _, s in samples if s is not None]
    server = statistics.median(servers) * 1e6 / n if servers else None
    return {"client": client, "server": server, "total": client + (server or 0.0)}


def _s(v: object) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _main(quick: bool = False, redis: str = "", binary: str = "") -> None:
    """Benchmark the trajectory store (one JSON object on stdout)."""
    import json

    print(json.dumps(run_store_bench(quick=quick, url=redis or None, binary=binary or None), indent=1))


if __name__ == "__main__":
    import typer

    def _cli(quick: bool = typer.Option(False, "--quick", help="Small counts (10,000 for the deletion)."),
             redis: str = typer.Option("", help="External server URL (default: embedded)."),
             binary: str = typer.Option("", help="redis-server binary for the embedded server.")) -> None:
        """Benchmark the trajectory store (one JSON object on stdout)."""
        _main(quick, redis, binary)

    typer.run(_cli)
