"""The store on a real Redis Cluster: 3 masters with one replica each on loopback ports
(``redis-server --cluster-enabled yes``, ``redis-cli --cluster create``), password and AOF on.

A short experiment through ``forgetful run --redis redis+cluster://...`` with exact deletion counts
checked against ``forgetful store stats``; the master holding the run's slot SIGKILLed in the middle
of a collection (its replica takes over); and an unreachable cluster URL refused in one line.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import redis
from redis.cluster import ClusterNode, RedisCluster

from faultkit import tiny, tiny_cli_args
from forgetful.store.deletion import Deletion

REDIS_SERVER = shutil.which("redis-server") or "/usr/bin/redis-server"
REDIS_CLI = shutil.which("redis-cli") or "/usr/bin/redis-cli"
IN_CI = os.environ.get("CI", "").lower() == "true"
PASSWORD = os.urandom(16).hex()
RUN_TIMEOUT_S = 420


def _free_port_pair(taken: set[int]) -> int:
    """A loopback port P with P + 10000 (its cluster bus port) free too, neither of them in
    ``taken``: a node started a moment ago may not have bound its port yet, so the kernel can hand
    the same free port out twice."""
    for _ in range(200):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port + 10000 > 65535 or {port, port + 10000} & taken:
            continue
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", port + 10000))
            return port
        except OSError:
            continue
    raise RuntimeError("no free port pair for a cluster node")


class Cluster:
    """Six real redis-server processes in cluster mode (3 masters, 3 replicas), owned by the test."""

    def __init__(self, root: Path):
        self.root = root
        self.ports: list[int] = []
        self.procs: dict[int, subprocess.Popen] = {}
        taken: set[int] = set()
        for i in range(6):
            port = _free_port_pair(taken)
            taken |= {port, port + 10000}
            d = root / f"n{port}"
            d.mkdir()
            self.ports.append(port)
            self.start(port)
        for port in self.ports:
            self._wait(lambda: redis.Redis(port=port, password=PASSWORD, socket_timeout=2).ping(), 15)
        r = subprocess.run([REDIS_CLI, "--cluster", "create", *[f"127.0.0.1:{p}" for p in self.ports],
                            "--cluster-replicas", "1", "--cluster-yes"],
                           env={**os.environ, "REDISCLI_AUTH": PASSWORD}, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        self.wait_ok(30)

    def start(self, port: int) -> None:
        """Start (or restart, from its nodes.conf and AOF) the node on ``port``."""
        d = self.root / f"n{port}"
        self.procs[port] = subprocess.Popen(
            [REDIS_SERVER, "--port", str(port), "--bind", "127.0.0.1", "--dir", str(d),
             "--cluster-enabled", "yes", "--cluster-config-file", "nodes.conf",
             "--cluster-node-timeout", "2000", "--appendonly", "yes", "--appendfsync", "always",
             "--save", "", "--maxmemory-policy", "noeviction", "--requirepass", PASSWORD,
             "--masterauth", PASSWORD, "--logfile", str(d / "redis.log")],
            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True)

    def replicas_of(self, master: int, timeout: float = 60) -> list[int]:
        """Ports of the replicas in sync with ``master`` (waits for at least one)."""
        c = redis.Redis(port=master, password=PASSWORD)
        deadline = time.monotonic() + timeout
        while True:
            info = c.info("replication")
            online = [int(v["port"]) for k, v in info.items()
                      if k.startswith("slave") and isinstance(v, dict) and v.get("state") == "online"]
            if online or time.monotonic() > deadline:
                return online
            time.sleep(0.5)

    def wait_ok(self, timeout: float = 60) -> None:
        for port in self.ports:
            self._wait(lambda: b"cluster_state:ok" in redis.Redis(port=port, password=PASSWORD).execute_command(
                "CLUSTER", "INFO"), timeout)

    @staticmethod
    def _wait(probe, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                if probe():
                    return
            except redis.RedisError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"cluster node not ready after {timeout} s")
            time.sleep(0.2)

    @property
    def url(self) -> str:
        """Two seed nodes: a URL keeps working when one of them is down."""
        return f"redis+cluster://:{PASSWORD}@" + ",".join(f"127.0.0.1:{p}" for p in self.ports[:2])

    def client(self) -> RedisCluster:
        alive = [ClusterNode("127.0.0.1", p) for p in self.ports if self.procs[p].poll() is None]
        return RedisCluster(startup_nodes=alive, password=PASSWORD)

    def master_of(self, key: str) -> int:
        return int(self.client().get_node_from_key(key).port)

    def kill(self, port: int) -> None:
        self.procs[port].send_signal(signal.SIGKILL)
        self.procs[port].wait(10)

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


@pytest.fixture(scope="module")
def cluster():
    if not (os.path.exists(REDIS_SERVER) and os.path.exists(REDIS_CLI)):
        if IN_CI:
            pytest.fail("redis-server / redis-cli missing in CI (Debian package redis-server)")
        pytest.skip("redis-server and redis-cli not installed (Debian package redis-server)")
    root = Path(tempfile.mkdtemp(prefix="fg-cluster-"))
    c = Cluster(root)
    try:
        yield c
    finally:
        c.stop()
        shutil.rmtree(root, ignore_errors=True)


def _env(tmp: Path) -> dict:
    return {**os.environ,
            "PYTHONPATH": os.pathsep.join(filter(None, [str(Path(__file__).resolve().parents[1] / "services"),
                                                        os.environ.get("PYTHONPATH")]))}


def _ray_address() -> list[str]:
    """The module's Ray cluster (conftest's ``ray_cluster``): the runs join it instead of each
    starting one (which costs tens of seconds on two cores)."""
    import ray

    return ["--ray-address", ray.get_runtime_context().gcs_address]


def _run(args: list[str], tmp: Path, timeout: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "forgetful.cli", *args], env=_env(tmp), capture_output=True,
                          text=True, timeout=timeout)


def _stats(cluster: Cluster, run_id: str, tmp: Path) -> dict:
    p = _run(["store", "stats", "--redis", cluster.url, "--run", run_id, "--json"], tmp, 60)
    assert p.returncode == 0, p.stderr
    assert PASSWORD not in p.stdout + p.stderr
    return json.loads(p.stdout)


def _check_exact(result: dict, stats: dict, cfg) -> None:
    """Every round collected exactly its budget; every boundary deleted exactly
    Deletion.delete_count of what the store held; the store holds exactly what is left."""
    rounds = result["rounds"]
    assert [r["round"] for r in rounds] == list(range(1, cfg.rounds + 1))
    assert all(r["collected_steps"] == cfg.samples_per_round for r in rounds), rounds
    d = Deletion.random(cfg.alpha)
    held = 0
    for r in rounds:
        held += r["collected_trajectories"]
        assert r["store_trajectories"] == held, r
        assert r["deleted_trajectories"] == d.delete_count(held), r
        held -= r["deleted_trajectories"]
    (run,) = stats["runs"]
    assert run["trajectories"] == held
    assert run["deleted_total"] == sum(r["deleted_trajectories"] for r in rounds)
    assert [e["deleted"] for e in run["rounds_ended"]] == [r["deleted_trajectories"] for r in rounds]
    assert sum(v["trajectories"] for v in run["by_origin_round"].values()) == held


def test_short_experiment_on_the_cluster(cluster, ray_cluster, tmp_path):
    cfg = tiny(run_id="cluster-a")
    out = tmp_path / "out"
    p = _run(["run", *tiny_cli_args(cfg), "--redis", cluster.url, "--out", str(out), "--quiet", *_ray_address()],
             tmp_path)
    assert p.returncode == 0, p.stderr[-4000:]
    assert PASSWORD not in p.stdout + p.stderr
    result = json.loads((out / "result.json").read_text())
    stats = _stats(cluster, "cluster-a", tmp_path)
    _check_exact(result, stats, cfg)
    # The run's keys share one slot: all of them are on the one master that holds it.
    c = cluster.client()
    master = cluster.master_of("fg:{cluster-a}:idx")
    node = c.get_node(host="127.0.0.1", port=master)
    on_master = list(c.scan_iter(match="fg:{cluster-a}:*", target_nodes=node))
    everywhere = list(c.scan_iter(match="fg:{cluster-a}:*", target_nodes=RedisCluster.PRIMARIES))
    assert on_master and sorted(on_master) == sorted(everywhere)


@pytest.mark.slow
def test_master_killed_mid_collection_fails_over_and_loses_nothing(cluster, ray_cluster, tmp_path):
    """SIGKILL of the master holding the run's slot while round 1 collects: its replica takes
    over; the run either rides it out or stops with one line naming the resume command, and the
    finished run has every round's exact budget and exact deletions."""
    cfg = tiny(run_id="cluster-b", rounds=3, samples_per_round=3000)
    out = tmp_path / "out"
    key = "fg:{cluster-b}:idx"
    master = cluster.master_of(key)
    proc = subprocess.Popen([sys.executable, "-m", "forgetful.cli", "run", *tiny_cli_args(cfg), "--redis",
                             cluster.url, "--out", str(out), "--quiet", *_ray_address()], env=_env(tmp_path),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        c = redis.Redis(port=master, password=PASSWORD)
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while c.zcard(key) == 0:  # round 1 has started writing
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "the run never wrote to the store"
            time.sleep(0.05)
        cluster.kill(master)
        stdout, stderr = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    new_master = cluster.master_of(key)
    assert new_master != master and new_master in cluster.ports
    cluster.start(master)  # back, as the new master's replica
    assert master in cluster.replicas_of(new_master)
    assert "Traceback" not in stderr, stderr[-4000:]
    if proc.returncode != 0:  # stopped: one line naming how to continue, then the resume finishes
        last = stderr.strip().splitlines()[-1]
        assert f"forgetful run --resume {out}" in last, stderr[-3000:]
        p = _run(["run", "--resume", str(out), "--redis", cluster.url, "--quiet", *_ray_address()], tmp_path)
        assert p.returncode == 0, p.stderr[-4000:]
    result = json.loads((out / "result.json").read_text())
    _check_exact(result, _stats(cluster, "cluster-b", tmp_path), cfg)


def test_unreachable_cluster_url_is_one_line_exit_2(tmp_path):
    with socket.socket() as a, socket.socket() as b:  # two loopback ports nothing listens on
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        url = f"redis+cluster://127.0.0.1:{a.getsockname()[1]},127.0.0.1:{b.getsockname()[1]}"
    p = _run(["run", "--rounds", "1", "--samples-per-round", "200", "--actors", "1", "--quiet", "--out",
              str(tmp_path / "o"), "--redis", url], tmp_path, 60)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and url in lines[0], p.stderr
    assert not (tmp_path / "o" / "result.json").exists()
