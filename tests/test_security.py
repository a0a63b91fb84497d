"""Security: no pickle is ever executed, Redis over TLS with a password and an ACL user, secrets
kept out of files, and the deployment exposes nothing it should not.

The central fixture runs a real tiny run on a local Ray cluster against Debian's redis-server 7
started with TLS only (a throwaway CA and server certificate made here), as a restricted ACL user,
and plants hostile values (truncated, wrong schema, random bytes, a pickle whose ``__reduce__``
would create a marker file) into the run's namespace while it runs.
"""

from __future__ import annotations

import datetime
import hashlib
import ipaddress
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import redis

from faultkit import get_raw, put_raw, tiny
from forgetful.estimator.table import WeightsTable
from forgetful.estimator.weights import WeightsError, load_weights, parse_manifest
from forgetful.store import EmbeddedRedis, StoreError, TrajectoryStore, connect, encode
from forgetful.store.testing import DEBIAN_REDIS, make_trajectory

ROOT = Path(__file__).resolve().parent.parent
USER, USER_PW, ADMIN_PW = "forgetful-run", "acl-user-pw-123", "admin-pw-456"
RUN = "sec-run"


def make_certs(d: Path) -> dict:
    """A throwaway CA and a server certificate for 127.0.0.1 signed by it (PEM files in ``d``)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("forgetful test CA")).issuer_name(name("forgetful test CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(name("127.0.0.1")).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    paths = {"ca": d / "ca.pem", "cert": d / "server.pem", "key": d / "server.key"}
    paths["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    paths["key"].write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
    os.chmod(paths["key"], 0o600)
    return {k: str(v) for k, v in paths.items()}


class Evil:
    """Unpickling this creates ``path``: the marker that would prove a pickle was executed."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory):
    if not os.access(DEBIAN_REDIS, os.X_OK):
        pytest.skip("Debian's redis-server (TLS build) is not installed")
    d = tmp_path_factory.mktemp("tls")
    certs = make_certs(d)
    with EmbeddedRedis(binary=DEBIAN_REDIS, tls=certs, password=ADMIN_PW) as s:
        admin = s.client()
        # The run's user: only the run namespaces, no dangerous commands (FLUSHALL, KEYS, CONFIG SET,
        # DEBUG, ...), but INFO and CONFIG GET so the store can check the eviction policy.
        admin.execute_command("ACL", "SETUSER", USER, "on", f">{USER_PW}", "resetkeys", "~fg:*", "resetchannels",
                              "-@all", "+@read", "+@write", "+@scripting", "+@transaction", "+@connection",
                              "+@keyspace", "-@dangerous", "+info", "+config|get")
        ca = certs["ca"]
        url = f"rediss://{USER}:{USER_PW}@127.0.0.1:{s.port}?ssl_ca_certs={ca}&ssl_cert_reqs=required"
        yield {"server": s, "url": url, "admin": admin, "certs": certs, "dir": d}
        admin.close()


