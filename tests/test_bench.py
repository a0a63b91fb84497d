"""Every part of `forgetful bench --quick` runs and reports every figure (the learner in its own call,
the other parts in one), and scripts/profile_eval.py accounts for an evaluation's time (presence,
sign and sums only, never a time)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import pytest


@pytest.mark.slow
def test_bench_parts_quick_report_positive_figures(tmp_path) -> None:
    """`bench rollout store run --quick --json`: every part but the learner (measured by its own
    test below, so that CI runs it once), in one call."""
    # Ray's socket paths must stay under 107 bytes: a short private temp dir, not tmp_path
    env = {**os.environ, "RAY_TMPDIR": tempfile.mkdtemp(prefix="fgr-", dir="/tmp")}
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "bench", "run", "rollout", "store", "--quick",
                        "--json"], capture_output=True, text=True, timeout=1500, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout)
    assert list(res) == ["rollout", "store", "run"]  # the parts asked for, in the benchmark's order
    want = {
        "rollout": ["steps_per_second", "raw_steps_per_second", "naive_steps_per_second", "ratio_vs_raw",
                    "ratio_vs_naive", "inference_only_steps_per_second_1", "raw_gymnasium_copies_steps_per_second_1",
                    "matmul_only_steps_per_second_1", "ceiling_ratio_vs_raw", "matmul_ceiling_ratio_vs_raw",
                    "ratio_1_actor_vs_ceiling"],
        "store": ["ingest_mb_per_second", "raw_mb_per_second", "ratio_vs_raw", "delete_half_of_100k_seconds"],
        "run": ["seconds", "collect", "train", "publish", "delete", "evaluate"],
    }
    for part, keys in want.items():
        for k in keys:
            v = res[part][k]
            assert isinstance(v, (int, float)) and v > 0, (part, k, v)
    # the MuJoCo environment is measured too
    hc = res["rollout"]["per_env"]["halfcheetah"]
    for k in ("steps_per_second", "physics_only_steps_per_second_1", "physics_ceiling_ratio_vs_naive_2",
              "physics_networks_ceiling_ratio_vs_naive_2"):
        assert hc[k] > 0, (k, hc[k])
    # the 1-actor-vs-ceiling and 2-vs-1 figures are medians of paired repetitions (1 in --quick)
    pen = res["rollout"]["per_env"]["pendulum"]
    assert pen["paired_reps"] == 1 and len(pen["ratio_1_actor_vs_ceiling_reps"]) == 1
    assert pen["ratio_1_actor_vs_ceiling"] == pen["ratio_1_actor_vs_ceiling_reps"][0] > 0
    assert pen["scaling_2_vs_1"] > 0 and len(pen["scaling_2_vs_1_reps"]) == 1
    # beside it, the machine's own 2-process scaling of raw stepping in the same repetition
    assert len(pen["raw_scaling_2_vs_1_reps"]) == 1 and pen["raw_scaling_2_vs_1"] > 0
    assert pen["raw_scaling_2_vs_1"] == pytest.approx(pen["raw_steps_per_second_2"] / pen["raw_steps_per_second_1"])
    assert pen["scaling_2_vs_1_vs_raw_scaling"] == pytest.approx(pen["scaling_2_vs_1"] / pen["raw_scaling_2_vs_1"],
                                                                 rel=1e-2)
    assert res["rollout"]["raw_scaling_2_vs_1"] == pen["raw_scaling_2_vs_1"]
    # a ceiling is a ratio in (0, 1): raw_time / (raw_time + network_time)
    for k in ("ceiling_ratio_vs_raw", "matmul_ceiling_ratio_vs_raw"):
        assert 0 < res["rollout"][k] < 1, (k, res["rollout"][k])


@pytest.mark.slow
def test_bench_learner_quick_reports_every_estimator() -> None:
    """Each estimator's compiled loop against the eager loop and the arithmetic ceiling, measured
    in the same call (figures present and positive, never a time)."""
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "bench", "learner", "--quick", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout)["learner"]
    for k in ("samples_per_second", "eager_samples_per_second", "ratio_vs_eager", "ceiling_samples_per_second",
              "ratio_vs_ceiling"):  # the headline (mlp-narrow) figures at the top
        assert isinstance(res[k], (int, float)) and res[k] > 0, (k, res[k])
    assert set(res["per_estimator"]) == {"mlp-wide", "mlp-narrow", "lstm", "gru"}
    for arch, fig in res["per_estimator"].items():
        for k in ("samples_per_second", "eager_samples_per_second", "ratio_vs_eager", "ceiling_samples_per_second",
                  "ratio_vs_ceiling", "gmacs_per_second", "macs_per_sample"):
            assert isinstance(fig[k], (int, float)) and fig[k] > 0, (arch, k, fig[k])
        assert fig["backend"] in ("jax", "eager"), fig["backend"]
        assert fig["samples_per_second"] * fig["steps_per_call"] > 0
        if fig["backend"] == "jax" and arch in ("lstm", "gru"):  # several runs' estimators trained together
            assert fig["group_samples_per_second"] > 0 and fig["group_ratio_vs_eager"] > 0, fig
        prof = fig["eager_profile_ms_per_step"]
        assert all(prof[k] > 0 for k in ("forward_loss", "backward", "adam_step")), (arch, prof)
    for k in ("train_round_samples_per_second", "bare_samples_per_second", "ratio_vs_bare"):
        assert res["train_round"][k] > 0, (k, res["train_round"][k])
    if res["backend"] == "jax":  # a fresh learner process, empty compilation cache, then a filled one
        assert res["first_round_seconds"]["cold"] > 0 and res["first_round_seconds"]["cached"] > 0
    # the adaptive rule's candidates: trained one by one and together, side by side
    assert set(res["adaptive_candidates"]) == {"mlp-narrow", "lstm"}
    for arch, fig in res["adaptive_candidates"].items():
        assert fig["candidates"] == 4 and fig["steps_per_candidate"] > 0, (arch, fig)
        assert fig["one_by_one_seconds"] > 0 and fig["together_seconds"] > 0 and fig["speedup"] > 0, (arch, fig)
        assert fig["together_backend"] == ("jax-group" if res["backend"] == "jax" else "eager"), (arch, fig)


def test_bench_rejects_unknown_part() -> None:
    for args in (["gpu"], ["store", "gpu"]):  # alone, or beside a valid part: nothing is measured
        p = subprocess.run([sys.executable, "-m", "forgetful.cli", "bench", *args], capture_output=True, text=True,
                           timeout=60)
        assert p.returncode == 2 and "unknown benchmark 'gpu'" in p.stderr and "Traceback" not in p.stderr
        assert p.stdout == "" and len(p.stderr.strip().splitlines()) == 1, (args, p.stdout, p.stderr)


def test_bench_all_is_every_part_in_order() -> None:
    """`bench` with no part, or with `all` among them, measures every part once, in one order; the
    two subprocess tests above measure them (rollout, store and run in one call; the learner)."""
    from forgetful.runtime.bench import PARTS, parts_of

    assert list(PARTS) == ["rollout", "learner", "store", "run"]
    assert parts_of(["all"]) == parts_of(["run", "all", "store"]) == list(PARTS)
    assert parts_of(["run", "rollout", "run"]) == ["rollout", "run"]


def test_profile_eval_script_accounts_for_the_whole_evaluation() -> None:
    """scripts/profile_eval.py (docs/benchmarks.md, "What bounds the evaluation"): the top-level
    pieces and the rest add up to the evaluation's time, every piece is non-negative; where the
    environment is a NumPy batch (or LunarLander's lean copies), gymnasium's copies are profiled
    beside it and the two give the same returns; an environment it cannot profile gets one line naming it."""
    import re
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "profile_eval.py"
    out = subprocess.run([sys.executable, str(script), "mountaincar", "mlp-narrow", "3"], capture_output=True,
                         text=True, check=True, timeout=120).stdout
    blocks = re.split(r"^(?=mountaincar mlp-narrow, )", out, flags=re.M)[1:]
    assert len(blocks) == 2, out
    for block, (label, stepped, unit) in zip(blocks, [("the NumPy batch", "MountainCarVectorEnv", "batch steps"),
                                                      ("gymnasium's copies", "MountainCarEnv", "environment steps")]):
        head = re.match(rf"mountaincar mlp-narrow, {label}: 3 contexts x 10 episodes, (\d+) {unit}[^,]*, (\d+) loop "
                        r"iterations, ([\d.]+) s", block)
        assert head is not None, block
        assert int(head.group(1)) >= (30 if unit == "environment steps" else 1) and int(head.group(2)) >= 1
        pieces = re.findall(r"^  (\S[^:]*): (-?[\d.]+) s \((-?\d+)%\)$", block, re.M)
        names = [n for n, _, _ in pieces]
        assert {f"environment ({stepped}.step)", "estimator (estimate)", "policy (act)"} <= set(names)
        assert names[-1].startswith("the rest")
        assert all(float(s) >= 0 for _, s, _ in pieces)
        assert sum(float(s) for _, s, _ in pieces) == pytest.approx(float(head.group(3)), abs=0.02 * len(pieces))
        ceiling = re.search(rf"^  ceiling, the physics \(environment \({stepped}\.step\)\) and the networks alone, "
                            r"less [\d.]+ us a clock: ([\d.]+) s; the evaluation takes ([\d.]+)x that$", block, re.M)
        assert ceiling is not None, block
        # disjoint pieces of the evaluation, each less its clocks: never more than the whole
        assert 0 < float(ceiling.group(1)) <= float(head.group(3)) + 0.01 and float(ceiling.group(2)) >= 0.99
    assert re.search(r"^mountaincar mlp-narrow: the NumPy batch takes [\d.]+ s, gymnasium's copies [\d.]+ s: "
                     r"[\d.]+x; returns identical: True$", out, re.M), out
    lander = subprocess.run([sys.executable, str(script), "lunarlander", "mlp-narrow", "2"], capture_output=True,
                            text=True, check=True, timeout=180).stdout
    assert "environment (LeanLunarLander.step)" in lander and "environment (LunarLander.step)" in lander, lander
    assert len(re.findall(r"^  ceiling, the physics \(Box2D's b2World\.Step\) and the networks alone", lander,
                          re.M)) == 2, lander
    assert re.search(r"^lunarlander mlp-narrow: the lean copies \(LeanLunarLander\) take [\d.]+ s, gymnasium's "
                     r"copies [\d.]+ s: [\d.]+x; returns identical: True$", lander, re.M), lander
    bad = subprocess.run([sys.executable, str(script), "brax-ant", "lstm", "3"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 1 and "'brax-ant'" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
