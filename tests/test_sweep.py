"""``forgetful sweep``: config validation, parallel execution, interruption and resume.

Real everything: the sweep's embedded Redis (AOF in the sweep folder), a local Ray cluster in a
private temp dir, one child process per run, the shipped pendulum policy.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from forgetful.errors import ForgetfulError
from forgetful.experiments.sweep import SweepConfigError, load_sweep, parse_sweep
from forgetful.policy import shipped_policy_dir


def _policy() -> tuple[str, str, Path]:
    for env, feats in (("pendulum", "g,l"), ("pendulum", "g")):
        try:
            return env, feats, shipped_policy_dir(env, feats)
        except ForgetfulError:
            continue
    pytest.skip("no shipped pendulum policy")


def _tiny_yaml(path: Path, rounds: int = 2, grid: str | None = None) -> Path:
    env, feats, pol = _policy()
    grid = grid or "  estimator: mlp-narrow\n  alpha: [0.5, 0.8, 1.0]\n  seed: 0\n"
    path.write_text(f"""name: tiny
settings:
  env: {env}
  features: "{feats}"
  policy: {pol}
  rounds: {rounds}
  samples_per_round: 1000
  eval_contexts_per_set: 2
  train_steps: 20
  envs_per_actor: 4
grid:
{grid}""")
    return path


@pytest.fixture()
def ray_tmp():
    # Ray's socket paths must stay short (pytest's tmp_path is too deep); removed afterwards.
    d = tempfile.mkdtemp(prefix="fgt-", dir="/tmp")
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _sweep(cfg: Path, out: Path, ray_tmp: str, *extra: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "RAY_TMPDIR": ray_tmp, "COLUMNS": "120"}
    env.pop("RAY_ADDRESS", None)
    env.pop("FORGETFUL_REDIS_URL", None)
    return subprocess.Popen([sys.executable, "-m", "forgetful.cli", "sweep", str(cfg), "--out", str(out),
                             "--no-report", *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kw)


def _children_alive(out: Path) -> list[int]:
    """Processes that are run children of the sweep in ``out``: started with its run folder on
    their command line, or (forked by the sweep's fork server) writing their output into it."""
    alive = []
    for c in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            cmd = c.read_bytes()
            stdout = os.readlink(c.parent / "fd" / "1")
        except OSError:
            continue
        if (b"experiments.sweep" in cmd and str(out).encode() in cmd) or stdout.startswith(f"{out}/runs/"):
            alive.append(int(c.parent.name))
    return alive


def _results(out: Path) -> dict[str, float]:
    return {p.parent.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*/result.json")}


def test_parse_expands_blocks_and_defaults(tmp_path) -> None:
    env, feats, pol = _policy()
    spec = parse_sweep({"settings": {"env": env, "features": feats, "rounds": 2},
                        "grid": [{"estimator": ["lstm", "gru"], "alpha": [0.5, 0.9], "seed": [0, 1]},
                                 {"estimator": "lstm", "deletion": ["stale", "uniform"], "alpha": 0.9},
                                 {"estimator": "lstm", "alpha": 0.5, "seed": 0}]})  # duplicate of block 1
    assert len(spec.runs) == 2 * 2 * 2 + 2
    assert len({c.run_id for c in spec.runs}) == len(spec.runs)
    assert all(c.actors == 1 and c.rounds == 2 for c in spec.runs)  # sweep default, settings applied
    assert {c.deletion for c in spec.runs} == {"random", "stale", "uniform"}


@pytest.mark.parametrize("body, needle", [
    ("grid:\n  alpha: [0.5]\n  colour: [red]\n", "'colour'"),
    ("grid:\n  alpha: [0.5, 2]\n", "alpha=2"),
    ("grid:\n  alpha: [0.5\n  seed: 1\n", "invalid YAML at line"),
    ("grid:\n  env: [nosuchenv]\n", "nosuchenv"),
    ("sweep: 1\ngrid:\n  alpha: 0.5\n", "'sweep'"),
    ("grid:\n  estimator: [transformer]\n", "transformer"),
])
def test_malformed_config_is_refused_with_one_line_and_exit_2(tmp_path, body, needle) -> None:
    env, feats, pol = _policy()
    cfg = tmp_path / "bad.yaml"
    if "settings:" not in body and "invalid" not in needle:
        body = f"settings:\n  env: {env}\n  features: '{feats}'\n" + body
    cfg.write_text(body)
    with pytest.raises(SweepConfigError) as e:
        load_sweep(cfg)
    assert needle in str(e.value) and "\n" not in str(e.value)
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "sweep", str(cfg), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "o" / "runs").exists()


@pytest.mark.slow
def test_sweep_runs_in_parallel_survives_sigterm_and_resumes(tmp_path, ray_tmp) -> None:
    cfg = _tiny_yaml(tmp_path / "tiny.yaml")
    out = tmp_path / "sweep"
    # 1) interrupt: SIGTERM as soon as the first run has finished.
    p = _sweep(cfg, out, ray_tmp, "--parallel", "2", "--keep-data")
    deadline = time.time() + 150
    while time.time() < deadline and p.poll() is None and not _results(out):
        time.sleep(0.3)
    assert p.poll() is None, p.communicate()[0]
    p.send_signal(signal.SIGTERM)
    log1 = p.communicate(timeout=60)[0]
    assert p.returncode == 130, log1
    status = json.loads((out / "sweep.json").read_text())
    states = {r["run_id"]: r["state"] for r in status["runs"]}
    assert status["interrupted"] and "done" in states.values(), status
    started = sorted(r["started"] for r in status["runs"] if r["started"])
    assert len(started) >= 2  # two runs were under way at the same time: parallel
    first = _results(out)
    assert 1 <= len(first) < 3
    assert not _children_alive(out)  # the runs died with the sweep

    # 2) run again: finished runs are skipped (files untouched), the others complete.
    p = _sweep(cfg, out, ray_tmp, "--parallel", "2", "--keep-data")
    log2 = p.communicate(timeout=300)[0]
    assert p.returncode == 0, log2
    after = _results(out)
    assert len(after) == 3
    assert all(after[k] == v for k, v in first.items())  # not rerun
    assert f"{len(first)} already finished" in log2.replace("\n", " ")
    use = json.loads((out / "sweep.json").read_text())["utilisation"]  # this invocation's use of the cores
    assert use["cores"] >= 1 and use["parallel"] == 2 and use["wall_seconds"] > 0
    assert use["tree_cpu_seconds"] > 0 and 0 < use["tree_core_share"] <= 1.05
    assert 0 < use["slot_share"] <= 1.0 and 0 <= use["machine_busy_share"] <= 1.0
    assert "cores: the sweep's processes used" in log2

    # 3) a run whose result is lost but whose rounds are all in state.json and in the sweep's Redis
    # (reloaded from its AOF in DIR/redis) resumes after its last round: only evaluation is redone.
    victim = sorted(after)[0]
    res_before = json.loads((out / "runs" / victim / "result.json").read_text())
    (out / "runs" / victim / "result.json").unlink()
    p = _sweep(cfg, out, ray_tmp, "--parallel", "2")
    log3 = p.communicate(timeout=300)[0]
    assert p.returncode == 0, log3
    again = _results(out)
    assert all(again[k] == v for k, v in after.items() if k != victim)
    runlog = (out / "runs" / victim / "run.log").read_text()
    assert "resuming after round 2" in runlog, runlog[-2000:]
    res_after = json.loads((out / "runs" / victim / "result.json").read_text())
    assert res_after["rounds"] == res_before["rounds"]
    assert res_after["robustness_gap"]["mean"] == pytest.approx(res_before["robustness_gap"]["mean"])


@pytest.mark.slow
def test_run_children_die_when_the_sweep_is_killed(tmp_path, ray_tmp, redis_factory) -> None:
    """SIGKILL leaves the sweep no chance to stop its children: the fork server they were forked
    from exits with it, and each child, whose parent that is, gets its death signal."""
    server = redis_factory()
    cfg = _tiny_yaml(tmp_path / "tiny.yaml", rounds=6)
    out = tmp_path / "sweep"
    p = _sweep(cfg, out, ray_tmp, "--parallel", "2", "--redis", server.url)
    # Killed once both runs are in their rounds: a child in ``ray.init`` would first wait out its
    # connection to the dead cluster (about 35 s in Ray's C++ client) before it handles the signal.
    def in_rounds() -> int:
        return sum("round 1/" in f.read_text() for f in out.glob("runs/*/run.log"))

    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None and (len(_children_alive(out)) < 2 or in_rounds() < 2):
        time.sleep(0.2)
    children = _children_alive(out)
    assert p.poll() is None and len(children) == 2, p.communicate()[0]
    p.kill()
    p.wait(timeout=30)
    deadline = time.time() + 30
    while time.time() < deadline and _children_alive(out):
        time.sleep(0.2)
    assert not _children_alive(out), children


def test_a_forked_child_has_the_run_modules_and_its_own_output_and_environment(tmp_path) -> None:
    from forgetful.experiments import children

    log = tmp_path / "child.log"
    env = {**os.environ, "FORGETFUL_PROBE": "forked"}
    child = children.start_child(["child", "--help"], str(log), env)
    assert child.wait(timeout=120) == 0 and child.returncode == 0
    assert "The run's folder" in log.read_text()  # the child command's own output, in its log
    code = children.start_child(["child", str(tmp_path / "no-such-run")], str(log), env).wait(timeout=120)
    assert code != 0 and "no-such-run" in log.read_text()
    # what the fork server loaded and the environment each child is given
    probe = tmp_path / "probe.json"
    proc = children._context().Process(target=_probe_child, args=(str(probe), env))
    proc.start()
    proc.join(120)
    seen = json.loads(probe.read_text())
    assert set(children.CHILD_PRELOAD) <= set(seen["modules"]) and "torch" in seen["modules"]
    assert "jax" not in seen["modules"]  # never imported before a fork
    assert seen["omp"] == "1"


def _probe_child(path: str, env: dict) -> None:
    import multiprocessing.forkserver  # noqa: F401

    with open(path, "w") as f:
        json.dump({"modules": sorted(sys.modules), "omp": os.environ.get("OMP_NUM_THREADS")}, f)


def test_cpu_sampler_counts_a_childs_cpu_time_and_keeps_it_after_it_exits() -> None:
    from forgetful.experiments.utilisation import CpuSampler

    burn = "import time\nt = time.process_time()\nwhile time.process_time() - t < 1.5: pass\n"
    with CpuSampler(interval_s=0.2) as cpu:
        child = subprocess.Popen([sys.executable, "-c", burn])
        child.wait(timeout=60)
        time.sleep(0.3)  # the child is gone: its last sample must still count
    use = cpu.summary()
    # The child burnt 1.5 s of CPU (plus its start-up); the sampler misses at most its last 0.2 s.
    assert 1.2 <= use["tree_cpu_seconds"] <= use["wall_seconds"] * use["cores"] + 0.5, use
    assert 0 < use["tree_core_share"] <= 1.0


def test_estimate_prints_a_time_per_phase_and_runs_nothing(tmp_path) -> None:
    from forgetful.store import connect, list_runs

    cfg = _tiny_yaml(tmp_path / "tiny.yaml")
    client, emb = connect()
    try:
        p = subprocess.run([sys.executable, "-m", "forgetful.cli", "sweep", str(cfg), "--estimate", "--json",
                            "--redis", emb.url, "--out", str(tmp_path / "out")],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        est = json.loads(p.stdout)
        assert est["runs"] == 3
        assert set(est["seconds_by_phase"]) == {"start-up", "collect", "train", "score", "evaluate"}
        assert all(v > 0 for v in est["seconds_by_phase"].values()) and est["total_seconds"] > 0
        assert est["total_seconds"] >= est["longest_run_seconds"] > 0
        assert list(est["seconds_by_env"]) == ["pendulum"]
        assert list_runs(client) == [] and client.dbsize() == 0  # nothing ran, nothing stored
        assert not (tmp_path / "out").exists()
        text = subprocess.run([sys.executable, "-m", "forgetful.cli", "sweep", str(cfg), "--estimate"],
                              capture_output=True, text=True, timeout=300)
        assert text.returncode == 0 and "total" in text.stdout and "collect" in text.stdout, text.stderr
    finally:
        client.close()
        emb.stop()


def test_issue16_grid_file_holds_the_issues_400_runs() -> None:
    """configs/issue16-grid.yaml: random deletion at four alphas x four estimators x five seeds on
    the four classic environments, stale and uniform at 0.8 on Pendulum and LunarLander, the
    shipped policies and the paper configs' settings."""
    from collections import Counter

    from forgetful.policy import shipped_policy_dir

    root = Path(__file__).resolve().parents[1]
    runs = load_sweep(root / "configs" / "issue16-grid.yaml").runs
    assert len(runs) == 400
    cells = Counter((r.env, r.deletion, r.alpha) for r in runs)
    for env in ("pendulum", "acrobot", "mountaincar", "lunarlander"):
        for a in (0.5, 0.8, 0.9, 1.0):
            assert cells[env, "random", a] == 20, (env, a)
    for env in ("pendulum", "lunarlander"):
        assert cells[env, "stale", 0.8] == cells[env, "uniform", 0.8] == 20
    assert sum(cells.values()) == 4 * 80 + 2 * 40
    assert {(r.estimator, r.seed) for r in runs} == {(e, s) for e in ("mlp-wide", "mlp-narrow", "lstm", "gru")
                                                     for s in range(5)}
    for r in runs:
        assert r.policy_dir() == shipped_policy_dir(r.env, r.features), r.env
        assert (r.rounds, r.samples_per_round, r.eval_episodes, r.train_protocol) == (6, 20000, 10, "fixed-steps")


def test_estimate_prices_round_one_at_its_own_rate_and_every_adaptive_candidate() -> None:
    from forgetful.experiments.estimate import LEARNER_LOAD_SECONDS, Rates, run_cost
    from forgetful.runtime.config import RunConfig

    env, feats, pol = _policy()
    base = dict(env=env, features=tuple(feats.split(",")), policy=str(pol), rounds=3, samples_per_round=1000,
                actors=2, train_steps=20)
    rates = Rates(act_steps_per_second=500.0, true_context_steps_per_second=2000.0, mean_episode_steps=200.0,
                  seconds_per_gradient_step=0.01, score_windows_per_second=1e5, eval_seconds_per_episode=0.1)
    cfg = RunConfig(**base).validated()
    cost = run_cost(cfg, rates)
    # round 1 on the true context at its rate, rounds 2-3 and the deployment with the estimator, over 2 actors
    assert cost["collect"] == pytest.approx((1000 / 2000 + (2 * 1000 + cfg.deployment_steps) / 500) / 2)
    assert cost["train"] == pytest.approx(3 * 20 * 0.01 + LEARNER_LOAD_SECONDS)
    adaptive = RunConfig(**base, deletion="adaptive", alpha_set=(0.5, 0.9, 1.0)).validated()
    # the run's own training and one copy per candidate alpha, every round
    assert run_cost(adaptive, rates)["train"] == pytest.approx(4 * 3 * 20 * 0.01 + LEARNER_LOAD_SECONDS)


def test_estimate_evaluation_runs_the_estimator_and_acts_on_the_true_context() -> None:
    from forgetful.experiments.estimate import _PricedTrueContext

    class Recording:  # stands in for EstimatorProvider: records what the evaluation asked of it
        def __init__(self):
            self.calls = []

        def reset(self, mask, obs):
            self.calls.append(("reset", mask.tolist()))

        def estimate(self, obs, rows=None):
            self.calls.append(("estimate", None if rows is None else rows.tolist()))
            return np.full((len(obs) if rows is None else len(rows), 2), 9.0, np.float32)

        def observe(self, actions):
            self.calls.append(("observe", actions.tolist()))

    true = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], np.float32)
    inner = Recording()
    p = _PricedTrueContext(inner, true)
    p.reset(np.ones(3, bool), np.zeros((3, 4)))
    assert np.array_equal(p.estimate(np.zeros((3, 4))), true)
    p.observe(np.array([0, 1, 2]))
    assert np.array_equal(p.estimate(np.zeros((3, 4)), np.array([0, 2])), true[[0, 2]])
    assert inner.calls == [("reset", [True] * 3), ("estimate", None), ("observe", [0, 1, 2]), ("estimate", [0, 2])]


