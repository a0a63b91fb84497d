"""The services a run or a sweep needs, acquired and released in one place: :class:`Services`.

Entering it, in this order: Redis (the server at the given URL or ``$FORGETFUL_REDIS_URL``,
checked, else an embedded ``redis-server`` with its append-only file), its durability settings
(read and, for a given server, checked against the ``appendfsync`` asked for), the Prometheus
endpoint of a run's metrics, Ray (the cluster at the given address or ``$RAY_ADDRESS``, else a
private local cluster without the dashboard's web UI), and signal handling: after ``ray.init``
(which makes SIGTERM a bare ``sys.exit``) SIGTERM and SIGHUP raise :class:`Interrupted`, a
``KeyboardInterrupt``, so the caller stops like on Ctrl-C and state stays resumable. Leaving it
restores the handlers and stops what it started (the local cluster, the embedded server), in
reverse order. ``forgetful run`` (``coordinator.py``) and ``forgetful sweep``
(``experiments/sweep.py``) both use it.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import tempfile
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from ..errors import ForgetfulError


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where the main thread is (``str()`` is the signal's name)."""


def _raise_interrupted(signum, frame) -> None:
    raise Interrupted(signal.Signals(signum).name)


#: Signals that stop a run or a sweep like Ctrl-C.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


@dataclass(frozen=True)
class ServiceOptions:
    """What to acquire.

    Attributes:
        redis: Redis URL; empty: ``$FORGETFUL_REDIS_URL`` (not with ``redis_dir``), else an
            embedded server.
        appendfsync: AOF fsync of the embedded server; for a given server, the value it must
            already run with (empty: not checked; the embedded server then uses ``everysec``).
        redis_dir: where the embedded server keeps its append-only file across restarts (a
            sweep's ``DIR/redis``, with ``server.json`` naming the running server); None: a
            private folder removed when it stops.
        ray_address: Ray cluster to join; empty: ``$RAY_ADDRESS``, else a private local cluster.
        ray: False: do not connect to Ray in this process (a sweep joining a given cluster: only
            its child runs connect).
        num_cpus: logical CPUs of a local cluster.
        metrics_port: port of the metrics endpoint (-1: none, 0: a free port).
    """

    redis: str = ""
    appendfsync: str = ""
    redis_dir: Path | None = None
    ray_address: str = ""
    ray: bool = True
    num_cpus: int = 1
    metrics_port: int = -1


def start_ray(address: str, num_cpus: int) -> tuple[bool, str | None]:
    """Join ``address`` (or ``$RAY_ADDRESS``) or start a private local cluster; returns (started
    here, temp folder made here). A local cluster starts with include_dashboard=False: Ray still
    runs its dashboard process, bound to 127.0.0.1, but no web UI listens (docs/reliability.md)."""
    import ray

    if ray.is_initialized():
        return False, None
    address = address or os.environ.get("RAY_ADDRESS") or ""
    kwargs = dict(log_to_driver=False, logging_level=logging.WARNING)
    if address:
        ray.init(address=address, **kwargs)
        return True, None
    made = None
    tmp = os.environ.get("RAY_TMPDIR") or None
    if tmp is None:  # short, under /tmp: Ray's socket paths must stay under about 100 bytes
        made = tmp = tempfile.mkdtemp(prefix="fgray-", dir="/tmp")
    ray.init(num_cpus=num_cpus, include_dashboard=False, _temp_dir=tmp, **kwargs)
    return True, made


def durability(client) -> dict:
    """The server's AOF settings (None where CONFIG is not permitted), recorded in result.json:
    they decide what a Redis crash can lose (docs/reliability.md)."""
    import redis

    out = {"appendonly": None, "appendfsync": None}
    try:
        got = client.config_get("append*")
        for k in out:
            v = got.get(k.encode(), got.get(k))
            out[k] = v.decode() if isinstance(v, bytes) else v
    except redis.exceptions.ResponseError:  # CONFIG renamed or not granted to this ACL user
        pass
    return out


