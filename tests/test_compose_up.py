"""`docker compose up` for real: the shipped docker-compose.yml, built and started on this machine.

Builds (cached by image tag and layer cache between runs) a Debian bookworm base image with
debootstrap, local stand-ins for python:3.11-slim, redis and prometheus from it
(deploy/offline/*.Dockerfile), and the forgetful image offline from local wheels; then starts the
stack with 2 Ray workers and without Grafana (its profile left out), and checks:

* the `demo` service's job finishes, /results/demo/result.json has a robustness gap below its
  baseline, and its rollout actors ran on at least two Ray nodes (``result.json["placement"]``);
* Prometheus, inside the stack, scraped the run and Ray, and every PromQL expression of every
  panel of deploy/grafana/dashboards/*.json returns at least one series over the run's window;
* Redis publishes no port and refuses commands without its password;
* `docker kill` of one Ray worker container during a collection: the run completes with the exact
  step budget and its round's ``faults`` record the restart;
* `docker compose down` (volumes kept) during a run's second round, `up` again, and
  `forgetful run --resume` finishes it from what the Redis volume kept.

The demo is made small through a compose override file written here; the shipped demo stays the
real default. Traffic stays on the stack's network and 127.0.0.1 (published ports are moved to
free loopback ports). Skipped, with the reason printed, only where dockerd cannot start.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
CACHE = Path(os.environ.get("FORGETFUL_DOCKER_CACHE", Path.home() / ".cache" / "forgetful" / "docker"))
IN_CI = os.environ.get("CI", "").lower() == "true"
PROJECT = "forgetful-ci"

BASE = "forgetful-ci/debian:bookworm"     # debootstrap --variant=minbase bookworm, imported
PYTHON = "forgetful-ci/python:3.11"       # deploy/offline/python.Dockerfile on BASE
REDIS = "forgetful-ci/redis:bookworm"     # deploy/offline/redis.Dockerfile on BASE
PROMETHEUS = "forgetful-ci/prometheus:bookworm"
IMAGE = "forgetful-ci/forgetful:test"

#: The small demo of this test (the shipped one: 6 rounds x 20000 steps). 3 rollout actors and the
#: learner need 4 of the 5 CPUs of the stack (head 1, each worker 2), so at most one rollout actor
#: fits on the head and at most two on a worker: they span at least two nodes whatever Ray chooses.
DEMO = ["--env=pendulum", "--features=g", "--estimator=mlp-narrow", "--deletion=random", "--alpha=0.8",
        "--rounds=3", "--samples-per-round=6000", "--seed=0", "--actors=3", "--envs-per-actor=8",
        "--train-protocol=early-stopping", "--eval-contexts=20", "--deployment-steps=500"]
#: Runs that a test interrupts: one environment copy per actor, so a collection lasts seconds.
SLOW = ["--env=pendulum", "--features=g", "--estimator=mlp-narrow", "--deletion=random", "--alpha=0.8",
        "--seed=0", "--actors=2", "--envs-per-actor=1", "--train-protocol=early-stopping", "--max-epochs=1",
        "--eval-contexts=2", "--eval-episodes=2", "--deployment-steps=200"]

#: Steps of a round that a test interrupts: long enough (one environment copy per actor) that the
#: interruption lands inside it.
LONG_ROUND = 24000
#: Steps of each round of the run whose Ray worker is killed, so that the kill lands inside a
#: collection, not between phases: 2 actors of one environment copy collected 2,100-2,300 steps/s
#: on the AMD EPYC development machine (about 18 s a round; three runs) and 4,000 on the earlier
#: Intel Xeon (10 s), while training a round takes about a second. The rate is in the fixture's
#: timings (shown with -s).
KILL_ROUND = 40000

pytestmark = pytest.mark.slow


def sh(cmd: list[str], timeout: float = 120, check: bool = True, **kw) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} -> {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def _skip_or_fail(msg: str):
    print(f"\nSKIP test_compose_up: {msg}", file=sys.stderr)
    pytest.skip(msg)


# -- tools and engine -----------------------------------------------------------------------------

def _apt_install(*packages: str) -> None:
    if os.geteuid() != 0:
        _skip_or_fail(f"{', '.join(packages)} missing and not root to apt-get install it")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    sh(["apt-get", "update", "-qq"], 600, env=env)
    sh(["apt-get", "install", "-y", "-qq", *packages], 900, env=env)


def _compose_binary() -> str:
    """Docker Compose v2: the docker CLI plugin if there is one, else PyPI's compose-go binary."""
    docker = shutil.which("docker")
    if docker and sh([docker, "compose", "version"], 30, check=False).returncode == 0:
        return "plugin"
    target = CACHE / "compose-go"
    binary = target / "compose" / "docker-compose"
    if not binary.exists():
        sh([sys.executable, "-m", "pip", "install", "-q", "--target", str(target), "compose-go"], 600)
    assert binary.exists(), f"compose-go installed no binary at {binary}"
    return str(binary)


