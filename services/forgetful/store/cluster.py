"""Redis Cluster for the store: the ``redis+cluster://`` URL, its client, and the run's node.

A run's keys all carry the hash tag ``{run_id}`` (``fg:{run}:...``), so one run lives in one hash
slot, on one master at a time: every multi-key command and Lua script of the store stays valid on a
cluster, and a run scales out by running many runs. redis-py's :class:`~redis.cluster.RedisCluster`
routes each command to the slot's master and follows MOVED/ASK replies and failovers.

redis-py gives a cluster URL no scheme of its own (``RedisCluster.from_url`` takes ``redis://``),
so forgetful marks one with ``+cluster``:

    redis+cluster://[user:password@]host:port[,host:port...][/0]
    rediss+cluster://...                    (TLS; query arguments as for rediss://)

The hosts are seed nodes (any of the cluster's nodes); the client discovers the others with
``CLUSTER SLOTS``. Only database 0 exists on a cluster.
"""

from __future__ import annotations

import time
from urllib.parse import urlsplit, urlunsplit

import redis
from redis.cluster import ClusterNode, RedisCluster

from .errors import StoreError

#: ``+cluster`` scheme -> the scheme redis-py parses.
SCHEMES = {"redis+cluster": "redis", "rediss+cluster": "rediss"}

#: Errors after which the run's slot may have moved (a failover, a resharding): ask the cluster
#: for its map again and resend (every store write is idempotent).
MOVED_ERRORS = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, redis.exceptions.MovedError,
                redis.exceptions.AskError, redis.exceptions.TryAgainError, redis.exceptions.ClusterDownError)


#: What redis-py's cluster client raises when a slot has no reachable master (beyond its own
#: retries): a Redis outage to wait out, like a ConnectionError of a single server.
OUTAGE_ERRORS = tuple(getattr(redis.exceptions, n) for n in
                      ("ClusterDownError", "RedisClusterUnreachableError", "SlotNotCoveredError")
                      if hasattr(redis.exceptions, n))


def is_cluster_url(url: str) -> bool:
    return urlsplit(url).scheme in SCHEMES


def is_cluster(client: object) -> bool:
    return isinstance(client, RedisCluster)


def split_url(url: str) -> tuple[str, list[tuple[str, int]]]:
    """``(url for redis-py with the first seed node, [(host, port) of every seed node])``."""
    parts = urlsplit(url)
    if parts.scheme not in SCHEMES:
        raise StoreError(f"{url!r} is not a redis+cluster:// or rediss+cluster:// URL")
    creds, _, hosts = parts.netloc.rpartition("@")
    seeds = []
    for h in hosts.split(","):
        host, sep, port = h.strip().rpartition(":")
        if not sep or not host or not port.isdigit():
            raise StoreError(f"cluster seed node {h.strip()!r} must be host:port")
        seeds.append((host.strip("[]"), int(port)))
    if parts.path not in ("", "/", "/0"):
        raise StoreError(f"a Redis Cluster has only database 0, not {parts.path.lstrip('/')!r}")
    h0, p0 = seeds[0]
    first = (f"[{h0}]" if ":" in h0 else h0) + f":{p0}"
    netloc = f"{creds}@{first}" if creds else first
    return urlunsplit((SCHEMES[parts.scheme], netloc, "", parts.query, "")), seeds


def cluster_client(url: str, **kwargs) -> RedisCluster:
    """redis-py's cluster client for a ``redis+cluster://`` URL (seed nodes contacted now).

    ``kwargs`` go to :class:`RedisCluster` and its node connections (``retry`` is also the
    cluster client's own retry of commands that fail with a connection error or a moved slot).
    Raises :class:`redis.exceptions.RedisClusterException` when no seed node answers.
    """
    plain, seeds = split_url(url)
    others = [ClusterNode(h, p) for h, p in seeds[1:]]
    return RedisCluster.from_url(plain, startup_nodes=others, **kwargs)


def node_client(client: RedisCluster, key: str) -> redis.Redis:
    """The plain client of the master that holds ``key``'s slot now."""
    node = client.get_node_from_key(key)
    if node.redis_connection is None:
        client.nodes_manager.initialize()
        node = client.get_node_from_key(key)
    return node.redis_connection


def refresh(client: RedisCluster, key: str, deadline: float) -> None:
    """Wait (until the monotonic ``deadline``) until the slot of ``key`` has a master that answers.

    Runs one cheap command through the cluster client, which re-reads the slot map and retries
    with its own backoff; a failover of a killed master takes about ``cluster-node-timeout``.
    """
    delay = 0.25
    while True:
        try:
            client.exists(key)
            return
        except MOVED_ERRORS:
            if time.monotonic() >= deadline:
                raise
            time.sleep(delay)
            delay = min(2 * delay, 2.0)
            try:
                client.nodes_manager.initialize()
            except (redis.exceptions.RedisError, redis.exceptions.RedisClusterException):
                pass


def masters(client: RedisCluster) -> list[redis.Redis]:
    """Plain clients of every master of the cluster (for per-node checks such as eviction)."""
    return [n.redis_connection for n in client.get_primaries()]
