"""Faults actually injected into real runs: a real local Ray cluster, real redis-server processes.

Each test makes one fault happen during a tiny run (2 rounds x 2000 steps) and checks, from
result.json and from the store itself, that nothing was lost, duplicated or published twice; the
uninterrupted run with the same seed (``baseline``) is the reference wherever the components are
deterministic. docs/reliability.md lists what each test shows.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from faultkit import RUN_ID, arm, check_store_consistent, fired, tiny, tiny_cli_args, wait_for_exit
from forgetful.errors import ForgetfulError
from forgetful.estimator.table import WeightsTable
from forgetful.estimator.weights import parse_manifest
from forgetful.runtime.config import DeployConfig
from forgetful.runtime.coordinator import Run
from forgetful.store import EmbeddedRedis, TrajectoryStore

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def baseline(ray_cluster, tmp_path_factory):
    """The uninterrupted run (its own Redis, kept for the comparisons)."""
    server = EmbeddedRedis(tcp=True)
    out = tmp_path_factory.mktemp("baseline")
    res = Run(tiny(), out, deploy=DeployConfig(redis=server.url)).execute()
    client = server.client()
    store = TrajectoryStore(client, RUN_ID)
    snap = {"ids": store.ids(), "by_round": store.count_by_round()}
    yield res, snap
    client.close()
    server.stop()


def _same_as_baseline(res: dict, store, baseline, j_pi: bool = True) -> None:
    base, snap = baseline
    assert store.ids() == snap["ids"], "surviving trajectory ids differ from the uninterrupted run"
    assert store.count_by_round() == snap["by_round"]
    for a, b in zip(res["rounds"], base["rounds"]):
        for k in ("collected_trajectories", "collected_steps", "store_by_origin_round", "deleted_trajectories",
                  "trained_trajectories", "weights_version"):
            assert a[k] == b[k], (k, a[k], b[k])
        for k in ("train_loss", "val_loss"):
            if b[k] is None:
                assert a[k] is None, (k, a[k])
            else:
                assert a[k] == pytest.approx(b[k], rel=1e-6, abs=1e-9), (k, a[k], b[k])
    if j_pi:
        assert [e["j_pi"] for e in res["eval"]] == pytest.approx([e["j_pi"] for e in base["eval"]], rel=1e-6)


def _versions_once(table: WeightsTable, rounds: int) -> None:
    """Versions 1..rounds present exactly once (each manifest names its own version), none beyond."""
    assert table.latest_version() == rounds
    client = table.client
    keys = sorted(k.decode() for k in client.scan_iter(match=f"fg:{{{RUN_ID}}}:meta:weights:*:manifest"))
    assert len(keys) == rounds, keys
    for v in range(1, rounds + 1):
        manifest, _ = table.get(v)
        assert parse_manifest(manifest).version == v


@pytest.fixture()
def server(redis_factory):
    return redis_factory(appendonly=True, appendfsync="always")


def _killed(fault_dir: Path, point: str, round_: int) -> int:
    """The pid of the worker that fired ``point`` of ``round_``, checked dead."""
    pids = fired(fault_dir, point, round_)
    assert len(pids) == 1, f"{point} of round {round_} fired {len(pids)} times"
    assert not psutil.pid_exists(pids[0]) or psutil.Process(pids[0]).status() == psutil.STATUS_ZOMBIE
    return pids[0]


def test_rollout_actor_killed_mid_collect(ray_cluster, fault_dir, baseline, server, tmp_path) -> None:
    """A rollout worker SIGKILLs itself inside its round-2 collect call, right after it wrote its
    trajectories and before it reported them: Ray restarts it, the retried call writes the same ids
    again, and the run ends as the uninterrupted one (no id twice, no step more)."""
    arm(fault_dir, "written", 2)
    Run(tiny(), tmp_path, deploy=DeployConfig(redis=server.url)).execute()
    _killed(fault_dir, "written", 2)
    on_disk = json.loads((tmp_path / "result.json").read_text())
    r2 = on_disk["rounds"][1]
    assert r2["collected_steps"] == 2000
    assert r2["faults"]["restarted_actors"] + r2["faults"]["replaced_actors"] >= 1, r2["faults"]
    client = server.client()
    store = TrajectoryStore(client, RUN_ID)
    check_store_consistent(store)
    _same_as_baseline(on_disk, store, baseline)
    client.close()


def test_learner_killed_mid_training(ray_cluster, fault_dir, baseline, server, tmp_path) -> None:
    """The learner SIGKILLs itself inside its round-2 train call, after reading its training set
    and before training or publishing anything."""
    arm(fault_dir, "train", 2)
    res = Run(tiny(), tmp_path, deploy=DeployConfig(redis=server.url)).execute()
    _killed(fault_dir, "train", 2)
    r2 = res["rounds"][1]
    assert r2["faults"]["restarted_actors"] + r2["faults"]["replaced_actors"] >= 1, r2["faults"]
    client = server.client()
    store = TrajectoryStore(client, RUN_ID)
    _versions_once(WeightsTable(store), 2)
    check_store_consistent(store)
    # The restarted learner warm-started from version 1: round 2's losses equal the baseline's
    # (a cold start from fresh weights would not reproduce them).
    _same_as_baseline(res, store, baseline)
    client.close()


OUTAGE_S = 3.0


def test_redis_killed_and_restarted_mid_collect(ray_cluster, fault_dir, baseline, server, tmp_path, caplog) -> None:
    """The first rollout worker to write round 2 SIGKILLs redis-server right before its write;
    the server is restarted OUTAGE_S later on the same port and directory (AOF, appendfsync
    always): the run rides it out and loses nothing."""
    arm(fault_dir, "collect", 2, target=server.pid)
    events: list[str] = []
    over = threading.Event()

    def outage() -> None:
        # Woken by the worker's SIGKILL (or, if the fault never fired, by the fixture's stop).
        if not wait_for_exit(server.pid, 600) or over.is_set():
            return
        server.kill()  # collects the exit status; the server is already gone
        events.append("killed")
        time.sleep(OUTAGE_S)  # the outage itself
        server.restart()
        events.append("restarted")

    t = threading.Thread(target=outage, daemon=True)
    t.start()
    caplog.set_level("WARNING")
    try:
        res = Run(tiny(), tmp_path, deploy=DeployConfig(redis=server.url)).execute()
    finally:
        over.set()
    t.join(30)
    assert events == ["killed", "restarted"]
    assert len(fired(fault_dir, "collect", 2)) == 1
    client = server.client()
    store = TrajectoryStore(client, RUN_ID)
    check_store_consistent(store)
    _versions_once(WeightsTable(store), 2)
    _same_as_baseline(res, store, baseline)
    # The retries were bounded and logged: by the actors' clients (in their Ray worker logs) or
    # by the driver's own client and the coordinator.
    logs = "\n".join(p.read_text(errors="replace") for p in Path(ray_cluster).rglob("worker-*.err"))
    logs += "\n".join(r.getMessage() for r in caplog.records)
    assert "redis connection failed" in logs or "waiting for Redis" in logs
    assert res["store_durability"] == {"appendonly": "yes", "appendfsync": "always"}
    client.close()


def test_resume_after_the_last_weights_were_published_acts_with_the_rounds_own(ray_cluster, baseline, server,
                                                                                tmp_path) -> None:
    """The driver died after round 2 published weights version 2 and ended its boundary, before
    state.json recorded the round. The resume collects round 2 again: with version 1, the round's
    own weights (not the latest published, which gave a policy lag of -1 and a run that could never
    finish), and the run ends as the uninterrupted one."""
    Run(tiny(), tmp_path, deploy=DeployConfig(redis=server.url)).execute()
    state = json.loads((tmp_path / "state.json").read_text())
    assert state["completed_rounds"] == [1, 2]
    state["completed_rounds"] = [1]
    state["rounds"] = [e for e in state["rounds"] if e["round"] == 1]
    state.pop("deployment", None)
    (tmp_path / "state.json").write_text(json.dumps(state))
    (tmp_path / "result.json").unlink()
    client = server.client()
    store = TrajectoryStore(client, RUN_ID)
    assert WeightsTable(store).latest_version() == 2 and max(e.round for e in store.round_reports()) == 2
    res = Run.resume(tmp_path, DeployConfig(redis=server.url)).execute()
    assert [e["weights_version"] for e in res["rounds"]] == [1, 2]
    assert [e["weights_versions_used"] for e in res["rounds"]] == [[0], [1]]
    check_store_consistent(store)
    _versions_once(WeightsTable(store), 2)
    _same_as_baseline(res, store, baseline)
    client.close()


def test_store_full_stops_cleanly_and_evicts_nothing(ray_cluster, redis_factory, tmp_path) -> None:
    s = redis_factory()
    c = s.client()
    # Room for round 1 (about 10 trajectories of 5 KB plus the weights) but not for round 2.
    used = int(c.info("memory")["used_memory"])
    c.config_set("maxmemory", used + 400_000)
    with pytest.raises(ForgetfulError) as ei:
        Run(tiny(samples_per_round=2000, rounds=6, actors=1, envs_per_actor=4), tmp_path,
            deploy=DeployConfig(redis=s.url)).execute()
    msg = str(ei.value)
    assert "\n" not in msg and "maxmemory" in msg and "full" in msg, msg
    assert c.info("stats")["evicted_keys"] == 0
    store = TrajectoryStore(c, RUN_ID)
    by_round = check_store_consistent(store)
    state = json.loads((tmp_path / "state.json").read_text())
    done = state["completed_rounds"]
    assert done and len(done) < 6
    # Every completed round's boundary is recorded, and the store agrees with the last one.
    last = sorted(state["rounds"], key=lambda e: e["round"])[-1]
    after = {k: v for k, v in last["store_by_origin_round"].items()}
    assert sum(by_round.get(int(k), 0) for k in after) <= sum(after.values())
    assert max(e.round for e in store.round_reports()) == done[-1]
    c.close()


def _tree(pid: int) -> list[psutil.Process]:
    try:
        p = psutil.Process(pid)
        return [p, *p.children(recursive=True)]
    except psutil.Error:
        return []


def _kill_session(sid: int | None, marker: str) -> None:
    """SIGKILL what the test started: processes of the session ``sid`` (the CLI's, started with
    start_new_session) and those whose command line names ``marker`` (its private Ray folder)."""
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            if (sid is not None and os.getsid(p.pid) == sid) or marker in " ".join(p.info["cmdline"] or []):
                p.kill()
        except (psutil.Error, ProcessLookupError, PermissionError):
            pass


def _wait_for_line(proc: subprocess.Popen, needle: str, timeout: float) -> str:
    """Block until ``proc`` writes ``needle`` to its stderr (the run's own progress display: the
    event itself, no polling); returns everything it wrote up to there."""
    import selectors

    fd = proc.stderr.fileno()
    seen = b""
    deadline = time.monotonic() + timeout
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while time.monotonic() < deadline and sel.select(timeout=max(0.0, deadline - time.monotonic())):
            chunk = os.read(fd, 65536)
            if not chunk:  # the process closed stderr: it ended
                break
            seen += chunk
            if needle.encode() in seen:
                return seen.decode(errors="replace")
    raise AssertionError(f"no {needle!r} on stderr within {timeout} s; so far:\n{seen.decode(errors='replace')[-3000:]}")


@pytest.mark.slow
def test_driver_killed_then_resume_matches_uninterrupted(ray_cluster, baseline, server, tmp_path) -> None:
    """SIGKILL `forgetful run` (driver, local cluster and all) once round 1 is complete (the driver
    is stopped on the line, then its processes are inspected, then it is killed); a first
    `forgetful run --resume DIR --redis URL` is stopped by SIGTERM, a second finishes the run with
    the uninterrupted run's figures. Each signal is sent on the run's own progress line of round 2
    (written after state.json saved round 1)."""
    out = tmp_path / "run"
    ray_tmp = Path("/tmp") / f"fgray-{os.getpid()}-{time.monotonic_ns() % 10**6}"  # short: socket paths
    env = {**os.environ, "RAY_TMPDIR": str(ray_tmp), "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    env.pop("RAY_ADDRESS", None)
    cfg = tiny()
    cmd = [sys.executable, "-m", "forgetful.cli", "run", "--out", str(out), "--redis", server.url,
           *tiny_cli_args(cfg)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    state = out / "state.json"
    try:
        _wait_for_line(proc, "round 2/", 240)
        # Freeze the driver, state.json's one writer, before looking at its processes: under load
        # the scan below outlasted round 2 once, so the kill found the run complete.
        os.kill(proc.pid, signal.SIGSTOP)
        dashboards, listening = set(), set()
        for p in _tree(proc.pid):
            try:
                # The web dashboard is dashboard/dashboard.py (dashboard/agent.py is the node agent).
                cmdline = " ".join(p.cmdline())
                if "dashboard/dashboard.py" in cmdline:
                    dashboards.add("--host=127.0.0.1" in cmdline)
                listening |= {c.laddr for c in p.net_connections("tcp") if c.status == psutil.CONN_LISTEN
                              and c.laddr.port == 8265}
            except psutil.Error:
                pass
        assert proc.poll() is None, proc.communicate()[1].decode()[-3000:]
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        _kill_session(proc.pid, str(ray_tmp))
    # The driver's local cluster runs Ray's dashboard process only bound to 127.0.0.1 and with
    # no web UI (include_dashboard=False: nothing listens on 8265).
    assert dashboards <= {True} and listening == set(), (dashboards, listening)
    first = json.loads(state.read_text())
    assert first["completed_rounds"] == [1] and not (out / "result.json").exists()

    resume = [sys.executable, "-m", "forgetful.cli", "run", "--resume", str(out), "--redis", server.url]
    # First resume: stopped by SIGTERM (docker stop, a scheduler) once it has started round 2 -
    # one line naming the resume command, exit 130, no traceback, its local cluster gone with it.
    proc = subprocess.Popen(resume, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        before = _wait_for_line(proc, "round 2/", 240)
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
        err = before + err
        # the cluster's processes end after their driver: wait for each (bounded), keep those left
        ours = [q for q in psutil.process_iter(["cmdline"]) if str(ray_tmp) in " ".join(q.info["cmdline"] or [])]
        leftovers = [q.pid for q in psutil.wait_procs(ours, timeout=10)[1]]
    finally:
        _kill_session(proc.pid, str(ray_tmp))
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "forgetful run --resume" in err, err[-2000:]
    assert leftovers == [], "the local Ray cluster outlived a SIGTERM of its driver"
    assert json.loads(state.read_text())["completed_rounds"] == [1]
    # Second resume: runs to the end (joining this module's cluster, which saves a Ray start-up).
    try:
        p = subprocess.run([*resume, "--ray-address", ray.get_runtime_context().gcs_address], env=env,
                           capture_output=True, text=True, timeout=300, start_new_session=True)
    finally:
        _kill_session(None, str(ray_tmp))
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    assert [r["round"] for r in res["rounds"]] == [1, 2]
    client = server.client()
    store = TrajectoryStore(client, RUN_ID)
    check_store_consistent(store)
    _versions_once(WeightsTable(store), 2)
    _same_as_baseline(res, store, baseline)
    client.close()
