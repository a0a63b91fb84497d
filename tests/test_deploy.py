"""deploy/ and docker-compose.yml: schema-valid, safe, self-consistent, and working where this
machine allows (no Docker engine here: promtool, a real Prometheus and a real Redis instead)."""

from __future__ import annotations

import copy
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml

from forgetful.metrics import RunMetrics

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
COMPOSE = REPO / "docker-compose.yml"
SCHEMA = REPO.parent / "shared" / "schemas" / "compose-spec.json"
PROM_CONFIG = DEPLOY / "prometheus" / "prometheus.yml"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "forgetful-rounds.json"
IN_CI = os.environ.get("CI", "").lower() == "true"

SECRETS = ("REDIS_PASSWORD", "RAY_AUTH_TOKEN", "GRAFANA_ADMIN_PASSWORD")
RAY_SERVICES = ("ray-head", "ray-worker", "demo")
FORGETFUL_NAME = re.compile(r"\bforgetful_\w+")


# -- helpers ------------------------------------------------------------------------------------

def _tool(name: str) -> str:
    path = shutil.which(name) or (f"/usr/bin/{name}" if os.path.exists(f"/usr/bin/{name}") else None)
    if path is None:
        if IN_CI:
            pytest.fail(f"{name} is missing in CI (install Debian's prometheus package)")
        pytest.skip(f"{name} not installed (Debian package prometheus)")
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _services(compose: dict) -> dict:
    return compose["services"]


def _env(svc: dict) -> dict:
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(e.split("=", 1) if "=" in e else (e, None) for e in env)
    return env


def _cmd(svc: dict) -> str:
    c = svc.get("command", "")
    return " ".join(c) if isinstance(c, list) else c


def _bind_mounts(svc: dict) -> list[tuple[str, str]]:
    """(host source, container target) of the service's bind mounts (short or long syntax)."""
    out = []
    for v in svc.get("volumes", []):
        if isinstance(v, str):
            src, tgt = v.split(":")[:2]
        else:
            if v.get("type") != "bind":
                continue
            src, tgt = v["source"], v["target"]
        if src.startswith((".", "/")):
            out.append((src, tgt))
    return out


def _exported_families() -> set[str]:
    m = RunMetrics("r", "pendulum", "mlp-narrow", "random")
    from test_metrics import exercise  # the same calls a run makes

    exercise(m)
    return m.family_names()


def _is_exported(name: str, families: set[str]) -> bool:
    if name in families:
        return True
    for suffix in ("_bucket", "_sum", "_count", "_total"):
        if name.endswith(suffix) and name[: -len(suffix)] in {f.removesuffix("_total") for f in families}:
            return True
    return False


class PrometheusServer:
    """A real Prometheus (/usr/bin/prometheus) on a free loopback port, in a private dir."""

    def __init__(self, config: dict, workdir: Path, binary: str) -> None:
        self.dir = workdir
        self.port = _free_port()
        cfg = workdir / "prometheus.yml"
        cfg.write_text(yaml.safe_dump(config))
        self.log = workdir / "prometheus.log"
        with open(self.log, "wb") as fh:
            self.proc = subprocess.Popen(
                [binary, f"--config.file={cfg}", f"--storage.tsdb.path={workdir / 'data'}",
                 f"--web.listen-address=127.0.0.1:{self.port}", "--storage.tsdb.retention.time=1h"],
                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
        self._wait_ready(timeout=30)

    def _wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"prometheus exited {self.proc.returncode}: {self.tail()}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/-/ready", timeout=2) as r:
                    if r.status == 200:
                        return
            except OSError:
                pass
            time.sleep(0.2)
        raise AssertionError(f"prometheus not ready after {timeout} s: {self.tail()}")

    def query(self, expr: str) -> list[dict]:
        url = f"http://127.0.0.1:{self.port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        with urllib.request.urlopen(url, timeout=5) as r:
            body = json.load(r)
        assert body["status"] == "success", body
        return body["data"]["result"]

    def wait_for(self, expr: str, pred=lambda res: bool(res), timeout: float = 30) -> list[dict]:
        deadline = time.monotonic() + timeout
        res: list[dict] = []
        while time.monotonic() < deadline:
            res = self.query(expr)
            if pred(res):
                return res
            time.sleep(0.5)
        raise AssertionError(f"{expr!r} never satisfied within {timeout} s; last: {res}\n{self.tail()}")

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:] if self.log.exists() else ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


