"""A real Prometheus scrapes a real tiny `forgetful run`; promtool lints the run's exposition."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import urllib.request

import pytest

from test_deploy import _free_port, _tool, deploy_prometheus_config, prometheus_factory  # noqa: F401


def test_prometheus_scrapes_a_running_experiment(prometheus_factory, tmp_path):
    from forgetful.policy import shipped_policy_dir

    promtool = _tool("promtool")
    pdir = shipped_policy_dir("pendulum", "g")
    port = _free_port()
    env = {**os.environ, "RAY_TMPDIR": str(tmp_path / "ray")}
    (tmp_path / "ray").mkdir()
    run = subprocess.Popen(
        [sys.executable, "-m", "forgetful.cli", "run", "--policy", str(pdir), "--rounds", "3",
         "--samples-per-round", "3000", "--actors", "1", "--envs-per-actor", "8", "--eval-contexts", "4",
         "--max-epochs", "2", "--metrics-port", str(port), "--run-id", "prom-run", "--quiet",
         "--out", str(tmp_path / "out")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        prom = prometheus_factory(deploy_prometheus_config({"forgetful": [f"127.0.0.1:{port}"]}))
        res = prom.wait_for('forgetful_round{run_id="prom-run"} >= 2', timeout=300)
        assert res[0]["metric"]["env"] == "pendulum" and res[0]["metric"]["estimator"] == "mlp-narrow"
        comp = prom.wait_for('forgetful_store_trajectories{run_id="prom-run"}', lambda r: len(r) >= 1, timeout=60)
        assert {r["metric"]["origin_round"] for r in comp} >= {"1"}
        # the live exposition passes promtool's linter
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            text = r.read()
        lint = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, timeout=30)
        assert lint.returncode == 0, lint.stdout + lint.stderr
        out, err = run.communicate(timeout=600)
        assert run.returncode == 0, err[-3000:]
        assert (tmp_path / "out" / "result.json").exists()
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(timeout=30)
