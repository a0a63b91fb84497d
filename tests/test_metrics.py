"""RunMetrics: the run's Prometheus metrics, read back, linted by promtool, served over HTTP."""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import psutil
import pytest
from prometheus_client import REGISTRY, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from forgetful.errors import ForgetfulError
from forgetful.metrics import BASE_LABELS, PHASES, RunMetrics, policy_lag_of

BASE = {"run_id": "run-a", "env": "pendulum", "estimator": "mlp-narrow", "strategy": "random"}
ALLOWED_EXTRA_LABELS = {"phase", "origin_round", "kind", "le"}
IN_CI = os.environ.get("CI", "").lower() == "true"


def new(run_id: str = "run-a") -> RunMetrics:
    return RunMetrics(run_id, BASE["env"], BASE["estimator"], BASE["strategy"])


def exercise(m: RunMetrics) -> None:
    """Call every recording method once or more, the way a 3-round run would."""
    m.planned(rounds=3, samples_per_round=2000)
    for r in (1, 2, 3):
        m.round_started(r)
        with m.phase("collect"):
            pass
        m.trajectories_written(10, 2000)
        m.policy_lag([policy_lag_of(r, r - 1)] * 10)
        m.rollout_throughput(12345.5)
        m.store_composition({k: 10 for k in range(1, r + 1)})
        m.observe_phase("train", 0.75)
        m.losses(0.5 / r, 0.6 / r)
        m.learner_throughput(99000.0)
        m.observe_phase("publish", 0.002)
        m.weights_version(r)
        m.observe_phase("delete", 0.01)
        m.trajectories_deleted(2)
    m.corrupt_entries(1)
    m.observe_phase("evaluate", 3.0)
    m.robustness_gap(0.25, baseline=0.6)
    m.run_finished()


def test_series_known_to_exist_are_exported_from_the_start():
    m = new()
    for name in ("forgetful_trajectories_written_total", "forgetful_env_steps_total",
                 "forgetful_trajectories_deleted_total", "forgetful_store_corrupt_entries_total",
                 "forgetful_policy_lag_rounds_count", "forgetful_round", "forgetful_weights_version"):
        assert m.sample(name) == 0.0, name
    for p in PHASES:
        assert m.sample("forgetful_phase_duration_seconds_count", {"phase": p}) == 0.0
    # Not measured yet: NaN, never a misleading 0.
    assert math.isnan(m.sample("forgetful_estimator_train_loss"))
    for kind in ("adaptive", "baseline"):
        assert math.isnan(m.sample("forgetful_robustness_gap", {"kind": kind}))
    assert m.sample("forgetful_run_start_timestamp_seconds") == pytest.approx(time.time(), abs=60)


def test_values_read_back_after_a_run():
    m = new()
    exercise(m)
    s = m.sample
    assert s("forgetful_round") == 3
    assert s("forgetful_rounds_planned") == 3 and s("forgetful_round_step_budget") == 2000
    assert s("forgetful_trajectories_written_total") == 30
    assert s("forgetful_env_steps_total") == 6000
    assert s("forgetful_trajectories_deleted_total") == 6
    assert s("forgetful_store_corrupt_entries_total") == 1
    assert s("forgetful_store_trajectories", {"origin_round": 3}) == 10
    assert s("forgetful_estimator_train_loss") == pytest.approx(0.5 / 3)
    assert s("forgetful_estimator_val_loss") == pytest.approx(0.2)
    assert s("forgetful_weights_version") == 3
    assert s("forgetful_policy_lag_rounds_count") == 30
    assert s("forgetful_policy_lag_rounds_bucket", {"le": "0.0"}) == 30
    assert s("forgetful_rollout_env_steps_per_second") == 12345.5
    assert s("forgetful_learner_samples_per_second") == 99000.0
    assert s("forgetful_robustness_gap", {"kind": "adaptive"}) == 0.25
    assert s("forgetful_robustness_gap", {"kind": "baseline"}) == 0.6
    assert s("forgetful_phase_duration_seconds_count", {"phase": "train"}) == 3
    assert s("forgetful_phase_duration_seconds_sum", {"phase": "train"}) == pytest.approx(2.25)
    assert s("forgetful_phase_duration_seconds_count", {"phase": "collect"}) == 3
    assert s("forgetful_run_end_timestamp_seconds") > 0