class Services:
    """``with Services(options, metrics) as s:`` -- ``s.client``, ``s.redis_url``, ``s.embedded``,
    ``s.durability``, ``s.metrics_port``, ``s.ray_address``; see the module docstring."""

    def __init__(self, options: ServiceOptions, metrics=None):
        self.opt = options
        self.metrics = metrics
        self.client = None
        self.embedded = None
        self.redis_url = ""
        self.durability: dict = {}
        self.metrics_port: int | None = None
        self.ray_address = options.ray_address
        self._stack = ExitStack()

    def __enter__(self) -> "Services":
        try:
            self._redis()
            if self.metrics is not None:
                self._stack.callback(self.metrics.stop)
                if self.opt.metrics_port >= 0:
                    self.metrics_port = self.metrics.serve(self.opt.metrics_port)
            if self.opt.ray:
                self._ray()
            self._signals()
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    # -- Redis -----------------------------------------------------------------------------------
    def _redis(self) -> None:
        from ..store import connect
        from ..store.server import APPENDFSYNC_CHOICES, URL_ENV

        o = self.opt
        if o.appendfsync and o.appendfsync not in APPENDFSYNC_CHOICES:
            raise ForgetfulError(f"--appendfsync {o.appendfsync!r} is not one of {', '.join(APPENDFSYNC_CHOICES)}")
        # A sweep's server (redis_dir) is its own unless a URL is given on its command line.
        given = o.redis or ("" if o.redis_dir is not None else os.environ.get(URL_ENV, ""))
        fsync = o.appendfsync or "everysec"
        if given:
            client, _ = connect(given)
        elif o.redis_dir is not None:
            self.embedded = self._persistent_server(Path(o.redis_dir), fsync)
            client, _ = connect(self.embedded.url)
        else:
            client, self.embedded = connect(None, embedded_options={"appendonly": True, "tcp": True,
                                                                     "appendfsync": fsync})
            self._stack.callback(self.embedded.stop)
        self._stack.callback(client.close)
        self.client = client
        self.redis_url = self.embedded.url if self.embedded is not None else given
        self.durability = d = durability(client)
        if given and o.appendfsync and d.get("appendfsync") not in (None, o.appendfsync):
            want = o.appendfsync
            raise ForgetfulError(
                f"--appendfsync {want} asks for appendfsync {want!r}, but the Redis at the given URL runs "
                f"appendonly={d.get('appendonly')} appendfsync={d.get('appendfsync')}; configure the server "
                f"(CONFIG SET appendonly yes; CONFIG SET appendfsync {want}) or drop the option")

    def _persistent_server(self, rdir: Path, fsync: str):
        """An embedded server whose AOF lives in ``rdir`` (reloaded when started again there)."""
        from ..store import EmbeddedRedis

        rdir.mkdir(parents=True, exist_ok=True)
        info = rdir / "server.json"
        if info.exists():  # a server left running by a process that was killed: shut it down (AOF synced)
            _shutdown_orphan(info, rdir)
        # The server's own --dir comes last on its command line, so the AOF lives in rdir.
        server = EmbeddedRedis(appendonly=True, appendfsync=fsync, tcp=True, extra_args=("--dir", str(rdir)))
        pid = getattr(getattr(server, "_proc", None), "pid", None)
        info.write_text(json.dumps({"pid": pid, "url": server.url}))

        def stop() -> None:
            server.stop()
            try:
                info.unlink()
            except OSError:
                pass

        self._stack.callback(stop)
        return server

    # -- Ray and signals -------------------------------------------------------------------------
    def _ray(self) -> None:
        import ray

        started, made = start_ray(self.opt.ray_address, self.opt.num_cpus)
        if made:
            self._stack.callback(shutil.rmtree, made, True)
        if started:
            self._stack.callback(ray.shutdown)
        self.ray_address = ray.get_runtime_context().gcs_address

    def _signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for s in STOP_SIGNALS:
            before = signal.getsignal(s)
            signal.signal(s, _raise_interrupted)
            self._stack.callback(signal.signal, s, before)


def _shutdown_orphan(info: Path, rdir: Path) -> None:
    """Stop the server ``info`` names if it is still up and really serves ``rdir`` (redis-server
    rewrites its process title, so the check asks the server for its ``dir``)."""
    import redis

    try:
        url = json.loads(info.read_text())["url"]
        c = redis.Redis.from_url(url, socket_connect_timeout=2, socket_timeout=5)
        if Path(c.config_get("dir").get("dir", "")).resolve() == rdir.resolve():
            try:
                c.shutdown()
            except redis.ConnectionError:
                pass  # the server closes the connection as it exits
            time.sleep(0.5)
    except (OSError, ValueError, KeyError, redis.RedisError):
        pass


__all__ = ["Interrupted", "ServiceOptions", "Services", "durability", "start_ray"]