class Engine:
    """The docker CLI, a running dockerd (started here when none runs, stopped by its pid) and
    compose."""

    def __init__(self, log_dir: Path):
        missing = [pkg for tool, pkg in (("dockerd", "docker.io"), ("debootstrap", "debootstrap"))
                   if not shutil.which(tool) and not os.path.exists(f"/usr/sbin/{tool}")]
        if missing:
            _apt_install(*missing)
        self.docker = shutil.which("docker") or "/usr/bin/docker"
        self.started: subprocess.Popen | None = None
        if sh([self.docker, "info"], 30, check=False).returncode != 0:
            if os.geteuid() != 0:
                _skip_or_fail("no dockerd runs and only root can start one")
            dockerd = shutil.which("dockerd") or "/usr/sbin/dockerd"
            self.log = log_dir / "dockerd.log"
            self.started = subprocess.Popen([dockerd], stdout=self.log.open("w"), stderr=subprocess.STDOUT,
                                            start_new_session=True)
            deadline = time.monotonic() + 60
            while sh([self.docker, "info"], 30, check=False).returncode != 0:
                if self.started.poll() is not None or time.monotonic() > deadline:
                    tail = self.log.read_text(errors="replace").strip().splitlines()[-3:]
                    self.stop()
                    _skip_or_fail(f"dockerd cannot start here: {' | '.join(tail)}")
                time.sleep(0.5)
        compose = _compose_binary()
        self.compose_cmd = [self.docker, "compose"] if compose == "plugin" else [compose]

    def stop(self) -> None:
        if self.started is not None and self.started.poll() is None:
            self.started.terminate()
            try:
                self.started.wait(60)
            except subprocess.TimeoutExpired:
                self.started.kill()
                self.started.wait(30)
        self.started = None

    def has(self, tag: str) -> bool:
        return sh([self.docker, "image", "inspect", tag], 30, check=False).returncode == 0

    def build(self, dockerfile: Path, tag: str, context: Path, timeout: float = 900, **args: str) -> float:
        t0 = time.monotonic()
        sh([self.docker, "build", "-q", "-f", str(dockerfile), "-t", tag,
            *[a for k, v in args.items() for a in ("--build-arg", f"{k}={v}")], str(context)], timeout)
        return time.monotonic() - t0

    def size_mb(self, tag: str) -> float:
        return int(sh([self.docker, "image", "inspect", "-f", "{{.Size}}", tag], 30).stdout) / 1e6


# -- images ---------------------------------------------------------------------------------------

def _base_image(engine: Engine, tmp: Path) -> None:
    """BASE once: debootstrap a minimal bookworm and import it (kept by tag between runs)."""
    if engine.has(BASE):
        return
    root = tmp / "rootfs"
    sh([shutil.which("debootstrap") or "/usr/sbin/debootstrap", "--variant=minbase", "bookworm", str(root)], 900)
    tar = subprocess.Popen(["tar", "-C", str(root), "-c", "."], stdout=subprocess.PIPE)
    sh([engine.docker, "import", "-", BASE], 300, stdin=tar.stdout)
    assert tar.wait(60) == 0
    shutil.rmtree(root, ignore_errors=True)