def deploy_prometheus_config(targets: dict[str, list[str] | Path], interval: str = "1s") -> dict:
    """deploy/prometheus/prometheus.yml adapted to a test: the same jobs and rules, each job's
    targets replaced by ``targets[job]`` (a static list, or a service-discovery file), the
    scrape interval shortened. Jobs not in ``targets`` are dropped."""
    cfg = yaml.safe_load(PROM_CONFIG.read_text())
    cfg["global"].update(scrape_interval=interval, scrape_timeout=interval, evaluation_interval=interval)
    cfg["rule_files"] = [str(PROM_CONFIG.parent / p) for p in cfg.get("rule_files", [])]
    jobs = []
    for job in cfg["scrape_configs"]:
        if job["job_name"] not in targets:
            continue
        t = targets[job["job_name"]]
        job.pop("static_configs", None)
        job.pop("file_sd_configs", None)
        if isinstance(t, Path):
            job["file_sd_configs"] = [{"files": [str(t)], "refresh_interval": "1s"}]
        else:
            job["static_configs"] = [{"targets": t}]
        jobs.append(job)
    cfg["scrape_configs"] = jobs
    return cfg


# -- compose: schema and structure --------------------------------------------------------------

def test_compose_validates_against_the_compose_spec(compose):
    jsonschema = pytest.importorskip("jsonschema")
    if not SCHEMA.exists():
        msg = f"compose schema not found at {SCHEMA} (shared/ must sit beside the repository)"
        if IN_CI:
            pytest.fail(msg)
        pytest.skip(msg)
    schema = json.loads(SCHEMA.read_text())
    validator = jsonschema.Draft7Validator(schema)
    errors = sorted(validator.iter_errors(compose), key=lambda e: list(e.path))
    assert not errors, "\n".join(f"{list(e.path)}: {e.message}" for e in errors)


def test_services_are_the_documented_ones(compose):
    assert set(_services(compose)) == {"redis", "ray-head", "ray-worker", "prometheus", "grafana", "demo"}


def test_every_file_the_compose_mounts_or_builds_from_exists(compose):
    seen = 0
    for name, svc in _services(compose).items():
        for src, _ in _bind_mounts(svc):
            seen += 1
            assert (REPO / src).exists(), f"{name} mounts {src}, which does not exist"
        b = svc.get("build")
        if b:
            ctx = REPO / (b if isinstance(b, str) else b.get("context", "."))
            assert ctx.is_dir()
            assert (ctx / (b.get("dockerfile", "Dockerfile") if isinstance(b, dict) else "Dockerfile")).is_file()
    assert seen >= 4


def test_only_dashboards_are_published_and_only_on_localhost(compose):
    published = {}
    for name, svc in _services(compose).items():
        for p in svc.get("ports", []):
            published.setdefault(name, []).append(p)
            if isinstance(p, dict):
                assert p.get("host_ip") == "127.0.0.1", f"{name}: {p}"
            else:
                assert str(p).startswith("127.0.0.1:"), f"{name} publishes {p} beyond localhost"
    assert "redis" not in published and not _services(compose)["redis"].get("expose")
    assert set(published) == {"ray-head", "prometheus", "grafana"}
    assert published["ray-head"] == ["127.0.0.1:8265:8265"]


