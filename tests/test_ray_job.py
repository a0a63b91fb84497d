"""Ray job submission against a real local cluster started with ``ray start --head``.

The cluster is private to this module: its own short temp dir (Ray's unix sockets must fit in
107 bytes, so not under pytest's long tmp_path), free ports for every listener, a worker port
list, 2 CPUs, the dashboard on 127.0.0.1 only.

Why not ``ray stop`` at the end: ``ray stop`` terminates every Ray process on the machine by name,
whichever cluster it belongs to (see ``ray/scripts/scripts.py``), and this machine is shared. The
cluster is instead started with ``--block`` in its own session; SIGTERM to that process shuts down
the node it started (Ray's shutdown hooks), and any survivor is found by the private temp dir in
its command line and killed by pid.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
import uuid
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import psutil
import pytest

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
RAY = VENV_BIN / "ray"
SUBMIT_SCRIPT = REPO / "deploy" / "ray" / "submit_job.py"

sys.path.insert(0, str(SUBMIT_SCRIPT.parent))
from submit_job import DEFAULT_EXCLUDES  # noqa: E402
from test_deploy import deploy_prometheus_config  # noqa: E402

pytestmark = pytest.mark.skipif(not RAY.exists(), reason=f"no ray CLI next to {sys.executable}")

START_TIMEOUT_S = 120
TRIVIAL_TIMEOUT_S = 120
RUN_TIMEOUT_S = 600


def _free_ports(n: int) -> list[int]:
    """n distinct free TCP ports on 127.0.0.1 (held open together so they are distinct)."""
    with ExitStack() as stack:
        socks = []
        for _ in range(n):
            s = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]


@dataclass
class LocalRay:
    address: str  #: job API / dashboard, http://127.0.0.1:PORT
    temp_dir: Path
    proc: subprocess.Popen
    log: Path
    probe: str  #: value of FORGETFUL_TEST_PROBE in the cluster's environment
    metrics_port: int  #: the node's --metrics-export-port

    def job_submit(self, entrypoint: list[str], submission_id: str, timeout: float,
                   runtime_env: dict | None = None) -> subprocess.CompletedProcess:
        env = {"excludes": DEFAULT_EXCLUDES, **(runtime_env or {})}
        cmd = [str(RAY), "job", "submit", "--address", self.address, "--submission-id", submission_id,
               "--working-dir", str(REPO), "--runtime-env-json", json.dumps(env), "--", *entrypoint]
        try:
            return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                                  env=_client_env())
        except subprocess.TimeoutExpired:
            subprocess.run([str(RAY), "job", "stop", "--address", self.address, submission_id],
                           capture_output=True, timeout=60, env=_client_env())
            raise

    def client(self):
        from ray.job_submission import JobSubmissionClient

        # An explicit header, not os.environ: Ray caches the token it loads process-wide.
        return JobSubmissionClient(self.address, headers=AUTH_HEADERS)

    def status(self, submission_id: str) -> str:
        return str(self.client().get_job_status(submission_id).value)

    def log_tail(self, n: int = 4000) -> str:
        return self.log.read_text(errors="replace")[-n:] if self.log.exists() else ""


# Ray 2.61 turns token authentication on by default: the cluster and every client must share a
# token. It travels in RAY_AUTH_TOKEN (never ~/.ray/auth_token: that file is the machine user's).
AUTH_TOKEN = secrets.token_hex(32)
AUTH_HEADERS = {"Authorization": f"Bearer {AUTH_TOKEN}"}


def _client_env() -> dict[str, str]:
    env = dict(os.environ)
    for k in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE"):
        env.pop(k, None)
    env["RAY_AUTH_TOKEN"] = AUTH_TOKEN
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    return env


def _ours(temp_dir: Path) -> list[psutil.Process]:
    """Processes whose command line names our private temp dir (and only those)."""
    found = []
    for p in psutil.process_iter(["cmdline"]):
        try:
            if any(str(temp_dir) in part for part in (p.info["cmdline"] or [])):
                found.append(p)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return found


@pytest.fixture(scope="module")
def ray_cluster():
    temp_dir = Path(tempfile.mkdtemp(prefix="fgray-", dir="/tmp"))
    (gcs, dash, client, nm, om, metrics, agent_http, agent_grpc, rt_agent,
     *workers) = _free_ports(9 + 24)
    probe = uuid.uuid4().hex
    env = _client_env()
    # The job's entrypoint runs with the environment of the cluster's processes: putting the
    # venv's bin first on PATH is what makes `forgetful` and `python` there the project's own.
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    env["RAY_TMPDIR"] = str(temp_dir)
    env["FORGETFUL_TEST_PROBE"] = probe
    # As in docker-compose.yml: metrics endpoints open (Prometheus has no token), all else
    # behind the token.
    env["RAY_AUTH_SKIP_METRICS"] = "1"
    log = temp_dir / "ray-start.log"
    cmd = [str(RAY), "start", "--head", "--block", "--temp-dir", str(temp_dir),
           "--port", str(gcs), "--dashboard-host", "127.0.0.1", "--dashboard-port", str(dash),
           "--ray-client-server-port", str(client), "--node-manager-port", str(nm),
           "--object-manager-port", str(om), "--metrics-export-port", str(metrics),
           "--dashboard-agent-listen-port", str(agent_http), "--dashboard-agent-grpc-port",
           str(agent_grpc), "--runtime-env-agent-port", str(rt_agent),
           "--worker-port-list", ",".join(map(str, workers)), "--num-cpus", "2",
           "--include-dashboard", "true", "--disable-usage-stats"]
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
    cluster = LocalRay(f"http://127.0.0.1:{dash}", temp_dir, proc, log, probe, metrics)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"ray start exited with {proc.returncode}:\n{cluster.log_tail()}")
            try:
                req = urllib.request.Request(f"{cluster.address}/api/version", headers=AUTH_HEADERS)
                with urllib.request.urlopen(req, timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"Ray job API not up after {START_TIMEOUT_S} s:\n{cluster.log_tail()}")
            time.sleep(0.5)
        yield cluster
    finally:
        _shutdown(proc, temp_dir)


def _shutdown(proc: subprocess.Popen, temp_dir: Path) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    # Backstop: anything of ours that outlived its parent (found by our temp dir, killed by pid).
    survivors = _ours(temp_dir)
    for p in survivors:
        try:
            p.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(survivors, timeout=10)
    for p in alive:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    shutil.rmtree(temp_dir, ignore_errors=True)


def test_cluster_dashboard_bound_to_localhost(ray_cluster):
    port = int(ray_cluster.address.rsplit(":", 1)[1])
    listeners = [c for c in psutil.net_connections("tcp")
                 if c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port]
    assert listeners, f"nothing listens on dashboard port {port}"
    assert {c.laddr.ip for c in listeners} == {"127.0.0.1"}


def _get(url: str, headers: dict | None = None) -> int:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=5) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def test_job_api_needs_the_token_and_the_healthcheck_sends_it(ray_cluster):
    assert _get(f"{ray_cluster.address}/api/version") == 401
    assert _get(f"{ray_cluster.address}/api/version", AUTH_HEADERS) == 200
    check = [sys.executable, str(REPO / "deploy" / "ray" / "healthcheck.py"),
             f"{ray_cluster.address}/api/version"]
    env = _client_env()
    assert subprocess.run(check, env=env, capture_output=True, timeout=30).returncode == 0
    # The compose worker check: the node's metrics agent, token sent though not needed there.
    metrics_check = [*check[:2], f"http://127.0.0.1:{ray_cluster.metrics_port}/metrics"]
    deadline = time.monotonic() + 60
    while subprocess.run(metrics_check, env=env, capture_output=True, timeout=30).returncode != 0:
        assert time.monotonic() < deadline, "the node's metrics agent never became healthy"
        time.sleep(1)
    env.pop("RAY_AUTH_TOKEN")
    r = subprocess.run(check, env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "401" in r.stderr
    assert subprocess.run(metrics_check, env=env, capture_output=True, timeout=30).returncode == 0


def test_prometheus_scrapes_ray_through_its_service_discovery_file(ray_cluster, prometheus_factory):
    """The deploy config's `ray` job, pointed at this cluster's discovery file, finds every Ray
    metrics endpoint and scrapes ray_* series without a token (RAY_AUTH_SKIP_METRICS)."""
    sd = ray_cluster.temp_dir / "prom_metrics_service_discovery.json"
    deadline = time.monotonic() + 60
    while not (sd.exists() and sd.stat().st_size > 0):
        assert time.monotonic() < deadline, f"Ray wrote no {sd}"
        time.sleep(0.5)

    def current_targets() -> set[str]:  # Ray rewrites the file as its agents come up
        try:
            return {t for group in json.loads(sd.read_text()) for t in group["targets"]}
        except (OSError, ValueError):
            return set()

    # 2 s, not 1 s: Ray's node endpoint serves ~250 KB, slow to scrape on a busy 2-core machine.
    prom = prometheus_factory(deploy_prometheus_config({"ray": sd}, interval="2s"))
    prom.wait_for('up{job="ray"}',
                  lambda r: bool(r) and {x["metric"]["instance"] for x in r} >= current_targets(),
                  timeout=60)
    prom.wait_for('up{job="ray"} == 1', timeout=60)
    names = prom.wait_for('count by (__name__) ({job="ray", __name__=~"ray_.+"})', timeout=60)
    assert len(names) > 10


def test_trivial_entrypoint_succeeds(ray_cluster):
    sid = f"trivial-{uuid.uuid4().hex[:8]}"
    r = ray_cluster.job_submit(["python", "-c", "print(1)"], sid, TRIVIAL_TIMEOUT_S)
    assert r.returncode == 0, f"ray job submit failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert ray_cluster.status(sid) == "SUCCEEDED"
    logs = ray_cluster.client().get_job_logs(sid)
    assert logs.strip().splitlines()[-1] == "1"


def test_job_runs_with_the_clusters_python_and_environment(ray_cluster, tmp_path):
    """Through deploy/ray/submit_job.py (JobSubmissionClient): the entrypoint sees the cluster's
    environment (so secrets such as FORGETFUL_REDIS_URL can live on the nodes, not in the job),
    the venv's `forgetful` on PATH, and an uploaded working dir without the excluded folders."""
    probe_out = tmp_path / "probe.json"
    code = ("import json, os, shutil, sys, forgetful; "
            f"json.dump({{'probe': os.environ.get('FORGETFUL_TEST_PROBE'), "
            "'forgetful': shutil.which('forgetful'), 'prefix': sys.prefix, "
            "'cwd_has_venv': os.path.exists('.venv'), 'cwd_has_git': os.path.exists('.git'), "
            "'cwd_has_deploy': os.path.isdir('deploy')}, "
            f"open({str(probe_out)!r}, 'w'))")
    sid = f"probe-{uuid.uuid4().hex[:8]}"
    r = subprocess.run([sys.executable, str(SUBMIT_SCRIPT), "--address", ray_cluster.address,
                        "--working-dir", str(REPO), "--submission-id", sid, "--timeout",
                        str(TRIVIAL_TIMEOUT_S), "--", "python", "-c", code],
                       capture_output=True, text=True, timeout=TRIVIAL_TIMEOUT_S + 30,
                       env=_client_env())
    assert r.returncode == 0, f"submit_job.py failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert ray_cluster.status(sid) == "SUCCEEDED"
    seen = json.loads(probe_out.read_text())
    assert seen["probe"] == ray_cluster.probe
    assert seen["forgetful"] == str(VENV_BIN / "forgetful")
    assert Path(seen["prefix"]).resolve() == Path(sys.prefix).resolve()
    assert seen["cwd_has_deploy"] and not seen["cwd_has_venv"] and not seen["cwd_has_git"]

    # Resubmitting the same id follows the finished job rather than starting a second one.
    again = subprocess.run([sys.executable, str(SUBMIT_SCRIPT), "--address", ray_cluster.address,
                            "--submission-id", sid, "--timeout", "30", "--", "python", "-c",
                            "raise SystemExit(3)"],
                           capture_output=True, text=True, timeout=90, env=_client_env())
    assert again.returncode == 0, again.stderr[-2000:]
    assert "already exists" in again.stderr