def test_store_composition_zeroes_vanished_rounds():
    m = new()
    m.store_composition({1: 10, 2: 10})
    m.store_composition({2: 7, 3: 10})
    assert m.sample("forgetful_store_trajectories", {"origin_round": 1}) == 0
    assert m.sample("forgetful_store_trajectories", {"origin_round": 2}) == 7
    assert m.sample("forgetful_store_trajectories", {"origin_round": 3}) == 10
    m.store_composition({"3": 4})  # keys after a JSON round trip
    assert m.sample("forgetful_store_trajectories", {"origin_round": 3}) == 4
    m.store_composition({})
    assert all(m.sample("forgetful_store_trajectories", {"origin_round": k}) == 0 for k in (1, 2, 3))


def test_val_loss_none_reads_nan_and_numpy_integers_are_accepted():
    np = pytest.importorskip("numpy")
    m = new()
    m.losses(0.3, None)
    assert math.isnan(m.sample("forgetful_estimator_val_loss"))
    m.trajectories_written(np.int64(3), np.int64(600))
    m.store_composition({np.int64(1): np.int64(3)})
    assert m.sample("forgetful_env_steps_total") == 600
    assert m.sample("forgetful_store_trajectories", {"origin_round": 1}) == 3


def test_phase_context_manager_observes_even_when_the_block_raises():
    m = new()
    with pytest.raises(RuntimeError):
        with m.phase("train"):
            time.sleep(0.02)
            raise RuntimeError("boom")
    assert m.sample("forgetful_phase_duration_seconds_count", {"phase": "train"}) == 1
    assert m.sample("forgetful_phase_duration_seconds_sum", {"phase": "train"}) >= 0.02


@pytest.mark.parametrize("call, fragment", [
    (lambda m: m.observe_phase("shuffle", 1.0), "shuffle"),
    (lambda m: m.phase("shuffle").__enter__(), "collect, train, publish, delete, evaluate"),
    (lambda m: m.trajectories_written(-1, 10), "-1"),
    (lambda m: m.trajectories_written(1.5, 10), "1.5"),
    (lambda m: m.trajectories_deleted(-2), "-2"),
    (lambda m: m.policy_lag([0, -1]), "-1"),
    (lambda m: m.observe_phase("train", -0.1), "-0.1"),
    (lambda m: m.rollout_throughput(float("nan")), "nan"),
    (lambda m: m.store_composition({1: -3}), "-3"),
    (lambda m: m.store_composition({"one": 3}), "one"),
])
def test_bad_values_raise_forgetful_error_naming_them(call, fragment):
    with pytest.raises(ForgetfulError, match=fragment.replace(".", r"\.")):
        call(new())


def test_weights_version_never_goes_backwards():
    m = new()
    m.weights_version(2)
    m.weights_version(2)
    with pytest.raises(ForgetfulError, match="backwards: 1 after 2"):
        m.weights_version(1)
    assert m.sample("forgetful_weights_version") == 2


def test_empty_labels_are_refused():
    with pytest.raises(ForgetfulError, match="run_id"):
        RunMetrics("", "pendulum", "mlp-narrow", "random")


def test_policy_lag_definition():
    assert policy_lag_of(1, 0) == 0        # round 1 acts without an estimator (version 0)
    assert policy_lag_of(5, 4) == 0        # fresh weights
    assert policy_lag_of(5, 2) == 2        # two rounds stale


def test_private_registries_do_not_collide_and_global_registry_untouched():
    a, b = new("run-a"), new("run-b")
    a.trajectories_written(5, 100)
    assert b.sample("forgetful_trajectories_written_total") == 0
    assert a.sample("forgetful_trajectories_written_total") == 5
    same_id = new("run-a")  # even the same run id in one process is a separate registry
    assert same_id.sample("forgetful_trajectories_written_total") == 0
    assert b"forgetful_" not in generate_latest(REGISTRY)


