"""Shared test settings and fixtures: one torch thread per process (the machine has two cores,
shared), the files with slow tests first, a private short Ray temp folder for the whole session,
the real local Ray cluster of the runtime tests, real redis-server processes on free ports, and
real Prometheus servers.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

_OWN_RAY_TMP: str | None = None


def pytest_configure(config: pytest.Config) -> None:
    """Give the session a private Ray temp folder when the caller gave none (scripts/test.sh
    does): every Ray the tests start, in this process or in a CLI they launch, stays out of the
    user's /tmp/ray. Short, under /tmp: Ray's socket paths must stay under about 100 bytes."""
    global _OWN_RAY_TMP
    if not os.environ.get("RAY_TMPDIR"):
        _OWN_RAY_TMP = tempfile.mkdtemp(prefix="fgray-", dir="/tmp")
        os.environ["RAY_TMPDIR"] = _OWN_RAY_TMP


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The files that hold a test marked ``slow`` run first, in their usual order. scripts/test.sh
    runs the suite on two pytest-xdist workers, one file at a time each (``--dist loadfile``), so
    the longest end-to-end checks (and on a fresh machine the compose images' build and Brax's
    compilation) start at once instead of after the many short files."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)  # stable: the order within is kept


def pytest_unconfigure(config: pytest.Config) -> None:
    if _OWN_RAY_TMP:
        shutil.rmtree(_OWN_RAY_TMP, ignore_errors=True)


@pytest.fixture(scope="module")
def ray_cluster():
    """A real local Ray cluster for one test module (3 logical CPUs, no dashboard), in a short
    private temp folder, which it yields (the workers' logs are under it).

    Every worker starts with the fault points of ``faultkit`` installed (a
    ``worker_process_setup_hook``); they stay inert unless a test arms one in ``$FGTEST_FAULT_DIR``,
    a folder of this cluster (``fault_dir``).
    """
    ray = pytest.importorskip("ray")
    import faultkit

    # The hook travels by value: the workers cannot import this test folder's modules.
    ray.cloudpickle.register_pickle_by_value(faultkit)
    tmp = Path(tempfile.mkdtemp(prefix="fgray-", dir="/tmp"))
    faults = tmp / "faults"
    faults.mkdir()
    ray.init(num_cpus=3, include_dashboard=False, _temp_dir=str(tmp), log_to_driver=False,
             runtime_env={"worker_process_setup_hook": faultkit.install_fault_points,
                          "env_vars": {faultkit.FAULTS_ENV: str(faults)}})
    try:
        yield tmp
    finally:
        ray.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture
def fault_dir(ray_cluster) -> Path:
    """The folder where a test arms the faults of ``ray_cluster``'s workers (emptied after it)."""
    d = Path(ray_cluster) / "faults"
    yield d
    for f in d.iterdir():
        f.unlink()


@pytest.fixture
def redis_factory():
    """Start real redis-server processes (:class:`forgetful.store.EmbeddedRedis`, any of its
    options; ``tcp=True`` unless given) that are all stopped when the test ends."""
    from forgetful.store import EmbeddedRedis

    started = []

    def start(**kw) -> EmbeddedRedis:
        kw.setdefault("tcp", True)
        s = EmbeddedRedis(**kw)
        started.append(s)
        return s

    yield start
    for s in reversed(started):
        s.stop()


@pytest.fixture
def prometheus_factory(tmp_path):
    """Start real Prometheus servers (``test_deploy.PrometheusServer``: /usr/bin/prometheus on a
    free loopback port, the test skipped where it is not installed) from a config dict; all are
    stopped when the test ends."""
    from test_deploy import PrometheusServer, _tool

    binary = _tool("prometheus")
    started: list = []

    def start(config: dict):
        d = tmp_path / f"prom{len(started)}"
        d.mkdir()
        started.append(PrometheusServer(config, d, binary))
        return started[-1]

    yield start
    for p in started:
        p.stop()
