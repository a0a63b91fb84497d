"""Shared helpers of the fault, load, bad-input and security tests (real servers, real processes).

Not a test module (no ``test_`` prefix): the tests import it as a plain helper.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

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


# -- faults fired from inside Ray workers, at named points ----------------------------------------
#
# The module-scoped Ray cluster of the fault tests (conftest.py) starts every worker with
# :func:`install_fault_points` as its ``worker_process_setup_hook`` (a public Ray API). It wraps two
# store methods in that worker so that, at a named point of a named round, the worker fires the
# fault armed for it: SIGKILL itself (dies in the middle of the Ray call it is serving) or SIGKILL
# another process (redis-server). Nothing fires unless the test armed that point, so the other
# tests on the cluster run untouched.
#
# Points (the round is the one the call serves):
#   ``collect``  RolloutWorker.collect, right before its first store write of the round (every
#                environment step of its share taken, nothing written yet);
#   ``written``  RolloutWorker.collect, right after that write (its trajectories are in the store,
#                the call has not returned: a retried call writes the same ids again);
#   ``train``    Learner.train, right after it read its training set (nothing trained or published).

#: Environment variable (set in the cluster's runtime_env) naming the folder that holds armed faults.
FAULTS_ENV = "FGTEST_FAULT_DIR"


def arm(fault_dir: Path, point: str, round_: int, target: int | None = None) -> Path:
    """Arm ``point`` of round ``round_``: the first worker to reach it SIGKILLs ``target`` (a pid),
    or itself when ``target`` is None. Fires once; :func:`fired` says which process fired it."""
    f = Path(fault_dir) / f"{point}@{round_}"
    f.write_text("self" if target is None else str(int(target)))
    return f


def fired(fault_dir: Path, point: str, round_: int) -> list[int]:
    """Pids of the processes that fired ``point`` of round ``round_`` (at most one)."""
    return [int(p.name.rsplit("-", 1)[1]) for p in Path(fault_dir).glob(f"{point}@{round_}.fired-*")]


def _fire(point: str, round_: int) -> None:
    d = os.environ.get(FAULTS_ENV)
    if not d:
        return
    armed = Path(d) / f"{point}@{round_}"
    claimed = armed.with_name(f"{armed.name}.fired-{os.getpid()}")
    try:
        os.rename(armed, claimed)  # atomic: exactly one process fires an armed fault
    except FileNotFoundError:
        return
    what = claimed.read_text().strip()
    os.kill(os.getpid() if what == "self" else int(what), signal.SIGKILL)


def install_fault_points() -> None:
    """Ray ``worker_process_setup_hook``: wrap the store methods behind the points listed above."""
    from forgetful.store.redis_store import TrajectoryStore

    add, training_set = TrajectoryStore.add, TrajectoryStore.training_set

    def add_with_fault(self, trajs):
        trajs = list(trajs)
        if trajs:
            _fire("collect", int(trajs[0].round))
        n = add(self, trajs)
        if trajs:
            _fire("written", int(trajs[0].round))
        return n

    def training_set_with_fault(self, round, deletion):  # noqa: A002 - the store's own name
        out = training_set(self, round, deletion)
        _fire("train", int(round))
        return out

    TrajectoryStore.add, TrajectoryStore.training_set = add_with_fault, training_set_with_fault


def wait_for_exit(pid: int, timeout: float) -> bool:
    """Block until process ``pid`` exits (True) or ``timeout`` seconds pass (False), without
    reaping it (a pidfd: its parent still collects the exit status)."""
    import select

    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        return bool(select.select([fd], [], [], timeout)[0])
    finally:
        os.close(fd)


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