def test_every_series_carries_the_constant_labels_and_only_low_cardinality_extras():
    m = new()
    exercise(m)
    seen = 0
    for fam in text_string_to_metric_families(m.exposition().decode()):
        assert fam.name.startswith("forgetful_"), fam.name
        for smp in fam.samples:
            seen += 1
            assert {k: smp.labels[k] for k in BASE_LABELS} == BASE, smp
            assert set(smp.labels) - set(BASE_LABELS) <= ALLOWED_EXTRA_LABELS, smp
    assert seen > 50


def _promtool() -> str:
    path = shutil.which("promtool") or ("/usr/bin/promtool" if os.path.exists("/usr/bin/promtool") else None)
    if path is None:
        if IN_CI:
            pytest.fail("promtool is missing in CI (install Debian's prometheus package)")
        pytest.skip("promtool not installed (Debian package prometheus)")
    return path


def test_promtool_check_metrics_passes_on_the_exposition():
    m = new()
    exercise(m)
    r = subprocess.run([_promtool(), "check", "metrics"], input=m.exposition(), capture_output=True,
                       timeout=30)
    assert r.returncode == 0, (r.stdout + r.stderr).decode()
    # promtool prints lint findings even when it exits 0 on some versions: require none.
    assert not (r.stdout + r.stderr).strip(), (r.stdout + r.stderr).decode()


def _listen_addrs(port: int) -> set[str]:
    return {c.laddr.ip for c in psutil.net_connections("tcp")
            if c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port}


def test_serve_on_a_free_port_binds_loopback_and_stops(monkeypatch):
    monkeypatch.delenv("FORGETFUL_METRICS_ADDR", raising=False)
    m = new()
    m.round_started(4)
    port = m.serve(0)
    try:
        assert port > 0 and m.port == port
        assert _listen_addrs(port) == {"127.0.0.1"}
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            body = r.read().decode()
        fams = {f.name: f for f in text_string_to_metric_families(body)}
        assert fams["forgetful_round"].samples[0].value == 4
        with pytest.raises(ForgetfulError, match="already served"):
            m.serve(0)
    finally:
        m.stop()
    m.stop()  # idempotent
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2)
    assert m.sample("forgetful_round") == 4  # values outlive the server