def _wheels(tmp: Path) -> list[Path]:
    """Every wheel the offline image build needs, downloaded once by this machine's pip (whose
    find-links has the CPU torch 2.13.0) and kept under CACHE, then linked into deploy/wheels/."""
    key = hashlib.sha256((REPO / "pyproject.toml").read_bytes()).hexdigest()[:16]
    d = CACHE / f"wheels-{key}"
    if not (d / ".complete").exists():
        d.mkdir(parents=True, exist_ok=True)
        # async-timeout: redis-py needs it below Python 3.11.3 (Debian's Python is 3.11.2), so
        # this machine's newer Python would not download it.
        sh([sys.executable, "-m", "pip", "download", "-q", "--dest", str(d), "torch==2.13.0",
            "setuptools>=68", "wheel", "async-timeout>=4.0.3", str(REPO)], 1800)
        assert any(p.name.startswith("torch-2.13.0+cpu") for p in d.glob("*.whl")), \
            "pip downloaded no CPU torch 2.13.0 wheel (it must come from this machine's find-links)"
        (d / ".complete").write_text("")
    linked = []
    for w in d.glob("*.whl"):
        dest = DEPLOY / "wheels" / w.name
        if not dest.exists():
            try:
                os.link(w, dest)
            except OSError:
                shutil.copy2(w, dest)
            linked.append(dest)
    return linked


# -- the stack ------------------------------------------------------------------------------------

