"""A real Prometheus scrapes a real tiny `forgetful run`; promtool lints the run's exposition."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import urllib.request

from test_deploy import _free_port, _tool, deploy_prometheus_config


def _scrape(port: int) -> bytes | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2) as r:
            return r.read()
    except OSError:
        return None


def test_prometheus_scrapes_a_running_experiment(prometheus_factory, tmp_path):
    from forgetful.policy import shipped_policy_dir

    promtool = _tool("promtool")
    pdir = shipped_policy_dir("pendulum", "g")
    port = _free_port()
    # Prometheus first, so that it is scraping when the run's endpoint appears (a tiny run is short);
    # at the shipped 5 s interval it may miss whole rounds: the run waits for one scrape at its end.
    prom = prometheus_factory(deploy_prometheus_config({"forgetful": [f"127.0.0.1:{port}"]}, interval="5s"))
    # Ray's socket paths must stay under 107 bytes: a short private temp dir, not tmp_path
    env = {**os.environ, "RAY_TMPDIR": tempfile.mkdtemp(prefix="fgr-", dir="/tmp")}
    log = open(tmp_path / "run.log", "w")
    run = subprocess.Popen(
        [sys.executable, "-m", "forgetful.cli", "run", "--policy", str(pdir), "--rounds", "4",
         "--samples-per-round", "3000", "--actors", "1", "--envs-per-actor", "8", "--eval-contexts", "4",
         "--train-protocol", "early-stopping", "--max-epochs", "3", "--metrics-port", str(port), "--run-id", "prom-run", "--quiet",
         "--out", str(tmp_path / "out")],
        stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        # the live exposition, once a round is under way, passes promtool's linter
        text = None
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and run.poll() is None:
            text = _scrape(port)
            if text and b"\nforgetful_round{" in text and b"forgetful_store_trajectories{" in text:
                break
            time.sleep(0.3)
        assert text, (tmp_path / "run.log").read_text()[-3000:]
        lint = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, timeout=30)
        assert lint.returncode == 0, lint.stdout + lint.stderr
        assert run.wait(timeout=600) == 0, (tmp_path / "run.log").read_text()[-3000:]
        assert (tmp_path / "out" / "result.json").exists()
        # what Prometheus recorded while the run was up (range functions keep it after the target left)
        res = prom.wait_for('max_over_time(forgetful_round{run_id="prom-run"}[10m]) >= 2', timeout=30)
        assert res[0]["metric"]["env"] == "pendulum" and res[0]["metric"]["estimator"] == "mlp-narrow"
        comp = prom.wait_for('max_over_time(forgetful_store_trajectories{run_id="prom-run"}[10m])',
                             lambda r: len(r) >= 2, timeout=30)
        assert {r["metric"]["origin_round"] for r in comp} >= {"1", "2"}
        # the values recorded last reached Prometheus too: the run waited for its final scrape
        prom.wait_for('max_over_time(forgetful_run_end_timestamp_seconds{run_id="prom-run"}[10m]) > 0', timeout=30)
        gap = prom.wait_for('max_over_time(forgetful_robustness_gap{run_id="prom-run"}[10m]) >= 0',
                            lambda r: len(r) == 2, timeout=30)
        assert {r["metric"]["kind"] for r in gap} == {"adaptive", "baseline"}
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(timeout=30)
        log.close()
