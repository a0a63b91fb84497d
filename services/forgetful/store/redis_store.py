"""The Redis-backed trajectory store of one run.

Key layout (all keys of a run share the Redis Cluster hash tag ``{run_id}``):

=========================  ======  ===========================================================
``fg:{run}:schema``        string  the run's :class:`TrajectorySchema` (protobuf), set once
``fg:{run}:t:ID``          string  the encoded Trajectory (protobuf) of trajectory ID
``fg:{run}:idx``           zset    trajectory id, score = origin round * 2**21 + T (canonical order)
``fg:{run}:count``         hash    ``n:R`` / ``s:R`` -> trajectories / steps of origin round R
``fg:{run}:ends``          hash    round -> JSON report of that round boundary
``fg:{run}:dels``          hash    round -> newline-joined ids deleted at that boundary
``fg:{run}:stat``          hash    ``last_round``, ``deleted_total``, ``refused_late``, ``gc_round``
``fg:{run}:cfg``           hash    ``seed``: the run seed the boundaries were drawn with;
                                   ``deletion``: the run's declared :class:`Deletion` (spec text)
``fg:{run}:corrupt``       set     ids whose stored value did not decode (seen by any reader)
``fg:{run}:meta:NAME``     string  small blobs (weights, manifests) put by other components
``fg:runs``                set     run ids with a schema or meta on this server (for list_runs)
=========================  ======  ===========================================================

Payloads are plain string keys, not fields of one hash: Redis stores a SET's value without
copying it, while HSET copies every 100 KB value once more (measured: 43 us against 3 us per call).

Every count, round and version lives in Redis (never only in this object), so any number of
processes on any hosts can share a run. The only per-object state is the schema cache (a schema
never changes once declared) and this reader's corrupt-entry tally.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from typing import Iterable, Sequence

import numpy as np
import redis
from redis.exceptions import NoScriptError, OutOfMemoryError, ResponseError

from . import lua
from .cluster import MOVED_ERRORS as CLUSTER_RETRY
from .cluster import is_cluster, masters, node_client, refresh
from .deletion import Deletion, RoundDeletion, matched_count, sample_positions, seed_words
from .errors import CorruptEntry, SchemaError, StoreError
from .server import check_no_eviction
from .trajectory import Trajectory, TrajectorySchema, decode, encode_parts

log = logging.getLogger("forgetful.store")

_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_META_KEY = re.compile(r"^[A-Za-z0-9._:/-]{1,200}$")


def check_run_id(run_id: str) -> str:
    """``run_id`` if it is usable in key names (letters, digits, ``.``, ``_``, ``-``; at most 128)."""
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id):
        raise StoreError(f"run id {run_id!r} is not valid: use 1-128 letters, digits, '.', '_' or '-', "
                         "starting with a letter or digit")
    return run_id


class _Keys:
    def __init__(self, run_id: str):
        p = f"fg:{{{run_id}}}:"
        self.prefix = p
        for name in ("schema", "idx", "count", "ends", "dels", "stat", "cfg", "corrupt"):
            setattr(self, name, p + name)

    def payload(self, tid: str) -> str:
        return f"{self.prefix}t:{tid}"

    def meta(self, key: str) -> str:
        return f"{self.prefix}meta:{key}"

    @property
    def end_keys(self) -> list[str]:
        return [self.idx, self.count, self.ends, self.dels, self.stat, self.cfg]


def _s(v: bytes | str) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


class TrajectoryStore:
    """All trajectories of one run on one Redis server, and the deletion applied at round ends.

    ``seed`` is the run seed: together with the round number it fixes which trajectories a
    boundary deletes and which a uniform round trains on. It is recorded at the first boundary and
    a later boundary with another seed is refused. Writes are checked against the run's schema
    before anything is sent; writes are idempotent by trajectory id.
    """

    def __init__(self, client: redis.Redis, run_id: str, seed: int = 0, *, batch_size: int = 64,
                 batch_bytes: int = 8 << 20, read_batch: int = 256):
        self.run_id = check_run_id(run_id)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise StoreError(f"run seed {seed!r} must be a non-negative integer")
        self.seed = int(seed)
        kw = getattr(getattr(client, "connection_pool", None), "connection_kwargs", {})
        if kw.get("decode_responses"):
            raise StoreError("the Redis client decodes responses to str; the store needs bytes "
                             "(create it with decode_responses=False, or use forgetful.store.connect)")
        self.client = client
        check_no_eviction(client, "this client's server")
        self.keys = _Keys(run_id)
        if not 1 <= int(batch_size) <= 1000:  # the index script unpacks a batch onto Lua's stack
            raise StoreError(f"batch_size {batch_size!r} must be between 1 and 1000")
        self.batch_size = int(batch_size)
        self.batch_bytes = int(batch_bytes)
        self.read_batch = int(read_batch)
        self._schema: TrajectorySchema | None = None
        self._arena: bytearray | None = None
        self._lock = threading.Lock()
        self._index = client.register_script(lua.INDEX)
        client.script_load(lua.INDEX)  # add() calls it by its SHA inside pipelines
        self._free = client.register_script(lua.FREE)
        self._end = client.register_script(lua.END_ROUND)
        self.skipped_corrupt = 0
        """Undecodable or off-schema entries this object has skipped while reading."""
        self.corrupt_keys: list[str] = []
        """Where they were: the payload keys of the skipped entries."""

    def __repr__(self) -> str:
        return f"TrajectoryStore(run_id={self.run_id!r}, seed={self.seed})"

    # -- schema -----------------------------------------------------------------------------
    def declare_schema(self, schema: TrajectorySchema) -> TrajectorySchema:
        """Record ``schema`` as the run's schema; a repeat with the same schema is a no-op.

        Raises SchemaError if the run already has a different schema.
        """
        if not isinstance(schema, TrajectorySchema):
            raise SchemaError(f"declare_schema needs a TrajectorySchema, got {type(schema).__name__}")
        self.client.sadd(RUNS_KEY, self.run_id)
        if not self.client.set(self.keys.schema, schema.to_bytes(), nx=True):
            existing = self.schema()
            if existing != schema:
                raise SchemaError(f"run {self.run_id!r} already has schema {existing.to_dict()}; "
                                  f"refusing {schema.to_dict()} (use another run id)")
        self._schema = schema
        return schema

    def schema(self) -> TrajectorySchema | None:
        """The run's declared schema, or None if none was declared yet."""
        if self._schema is None:
            raw = self.client.get(self.keys.schema)
            if raw is not None:
                self._schema = TrajectorySchema.from_bytes(raw)
        return self._schema

    def _require_schema(self) -> TrajectorySchema:
        s = self.schema()
        if s is None:
            raise SchemaError(f"run {self.run_id!r} has no schema yet: call store.declare_schema("
                              "TrajectorySchema.of(trajectory)) before adding")
        return s

    # -- writing ----------------------------------------------------------------------------
    def add(self, trajs: Iterable[Trajectory]) -> int:
        """Store ``trajs``; returns how many ids were new (rewrites replace, never duplicate).

        All trajectories are checked against the schema first: one bad trajectory stores nothing.
        Each batch (``batch_size`` trajectories or ``batch_bytes``) becomes visible at once, when
        its index script runs, so a concurrent round boundary sees a batch entirely or not at all.
        A trajectory that is not stored and whose origin round has already ended is refused (a
        late or replayed write: it would escape that round's deletion, or bring a deleted
        trajectory back); it is left out of the returned count, logged, and counted in
        ``stats()['refused_late_writes']``.
        """
        trajs = list(trajs)
        if not trajs:
            return 0
        schema = self._require_schema()
        for t in trajs:
            if not isinstance(t, Trajectory):
                raise SchemaError(f"add() takes Trajectory objects, got {type(t).__name__}")
            schema.check(t, self.run_id)
        # Batches: at most batch_size trajectories and (beyond the first) batch_bytes each.
        new, i = 0, 0
        while i < len(trajs):
            j, size = i, 0
            while j < len(trajs) and j - i < self.batch_size:
                size += trajs[j].observations.nbytes + trajs[j].actions.nbytes
                if j > i and size > self.batch_bytes:
                    break
                j += 1
            new += self._write(trajs[i:j], i)
            i = j
        return new

    def _encode_batch(self, trajs: Sequence[Trajectory], keys: Sequence[bytes]) -> memoryview:
        """``SET key payload`` for every trajectory as one RESP byte stream in a reusable buffer.

        Why by hand: redis-py (with hiredis) packs each command into a fresh bytes object, a second
        copy of every 100 KB payload, on freshly allocated pages that cost the kernel more page
        faults than the copy itself. Here each payload is encoded once, straight into its place in
        the command stream, and the buffer is reused. The view is valid until the next call;
        _write sends it before that.
        """
        parts = [encode_parts(t) for t in trajs]
        heads = []
        total = 0
        for k, ps in zip(keys, parts):
            n = sum(len(p) for p in ps)
            h = b"*3\r\n$3\r\nSET\r\n$%d\r\n%b\r\n$%d\r\n" % (len(k), k, n)
            heads.append(h)
            total += len(h) + n + 2
        if self._arena is None or len(self._arena) < total:
            self._arena = bytearray(max(total, 2 * len(self._arena or b"")))
        arena, off = self._arena, 0
        for h, ps in zip(heads, parts):
            for p in (h, *ps, b"\r\n"):
                end = off + len(p)
                arena[off:end] = p
                off = end
        return memoryview(arena)[:off]

    def _write(self, trajs: Sequence[Trajectory], stored_before: int) -> int:
        with self._lock:  # the encode buffer is reused: one batch in flight per store object
            return self._write_locked(trajs, stored_before)

    def _write_locked(self, trajs: Sequence[Trajectory], stored_before: int) -> int:
        keys = [self.keys.idx, self.keys.count, self.keys.stat]
        payload_keys, args = [], []  # one per trajectory, duplicates included (the script pairs KEYS and ARGV)
        for t in trajs:
            tid = t.id
            payload_keys.append(self.keys.payload(tid))
            args += [tid, int(t.round), t.steps, index_score(t.round, t.steps)]
        keys += payload_keys
        stream = self._encode_batch(trajs, [k.encode() for k in payload_keys])
        # No MULTI: the payload SETs run as they stream in (a transaction would hold them until
        # EXEC and double the wait), and the index script is the commit point - atomic, and it
        # indexes only payloads that are really there. A payload whose index step never ran is
        # invisible to readers and counts (no index entry) and is indexed by a retry.
        for attempt in (0, 1):
            replies = self._exchange(stream, len(trajs), ("EVALSHA", self._index.sha, len(keys), *keys, *args))
            errors = [r for r in replies if isinstance(r, ResponseError)]
            if isinstance(replies[-1], NoScriptError) and not attempt:
                self.client.script_load(lua.INDEX)  # a restarted or flushed server
                continue
            for e in errors:
                if isinstance(e, OutOfMemoryError) or "OOM" in str(e):
                    raise self._oom(e, stored_before) from None
            if errors:
                raise errors[0]
            break
        new, late = int(replies[-1][0]), int(replies[-1][1])
        if late:
            log.warning("run %s: refused %d trajectories of rounds that have already ended", self.run_id, late)
        return new

    def _exchange(self, stream: memoryview, n_sets: int, last: tuple) -> list:
        """Send the SET stream and the ``last`` command on one connection; the n_sets + 1 replies.

        Error replies are returned, not raised, so every reply is read and the connection stays in
        step. A lost connection is retried with the client's retry policy (as redis-py's pipelines
        do): the whole exchange is idempotent.
        """
        if is_cluster(self.client):
            return self._exchange_cluster(stream, n_sets, last)
        return self._exchange_on(self.client.connection_pool, stream, n_sets, last)

    def _exchange_cluster(self, stream: memoryview, n_sets: int, last: tuple) -> list:
        """:meth:`_exchange` on a Redis Cluster: on the master of the run's slot (all of its keys
        share it). After a lost connection or a moved slot (a failover) the slot map is read again
        and the whole exchange resent, for as long as the client's retries would wait."""
        retry = getattr(self.client, "retry", None)
        deadline = time.monotonic() + _retry_budget_s(retry)
        while True:
            node = node_client(self.client, self.keys.idx)
            try:
                replies = self._exchange_on(node.connection_pool, stream, n_sets, last)
            except CLUSTER_RETRY as e:
                log.warning("run %s: cluster node lost (%s: %s); finding the slot's master again", self.run_id,
                            type(e).__name__, e)
            else:
                if not any(isinstance(r, CLUSTER_RETRY) for r in replies):
                    return replies
                log.warning("run %s: the run's slot moved (%s); resending the batch", self.run_id,
                            next(r for r in replies if isinstance(r, CLUSTER_RETRY)))
            refresh(self.client, self.keys.idx, deadline)

    @staticmethod
    def _exchange_on(pool, stream: memoryview, n_sets: int, last: tuple) -> list:
        try:
            conn = pool.get_connection()
        except TypeError:  # redis-py before 5.3 wants a command name
            conn = pool.get_connection("SET")

        def once() -> list:
            conn.send_packed_command([stream, *conn.pack_command(*last)])
            replies = []
            for _ in range(n_sets + 1):
                try:
                    replies.append(conn.read_response())
                except ResponseError as e:
                    replies.append(e)
            return replies

        try:
            return conn.retry.call_with_retry(once, lambda error, *_: conn.disconnect())
        except BaseException:
            conn.disconnect()  # replies may be left unread on it
            raise
        finally:
            pool.release(conn)

    def _oom(self, e: Exception, stored_before: int) -> StoreError:
        why = str(e).split("caused error: ")[-1]  # without redis-py's echo of the command and its bytes
        return StoreError(f"Redis is out of memory (maxmemory reached; noeviction refuses writes) storing run "
                          f"{self.run_id!r}: {why} The first {stored_before} trajectories of this add() were "
                          "stored; of the failed batch, only trajectories whose payload fitted may be, and "
                          "every stored one is indexed and counted. Raise maxmemory or free space, then retry "
                          "(writes are idempotent)")

    # -- counting ---------------------------------------------------------------------------
    def _counts(self) -> dict[str, int]:
        return {_s(k): int(v) for k, v in self.client.hgetall(self.keys.count).items()}

    def count(self) -> int:
        """Number of stored trajectories."""
        return int(self.client.zcard(self.keys.idx))

    def count_steps(self) -> int:
        """Number of stored environment steps (sum of T)."""
        return sum(v for k, v in self._counts().items() if k.startswith("s:"))

    def count_by_round(self) -> dict[int, int]:
        """Stored trajectories by origin round (rounds with none left are omitted), ascending."""
        c = self._counts()
        out = {int(k[2:]): v for k, v in c.items() if k.startswith("n:") and v > 0}
        return dict(sorted(out.items()))

    def steps_by_round(self) -> dict[int, int]:
        """Stored steps by origin round (rounds with none left are omitted), ascending."""
        c = self._counts()
        out = {int(k[2:]): v for k, v in c.items() if k.startswith("s:") and c.get("n:" + k[2:], 0) > 0}
        return dict(sorted(out.items()))

    def ids(self) -> list[str]:
        """Stored ids in canonical order: by origin round, then length, then id (bytewise)."""
        return [_s(m) for m in self.client.zrange(self.keys.idx, 0, -1)]

    def members(self) -> list[tuple[str, int, int]]:
        """(id, origin round, steps) of every stored trajectory, in canonical order."""
        out = []
        for m, sc in self.client.zrange(self.keys.idx, 0, -1, withscores=True):
            r, t = divmod(int(sc), SCORE_SHIFT)
            out.append((_s(m), r, t))
        return out

    # -- the run's deletion strategy, declared once --------------------------------------
    def declare_deletion(self, deletion: Deletion) -> Deletion:
        """Record ``deletion`` as the run's strategy (once, in the ``cfg`` hash) and return it.

        Declaring the same strategy again is a no-op; any other is refused: a run's data is
        deleted (or weighted) by one rule from its first boundary to its last.
        """
        if not isinstance(deletion, Deletion):
            raise StoreError(f"deletion must be a Deletion value, got {deletion!r}")
        spec = deletion.to_spec()
        self.client.hsetnx(self.keys.cfg, "deletion", spec)
        have = self.client.hget(self.keys.cfg, "deletion")
        if have is not None and _s(have) != spec:
            raise StoreError(f"run {self.run_id!r} was declared with deletion {_s(have)}, not {spec}; "
                             f"a run keeps one deletion strategy (use another run id)")
        return deletion

    def declared_deletion(self) -> Deletion | None:
        """The run's declared deletion strategy (None before :meth:`declare_deletion`)."""
        have = self.client.hget(self.keys.cfg, "deletion")
        return Deletion.from_spec(_s(have)) if have is not None else None

    def _deletion_for(self, deletion: Deletion | None, what: str) -> Deletion:
        """``deletion`` checked against the declared one, or the declared one when None."""
        declared = self.declared_deletion()
        if deletion is None:
            if declared is None:
                raise StoreError(f"run {self.run_id!r}: {what} needs a deletion strategy; none was declared")
            return declared
        if not isinstance(deletion, Deletion):
            raise StoreError(f"deletion must be a Deletion value, got {deletion!r}")
        if declared is not None and deletion != declared and not (
                declared.name == "adaptive" and deletion.name == "adaptive" and deletion.alpha in declared.alpha_set):
            raise StoreError(f"run {self.run_id!r} was declared with deletion {declared.to_spec()}, not "
                             f"{deletion.to_spec()}")
        return deletion

    # -- reading ----------------------------------------------------------------------------
    def read(self, ids: Sequence[str] | None = None) -> list[Trajectory]:
        """The stored trajectories (all, in canonical order, or those of ``ids`` in that order).

        Ids not stored (never written, or deleted) are left out. A stored value that does not
        decode, or does not match the run's schema or its own key, is skipped: counted in
        :attr:`skipped_corrupt`, its key appended to :attr:`corrupt_keys`, logged, and recorded in
        Redis for ``stats()``. Nothing in a value is ever executed (no pickle).
        """
        explicit = ids is not None
        ids = self.ids() if ids is None else [str(i) for i in ids]
        schema = self.schema()
        out: list[Trajectory] = []
        for a in range(0, len(ids), self.read_batch):
            chunk = ids[a:a + self.read_batch]
            if explicit and chunk:  # only indexed ids: a deleted one's payload may not be freed yet
                chunk = [i for i, sc in zip(chunk, self.client.zmscore(self.keys.idx, chunk)) if sc is not None]
                if not chunk:
                    continue
            for tid, raw in zip(chunk, self.client.mget([self.keys.payload(i) for i in chunk])):
                if raw is None:
                    continue
                try:
                    t = decode(raw)
                    if t.id != tid:
                        raise CorruptEntry(f"value holds trajectory {t.id}, not {tid}")
                    if schema is not None:
                        schema.check(t, self.run_id)
                except (CorruptEntry, SchemaError) as e:
                    self._corrupt(tid, e)
                    continue
                out.append(t)
        return out

    def _corrupt(self, tid: str, err: Exception) -> None:
        key = self.keys.payload(tid)
        self.skipped_corrupt += 1
        self.corrupt_keys.append(key)
        log.warning("skipping corrupt trajectory entry %s: %s", key, err)
        try:
            self.client.sadd(self.keys.corrupt, tid)
        except redis.exceptions.RedisError:  # reporting must not stop a reader
            pass

    def training_set(self, round: int, deletion: Deletion | None = None) -> list[Trajectory]:
        """What the learner trains on in ``round``.

        ``uniform(alpha)``: a seeded uniform sample of the stored trajectories (every round ever
        collected; uniform deletes nothing), drawn afresh each round from (run seed, round), of as
        many as random deletion at alpha would hold now (:func:`~forgetful.store.deletion.matched_count`
        of the per-round counts): the two strategies train on equal amounts of data. Every other
        strategy: everything stored (their deletion already happened at the previous boundaries;
        age-weighted weights, rather than drops, the old rounds when minibatches are drawn).
        ``deletion`` defaults to the run's declared one, and must agree with it when given.
        """
        _check_round(round)
        deletion = self._deletion_for(deletion, "training_set")
        if deletion.name != "uniform":
            return self.read()
        ids = self.ids()
        k = min(len(ids), matched_count(self.count_by_round(), deletion.alpha, round))
        keep = sample_positions(len(ids), k, self.seed, round, "uniform")
        return self.read([ids[p] for p in keep])

    # -- round boundary ---------------------------------------------------------------------
    def end_round(self, round: int, deletion: Deletion | None = None) -> RoundDeletion:
        """Apply ``deletion`` at the end of ``round``, atomically, and return what it did.

        Random and stale delete exactly round((1-alpha) N) of the N trajectories stored at that
        instant (see :mod:`forgetful.store.deletion` for the plan), adaptive as random with the
        alpha chosen for this boundary (``declared.chosen(alpha)``); uniform, age-weighted and none
        delete nothing. ``deletion`` defaults to the run's declared one and must agree with it.
        A batch written concurrently becomes visible wholly before the boundary (and may be
        deleted) or wholly after it (and is kept). The deletion is the atomic removal from the
        index; the payloads are freed right after (a later boundary finishes that if this process
        dies in between). Calling it again for the same round changes nothing and returns
        the recorded report; a different strategy for an ended round, a round not after the last
        ended one, or another run seed than earlier boundaries used is refused.
        """
        _check_round(round)
        deletion = self._deletion_for(deletion, "end_round")
        if deletion.name == "adaptive" and deletion.alpha_set:
            raise StoreError(f"run {self.run_id!r}: an adaptive boundary needs its chosen alpha "
                             f"(end_round(round, declared.chosen(alpha)))")
        args = [int(round), deletion.name, repr(deletion.alpha), repr(1.0 - deletion.alpha),
                *seed_words(self.seed, round, deletion.name), self.seed]
        self._finish_free()  # a previous boundary whose caller died before freeing its payloads
        try:
            report_raw, joined = self._end(keys=self.keys.end_keys, args=args)
        except ResponseError as e:
            raise StoreError(f"run {self.run_id!r}: cannot end round {round}: {e}") from None
        rep = json.loads(report_raw)
        joined = _s(joined)
        if joined and self.client.hget(self.keys.stat, "gc_round") == str(int(round)).encode():
            self._free_payloads(int(round), joined.split("\n"))  # fresh boundary: free its payloads
        result = RoundDeletion(round=int(rep["round"]), strategy=rep["strategy"], alpha=float(rep["alpha"]),
                               before=int(rep["before"]), deleted=int(rep["deleted"]),
                               remaining=int(rep["remaining"]),
                               deleted_ids=tuple(joined.split("\n")) if joined else ())
        if (result.strategy, result.alpha) != (deletion.name, deletion.alpha):
            raise StoreError(f"run {self.run_id!r}: round {round} already ended with "
                             f"{result.strategy}({result.alpha:g}), not {deletion}")
        return result

    def _free_payloads(self, round: int, ids: list[str]) -> int:
        """UNLINK the payloads of ``ids`` (deleted at ``round``'s boundary) unless re-indexed."""
        freed = 0
        for a in range(0, len(ids), 1000):
            chunk = ids[a:a + 1000]
            freed += int(self._free(keys=[self.keys.idx, *map(self.keys.payload, chunk)], args=chunk))
        # Clear the mark unless a later boundary has already set its own.
        if self.client.hget(self.keys.stat, "gc_round") == str(round).encode():
            self.client.hdel(self.keys.stat, "gc_round")
        return freed

    def _finish_free(self) -> None:
        mark = self.client.hget(self.keys.stat, "gc_round")
        if mark is not None:
            joined = self.client.hget(self.keys.dels, mark)
            self._free_payloads(int(mark), _s(joined).split("\n") if joined else [])

    def round_reports(self) -> list[RoundDeletion]:
        """Every recorded round boundary, by round (without deleted ids)."""
        out = []
        for _, v in self.client.hgetall(self.keys.ends).items():
            rep = json.loads(v)
            out.append(RoundDeletion(round=int(rep["round"]), strategy=rep["strategy"], alpha=float(rep["alpha"]),
                                     before=int(rep["before"]), deleted=int(rep["deleted"]),
                                     remaining=int(rep["remaining"])))
        return sorted(out, key=lambda r: r.round)

    # -- statistics -------------------------------------------------------------------------
    def stats(self) -> dict:
        """A JSON-ready summary: totals and per-origin-round trajectories/steps/bytes, boundaries,
        deletions so far, corrupt entries seen, and memory (payload bytes; server memory)."""
        c = self._counts()
        by_round: dict[str, dict[str, int]] = {}
        for k, v in c.items():
            kind, r = k.split(":", 1)
            d = by_round.setdefault(r, {"trajectories": 0, "steps": 0})
            d[{"n": "trajectories", "s": "steps"}[kind]] = v
        by_round = {r: d for r, d in sorted(by_round.items(), key=lambda kv: int(kv[0])) if d["trajectories"] > 0}
        st = {_s(k): int(v) for k, v in self.client.hgetall(self.keys.stat).items()}
        schema = self.schema()
        pipe = self.client.pipeline(transaction=False)
        pipe.zcard(self.keys.idx)
        pipe.scard(self.keys.corrupt)
        n, corrupt = pipe.execute()
        return {
            "run_id": self.run_id,
            "schema": schema.to_dict() if schema else None,
            "deletion": (lambda d: d.to_spec() if d else None)(self.declared_deletion()),
            "trajectories": int(n),
            "steps": sum(d["steps"] for d in by_round.values()),
            "by_origin_round": by_round,
            "rounds_ended": [r.to_dict() for r in self.round_reports()],
            "deleted_total": st.get("deleted_total", 0),
            "refused_late_writes": st.get("refused_late", 0),
            "corrupt_entries_seen": int(corrupt),
            "memory": {"trajectories_bytes_estimate": self._payload_memory(int(n)),
                       "index_bytes_estimate": self._memory_usage(self.keys.idx),
                       "server_used_memory_bytes": server_memory(self.client)},
        }

    def _memory_usage(self, key: str) -> int | None:
        # MEMORY USAGE samples a few fields of a hash: cheap, and an estimate for large ones.
        try:
            v = self.client.memory_usage(key, samples=64)
            return int(v) if v is not None else 0
        except redis.exceptions.ResponseError:
            return None

    def _payload_memory(self, n: int, sample: int = 32) -> int | None:
        """Estimated memory of the run's payload keys: mean MEMORY USAGE of a sample, times n."""
        if n == 0:
            return 0
        ids = [_s(i) for i in self.client.zrange(self.keys.idx, 0, sample - 1)]
        sizes = [self._memory_usage(self.keys.payload(i)) for i in ids]
        sizes = [v for v in sizes if v]
        return int(sum(sizes) / len(sizes) * n) if sizes else None

    # -- small blobs ------------------------------------------------------------------------
    def put_meta(self, key: str, value: bytes) -> None:
        """Store the bytes ``value`` under the run's metadata ``key`` (e.g. published weights)."""
        if not isinstance(key, str) or not _META_KEY.match(key):
            raise StoreError(f"meta key {key!r} is not valid: 1-200 of letters, digits and . _ : / -")
        if not isinstance(value, (bytes, bytearray, memoryview)):
            raise StoreError(f"meta value for {key!r} must be bytes (serialise it first), got {type(value).__name__}")
        self.client.sadd(RUNS_KEY, self.run_id)
        self.client.set(self.keys.meta(key), bytes(value))

    def get_meta(self, key: str) -> bytes | None:
        """The bytes stored under ``key``, or None."""
        if not isinstance(key, str) or not _META_KEY.match(key):
            raise StoreError(f"meta key {key!r} is not valid: 1-200 of letters, digits and . _ : / -")
        return self.client.get(self.keys.meta(key))

    def drop(self) -> int:
        """Delete every key of the run (trajectories, index, reports, meta); returns keys removed.

        Iterates the server's keyspace (SCAN), so it takes time proportional to the whole server."""
        removed = 0
        batch: list = []
        for k in self.client.scan_iter(match=self.keys.prefix + "*", count=1000):
            batch.append(k)
            if len(batch) >= 500:
                removed += self.client.unlink(*batch)
                batch = []
        if batch:
            removed += self.client.unlink(*batch)
        self.client.srem(RUNS_KEY, self.run_id)
        self._schema = None
        return int(removed)