def test_no_literal_secrets(compose):
    text = COMPOSE.read_text()
    # Each secret comes only from the environment, and compose refuses to start without it.
    for var in SECRETS:
        uses = re.findall(r"\$\{" + var + r"([^}]*)\}", text)
        assert uses, f"{var} is never used"
        assert all(u.startswith(":?") for u in uses), f"${{{var}}} without ':?': {uses}"
    secretish = re.compile(r"PASSWORD|TOKEN|SECRET|AUTH$|_KEY$")
    for name, svc in _services(compose).items():
        for k, v in _env(svc).items():
            if secretish.search(k) and k not in ("RAY_AUTH_MODE", "RAY_AUTH_SKIP_METRICS") and k != "GF_AUTH_ANONYMOUS_ENABLED":
                assert re.fullmatch(r"\$\{\w+:\?[^}]*\}", str(v)), f"{name}.{k} holds a literal: {v!r}"
        # URLs with credentials must interpolate them.
        for url in re.findall(r"rediss?://[^\s'\"]+", json.dumps(svc)):
            assert "${REDIS_PASSWORD" in url or "@" not in url, f"{name}: {url}"
    assert not re.search(r"requirepass\s+\w", text + (DEPLOY / "redis" / "redis.conf").read_text())
    # .env.example: every secret present and empty.
    example = dict(line.split("=", 1) for line in (REPO / ".env.example").read_text().splitlines()
                   if line and not line.startswith("#"))
    for var in SECRETS:
        assert example.get(var, None) == "", f".env.example must list {var} with no value"


def test_env_file_is_git_ignored():
    r = subprocess.run(["git", "check-ignore", "-q", ".env"], cwd=REPO, timeout=10)
    assert r.returncode == 0, ".env (the compose secrets) must be in .gitignore"


def test_health_checks_and_dependency_conditions(compose):
    svcs = _services(compose)
    for name, svc in svcs.items():
        if name != "demo":
            assert svc.get("healthcheck", {}).get("test"), f"{name} has no healthcheck"
        for dep, spec in (svc.get("depends_on") or {}).items():
            assert spec["condition"] == "service_healthy", f"{name} -> {dep}: {spec}"
            assert svcs[dep].get("healthcheck"), f"{name} waits for {dep}'s health, which has no check"
    assert set(svcs["demo"]["depends_on"]) >= {"ray-head", "redis"}
    assert svcs["demo"]["restart"] == "no"
    assert svcs["ray-head"]["depends_on"]["redis"]["condition"] == "service_healthy"


def _bytes(size: str) -> int:
    m = re.fullmatch(r"(\d+)([kmg]?)b?", str(size).lower())
    assert m, size
    return int(m.group(1)) * {"": 1, "k": 2**10, "m": 2**20, "g": 2**30}[m.group(2)]


def test_ray_containers_have_a_large_shm_and_one_image(compose):
    svcs = _services(compose)
    for name in ("ray-head", "ray-worker"):
        assert _bytes(svcs[name]["shm_size"]) >= 2 * 2**30, name
    assert len({svcs[n]["image"] for n in RAY_SERVICES}) == 1
    assert svcs["ray-worker"]["deploy"]["replicas"] >= 1


def test_ray_head_worker_and_demo_commands(compose):
    svcs = _services(compose)
    head = _cmd(svcs["ray-head"])
    for flag in ("ray start", "--head", "--dashboard-host=0.0.0.0", "--metrics-export-port=", "--block"):
        assert flag in head, flag
    worker = _cmd(svcs["ray-worker"])
    assert "--address=ray-head:" in worker and "--block" in worker
    demo = _cmd(svcs["demo"])
    assert demo.startswith("ray job submit --address=http://ray-head:8265 --working-dir=/app -- forgetful run")
    for flag in ("--env=pendulum", "--features=g", "--estimator=mlp-narrow", "--deletion=random",
                 "--alpha=0.8", "--rounds=6", "--samples-per-round=20000", "--seed=0",
                 "--metrics-port=9400", "--out=/results/demo"):
        assert flag in demo, flag
    assert "REDIS_PASSWORD" not in demo, "the password must not be in the job's command line"
    for name in ("ray-head", "ray-worker"):
        env = _env(svcs[name])
        assert env["FORGETFUL_REDIS_URL"].startswith("redis://:${REDIS_PASSWORD:?")
        assert env["FORGETFUL_REDIS_URL"].endswith("@redis:6379/0")
    assert _env(svcs["ray-head"])["FORGETFUL_METRICS_ADDR"] == "0.0.0.0"


