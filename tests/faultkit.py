"""Shared helpers of the fault, load, bad-input and security tests (real servers, real processes).

Not a test module (no ``test_`` prefix): the tests import it as a plain helper.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import psutil

from forgetful.envs import get_spec
from forgetful.errors import ForgetfulError
from forgetful.policy import shipped_policy_dir
from forgetful.runtime.config import RunConfig


def pendulum_policy() -> tuple[Path, tuple[str, ...]]:
    """The shipped pendulum policy for (g), else the one for (g, l)."""
    for feats in (("g",), ("g", "l")):
        try:
            d = shipped_policy_dir("pendulum", feats)
        except ForgetfulError:
            continue
        if (d / "j_star.json").is_file() and (d / "policy.safetensors").is_file():  # complete artifact
            return d, feats
    raise RuntimeError("no shipped pendulum policy (g) or (g, l)")


RUN_ID = "faults"


def tiny(**kw) -> RunConfig:
    """2 rounds x 2000 steps, one environment copy per actor (so a collection lasts long enough to
    be hit), 2 evaluation contexts per set, one epoch: a few seconds of work besides start-up."""
    pdir, feats = pendulum_policy()
    base = dict(env="pendulum", features=feats, policy=str(pdir), estimator="mlp-narrow", deletion="random",
                alpha=0.8, rounds=2, samples_per_round=2000, seed=0, actors=2, envs_per_actor=1,
                eval_contexts_per_set=2, train_protocol="early-stopping", max_epochs=1, run_id=RUN_ID)
    base.update(kw)
    return RunConfig(**base)


def tiny_cli_args(cfg: RunConfig) -> list[str]:
    """The ``forgetful run`` flags of ``cfg`` (same run as ``Run(cfg)``)."""
    return ["--env", cfg.env, "--features", ",".join(cfg.features), "--policy", cfg.policy,
            "--estimator", cfg.estimator, "--deletion", cfg.deletion, "--alpha", str(cfg.alpha),
            "--rounds", str(cfg.rounds), "--samples-per-round", str(cfg.samples_per_round), "--seed", str(cfg.seed),
            "--actors", str(cfg.actors), "--envs-per-actor", str(cfg.envs_per_actor),
            "--eval-contexts", str(cfg.eval_contexts_per_set), "--train-protocol", cfg.train_protocol,
            "--max-epochs", str(cfg.max_epochs),
            "--run-id", cfg.run_id]


class ProcessKiller(threading.Thread):
    """SIGKILLs the first process below this one whose title starts with ``title`` once armed.

    Ray names a worker process ``ray::Class.method`` while it runs that method, so a match is a
    process caught in the middle of that call.
    """

    def __init__(self, title: str, timeout: float = 180.0):
        super().__init__(daemon=True)
        self.title, self.timeout = title, timeout
        self.armed, self.done = threading.Event(), threading.Event()
        self.killed: int | None = None
        self.seen_titles: set[str] = set()

    def run(self) -> None:
        me = psutil.Process()
        deadline = time.monotonic() + self.timeout
        self.armed.wait(self.timeout)
        while time.monotonic() < deadline and not self.done.is_set():
            for p in me.children(recursive=True):
                try:
                    cmd = " ".join(p.cmdline())
                except psutil.Error:
                    continue
                if cmd.startswith("ray::"):
                    self.seen_titles.add(cmd.split()[0])
                if cmd.startswith(self.title):
                    os.kill(p.pid, signal.SIGKILL)
                    self.killed = p.pid
                    self.done.set()
                    return
            time.sleep(0.003)


def arm_on(message_part: str, *events: threading.Event):
    """A progress callback that sets ``events`` when a message containing ``message_part`` appears."""
    seen: list[str] = []

    def progress(msg: str) -> None:
        seen.append(msg)
        if message_part in msg:
            for e in events:
                e.set()

    progress.seen = seen  # type: ignore[attr-defined]
    return progress


def store_snapshot(client, run_id: str) -> dict:
    """Every key of ``run_id`` with its type and full value (for before/after comparisons)."""
    out = {}
    for k in sorted(client.scan_iter(match=f"fg:{{{run_id}}}:*", count=1000)):
        t = client.type(k)
        if t == b"string":
            v = client.get(k)
        elif t == b"hash":
            v = sorted(client.hgetall(k).items())
        elif t == b"zset":
            v = client.zrange(k, 0, -1, withscores=True)
        elif t == b"set":
            v = sorted(client.smembers(k))
        else:
            v = t
        out[k] = (t, v)
    return out


def payload_key(store, tid: str) -> tuple[str, str | None]:
    """(key, hash field) where the store keeps trajectory ``tid``'s bytes (one key per trajectory,
    or one hash of them: whichever layout the store uses)."""
    k = store.keys
    if hasattr(k, "payload"):
        return k.payload(tid), None
    return k.traj, tid


def put_raw(store, tid: str, raw: bytes) -> None:
    """Overwrite trajectory ``tid``'s stored bytes with ``raw``, straight into Redis."""
    key, field = payload_key(store, tid)
    if field is None:
        store.client.set(key, raw)
    else:
        store.client.hset(key, field, raw)


def get_raw(store, tid: str) -> bytes | None:
    key, field = payload_key(store, tid)
    return store.client.get(key) if field is None else store.client.hget(key, field)


def payload_count(store) -> int:
    k = store.keys
    if hasattr(k, "payload"):
        return sum(1 for _ in store.client.scan_iter(match=k.payload("*"), count=1000))
    return int(store.client.hlen(k.traj))


def check_store_consistent(store) -> dict:
    """Assert the store's invariants (index == values == counts) and return counts by round."""
    client = store.client
    ids = store.ids()
    assert len(ids) == len(set(ids)), "duplicate ids in the index"
    assert payload_count(store) == len(ids) == store.count(), "index and values disagree"
    by_round = store.count_by_round()
    assert sum(by_round.values()) == len(ids), (by_round, len(ids))
    members = store.members()
    for r, n in by_round.items():
        assert n == sum(1 for _, rr, _ in members if rr == r)
        assert store.steps_by_round()[r] == sum(t for _, rr, t in members if rr == r)
    return by_round


def spec_bounds(env: str, feature: str) -> tuple[float, float]:
    f = get_spec(env).feature(feature)
    return float(f.lower), float(f.upper)