def test_failing_entrypoint_is_reported_failed(ray_cluster):
    sid = f"fail-{uuid.uuid4().hex[:8]}"
    r = ray_cluster.job_submit(["python", "-c", "raise SystemExit(7)"], sid, TRIVIAL_TIMEOUT_S)
    assert r.returncode != 0
    assert ray_cluster.status(sid) == "FAILED"


@pytest.mark.slow
def test_forgetful_run_as_ray_job(ray_cluster, tmp_path):
    """The tiny run of the brief, submitted with `ray job submit`; needs `forgetful run`."""
    out = tmp_path / "job"
    sid = f"run-{uuid.uuid4().hex[:8]}"
    r = ray_cluster.job_submit(
        ["forgetful", "run", "--env", "pendulum", "--features", "g", "--estimator", "mlp-narrow",
         "--deletion", "random", "--alpha", "0.8", "--rounds", "2", "--samples-per-round", "2000",
         "--seed", "0", "--out", str(out)], sid, RUN_TIMEOUT_S)
    assert r.returncode == 0, f"job failed:\n{r.stdout[-5000:]}\n{r.stderr[-3000:]}"
    assert ray_cluster.status(sid) == "SUCCEEDED"
    result = json.loads((out / "result.json").read_text())
    assert [x["round"] for x in result["rounds"]] == [1, 2]
    assert all(x["collected_steps"] == 2000 for x in result["rounds"])