def _get(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def test_final_scrape_wait_waits_for_a_scraper_and_only_for_one():
    import threading

    # not served, or served and never scraped (in-process reads are not scrapes): nobody to wait for
    m = new()
    assert m.await_final_scrape() is False
    with new() as m:
        port = m.serve(0)
        assert m.sample("forgetful_round") == 0  # an in-process read
        t0 = time.monotonic()
        assert m.await_final_scrape() is False and time.monotonic() - t0 < 1.0

        # scraped; the next scrape comes 0.3 s after the run asks: it waits for that one
        _get(port)
        m.robustness_gap(0.25, 0.5)
        seen: list[str] = []
        later = threading.Timer(0.3, lambda: seen.append(_get(port)))
        later.start()
        t0 = time.monotonic()
        assert m.await_final_scrape() is True
        waited = time.monotonic() - t0
        later.join()
        assert 0.2 <= waited < 5.0, waited
        fams = {f.name: f for f in text_string_to_metric_families(seen[0])}
        assert {s.labels["kind"]: s.value for s in fams["forgetful_robustness_gap"].samples} == {
            "adaptive": 0.25, "baseline": 0.5}

        # no further scrape: the wait ends at its bound; a scraper silent for longer than the
        # bound is gone, and nothing is waited for
        t0 = time.monotonic()
        assert m.await_final_scrape(max_wait=0.5) is False
        assert 0.4 <= time.monotonic() - t0 < 3.0
        time.sleep(0.3)
        t0 = time.monotonic()
        assert m.await_final_scrape(max_wait=0.2) is False and time.monotonic() - t0 < 0.1


def test_serve_address_from_environment(monkeypatch):
    monkeypatch.setenv("FORGETFUL_METRICS_ADDR", "0.0.0.0")
    with new() as m:
        port = m.serve(0)
        assert _listen_addrs(port) == {"0.0.0.0"}


def test_serve_on_a_busy_port_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        with pytest.raises(ForgetfulError, match=f"127.0.0.1:{busy}.*--metrics-port"):
            new().serve(busy)
    with pytest.raises(ForgetfulError, match="70000"):
        new().serve(70000)


def test_corrupt_entries_tally_counts_what_is_new_and_survives_a_reader_restart():
    m = new()
    s = lambda: m.sample("forgetful_store_corrupt_entries_total")  # noqa: E731
    m.corrupt_entries_tally("learner", 0)
    assert s() == 0
    m.corrupt_entries_tally("learner", 2)  # round 1: the learner skipped 2 entries
    m.corrupt_entries_tally("learner", 2)  # round 2: nothing new
    assert s() == 2
    m.corrupt_entries_tally("learner", 5)  # round 3: 3 more
    assert s() == 5
    m.corrupt_entries_tally("learner", 1)  # a restarted learner counts from zero again
    assert s() == 6
    m.corrupt_entries_tally("other-reader", 4)  # readers are tallied apart
    assert s() == 10
    with pytest.raises(ForgetfulError, match="corrupt entries tally.*-1"):
        m.corrupt_entries_tally("learner", -1)
    assert s() == 10


RULES = Path(__file__).resolve().parents[1] / "deploy" / "prometheus" / "rules" / "forgetful.yml"


def _scraped(m: RunMetrics, name: str) -> tuple[str, float]:
    """The one sample ``name`` of ``m``'s exposition as a promtool series selector and its value."""
    found = [smp for fam in text_string_to_metric_families(m.exposition().decode()) for smp in fam.samples
             if smp.name == name]
    assert len(found) == 1, found
    labels = ",".join(f'{k}="{v}"' for k, v in sorted(found[0].labels.items()))
    return f"{name}{{{labels}}}", found[0].value


def test_corrupt_entries_alert_fires_on_the_series_runmetrics_exports(tmp_path):
    """The alert ForgetfulCorruptStoreEntries of deploy/prometheus/rules evaluated by promtool on
    what RunMetrics exposes, scraped once a minute: silent while nothing is skipped, firing once a
    learner's tally rises (with the increase in its description), silent again 10 minutes later."""
    promtool = _promtool()
    m = new()
    tallies = {3: 2, 4: 2, 6: 1}  # minute -> the learner's corrupt_skipped (minute 6: a restarted learner)
    series, values = None, []
    for minute in range(20):
        if minute in tallies:
            m.corrupt_entries_tally("learner", tallies[minute])
        series, v = _scraped(m, "forgetful_store_corrupt_entries_total")
        values.append(v)
    assert values[:3] == [0, 0, 0] and values[3:6] == [2, 2, 2] and values[6:] == [3] * 14
    labels = {**BASE, "severity": "warning"}
    firing = lambda n: [{"exp_labels": labels, "exp_annotations": {  # noqa: E731
        "summary": f"run {BASE['run_id']}: readers skipped corrupt store entries",
        "description": f"{n} store entries failed to decode or validate in 10 minutes."}}]
    test = {
        "rule_files": [str(RULES)],
        "evaluation_interval": "1m",
        "tests": [{
            "interval": "1m",
            "input_series": [{"series": series, "values": " ".join(f"{v:g}" for v in values)}],
            "alert_rule_test": [
                {"eval_time": "2m", "alertname": "ForgetfulCorruptStoreEntries", "exp_alerts": []},
                {"eval_time": "5m", "alertname": "ForgetfulCorruptStoreEntries", "exp_alerts": firing(2)},
                {"eval_time": "8m", "alertname": "ForgetfulCorruptStoreEntries", "exp_alerts": firing(3)},
                {"eval_time": "19m", "alertname": "ForgetfulCorruptStoreEntries", "exp_alerts": []},
            ],
        }],
    }
    f = tmp_path / "corrupt_alert_test.yml"
    f.write_text(json.dumps(test))  # JSON is YAML
    r = subprocess.run([promtool, "test", "rules", str(f)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
