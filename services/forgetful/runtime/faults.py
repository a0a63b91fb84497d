"""Fault handling of a run: one :class:`FaultPolicy` value and the one retry layer that applies it.

Below this layer sit redis-py's own ``Retry`` (each client retries a failed command a few times
with backoff, ``store/server.py``) and Ray's actor restarts (``max_restarts``/``max_task_retries``
from the policy). :class:`FaultGuard` is the only retry loop above them: it runs one phase of the
round loop and, on a fault that is worth another try, waits for Redis or replaces dead actors and
runs the phase again. Phases are idempotent (deterministic collection with idempotent writes, a
learner that skips a published version, round ends applied once), so a re-run adds nothing.

* Redis unreachable after the clients' own retries: ping it with exponential backoff (every check
  logged, at most ``redis_wait_s`` seconds in all), then run the phase again.
* An actor dead beyond Ray's restarts: replace it with a new one of the same configuration (at
  most ``max_replacements`` per run) and run the phase again.
* Out of memory under ``noeviction``, or a refusal (a ForgetfulError inside an actor): stop the run
  with one line naming the round, the phase and the cause; nothing is retried.
* Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..errors import ForgetfulError

log = logging.getLogger("forgetful.run")


@dataclass(frozen=True)
class FaultPolicy:
    """How much a run tolerates before it stops (``forgetful run --resume`` continues it).

    Attributes:
        phase_attempts: attempts of one phase after Redis outages or actor deaths (the first
            included).
        collect_attempts: collections of one round when the store lost acknowledged writes (the
            first included).
        max_replacements: replacements of dead actors in one run (beyond Ray's own restarts).
        actor_restarts: Ray's ``max_restarts`` and ``max_task_retries`` of every actor.
        redis_wait_s: how long, in all, one phase waits for an unreachable Redis to come back.
        start_timeout_s: how long a replacement actor may take to be placed and start.
    """

    phase_attempts: int = 4
    collect_attempts: int = 3
    max_replacements: int = 4
    actor_restarts: int = 3
    redis_wait_s: float = 120.0
    start_timeout_s: float = 300.0


def one_line(text) -> str:
    return " ".join(str(text).split())


def root_cause(e: BaseException) -> BaseException:
    """The exception raised inside an actor (Ray wraps it), else ``e`` itself."""
    from ray.exceptions import RayTaskError

    seen = 0
    while isinstance(e, RayTaskError) and getattr(e, "cause", None) is not None and seen < 8:
        e, seen = e.cause, seen + 1
    return e


def classify(e: BaseException) -> str:
    """``oom``, ``redis``, ``actor``, ``refused`` or ``bug``."""
    import redis
    from ray.exceptions import GetTimeoutError, RayActorError

    text = str(e)
    if isinstance(e, redis.exceptions.OutOfMemoryError) or "OOM command not allowed" in text \
            or "out of memory" in text:
        return "oom"
    from ..store.cluster import OUTAGE_ERRORS  # a Redis Cluster slot without a master

    if isinstance(e, (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, *OUTAGE_ERRORS)):
        return "redis"
    if isinstance(e, (RayActorError, GetTimeoutError)):
        return "actor"
    if isinstance(e, ForgetfulError):
        return "refused"
    return "bug"


@dataclass(frozen=True)
class ActorInfo:
    """What an actor says about itself (Ray's public runtime context, read inside the actor)."""

    actor_id: str
    node_id: str
    pid: int


def _about_me(_self) -> ActorInfo:
    import ray

    ctx = ray.get_runtime_context()
    return ActorInfo(ctx.get_actor_id(), ctx.get_node_id(), os.getpid())


class Actors:
    """The rollout actors and the learner of one run, with their factories (to replace a dead one)."""

    def __init__(self, new_worker: Callable[[int], object], new_learner: Callable[[], object], n_workers: int):
        self.new_worker, self.new_learner = new_worker, new_learner
        self.workers = [new_worker(a) for a in range(n_workers)]
        self.learner = new_learner()

    def info(self, timeout: float | None = None) -> dict[str, ActorInfo]:
        """``{"rollout-<a>" | "learner": ActorInfo}`` of every actor (``__ray_call__``: Ray's
        developer method that runs a function inside an actor)."""
        import ray

        handles = {**{f"rollout-{a}": w for a, w in enumerate(self.workers)}, "learner": self.learner}
        got = ray.get([h.__ray_call__.remote(_about_me) for h in handles.values()], timeout=timeout)
        return dict(zip(handles, got))

    @staticmethod
    def alive(handle) -> bool:
        import ray
        from ray.exceptions import GetTimeoutError, RayActorError

        try:
            ray.get(handle.__ray_call__.remote(_about_me), timeout=120)
            return True
        except (RayActorError, GetTimeoutError):
            return False

    @staticmethod
    def stop(handle) -> None:
        """Kill one actor for good (no restart), whatever state it is in."""
        import ray

        try:
            ray.kill(handle, no_restart=True)
        except Exception as e:  # noqa: BLE001 - a dead or unreachable actor: nothing left to stop
            log.warning("could not stop actor %s: %s", handle, one_line(e))

    def kill(self) -> None:
        for h in (*self.workers, self.learner):
            self.stop(h)


class FaultGuard:
    """Runs the round loop's phases under a :class:`FaultPolicy` (see the module docstring)."""

    def __init__(self, policy: FaultPolicy, actors: Actors, redis_url: str, out: Path):
        from ..store import redact_url

        self.policy = policy
        self.actors = actors
        self.redis_url = redis_url
        self.shown = redact_url(redis_url)
        self.out = out
        self.replaced = 0
        self.round_faults: dict = {}
        self.begin_round()

    def begin_round(self) -> None:
        self.round_faults = {"redis_waits": 0, "replaced_actors": 0, "phase_retries": 0, "recollected": 0,
                             "retrained": 0}

    def call(self, r: int, phase: str, fn):
        attempts = self.policy.phase_attempts
        attempt = 0
        while True:
            attempt += 1
            try:
                return fn()
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001 - classified below; bugs are re-raised as they are
                cause = root_cause(exc)
                kind = classify(cause)
                where = f"round {r} {phase}" if r else phase
                if kind == "bug":
                    raise
                if kind == "oom":
                    raise ForgetfulError(
                        f"{where}: Redis at {self.shown} is full (maxmemory reached with noeviction; nothing "
                        f"was evicted, the batch was not stored): {one_line(cause)}; raise maxmemory or free "
                        f"space, then forgetful run --resume {self.out}") from None
                if kind == "refused":
                    raise ForgetfulError(f"{where}: {one_line(cause)}") from None
                if attempt >= attempts:
                    raise ForgetfulError(
                        f"{where}: gave up after {attempt} attempts ({type(cause).__name__}: {one_line(cause)}); "
                        f"the run can continue with forgetful run --resume {self.out}") from None
                self.round_faults["phase_retries"] += 1
                log.warning("%s failed (%s: %s); attempt %d of %d", where, type(cause).__name__,
                            one_line(cause)[:300], attempt + 1, attempts)
                if kind == "redis":
                    self.wait_for_redis(where)
                else:
                    self.replace_dead(where)

    def wait_for_redis(self, where: str) -> None:
        """Block until Redis answers a PING again; ForgetfulError after ``redis_wait_s`` seconds."""
        import redis
        from redis.backoff import ExponentialBackoff

        from ..store.server import PASSWORD_ENV, client_options, open_client

        pw = os.environ.get(PASSWORD_ENV)
        auth = {"password": pw} if pw and "@" not in self.redis_url else {}
        backoff = ExponentialBackoff(cap=5.0, base=0.25)
        wait_s = self.policy.redis_wait_s
        deadline = time.monotonic() + wait_s
        n = 0
        while True:
            n += 1
            self.round_faults["redis_waits"] += 1
            try:
                c = open_client(self.redis_url, **client_options(0), **auth)  # a cluster URL too
                try:
                    c.ping()
                    log.warning("%s: Redis at %s answers again (after %d checks)", where, self.shown, n)
                    return
                finally:
                    c.close()
            except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, OSError) as e:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ForgetfulError(f"{where}: Redis at {self.shown} unreachable for {wait_s:g} s "
                                         f"({one_line(e)}); start it again and run forgetful run --resume "
                                         f"{self.out}") from None
                log.warning("%s: waiting for Redis at %s (check %d, %s; %.0f s left)", where, self.shown, n,
                            type(e).__name__, left)
                time.sleep(min(backoff.compute(n - 1), max(left, 0.0)))

    def replace_dead(self, where: str) -> None:
        """Replace every actor that no longer answers (bounded per run).

        The old actor is killed for good first: after its node died, Ray may still hold a restart
        of it pending, which would wait for the same CPUs as its replacement (on a cluster that
        has lost a node, neither would ever be placed). A replacement that cannot be placed within
        ``start_timeout_s`` stops the run with one line."""
        import ray
        from ray.exceptions import GetTimeoutError

        a = self.actors
        for i, w in enumerate(a.workers):
            if not a.alive(w):
                self._count_replacement(where, f"rollout actor {i}")
                a.stop(w)
                a.workers[i] = a.new_worker(i)
                try:
                    ray.get(a.workers[i].ready.remote(), timeout=self.policy.start_timeout_s)
                except GetTimeoutError:
                    raise ForgetfulError(
                        f"{where}: the replacement of rollout actor {i} was not placed within "
                        f"{self.policy.start_timeout_s:g} s (the cluster lacks free CPUs); add a node, then "
                        f"forgetful run --resume {self.out}") from None
        if not a.alive(a.learner):
            self._count_replacement(where, "learner")
            a.stop(a.learner)
            a.learner = a.new_learner()

    def _count_replacement(self, where: str, what: str) -> None:
        most = self.policy.max_replacements
        self.replaced += 1
        self.round_faults["replaced_actors"] += 1
        if self.replaced > most:
            raise ForgetfulError(f"{where}: {what} died again after {most} replacements; stopping "
                                 f"(continue with forgetful run --resume {self.out})")
        log.warning("%s: %s is dead beyond its restarts; replacing it (%d of %d)", where, what, self.replaced, most)

    def pids(self) -> dict[str, int]:
        """``{actor id: process id}`` of every actor; a changed pid under the same actor id means Ray
        restarted that actor (a replacement has a new actor id)."""
        return {i.actor_id: i.pid for i in self.actors.info().values()}


__all__ = ["ActorInfo", "Actors", "FaultGuard", "FaultPolicy", "classify", "one_line", "root_cause"]