def test_redis_is_durable_and_never_evicts(compose):
    redis = _services(compose)["redis"]
    assert redis["image"] == "${REDIS_IMAGE:-redis:7.2}"  # swappable; the public image by default
    assert _interpolate(redis["image"], {}).startswith("redis:7")
    conf = (DEPLOY / "redis" / "redis.conf").read_text()
    directives = dict(line.split(None, 1) for line in conf.splitlines() if line and not line.startswith("#"))
    assert directives["appendonly"] == "yes"
    assert directives["appendfsync"] == "everysec"
    assert directives["maxmemory-policy"] == "noeviction"
    cmd = _cmd(redis)
    assert '--appendfsync "${REDIS_APPENDFSYNC:-everysec}"' in cmd
    assert '--maxmemory "${REDIS_MAXMEMORY:-2gb}" - <<EOF' in cmd  # "-": more config on stdin


def _interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's variable interpolation, enough for this file: $$, ${V}, ${V:-d}, ${V:?e}."""
    def sub(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name, op, arg = m.group(1), m.group(2), m.group(3)
        val = env.get(name, "")
        if op == ":?" and not val:
            raise AssertionError(f"compose would refuse: {name} unset ({arg})")
        return val if val or op != ":-" else arg

    return re.sub(r"\$\$|\$\{(\w+)(?:(:[-?])([^}]*))?\}", sub, text)


def test_compose_redis_command_runs_a_real_server(compose, tmp_path):
    """The compose service's own command (interpolated as compose would, with the config path and
    listener moved to this machine) on redis-server 7: redis-server is the process compose stops,
    the password works and is required, AOF is on, a full store refuses writes, nothing is evicted."""
    server = shutil.which("redis-server") or "/usr/bin/redis-server"
    if not os.path.exists(server):
        pytest.skip("redis-server not installed")
    redis = pytest.importorskip("redis")
    from redis.backoff import NoBackoff
    from redis.retry import Retry

    svc = _services(compose)["redis"]
    assert svc["command"][:2] == ["sh", "-c"]
    port, password = _free_port(), os.urandom(16).hex()
    script = _interpolate(svc["command"][2], {"REDIS_PASSWORD": password, "REDIS_APPENDFSYNC": "always"})
    assert password not in script  # only the shell expands it, at run time
    script = script.replace("/usr/local/etc/redis/redis.conf",
                            f"{DEPLOY / 'redis' / 'redis.conf'} --port {port} --bind 127.0.0.1 "
                            f"--dir {tmp_path} --logfile {tmp_path / 'redis.log'}")
    script = script.replace("--maxmemory \"2gb\"", "--maxmemory 2mb")
    env = {**os.environ, "REDIS_PASSWORD": password, "PATH": f"{Path(server).parent}:{os.environ['PATH']}"}
    proc = subprocess.Popen(["sh", "-c", script], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        client = redis.Redis(port=port, password=password, socket_timeout=5)
        deadline = time.monotonic() + 10
        while True:
            try:
                client.ping()
                break
            except redis.ConnectionError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise
                time.sleep(0.1)
        # `exec`: the process compose would signal is redis-server itself, not a shell.
        assert "redis-server" in Path(f"/proc/{proc.pid}/cmdline").read_bytes().decode()
        assert password.encode() not in Path(f"/proc/{proc.pid}/cmdline").read_bytes()
        with pytest.raises(redis.AuthenticationError):  # no retries: refusal is the answer
            redis.Redis(port=port, socket_timeout=5, retry=Retry(NoBackoff(), 0)).set("k", "v")
        cfg = client.config_get("*")
        assert cfg["appendonly"] == "yes" and cfg["maxmemory-policy"] == "noeviction"
        assert cfg["appendfsync"] == "always" and cfg["maxmemory"] == str(2 * 2**20)
        payload = b"x" * 100_000
        written = 0
        with pytest.raises(redis.ResponseError, match="maxmemory"):
            for i in range(200):
                client.set(f"t:{i}", payload)
                written += 1
        assert written > 0 and all(client.exists(f"t:{i}") for i in range(written))
        assert client.info("stats")["evicted_keys"] == 0
        proc.terminate()
        assert proc.wait(timeout=20) == 0
        assert "ready to exit" in (tmp_path / "redis.log").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


# -- image ----------------------------------------------------------------------------------------

def test_dockerfile_is_cpu_torch_pinned_and_copies_what_exists():
    text = (DEPLOY / "Dockerfile").read_text()
    # The base image is a build argument whose default is the public python:3.11-slim.
    assert re.search(r"^ARG FORGETFUL_BASE_IMAGE=python:3\.11-slim\s*$", text, re.M)
    froms = re.findall(r"^FROM (\S+)", text, re.M)
    assert froms and all(f == "${FORGETFUL_BASE_IMAGE}" for f in froms), froms
    assert re.search(r"^ARG TORCH_INDEX_URL=https://download\.pytorch\.org/whl/cpu\s*$", text, re.M)
    pin = re.search(r'pip install torch==(\S+) --index-url "\$TORCH_INDEX_URL"', text)
    assert pin and pin.group(1) == "2.13.0"
    assert re.search(r"pip install torch==2\.13\.0 --no-index --find-links /wheels", text)  # OFFLINE=1
    # torch before anything else is installed (so nothing else can pull the CUDA build).
    assert text.index("torch==2.13.0") < text.index("-r /tmp/requirements.txt") < text.index("pip install --no-deps")
    pyproject = (REPO / "pyproject.toml").read_text()
    assert '"torch==2.13.0"' in pyproject
    for line in re.findall(r"^COPY (.+)$", text, re.M):
        if line.startswith("--from="):
            continue
        *sources, _dest = line.split()
        for src in sources:
            assert (REPO / src).exists(), f"Dockerfile copies {src}, which does not exist"
    assert re.search(r"^USER (?!root)\w+", text, re.M)
    # The wheels only reach the discarded install stage, never the image.
    final = text[text.rindex("\nFROM "):]
    assert "/wheels" not in final and "COPY --from=install /opt/forgetful /opt/forgetful" in final
    # At the repository root, where both builders (BuildKit and the classic one) read it.
    ignore = (REPO / ".dockerignore").read_text().split()
    assert {".venv", ".git", ".env"} <= set(ignore)


def test_images_are_swappable_with_public_defaults(compose):
    svcs = _services(compose)
    build = svcs["ray-head"]["build"]
    assert build["args"]["FORGETFUL_BASE_IMAGE"] == "${FORGETFUL_BASE_IMAGE:-python:3.11-slim}"
    assert build["args"]["OFFLINE"] == "${FORGETFUL_OFFLINE:-0}"
    assert _interpolate(svcs["ray-head"]["image"], {}) == "forgetful:local"
    assert _interpolate(svcs["prometheus"]["image"], {}) == "prom/prometheus:v2.55.1"
    assert _interpolate(svcs["grafana"]["image"], {}) == "grafana/grafana-oss:11.4.0"
    assert _interpolate(svcs["redis"]["image"], {"REDIS_IMAGE": "local/redis:7"}) == "local/redis:7"
    for name in ("python", "redis", "prometheus"):  # stand-ins for machines without a registry
        assert re.search(r"^ARG BASE=debian:bookworm$", (DEPLOY / "offline" / f"{name}.Dockerfile").read_text(), re.M)
    assert (DEPLOY / "wheels" / "README.md").is_file()
    r = subprocess.run(["git", "check-ignore", "-q", "deploy/wheels/torch-2.13.0+cpu-cp311-cp311-linux_x86_64.whl"],
                       cwd=REPO, timeout=10)
    assert r.returncode == 0, "wheels in deploy/wheels/ must be git-ignored"


def test_grafana_is_in_a_profile_that_env_example_turns_on(compose):
    svcs = _services(compose)
    assert svcs["grafana"]["profiles"] == ["grafana"]
    assert all("profiles" not in s for n, s in svcs.items() if n != "grafana")
    example = dict(line.split("=", 1) for line in (REPO / ".env.example").read_text().splitlines()
                   if line and not line.startswith("#"))
    assert example["COMPOSE_PROFILES"] == "grafana"


# -- Prometheus -----------------------------------------------------------------------------------

def test_promtool_check_config():
    r = subprocess.run([_tool("promtool"), "check", "config", str(PROM_CONFIG)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUCCESS" in r.stdout + r.stderr


def test_promtool_rule_unit_tests():
    r = subprocess.run([_tool("promtool"), "test", "rules",
                        str(DEPLOY / "prometheus" / "tests" / "forgetful_rules_test.yml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_prometheus_scrapes_the_run_endpoint_and_ray_discovery_file(compose):
    cfg = yaml.safe_load(PROM_CONFIG.read_text())
    jobs = {j["job_name"]: j for j in cfg["scrape_configs"]}
    demo_port = re.search(r"--metrics-port=(\d+)", _cmd(_services(compose)["demo"])).group(1)
    assert jobs["forgetful"]["static_configs"][0]["targets"] == [f"ray-head:{demo_port}"]
    ray_sd = jobs["ray"]["file_sd_configs"][0]["files"]
    assert ray_sd == ["/tmp/ray/prom_metrics_service_discovery.json"]
    prom_mounts = _services(compose)["prometheus"]["volumes"]
    assert "ray-tmp:/tmp/ray:ro" in prom_mounts and "ray-tmp:/tmp/ray" in _services(compose)["ray-head"]["volumes"]


def test_rule_and_dashboard_metrics_are_exported():
    families = _exported_families()
    dash = json.loads(DASHBOARD.read_text())

    def exprs(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k in ("expr", "query", "definition") and isinstance(v, str):
                    yield v
                else:
                    yield from exprs(v)
        elif isinstance(node, list):
            for v in node:
                yield from exprs(v)

    dash_names = {n for e in exprs(dash) for n in FORGETFUL_NAME.findall(e)}
    assert len(dash_names) >= 12
    missing = sorted(n for n in dash_names if not _is_exported(n, families))
    assert not missing, f"dashboard queries metrics RunMetrics does not export: {missing}"
    rules = yaml.safe_load((DEPLOY / "prometheus" / "rules" / "forgetful.yml").read_text())
    rule_names = {n for g in rules["groups"] for r in g["rules"] for n in FORGETFUL_NAME.findall(r["expr"])}
    missing = sorted(n for n in rule_names if not _is_exported(n, families))
    assert not missing, f"rules use metrics RunMetrics does not export: {missing}"


def test_dashboard_covers_the_round_panels():
    dash = json.loads(DASHBOARD.read_text())
    titles = {p["title"] for p in dash["panels"]}
    for t in ("Round progress", "Store composition by origin round", "Estimator loss", "Throughput",
              "Trajectories written and deleted", "Robustness gap (final)"):
        assert t in titles, t
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    assert dash["uid"] == "forgetful-rounds"


def test_grafana_provisioning_matches_compose(compose):
    ds = yaml.safe_load((DEPLOY / "grafana" / "provisioning" / "datasources" / "prometheus.yml").read_text())
    (src,) = ds["datasources"]
    assert src["type"] == "prometheus" and src["url"] == "http://prometheus:9090"
    dash = json.loads(DASHBOARD.read_text())
    dsvar = next(v for v in dash["templating"]["list"] if v["type"] == "datasource")
    assert dsvar["current"]["value"] == src["uid"]
    prov = yaml.safe_load((DEPLOY / "grafana" / "provisioning" / "dashboards" / "forgetful.yml").read_text())
    paths = {p["name"]: p["options"]["path"] for p in prov["providers"]}
    mounts = dict((tgt, src) for src, tgt in _bind_mounts(_services(compose)["grafana"]))
    assert mounts[paths["forgetful"]] == "./deploy/grafana/dashboards"
    assert paths["ray"].startswith("/tmp/ray/")
    assert mounts["/etc/grafana/provisioning"] == "./deploy/grafana/provisioning"


def test_real_prometheus_scrapes_a_run_endpoint(prometheus_factory):
    m = RunMetrics("prom-test", "pendulum", "mlp-narrow", "random")
    m.planned(3, 2000)
    m.round_started(2)
    m.store_composition({1: 8, 2: 10})
    port = m.serve(0)
    try:
        prom = prometheus_factory(deploy_prometheus_config({"forgetful": [f"127.0.0.1:{port}"]}))
        res = prom.wait_for('forgetful_round{run_id="prom-test"}')
        assert float(res[0]["value"][1]) == 2
        assert res[0]["metric"]["job"] == "forgetful" and res[0]["metric"]["env"] == "pendulum"
        res = prom.wait_for('forgetful_store_trajectories{run_id="prom-test"}', lambda r: len(r) == 2)
        assert {r["metric"]["origin_round"]: float(r["value"][1]) for r in res} == {"1": 8, "2": 10}
        # A later round: round 1 decays away, round 3 arrives; the scrape sees it.
        m.round_started(3)
        m.store_composition({2: 8, 3: 10})
        res = prom.wait_for('forgetful_store_trajectories{run_id="prom-test",origin_round="1"} == 0')
        # The deploy recording rule sums over origin rounds.
        prom.wait_for('forgetful:store_trajectories:sum{run_id="prom-test"} == 18')
    finally:
        m.stop()


# -- Ray cluster config ----------------------------------------------------------------------------

def test_ray_cluster_config_is_valid_for_ray_up():
    pytest.importorskip("ray")
    from ray.autoscaler._private.util import prepare_config, validate_config

    cfg = yaml.safe_load((DEPLOY / "ray" / "cluster.yaml").read_text())
    validate_config(prepare_config(copy.deepcopy(cfg)))  # Ray's own schema and checks, defaults filled
    head = " ".join(cfg["head_start_ray_commands"])
    assert "--dashboard-host=127.0.0.1" in head, "outside compose the dashboard binds to localhost"
    assert cfg["auth_mode"] == "token"
    assert any(o.startswith("--shm-size=") for o in cfg["docker"]["run_options"])


def test_submit_script_arguments():
    sys.path.insert(0, str(DEPLOY / "ray"))
    import submit_job

    a = submit_job.parse_args(["--address", "http://h:8265", "--env", "A=1", "--exclude", "data",
                               "--", "forgetful", "run", "--rounds", "2"])
    assert a.entrypoint == ["forgetful", "run", "--rounds", "2"]
    env = submit_job.runtime_env(a)
    assert env["working_dir"] == "." and env["env_vars"] == {"A": "1"}
    assert {".venv", ".git", "data"} <= set(env["excludes"])
    with pytest.raises(SystemExit):
        submit_job.parse_args(["--address", "http://h:8265"])


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
