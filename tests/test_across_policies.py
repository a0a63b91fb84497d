"""The report's effects across policies: the two-stage bootstrap of ``stats.nested_interval`` and
the "Across policies" part ``forgetful report`` writes when given the grids of several policies."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from forgetful.errors import ForgetfulError
from forgetful.experiments.report import (
    build_report,
    held_out,
    load_results,
    load_studies,
    seed_split,
)
from forgetful.experiments.stats import HELPS, NO_DIFF, nested_interval, paired_interval


def test_nested_interval_redraws_policies_as_well_as_seeds() -> None:
    # two policies, each with seeds that agree tightly, but on opposite sides of 0: pooled as
    # fixed units (most of them policy a's) the seeds say "helps"; with the policy redrawn the
    # interval reaches past 0
    a, b = [-0.30, -0.32, -0.31, -0.29, -0.30, -0.31], [0.10, 0.12]
    fixed = paired_interval(np.zeros(8), a + b)
    assert fixed.label == HELPS
    iv = nested_interval([[a, b]])
    assert iv.n == 2 and iv.mean == pytest.approx(np.mean([np.mean(a), np.mean(b)]))
    assert iv.label == NO_DIFF and iv.low < fixed.low and iv.high > 0
    # about the range of the two policies' means: the all-a and all-b resamples are its tails
    assert min(a) - 1e-12 <= iv.low <= np.mean(a) + 0.01 and np.mean(b) - 0.01 <= iv.high <= max(b) + 1e-12
    # policies that agree give a verdict
    assert nested_interval([[a, [-0.2, -0.22], [-0.1, -0.12]]]).label == HELPS
    # the generator is seeded: the same data, the same interval
    assert nested_interval([[a, b]]) == iv


def test_nested_interval_weights_environments_then_policies_and_drops_empties() -> None:
    # environment 1: policies with means -1 and -3 (-2); environment 2: one policy of mean 4 and
    # one of mean 2 given with more seeds (3): the mean over environments is 0.5, whatever the counts
    iv = nested_interval([[[-1.0], [-3.0, -3.0]], [[4.0, 4.0, 4.0, 4.0], [2.0]]])
    assert iv.mean == pytest.approx(0.5) and iv.n == 4
    # non-finite units and empty policies or environments are left out
    assert nested_interval([[[-1.0, float("nan")], [], [-3.0, -3.0]], [[]]]).mean == pytest.approx(-2.0)
    one = nested_interval([[[0.1, 0.2, 0.3]]])  # one policy: no spread between policies to measure
    assert one.n == 1 and one.label.startswith("too few pairs")
    assert nested_interval([]).n == 0


def _plant(root: Path, digest: str, estimator: str, alpha: float, seed: int, gap: float) -> None:
    """A minimal result.json of a run of the policy ``digest`` (the keys the report reads)."""
    rid = f"pendulum-{estimator}-random-a{alpha:g}-s{seed}"
    d = {"config": {"env": "pendulum", "features": ["g", "l"], "estimator": estimator, "deletion": "random",
                    "alpha": alpha, "seed": seed, "train_protocol": "fixed-steps"},
         "run_id": rid, "policy": {"digest": digest},
         "robustness_gap": {"mean": gap, "std": 0.0, "per_set": [gap] * 5},
         "mean_gap": {"mean": gap / 2, "std": 0.0, "per_set": [gap / 2] * 5},
         "baseline": {"robustness_gap": {"mean": 9.0}, "mean_gap": {"mean": 4.0}}, "rounds": []}
    p = root / "runs" / rid / "result.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(d))


# per policy: alpha -> gaps of seeds 0-4. Policy "a": alpha 0.5 chosen and lower by 0.3 on the
# scoring seeds 3-4; policy "b": alpha 0.8 chosen and higher by 0.1 there.
GRIDS = {"a" * 16: {1.0: [1.0] * 5, 0.5: [0.5, 0.5, 0.5, 0.70, 0.70], 0.8: [0.9] * 5},
         "b" * 16: {1.0: [1.0] * 5, 0.5: [1.2] * 5, 0.8: [0.8, 0.8, 0.8, 1.05, 1.15]}}


def _two_policy_folders(root: Path) -> list[Path]:
    folders = []
    for digest, grid in GRIDS.items():
        folder = root / f"grid-{digest[0]}"
        for a, gaps in grid.items():
            for s, g in enumerate(gaps):
                _plant(folder, digest, "lstm", a, s, g)
        folders.append(folder)
    return folders


def test_report_of_two_policies_grids_has_their_effect_across_policies(tmp_path) -> None:
    folders = _two_policy_folders(tmp_path)
    # the same run ids in both folders: runs of different policies are kept apart
    es = load_studies(folders)
    assert len(es) == 30 and {e.policy_digest for e in es} == set(GRIDS)
    assert len(load_studies([*folders, folders[0]])) == 30  # a folder given twice counts once
    out = tmp_path / "both"
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "report", *map(str, folders), "--out", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    md = (out / "tables.md").read_text()
    assert "## Across policies" in md and "pendulum (g,l)" in md.split("## Across policies")[1].splitlines()[2]
    held = {r.cell[2]: r for r in held_out(es, seed_split(es), "gap")}
    assert held["a" * 16].alpha == 0.5 and held["a" * 16].diffs == pytest.approx((-0.3, -0.3))
    assert held["b" * 16].alpha == 0.8 and held["b" * 16].diffs == pytest.approx((0.05, 0.15))
    iv = nested_interval([[held["a" * 16].diffs, held["b" * 16].diffs]])
    row = next(line for line in md.splitlines() if line.startswith("| pendulum (g,l) | fixed-steps | lstm | 2 |"))
    assert "aaaaaaaa (0.5): -0.300; bbbbbbbb (0.8): +0.100" in row and iv.text() in row, row
    assert iv.mean == pytest.approx(-0.1) and iv.label == NO_DIFF
    claim = next(line for line in md.splitlines()
                 if line.startswith("| deletion (best alpha < 1) lowers the gap of lstm against alpha = 1 (fixed-steps)"))
    assert f"{iv.text()} over 1 environment(s), 2 policies" in claim and "not detectable at this power" in claim
    # the pooled tables of the one-policy part count the environment once and its policies beside
    fixed = paired_interval(np.zeros(4), [-0.3, -0.3, 0.05, 0.15])
    assert f"| fixed-steps | lstm | 1 (2 policies) | 4 | {fixed.text()} |" in md
    assert f"| {fixed.text()} over 1 environment(s) (2 policies) |" in md
    # a report of one policy's grid has no such part
    build_report(folders[0])
    assert "## Across policies" not in (folders[0] / "tables.md").read_text()


def test_report_of_several_folders_without_out_is_one_line_exit_2(tmp_path) -> None:
    folders = _two_policy_folders(tmp_path)
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "report", *map(str, folders)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "--out" in lines[0] and str(folders[1]) in lines[0], p.stderr
    assert not any((f / "tables.md").exists() for f in folders)
    with pytest.raises(ForgetfulError, match="not a folder"):
        build_report([folders[0], tmp_path / "nope"], out=tmp_path / "x")
    assert not (tmp_path / "x" / "tables.md").exists()
    assert len(load_results(folders[0])) == 15  # the runs stored are untouched
