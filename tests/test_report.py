"""``forgetful report`` on the tiny committed results in tests/data/report-tiny/ (see
configs/tiny-report-data.yaml): every table and plot, with '—' for missing cells."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from forgetful.errors import ForgetfulError
from forgetful.experiments.report import PLOTS, build_report, export_results, fmt, load_results

DATA = Path(__file__).parent / "data" / "report-tiny"
SECTIONS = ["## Robustness gap per environment", "## Alpha tuning (lstm", "## Effect of deletion",
            "## Deletion strategies", "## Estimator sizes (input 23, output 2)", "## Plots"]


def _png(p: Path) -> bool:
    return p.is_file() and p.stat().st_size > 2000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_committed_data_is_there() -> None:
    es = load_results(DATA)
    assert len(es) >= 8
    assert {e.estimator for e in es} >= {"lstm", "mlp-narrow"}
    assert {e.deletion for e in es} >= {"random", "stale", "uniform"}
    assert len({e.seed for e in es}) >= 2


def test_report_cli_writes_every_table_and_plot(tmp_path) -> None:
    folder = tmp_path / "results"
    shutil.copytree(DATA, folder)
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "report", str(folder)], capture_output=True,
                       text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    md = (folder / "tables.md").read_text()
    for s in SECTIONS:
        assert s in md, s
    for name in PLOTS:
        assert _png(folder / name), name
    # the figures come from the files: the lstm alpha table holds the seeds' mean ± std
    es = [e for e in load_results(DATA) if e.estimator == "lstm" and e.deletion == "random" and e.alpha == 0.5]
    assert len(es) >= 2 and fmt([e.gap for e in es]) in md
    # the paper's sizes (input 23, output 2)
    for n in ("47,426", "8,322", "7,362", "5,538", "46,976", "8,128", "7,616", "5,760"):
        assert n in md, n
    # the survival plot's source: learner-view compositions consistent with random deletion at 0.5
    e = next(e for e in load_results(DATA) if e.deletion == "random" and e.alpha == 0.5)
    r1, r2 = e.rounds[0], e.rounds[1]
    assert r2["store_by_origin_round"]["1"] == r1["collected_trajectories"] - r1["deleted_trajectories"]


def test_missing_cells_show_a_dash(tmp_path) -> None:
    # only the lstm runs at alpha 0.5: the alpha = 1 column, the strategies, the effect are missing
    folder = tmp_path / "partial"
    for e in load_results(DATA):
        if e.estimator == "lstm" and e.deletion == "random" and e.alpha == 0.5:
            (folder / e.run_id).mkdir(parents=True)
            shutil.copy(e.path, folder / e.run_id / "result.json")
    # and one estimator with only an alpha = 1 run
    one = next(e for e in load_results(DATA) if e.estimator == "mlp-narrow" and e.alpha == 1.0)
    (folder / one.run_id).mkdir()
    shutil.copy(one.path, folder / one.run_id / "result.json")
    (folder / "junk").mkdir()
    (folder / "junk" / "result.json").write_text("{not json")  # ignored, not fatal
    written = build_report(folder, estimator="mlp-narrow")
    md = (folder / "tables.md").read_text()
    alpha_sec = md.split("## Alpha tuning")[1].split("##")[0]
    assert "alpha 0.5" in alpha_sec and "—" in alpha_sec  # mlp-narrow has no alpha 0.5 run
    assert "| lstm | — | — | — | 0 | — |" in md  # no alpha = 1 run for lstm: no effect row
    assert all(p.exists() for p in written) and len(written) == 1 + len(PLOTS)


def test_report_on_empty_folder_and_bad_estimator(tmp_path) -> None:
    build_report(tmp_path)
    assert "—" in (tmp_path / "tables.md").read_text()
    assert all(_png(tmp_path / n) for n in PLOTS)
    with pytest.raises(ForgetfulError, match="transformer"):
        build_report(tmp_path, estimator="transformer")
    with pytest.raises(ForgetfulError, match="not a folder"):
        build_report(tmp_path / "nope")


def test_export_drops_eval_and_keeps_what_report_reads(tmp_path) -> None:
    src = tmp_path / "src" / "r1"
    src.mkdir(parents=True)
    d = json.loads(next(DATA.rglob("result.json")).read_text())
    d["eval"] = [{"set": 0, "context": {"g": 10.0}, "j_star": -1.0, "j_pi": -2.0}]
    (src / "result.json").write_text(json.dumps(d))
    [p] = export_results(tmp_path / "src", tmp_path / "dst")
    out = json.loads(p.read_text())
    assert "eval" not in out and out["robustness_gap"] == d["robustness_gap"] and out["rounds"] == d["rounds"]
    assert load_results(tmp_path / "dst")[0].gap == d["robustness_gap"]["mean"]