def _retry_budget_s(retry) -> float:
    """Seconds a redis-py Retry would keep retrying (its backoff summed), at least 30."""
    total = 0.0
    try:
        for n in range(1, retry.get_retries() + 1):
            total += retry._backoff.compute(n)
    except AttributeError:  # another Retry implementation
        pass
    return max(total, 30.0)


SCORE_SHIFT = 2**21
"""Index score = origin round * SCORE_SHIFT + T (see lua.py); T < SCORE_SHIFT, round < 2**31."""


def index_score(round: int, steps: int) -> str:
    """The index score of a trajectory, formatted exactly (Lua would round it)."""
    return str(int(round) * SCORE_SHIFT + int(steps))


def _check_round(round: object) -> None:
    if isinstance(round, bool) or not isinstance(round, (int, np.integer)) or round < 0:
        raise StoreError(f"round {round!r} must be a non-negative integer")


def server_memory(client: redis.Redis) -> int | None:
    """``used_memory`` of the server in bytes (of a cluster: summed over its masters), or None
    where INFO is not permitted."""
    try:
        if is_cluster(client):
            return sum(int(m.info("memory").get("used_memory")) for m in masters(client))
        return int(client.info("memory").get("used_memory"))
    except (redis.exceptions.ResponseError, TypeError, ValueError):
        return None


RUNS_KEY = "fg:runs"
"""Set of run ids on the server (outside every run's hash tag: it spans runs)."""


def list_runs(client: redis.Redis) -> list[str]:
    """Run ids with a declared schema or metadata on this server, sorted."""
    return sorted(_s(r) for r in client.smembers(RUNS_KEY))