# -- one RunState: a run's state.json resumes in a sweep's child run, and the other way round ----

def _stop_at_round_2(msg: str) -> None:
    """A progress hook: the run is interrupted (like Ctrl-C) as it starts round 2, round 1 saved."""
    if msg.startswith("round 2/"):
        raise KeyboardInterrupt


def _cross_cfg(run_id: str):
    from forgetful.runtime.config import RunConfig

    env, feats, pol = _policy()
    return RunConfig(env=env, features=tuple(feats.split(",")), policy=str(pol), rounds=2, samples_per_round=1000,
                     actors=1, envs_per_actor=4, eval_contexts_per_set=2, train_steps=20, run_id=run_id).validated()


def _write_child_config(run_dir: Path, cfg) -> None:
    """What a sweep writes into a run's folder before it launches the child (``Sweep._launch``)."""
    from forgetful.experiments.sweep import CONFIG_FILE

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / CONFIG_FILE).write_text(json.dumps(cfg.to_dict(), indent=1))


@pytest.mark.slow
def test_state_of_run_resumes_in_sweep_and_of_sweep_in_run(ray_cluster, redis_factory, tmp_path, monkeypatch,
                                                            capsys) -> None:
    import ray

    from forgetful.experiments import sweep
    from forgetful.runtime.config import DeployConfig
    from forgetful.runtime.coordinator import Run
    from forgetful.runtime.state import RunState

    server = redis_factory(appendonly=True, appendfsync="always")
    address = ray.get_runtime_context().gcs_address

    # 1) `forgetful run` (the same Run) stops after round 1; the sweep's child run resumes it.
    cfg = _cross_cfg("cross-run")
    d1 = tmp_path / "from-run"
    with pytest.raises(KeyboardInterrupt):
        Run(cfg, d1, _stop_at_round_2, DeployConfig(redis=server.url)).execute()
    saved = RunState.load(d1)
    assert saved.completed_rounds == [1] and not (d1 / "result.json").exists()
    _write_child_config(d1, cfg)
    res = sweep.run_child(d1, DeployConfig(redis=server.url, ray_address=address))
    assert "resuming after round 1" in capsys.readouterr().out
    assert [r["round"] for r in res["rounds"]] == [1, 2]
    assert res["rounds"][0] == saved.rounds[0].to_dict() | {"deployment_loss": res["rounds"][0]["deployment_loss"]}

    # 2) a sweep's child run stops after round 1; `forgetful run --resume` (Run.resume) finishes it.
    cfg = _cross_cfg("cross-sweep")
    d2 = tmp_path / "from-sweep"
    _write_child_config(d2, cfg)
    monkeypatch.setattr(sweep, "_say", _stop_at_round_2)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_child(d2, DeployConfig(redis=server.url, ray_address=address))
    monkeypatch.undo()
    saved = RunState.load(d2)
    assert saved.completed_rounds == [1] and not (d2 / "result.json").exists()
    res = Run.resume(d2, DeployConfig(redis=server.url)).execute()
    assert [r["round"] for r in res["rounds"]] == [1, 2] and res["run_id"] == "cross-sweep"
    assert res["rounds"][0]["train_loss"] == saved.rounds[0].train_loss