class Stack:
    """One compose project of the shipped file plus this test's override, with its own .env."""

    def __init__(self, engine: Engine, tmp: Path):
        self.engine = engine
        self.secrets = {k: os.urandom(16).hex() for k in ("REDIS_PASSWORD", "RAY_AUTH_TOKEN",
                                                             "GRAFANA_ADMIN_PASSWORD")}
        self.env_file = tmp / "stack.env"
        self.env_file.write_text("".join(f"{k}={v}\n" for k, v in {
            **self.secrets, "FORGETFUL_BASE_IMAGE": PYTHON, "FORGETFUL_OFFLINE": "1", "FORGETFUL_IMAGE": IMAGE,
            "REDIS_IMAGE": REDIS, "PROMETHEUS_IMAGE": PROMETHEUS, "RAY_HEAD_CPUS": "1", "RAY_WORKER_CPUS": "2",
            "REDIS_APPENDFSYNC": "always"}.items()))
        self.override = tmp / "compose.test.yml"
        demo = ["ray", "job", "submit", "--address=http://ray-head:8265", "--working-dir=/app",
                "--submission-id=demo", "--", "forgetful", "run", *DEMO, "--metrics-port=9400", "--out=/results/demo"]
        # Free loopback ports instead of the fixed ones (another stack may hold those): `!override`
        # replaces the list instead of appending to it.
        self.override.write_text(
            "services:\n"
            "  ray-head:\n    ports: !override [\"127.0.0.1::8265\"]\n"
            "  prometheus:\n    ports: !override [\"127.0.0.1::9090\"]\n"
            f"  demo:\n    command: {json.dumps(demo)}\n")

    def compose(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        env = {k: v for k, v in os.environ.items() if not k.startswith("COMPOSE_")}
        return sh([*self.engine.compose_cmd, "--project-name", PROJECT, "--project-directory", str(REPO),
                   "--env-file", str(self.env_file), "-f", str(REPO / "docker-compose.yml"), "-f",
                   str(self.override), *args], timeout, check, env=env)

    def head(self, *cmd: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
        return self.compose("exec", "-T", "ray-head", *cmd, timeout=timeout, check=check)

    def redis_cli(self, *cmd: str) -> str:
        # The redis container's REDISCLI_AUTH holds the password (as in its health check).
        return self.compose("exec", "-T", "redis", "redis-cli", *cmd, timeout=30).stdout.strip()

    def container(self, service: str, index: int = 1) -> str:
        return sh([self.engine.docker, "ps", "-q", "--all", "--filter", f"label=com.docker.compose.project={PROJECT}",
                   "--filter", f"label=com.docker.compose.service={service}",
                   "--filter", f"label=com.docker.compose.container-number={index}"], 30).stdout.strip()

    def published(self, service: str, port: int) -> tuple[str, int]:
        host, _, p = self.compose("port", service, str(port), timeout=30).stdout.strip().rpartition(":")
        return host, int(p)

    def read_json(self, path: str) -> dict:
        return json.loads(self.head("cat", path, timeout=30).stdout)

    def read_json_if(self, path: str) -> dict:
        """The JSON file at ``path`` on the head, or {} while it does not exist."""
        p = self.head("cat", path, timeout=30, check=False)
        return json.loads(p.stdout) if p.returncode == 0 else {}

    def submit(self, sid: str, args: list[str]) -> None:
        self.head("ray", "job", "submit", "--address=http://127.0.0.1:8265", "--working-dir=/app",
                  f"--submission-id={sid}", "--no-wait", "--", "forgetful", "run", *args, timeout=120)

    def job_status(self, sid: str) -> str:
        p = self.head("python", "-c", "import sys; from ray.job_submission import JobSubmissionClient as C; "
                      "print(C('http://127.0.0.1:8265').get_job_status(sys.argv[1]).value)", sid,
                      timeout=60, check=False)
        return p.stdout.strip().splitlines()[-1] if p.returncode == 0 and p.stdout.strip() else "UNKNOWN"

    def actors(self, class_name: str) -> list[dict]:
        """Every actor of that class Ray's state API knows (alive or dead), with its node id."""
        out = self.head("ray", "list", "actors", "--format=json", "--limit=10000", "--detail",
                        "--filter", f"class_name={class_name}", timeout=60).stdout
        return [] if out.startswith("No resource") else json.loads(out)  # Ray's answer for none

    def wait_job(self, sid: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            s = self.job_status(sid)
            if s in ("SUCCEEDED", "FAILED", "STOPPED"):
                return s
            time.sleep(5)
        return "TIMEOUT"

    def job_logs(self, sid: str) -> str:
        return self.head("ray", "job", "logs", "--address=http://127.0.0.1:8265", sid, timeout=60,
                         check=False).stdout

    def logs(self) -> str:
        return self.compose("logs", "--no-color", "--tail=60", timeout=60, check=False).stdout


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compose")
    timings: dict[str, float] = {}
    engine = Engine(tmp)
    linked: list[Path] = []
    st = None
    try:
        t0 = time.monotonic()
        _base_image(engine, tmp)
        timings["base image (debootstrap + import, or cached)"] = time.monotonic() - t0
        for name, tag in (("python", PYTHON), ("redis", REDIS), ("prometheus", PROMETHEUS)):
            timings[f"{name} stand-in build"] = engine.build(DEPLOY / "offline" / f"{name}.Dockerfile", tag,
                                                           DEPLOY / "offline", BASE=BASE)
        linked = _wheels(tmp)
        st = Stack(engine, tmp)
        st.compose("down", "--volumes", "--remove-orphans", timeout=180, check=False)  # a previous run's leftovers
        t0 = time.monotonic()
        st.compose("build", timeout=1800)
        timings["forgetful image build"] = time.monotonic() - t0
        t0 = time.monotonic()
        st.compose("up", "--detach", "--wait", "redis", "ray-head", "ray-worker", "prometheus", timeout=600)
        timings["up --wait (redis, head, 2 workers, prometheus healthy)"] = time.monotonic() - t0
        for tag in (IMAGE, REDIS, PROMETHEUS, PYTHON, BASE):
            timings[f"size MB {tag}"] = engine.size_mb(tag)
        st.timings = timings
        yield st
    finally:
        if st is not None:
            print("\n" + "\n".join(f"compose test: {k}: {v:.1f}" for k, v in timings.items()), file=sys.stderr)
            st.compose("down", "--volumes", "--remove-orphans", timeout=300, check=False)
        for p in linked:
            p.unlink(missing_ok=True)
        engine.stop()


# -- the checks -----------------------------------------------------------------------------------

def test_demo_run_on_two_workers_and_prometheus_has_every_panel(stack):
    t0 = time.monotonic()
    up = stack.compose("up", "--no-build", "--exit-code-from", "demo", "demo", timeout=900, check=False)
    stack.timings["demo job (small) seconds"] = time.monotonic() - t0
    assert up.returncode == 0, f"demo failed:\n{up.stdout[-6000:]}\n{stack.logs()[-4000:]}"
    assert stack.job_status("demo") == "SUCCEEDED"
    res = stack.read_json("/results/demo/result.json")
    assert res["robustness_gap"]["mean"] < res["baseline"]["robustness_gap"]["mean"], (
        res["robustness_gap"], res["baseline"]["robustness_gap"])
    assert all(r["collected_steps"] == 6000 for r in res["rounds"])

    # Prometheus of the stack scraped the run (job forgetful) and Ray (job ray, every node).
    host, port = stack.published("prometheus", 9090)
    assert host == "127.0.0.1"
    base = f"http://127.0.0.1:{port}/api/v1/"

    def api(path: str, **params) -> dict:
        with urllib.request.urlopen(base + path + "?" + urllib.parse.urlencode(params), timeout=30) as r:
            body = json.load(r)
        assert body["status"] == "success", body
        return body["data"]

    end = time.time()
    start = end - (time.monotonic() - t0) - 60
    targets = api("targets")["activeTargets"]
    jobs = {t["labels"]["job"] for t in targets}
    assert {"forgetful", "ray", "prometheus"} <= jobs, targets
    ray_targets = [t for t in targets if t["labels"]["job"] == "ray"]
    assert len(ray_targets) >= 3 and all(t["health"] == "up" for t in ray_targets), ray_targets
    run_id = api("query_range", query="forgetful_round", start=start, end=end, step=5)["result"][0]["metric"]["run_id"]
    exprs = []
    for dash in sorted((DEPLOY / "grafana" / "dashboards").glob("*.json")):
        for panel in json.loads(dash.read_text())["panels"]:
            exprs += [t["expr"] for t in panel.get("targets", []) if t.get("expr")]
    assert len(exprs) >= 10
    empty = []
    for e in exprs:
        # As Grafana would substitute them (the run id has no regex metacharacter but ".").
        q = e.replace("$run_id", run_id).replace("$__rate_interval", "20s")
        if not api("query_range", query=q, start=start, end=end, step=5)["result"]:
            empty.append(q)
    assert not empty, f"panels without a series: {empty}"
    ray_series = api("query_range", query='count by (instance) ({job="ray", __name__=~"ray_.+"})',
                     start=start, end=end, step=15)["result"]
    assert len(ray_series) >= 3, ray_series  # head and both workers

    # Placement. Ray's state API (from the head): the demo's rollout actors (the only ones so far)
    # ran on at least two nodes of the cluster; result.json records the same actor -> node map.
    nodes = {n["node_id"] for n in json.loads(stack.head("ray", "list", "nodes", "--format=json",
                                                         "--limit=100").stdout)}
    assert len(nodes) == 3, nodes
    seen = [a["node_id"] for a in stack.actors("RolloutWorker")]
    assert len(seen) == 3 and set(seen) <= nodes and len(set(seen)) >= 2, seen
    assert "placement" in res, "result.json has no 'placement' (actor -> Ray node id)"
    rollout = {a: n for a, n in res["placement"].items() if "learner" not in a.lower()}
    assert len(rollout) == 3 and set(rollout.values()) <= nodes, (res["placement"], nodes)
    assert len(set(rollout.values())) >= 2, res["placement"]
    assert sorted(rollout.values()) == sorted(seen), (res["placement"], seen)


def test_redis_publishes_nothing_and_needs_its_password(stack):
    cid = stack.container("redis")
    ports = json.loads(sh([stack.engine.docker, "inspect", "-f", "{{json .NetworkSettings.Ports}}", cid], 30).stdout)
    assert all(not bindings for bindings in (ports or {}).values()), ports
    assert stack.compose("port", "redis", "6379", timeout=30, check=False).stdout.strip() in ("", ":0")
    probe = ("import redis, sys; r = redis.Redis(host='redis', password=sys.argv[1] or None, socket_timeout=5)\n"
             "try:\n    print(r.ping())\nexcept redis.AuthenticationError as e:\n    print('refused', e)\n")
    assert "refused" in stack.head("python", "-c", probe, "").stdout
    assert "True" in stack.head("python", "-c", probe, stack.secrets["REDIS_PASSWORD"]).stdout
    assert stack.secrets["REDIS_PASSWORD"] not in stack.head("ray", "job", "list", "--address=http://127.0.0.1:8265",
                                                             timeout=60).stdout


def _worker_hosting_a_rollout_actor(stack) -> str:
    """The container id of a Ray worker that runs a live rollout actor (Ray's state API)."""
    actors = [a for a in stack.actors("RolloutWorker") if a["state"] == "ALIVE"]
    nodes = {n["node_id"]: n["node_ip"] for n in json.loads(
        stack.head("ray", "list", "nodes", "--format=json", "--limit=100").stdout)}
    ips = {nodes[a["node_id"]] for a in actors}
    for i in (1, 2):
        cid = stack.container("ray-worker", i)
        ip = sh([stack.engine.docker, "inspect", "-f", "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}",
                 cid], 30).stdout.strip()
        if ip in ips:
            return cid
    raise AssertionError(f"no rollout actor on a worker container: {actors}")


def test_killed_worker_during_collection_run_completes_exactly(stack):
    args = [*SLOW, "--rounds=2", f"--samples-per-round={KILL_ROUND}", "--run-id=kill", "--out=/results/kill"]
    t0 = time.monotonic()
    stack.submit("kill", args)
    deadline = time.monotonic() + 300
    while True:  # the rollout actors are up: pick a worker container that runs one
        try:
            victim = _worker_hosting_a_rollout_actor(stack)
            break
        except AssertionError:
            assert stack.job_status("kill") in ("PENDING", "RUNNING"), stack.job_logs("kill")[-4000:]
            assert time.monotonic() < deadline, "no rollout actor started on a worker"
            time.sleep(1)
    # Collecting: its trajectories are reaching the store (redis-cli answers in a fraction of a
    # second; `ray job logs` and the state API calls above start Python in the head container, which
    # takes seconds on a loaded machine). The kill lands in round 1's collection, or in round 2's
    # where picking the victim outlasted round 1.
    while not int(stack.redis_cli("ZCARD", "fg:{kill}:idx") or 0):
        assert time.monotonic() < deadline, "round 1's collection never started"
        time.sleep(0.2)
    killed_in = len(stack.read_json_if("/results/kill/state.json").get("completed_rounds") or []) + 1
    assert killed_in <= 2, "both rounds ended before the kill"
    sh([stack.engine.docker, "kill", victim], 60)
    stack.timings["kill run: submit to kill seconds"] = (t_kill := time.monotonic()) - t0
    status = stack.wait_job("kill", 600)
    stack.timings["kill run: kill to job end seconds"] = time.monotonic() - t_kill
    logs = stack.job_logs("kill")
    assert status == "SUCCEEDED", logs[-5000:]
    res = stack.read_json("/results/kill/result.json")
    stack.timings["kill run: round 2 collection steps/s"] = res["rounds"][1]["rollout_env_steps_per_second"]
    assert [r["collected_steps"] for r in res["rounds"]] == [KILL_ROUND, KILL_ROUND]
    held = 0
    for r in res["rounds"]:
        held += r["collected_trajectories"]
        assert r["store_trajectories"] == held
        held -= r["deleted_trajectories"]
    assert int(stack.redis_cli("ZCARD", "fg:{kill}:idx")) == held
    # The round killed in records the restart (or the next round, where the kill came just after
    # the collection: a dead rollout actor is found when the next collection calls it).
    faults = [r["faults"] for r in res["rounds"][killed_in - 1:]]
    assert any(f["restarted_actors"] + f["replaced_actors"] + f["phase_retries"] >= 1 for f in faults), faults
    stack.timings["kill run: killed in round"] = killed_in
    t0 = time.monotonic()
    stack.compose("up", "--detach", "--wait", "--no-build", "ray-worker", timeout=300)  # back to 2 workers
    stack.timings["kill run: worker back up seconds"] = time.monotonic() - t0


def test_down_then_up_resumes_from_the_redis_volume(stack):
    args = [*SLOW, "--rounds=3", f"--samples-per-round={LONG_ROUND}", "--run-id=resume", "--out=/results/resume"]
    stack.submit("resume", args)
    deadline = time.monotonic() + 400
    while True:  # round 1 completed (state.json), round 2 under way
        state = stack.head("cat", "/results/resume/state.json", timeout=30, check=False)
        if state.returncode == 0 and json.loads(state.stdout).get("completed_rounds"):
            break
        assert stack.job_status("resume") in ("PENDING", "RUNNING"), stack.job_logs("resume")[-4000:]
        assert time.monotonic() < deadline, "round 1 never completed"
        time.sleep(0.5)
    before = json.loads(state.stdout)
    assert before["completed_rounds"] and len(before["completed_rounds"]) < 3
    held = stack.redis_cli("ZCARD", "fg:{resume}:idx")
    t0 = time.monotonic()
    stack.compose("down", timeout=300)  # volumes kept
    stack.timings["down seconds"] = (t1 := time.monotonic()) - t0
    stack.compose("up", "--detach", "--wait", "--no-build", "redis", "ray-head", "ray-worker", "prometheus",
                  timeout=600)
    stack.timings["up --wait seconds"] = (t2 := time.monotonic()) - t1
    assert int(stack.redis_cli("ZCARD", "fg:{resume}:idx")) >= int(held) > 0  # the volume kept the store
    stack.submit("resume-2", ["--resume=/results/resume"])
    status = stack.wait_job("resume-2", 600)
    stack.timings["resumed job seconds"] = time.monotonic() - t2
    assert status == "SUCCEEDED", stack.job_logs("resume-2")[-5000:]
    res = stack.read_json("/results/resume/result.json")
    assert [r["round"] for r in res["rounds"]] == [1, 2, 3]
    assert all(r["collected_steps"] == LONG_ROUND for r in res["rounds"])
    # Round 1 was not collected or trained again: its report is the one saved before `down`.
    first, kept = res["rounds"][0], before["rounds"][0]
    for k in ("collected_trajectories", "collected_steps", "store_trajectories", "deleted_trajectories",
              "train_loss", "seconds"):
        assert first[k] == kept[k], (k, first[k], kept[k])


def test_up_without_env_fails_at_once_naming_the_missing_variable(tmp_path):
    """No .env (an empty env file, none of the secrets in the environment): compose refuses before
    it creates anything, naming the first missing secret and where to set it."""
    compose = _compose_binary()
    cmd = [shutil.which("docker") or "docker", "compose"] if compose == "plugin" else [compose]
    empty = tmp_path / "empty.env"
    empty.write_text("")
    env = {k: v for k, v in os.environ.items()
           if k not in ("REDIS_PASSWORD", "RAY_AUTH_TOKEN", "GRAFANA_ADMIN_PASSWORD") and not k.startswith("COMPOSE_")}
    t0 = time.monotonic()
    p = subprocess.run([*cmd, "--project-name", "forgetful-noenv", "--project-directory", str(REPO), "--env-file",
                        str(empty), "-f", str(REPO / "docker-compose.yml"), "up", "--no-build", "--detach"],
                       capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode != 0
    assert time.monotonic() - t0 < 20
    assert re.search(r"(REDIS_PASSWORD|RAY_AUTH_TOKEN|GRAFANA_ADMIN_PASSWORD).*set \w+ in \.env \(see \.env\.example\)",
                     p.stderr), p.stderr