@pytest.fixture(scope="module")
def hostile_run(tls_server, ray_cluster, tmp_path_factory):
    """A tiny run over rediss:// as the ACL user, with hostile values planted in round 1."""
    from forgetful.runtime.config import DeployConfig
    from forgetful.runtime.coordinator import Run

    marker = tmp_path_factory.mktemp("marker") / "pwned"
    out = tmp_path_factory.mktemp("run")
    planted: dict[str, str] = {}
    client, _ = connect(tls_server["url"])
    store = TrajectoryStore(client, RUN)

    def progress(msg: str) -> None:
        # Called by the driver right before it asks the learner to train round 1: the values are
        # in place before anything reads them.
        if msg.startswith("round 1/") and "train" in msg:
            ids = store.ids()
            assert len(ids) >= 5, ids
            good = get_raw(store, ids[0])
            other = make_trajectory(RUN, *_round_actor_episode(ids[1]), T=9, obs_dim=7)  # off-schema shape
            for tid, raw in ((ids[0], good[: len(good) // 3]), (ids[1], encode(other)),
                             (ids[2], np.random.default_rng(1).bytes(777)),
                             (ids[3], pickle.dumps(Evil(marker)))):
                put_raw(store, tid, raw)
                planted[tid] = raw[:8].hex()

    res = Run(tiny(run_id=RUN), out, progress, DeployConfig(redis=tls_server["url"])).execute()
    yield {"res": res, "out": out, "marker": marker, "planted": planted, "store": store, "client": client}
    client.close()


def _round_actor_episode(tid: str) -> tuple[int, int, int]:
    r, a, e = tid.split("-")
    return int(r[1:]), int(a[1:]), int(e[1:])


def test_run_over_tls_as_acl_user_completes(hostile_run, tls_server) -> None:
    res = hostile_run["res"]
    assert [r["collected_steps"] for r in res["rounds"]] == [2000, 2000]
    assert res["rounds"][-1]["weights_version"] == 2
    # TLS only: the port does not speak plain Redis.
    plain = redis.Redis(host="127.0.0.1", port=tls_server["server"].port, socket_connect_timeout=3,
                        password=ADMIN_PW)
    with pytest.raises(redis.exceptions.ConnectionError):
        plain.ping()
    # The ACL user is confined: no key outside the run namespaces, no dangerous command.
    c = hostile_run["client"]
    with pytest.raises(redis.exceptions.NoPermissionError):
        c.set("elsewhere", b"x")
    with pytest.raises(redis.exceptions.NoPermissionError):
        c.flushall()


def test_secrets_stay_out_of_result_and_state(hostile_run) -> None:
    for name in ("result.json", "state.json"):
        text = (hostile_run["out"] / name).read_text()
        assert USER_PW not in text and ADMIN_PW not in text, name
        assert "***" in json.loads(text)["config"]["redis"]


def test_corrupt_entries_are_skipped_counted_and_the_round_goes_on(hostile_run) -> None:
    res, planted = hostile_run["res"], hostile_run["planted"]
    assert len(planted) == 4
    r1 = res["rounds"][0]
    assert r1["corrupt_skipped"] == 4, r1
    assert r1["trained_trajectories"] == r1["collected_trajectories"] - 4
    assert res["rounds"][1]["collected_steps"] == 2000
    seen = {x.decode() if isinstance(x, bytes) else x for x in hostile_run["client"].smembers(
        hostile_run["store"].keys.corrupt)}
    assert set(planted) <= seen, (planted, seen)


def test_pickle_in_the_store_is_never_executed(hostile_run) -> None:
    assert not hostile_run["marker"].exists()


def test_pickle_in_the_weights_slots_is_refused_unexecuted(hostile_run, tmp_path) -> None:
    """A pickle put where version 2's blob is, and a forged version 3 whose manifest vouches for a
    pickle blob: every reader refuses both, and nothing is unpickled."""
    from forgetful.policy import UniversalPolicy
    from forgetful.rollout.worker import estimator_identity

    cfg = tiny(run_id=RUN).validated()
    ident = estimator_identity(RUN, cfg.env, cfg.features, cfg.estimator, cfg.history,
                               UniversalPolicy.load(cfg.policy))
    store = hostile_run["store"]
    table = WeightsTable(store)
    marker = tmp_path / "pwned-weights"
    evil = pickle.dumps(Evil(marker))
    manifest2, _ = table.get(2)
    store.put_meta("weights:2:blob", evil)
    with pytest.raises(WeightsError):
        load_weights(*table.get(2), ident)
    m = parse_manifest(manifest2)
    m.version, m.round, m.sha256, m.size_bytes = 3, 3, hashlib.sha256(evil).hexdigest(), len(evil)
    table.publish(3, m.SerializeToString(), evil)
    with pytest.raises(WeightsError, match="not safetensors"):
        load_weights(*table.get(3), ident)
    # A rollout worker offered it refuses it too, and keeps what it had.
    import torch

    from forgetful.estimator.models import build

    model = build(ident.spec)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(WeightsError):
        load_weights(*table.get(3), ident, model)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert not marker.exists()


def test_wrong_password_and_unknown_user_are_refused(tls_server) -> None:
    base = tls_server["url"]
    for bad in (base.replace(USER_PW, "nope"), base.replace(f"{USER}:", "intruder:")):
        with pytest.raises(StoreError) as ei:
            connect(bad)
        assert "nope" not in str(ei.value) and USER_PW not in str(ei.value)
        assert "\n" not in str(ei.value)


def test_tls_with_an_untrusted_certificate_is_refused(tls_server, tmp_path) -> None:
    """A client that trusts another CA does not talk to the server (no silent downgrade)."""
    other = make_certs(tmp_path)
    url = tls_server["url"].replace(tls_server["certs"]["ca"], other["ca"])
    with pytest.raises(StoreError):
        connect(url)


# -- the deployment ---------------------------------------------------------------------------
def _compose() -> dict:
    import yaml

    f = ROOT / "docker-compose.yml"
    if not f.is_file():
        pytest.skip("no docker-compose.yml yet")
    return yaml.safe_load(f.read_text())


def test_compose_publishes_no_redis_port_and_binds_dashboards_to_localhost() -> None:
    services = _compose()["services"]
    redis_services = [n for n, s in services.items() if "redis" in str(s.get("image", "")) or n == "redis"]
    assert redis_services, "compose has no redis service"
    for n in redis_services:
        assert not services[n].get("ports"), f"{n} publishes {services[n].get('ports')}"
    for n, s in services.items():
        for p in s.get("ports", []) or []:
            text = p if isinstance(p, str) else f"{p.get('host_ip', '')}:{p.get('published', '')}"
            assert str(text).startswith("127.0.0.1:"), f"{n} publishes {p} beyond localhost"


def test_compose_takes_secrets_from_the_environment() -> None:
    services = _compose()["services"]
    import re

    secret_key = re.compile(r"(PASSWORD|TOKEN|SECRET|_KEY|_AUTH)$")
    for n, s in services.items():
        env = s.get("environment") or {}
        items = env.items() if isinstance(env, dict) else (e.split("=", 1) if "=" in e else (e, "") for e in env)
        for k, v in items:
            v = "" if v is None else str(v)
            if secret_key.search(k.upper()) and v:
                assert "${" in v, f"{n}: {k} has a literal value"
            if "://" in v and "@" in v:  # credentials inside a URL
                assert "${" in v.split("@")[0], f"{n}: {k} has literal credentials"
    text = (ROOT / "docker-compose.yml").read_text()
    for pw in ("changeme", "password123", "admin:admin"):
        assert pw not in text


def test_local_cluster_has_no_dashboard_web_ui() -> None:
    """Outside compose, the coordinator's own cluster starts with include_dashboard=False (the
    driver-kill test in test_faults.py also checks the running processes)."""
    import inspect

    from forgetful.runtime import services

    src = inspect.getsource(services.start_ray)
    assert "include_dashboard=False" in src
