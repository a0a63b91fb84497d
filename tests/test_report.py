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
SECTIONS = ["## Robustness gap per environment", "## Alpha tuning (lstm",
            "## Effect of deletion, held out (paper's gap)", "## Effect of deletion, held out (normalised gap)",
            "## Deletion strategies, paired against random", "## Training amount per round",
            "## Estimator sizes (input 23, output 2)", "## Plots"]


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
    held = md.split("## Effect of deletion, held out (paper's gap)")[1].split("###")[0]
    assert "| — | — | — | — | — | — | — | — | — | — | — |" in held  # no cell has both alpha = 1 and alpha < 1
    assert "no held-out split" in held  # seeds 0 and 1 only: the default split has no scoring seed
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
    d["eval"] = [{"set": 0, "context": {"g": 10.0}, "j_star": -1.0, "j_pi": -2.0},
                 {"set": 0, "context": {"g": 7.0}, "j_star": -4.0, "j_pi": -10.0},  # shortfall 1.5: set 0's max
                 {"set": 1, "context": {"g": 12.0}, "j_star": 50.0, "j_pi": 40.0},  # 0.2: set 1's max
                 {"set": 1, "context": {"g": 13.0}, "j_star": -100.0, "j_pi": -110.0}]  # 0.1
    (src / "result.json").write_text(json.dumps(d))
    [p] = export_results(tmp_path / "src", tmp_path / "dst")
    out = json.loads(p.read_text())
    assert "eval" not in out and out["robustness_gap"] == d["robustness_gap"] and out["rounds"] == d["rounds"]
    assert load_results(tmp_path / "dst")[0].gap == d["robustness_gap"]["mean"]
    # the contexts that set each set's maximum stay
    assert [x["context"] for x in out["eval_max"]] == [{"g": 7.0}, {"g": 12.0}]
    [q] = export_results(tmp_path / "src", tmp_path / "keep", keep_eval=True)
    assert json.loads(q.read_text())["eval"] == d["eval"] and "eval_max" not in json.loads(q.read_text())


# -- held-out selection, intervals, the normalised gap: planted results ---------------------------

def _plant(root: Path, env: str = "pendulum", features=("g", "l"), estimator: str = "lstm", deletion: str = "random",
           alpha: float = 1.0, seed: int = 0, gap: float = 1.0, per_set=None, protocol: str | None = None,
           **extra) -> Path:
    """A minimal result.json with exactly the keys the report reads (plus ``extra``)."""
    cfg = {"env": env, "features": list(features), "estimator": estimator, "deletion": deletion,
           "alpha": alpha, "seed": seed}
    if protocol is not None:
        cfg["train_protocol"] = protocol
    rid = f"{env}-{estimator}-{deletion}-a{alpha:g}-s{seed}-{protocol or 'old'}"
    ps = list(per_set) if per_set is not None else [gap] * 5
    d = {"config": cfg, "run_id": rid, "policy": {"dir": "", "algo": None},
         "robustness_gap": {"mean": gap, "std": 0.0, "per_set": ps},
         "mean_gap": {"mean": gap / 2, "std": 0.0, "per_set": [gap / 2] * len(ps)},
         "baseline": {"robustness_gap": {"mean": 9.0}, "mean_gap": {"mean": 4.0}}, "rounds": []}
    d.update(extra)
    p = root / "runs" / rid / "result.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(d))
    return p


# seed -> gap. Selection seeds 0-2 favour alpha 0.5; seeds 3-4 make alpha 0.8 best over all seeds.
PLANT = {1.0: [1.0, 1.0, 1.0, 1.0, 1.0],
         0.5: [0.70, 0.70, 0.70, 0.90, 0.95],
         0.8: [0.95, 0.95, 0.95, 0.10, 0.10]}


def _plant_grid(root: Path, values=PLANT, **kw) -> None:
    for a, gaps in values.items():
        for s, g in enumerate(gaps):
            _plant(root, alpha=a, seed=s, gap=g, **kw)


def test_held_out_selection_never_scores_a_selection_seed(tmp_path) -> None:
    from forgetful.experiments.report import held_out, seed_split

    _plant_grid(tmp_path)
    es = load_results(tmp_path)
    split = seed_split(es)
    assert (split.select, split.score) == ((0, 1, 2), (3, 4))
    [r] = held_out(es, split, "gap")
    # in-sample (all seeds): 0.8 has mean 0.61 < 0.5's 0.79; on seeds 0-2 alone 0.5 wins (0.70 < 0.95)
    assert r.insample_alpha == 0.8 and r.alpha == 0.5
    # scored on seeds 3 and 4 only, paired with alpha 1 there
    assert r.by_seed.n == 2 and r.chosen_mean == pytest.approx((0.90 + 0.95) / 2) and r.alpha1_mean == 1.0
    assert r.diffs == pytest.approx((0.90 - 1.0, 0.95 - 1.0))
    assert r.by_set.n == 2 * 5  # (scoring seed, set) pairs
    # changing only the selection seeds' alpha = 1 and chosen-alpha runs (keeping the choice) leaves
    # the scored difference as it was; changing a scoring seed never moves the choice
    moved = {1.0: [5.0, 7.0, 9.0, 1.0, 1.0], 0.5: [0.1, 0.2, 0.3, 0.90, 0.95], 0.8: PLANT[0.8]}
    _plant_grid(tmp_path / "b", moved)
    [rb] = held_out(load_results(tmp_path / "b"), split, "gap")
    assert rb.alpha == 0.5 and rb.by_seed == r.by_seed
    scoring_moved = {1.0: PLANT[1.0], 0.5: [0.70, 0.70, 0.70, 50.0, 60.0], 0.8: PLANT[0.8]}
    _plant_grid(tmp_path / "c", scoring_moved)
    [rc] = held_out(load_results(tmp_path / "c"), split, "gap")
    assert rc.alpha == 0.5 and rc.insample_alpha == 0.8 and rc.by_seed.mean == pytest.approx(54.0)
    # another split through the public flags: choose on 3,4, score on 0-2 -> alpha 0.8 is chosen
    [rs] = held_out(es, seed_split(es, (3, 4), None), "gap")
    assert rs.alpha == 0.8 and rs.by_seed.n == 3 and rs.chosen_mean == pytest.approx(0.95)


def test_verdicts_come_from_the_interval_not_the_mean(tmp_path) -> None:
    from forgetful.experiments.report import held_out, seed_split
    from forgetful.experiments.stats import HELPS, HURTS, NO_DIFF, paired_interval

    # alpha 0.5 chosen on seeds 0-2; on seeds 3, 4 it is +1.0 and -0.2 from alpha 1: mean +0.4 > 0,
    # interval [-0.2, +1.0] holds 0
    _plant_grid(tmp_path, {1.0: [1, 1, 1, 1, 1], 0.5: [0.5, 0.5, 0.5, 2.0, 0.8]})
    es = load_results(tmp_path)
    [r] = held_out(es, seed_split(es), "gap")
    assert r.by_seed.mean == pytest.approx(0.4) and r.by_seed.low <= 0 <= r.by_seed.high
    assert r.by_seed.label == NO_DIFF
    build_report(tmp_path)
    md = (tmp_path / "tables.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| pendulum (g,l) | early-stopping | lstm | 0.5 |"))
    assert "| +0.400 [-0.200, +1.000] | no detectable difference |" in row and "| helps |" not in row
    assert "Only 2 scoring seed(s)" in md and "selection seeds 0, 1, 2; scoring seeds 3, 4" in md
    # an interval wholly below / above 0, and too few pairs
    assert paired_interval([1, 1, 1], [0.5, 0.6, 0.7]).label == HELPS
    assert paired_interval([1, 1, 1], [1.5, 1.6, 1.1]).label == HURTS
    assert paired_interval([1], [0]).label.startswith("too few pairs")
    # seeded: the same input gives the same interval
    assert paired_interval([1, 2, 3, 4], [1.5, 1.0, 3.5, 3.0]) == paired_interval([1, 2, 3, 4], [1.5, 1.0, 3.5, 3.0])


def test_comparisons_never_mix_protocols(tmp_path) -> None:
    from forgetful.experiments.report import held_out, seed_split, strategy_diffs

    for s in range(5):
        _plant(tmp_path, alpha=1.0, seed=s, gap=1.0, protocol="fixed-steps")
        _plant(tmp_path, alpha=0.5, seed=s, gap=0.5)  # no train_protocol: an old, early-stopping file
        _plant(tmp_path, deletion="uniform", alpha=0.5, seed=s, gap=0.4, protocol="fixed-steps")
    es = load_results(tmp_path)
    assert {e.protocol for e in es} == {"fixed-steps", "early-stopping"}
    assert held_out(es, seed_split(es), "gap") == []  # alpha 1 and alpha 0.5 never share a protocol
    [d] = strategy_diffs(es, "gap")
    assert d.cell[1] == "fixed-steps" and d.by_seed.n == 0 and d.matched is True
    # nor policies: the same protocol, alpha 1 with one policy digest and alpha 0.5 with another
    for s in range(5):
        _plant(tmp_path / "p", alpha=1.0, seed=s, gap=1.0, protocol="fixed-steps", policy={"dir": "", "digest": "aaaa1111"})
        _plant(tmp_path / "p", alpha=0.5, seed=s, gap=0.5, protocol="fixed-steps", policy={"dir": "", "digest": "bbbb2222"},
               run_id=f"other-policy-{s}")
    es = load_results(tmp_path / "p")
    assert len(es) == 10 and held_out(es, seed_split(es), "gap") == []


def _policy_dir(root: Path) -> Path:
    """A j_star.json with 2 sets x 3 contexts (the runs below use the first 2 of each)."""
    d = root / "policy"
    d.mkdir(parents=True)
    (d / "j_star.json").write_text(json.dumps({
        "episodes": 10, "seed": 0, "sets": [100, 101],
        "j_star": [[-100.0, -150.0, -120.0], [-110.0, -90.0, -130.0]],
        "j_default": [[-300.0, -160.0, -125.0], [-200.0, -95.0, -140.0]],
        "j_random": [[-1000.0, -1200.0, -900.0], [-800.0, -1100.0, -700.0]]}))
    return d


def test_normalised_gap_recomputed_from_eval_and_j_random(tmp_path) -> None:
    pdir = _policy_dir(tmp_path)
    table = json.loads((pdir / "j_star.json").read_text())
    j_pi = [[-130.0, -151.0], [-200.0, -100.0]]
    ev = [{"set": s, "context": {"g": 10.0}, "j_star": table["j_star"][s][i], "j_pi": j_pi[s][i],
           "j_default": table["j_default"][s][i]} for s in range(2) for i in range(2)]
    _plant(tmp_path / "res", seed=0, gap=0.5, eval=ev, policy={"dir": str(pdir), "algo": "sac"},
           eval_protocol={"sets": 2, "contexts_per_set": 2, "episodes": 10, "seed": 0, "j_star_from_artifact": True})

    def share(js, jp, jr):  # this test's own arithmetic
        per = [max((js[s][i] - jp[s][i]) / (js[s][i] - jr[s][i]) for i in range(2)) for s in range(2)]
        return sum(per) / 2, per

    want, want_sets = share(table["j_star"], j_pi, table["j_random"])
    base, _ = share(table["j_star"], table["j_default"], table["j_random"])
    [e] = load_results(tmp_path / "res")
    assert e.norm_source == "recomputed"
    assert e.norm_gap == pytest.approx(want, rel=1e-12) and e.norm_per_set == pytest.approx(want_sets, rel=1e-12)
    assert e.baseline_norm_gap == pytest.approx(base, rel=1e-12)
    assert want == pytest.approx(((30 / 900) + (90 / 690)) / 2)  # hand check of the arithmetic itself

    # a file that carries normalised_gap is read as written, not recomputed
    _plant(tmp_path / "file", seed=0, gap=0.5, eval=ev, policy={"dir": str(pdir)},
           normalised_gap={"mean": 0.123, "std": 0.0, "per_set": [0.123]},
           baseline={"robustness_gap": {"mean": 9.0}, "mean_gap": {"mean": 4.0},
                     "normalised_gap": {"mean": 0.456, "std": 0.0, "per_set": [0.456]}})
    [f] = load_results(tmp_path / "file")
    assert (f.norm_gap, f.baseline_norm_gap, f.norm_source) == (0.123, 0.456, "file")

    # a run whose J* is not the artifact's (another protocol) is not recomputed against its J_random
    bad = [dict(x, j_star=x["j_star"] - 1.0) for x in ev]
    _plant(tmp_path / "other", seed=0, gap=0.5, eval=bad, policy={"dir": str(pdir)})
    [o] = load_results(tmp_path / "other")
    assert o.norm_gap is None and "not the artifact's" in o.norm_source
    # and the report prints the recomputed figure beside the paper's gap
    build_report(tmp_path / "res")
    assert f"{want:.2f} (n=1)" in (tmp_path / "res" / "tables.md").read_text()


def test_select_seeds_bad_input_one_line_exit_2(tmp_path) -> None:
    _plant_grid(tmp_path)
    from forgetful.experiments.report import parse_seeds, seed_split

    es = load_results(tmp_path)
    with pytest.raises(ForgetfulError, match="leaves no seed to score on"):
        seed_split(es, (0, 1, 2, 3, 4), None)
    with pytest.raises(ForgetfulError, match="empty"):
        parse_seeds("", "--select-seeds")
    with pytest.raises(ForgetfulError, match="twice"):
        parse_seeds("1,1", "--select-seeds")
    with pytest.raises(ForgetfulError, match="leaves no seed to select on"):
        seed_split(es, None, (0, 1, 2, 3, 4))
    # through the command line (each process imports the package: three calls)
    for args, needle in ((["--select-seeds", "9"], "has seed 9"),
                         (["--select-seeds", "0,1", "--score-seeds", "1,3"], "overlap in seed 1"),
                         (["--select-seeds", "x"], "'x'")):
        p = subprocess.run([sys.executable, "-m", "forgetful.cli", "report", str(tmp_path), *args],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, (args, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and "--s" in lines[0], (args, p.stderr)
    assert not (tmp_path / "tables.md").exists()


def test_deployment_loss_plot_drawn_when_files_carry_it(tmp_path) -> None:
    from forgetful.experiments.report import plot_deployment_loss, plot_loss_by_origin

    for a in (0.5, 1.0):
        for s in range(2):
            rounds = [{"round": i, "deployment_loss": 0.1 * i * a + 0.01 * s,
                       "loss_by_origin_round": {str(o): 0.05 * (i - o + 1) * a for o in range(1, i + 1)}}
                      for i in (1, 2, 3)]
            _plant(tmp_path, alpha=a, seed=s, rounds=rounds, protocol="fixed-steps")
    es = load_results(tmp_path)
    for plot in (plot_deployment_loss, plot_loss_by_origin):
        plot(es, tmp_path / "with.png")
        plot(load_results(DATA), tmp_path / "without.png")  # the tiny runs predate both keys
        assert _png(tmp_path / "with.png") and _png(tmp_path / "without.png")
        assert (tmp_path / "with.png").read_bytes() != (tmp_path / "without.png").read_bytes()
    plot_deployment_loss(es, tmp_path / "deployment.png")


def test_training_table_reads_gradient_steps_and_epochs(tmp_path) -> None:
    from forgetful.experiments.report import training_table

    for a, steps in ((0.5, 200), (1.0, 200)):
        _plant(tmp_path, alpha=a, seed=0, protocol="fixed-steps", rounds=[{"round": i, "gradient_steps": steps}
                                                                          for i in (1, 2)])
    _plant(tmp_path, alpha=0.5, seed=1, rounds=[{"round": 1, "epochs": 4}, {"round": 2, "epochs": 9}])
    t = training_table(load_results(tmp_path))
    assert "| fixed-steps | lstm | random | 0.5 | 1 | 200.0 (200-200) | — |" in t
    assert "| fixed-steps | lstm | random | 1 | 1 | 200.0 (200-200) | — |" in t
    assert "| early-stopping | lstm | random | 0.5 | 1 | — | 6.5 (4-9) |" in t


def test_docs_results_tables_match_the_report() -> None:
    """docs/results.md's re-derived rows are the report's own output on the committed files."""
    from forgetful.experiments.report import report_markdown, seed_split

    root = Path(__file__).resolve().parent.parent
    es = load_results(root / "docs" / "results")
    md = report_markdown(es, seed_split(es), "lstm", "docs/results")
    doc = (root / "docs" / "results.md").read_text()
    study = doc[doc.index("## Appendix: the reduced-scale study"):]  # the rows of this study live there
    mine = set(md.splitlines())
    rows = [line for line in study.splitlines() if line.startswith("| ") and " | early-stopping | " in line]
    assert len(rows) >= 3 * 4
    claims = [line for line in study.splitlines() if line.startswith(("| deletion (best alpha", "| stale deletion",
                                                                      "| uniform deletion"))]
    assert len(claims) >= 4 + 3  # the four estimators' deletion claims, the strategy claims
    for line in rows + claims:
        assert line in mine, line
    # three cells named outright: a held-out verdict, a pooled interval, a strategy difference
    cells = [("| pendulum (g,l) | early-stopping | lstm | 0.8 | 0.8 |", "+0.605 [+0.043, +1.167] | hurts"),
             ("| early-stopping | mlp-wide | 4 | 8 |", "+0.640 [-0.020, +1.502] | no detectable difference"),
             ("| lunarlander (GRAVITY_X,GRAVITY_Y) | early-stopping | lstm | 0.8 | uniform | 5 |",
              "-1.725 [-2.758, -0.640] | helps | +5% / -1% (unmatched)")]
    for prefix, cell in cells:
        [in_doc] = [line for line in study.splitlines() if line.startswith(prefix)]
        [in_report] = [line for line in md.splitlines() if line.startswith(prefix)]
        assert cell in in_doc and in_doc == in_report, prefix
    # the LSTM's epochs per round quoted in the text
    ep = [next(line for line in md.splitlines() if line.startswith(f"| early-stopping | lstm | random | {a} | "))
          .split(" | ")[-1].split(" ")[0] for a in ("0.5", "0.8", "0.9", "1")]
    assert f"LSTM {', '.join(ep)} at alpha 0.5, 0.8, 0.9, 1" in " ".join(doc.split())
    # The shipped Pendulum (g, l), Acrobot, MountainCar and (on 2026-12-24) LunarLander artifacts
    # were retrained after these runs: their tables no longer give the default-context gap the runs
    # recorded, so the report leaves the figure out rather than print the new policies' (the text
    # quotes the old artifacts' figures, and the artifacts are kept in policy-attempts/)
    assert "| 0.66 |" in doc  # LunarLander's, from the 1.2M lander these runs used
    for env, old in (("pendulum (g,l)", "pendulum-g+l-ddpg-50k"), ("acrobot (LINK_MASS_1,LINK_LENGTH_1)", "acrobot-LINK_MASS_1+LINK_LENGTH_1-ppo-1m"),
                     ("mountaincar (gravity,force)", "mountaincar-gravity+force-dqn-300k"),
                     ("lunarlander (GRAVITY_X,GRAVITY_Y)", "lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m")):
        row = next(line for line in md.splitlines() if line.startswith(f"| {env} | early-stopping | lstm | random | 1 |"))
        assert row.endswith("| — | — |"), row
        assert f"policy-attempts/{old}-shipped-before" in doc, env


def test_every_split_counts_verdicts_over_all_splits(tmp_path) -> None:
    from forgetful.experiments.report import seed_split, split_sensitivity

    # deletion lower than alpha 1 at every seed: every one of the C(5, 3) = 10 splits says helps
    _plant_grid(tmp_path, {1.0: [1.0, 1.1, 0.9, 1.2, 1.0], 0.5: [0.5, 0.7, 0.4, 0.8, 0.6], 0.8: [2.0] * 5})
    es = load_results(tmp_path)
    table = split_sensitivity(es, seed_split(es), "gap")
    assert "| pendulum (g,l) | early-stopping | lstm | 10 | 10 | 0 | 0 | 0.5: 10 |" in table
    # the planted grid of the held-out test: the choice moves with the split
    _plant_grid(tmp_path / "b")
    es = load_results(tmp_path / "b")
    row = next(line for line in split_sensitivity(es, seed_split(es), "gap").splitlines() if "lstm" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[3] == "10" and sum(map(int, cells[4:7])) == 10 and "0.5:" in cells[7] and "0.8:" in cells[7]


def test_docs_results_paper_scale_rows_match_the_report() -> None:
    """docs/results.md's paper-scale section copies its tables from the report of the committed
    docs/results/paper/ files (every environment): every table line there is the report's own
    output, and the cells quoted in its text are named outright."""
    from forgetful.experiments.report import report_markdown, seed_split

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "results.md").read_text()
    # up to the seed-1 Pendulum rerun, whose lines its own test checks against its own report
    section = doc[doc.index("## At the paper's scale"):doc.index("### The Pendulum grid with the seed-1 policy")]
    table_lines = [line for line in section.splitlines() if line.startswith("|")]
    assert len(table_lines) >= 20, table_lines
    es = load_results(root / "docs" / "results" / "paper")
    md = set(report_markdown(es, seed_split(es), "lstm", "docs/results/paper").splitlines())
    for line in table_lines:
        assert line in md, line
    for prefix, cell in PAPER_SCALE_CELLS:
        assert sum(cell in line for line in table_lines if line.startswith(prefix)) == 1, (prefix, cell)


#: (row prefix, cell) quoted in docs/results.md's paper-scale section, set when the results landed
PAPER_SCALE_CELLS: list[tuple[str, str]] = [
    ("| pendulum (g,l) · policy 23fab688 | fixed-steps | lstm |", "| 1.24 ± 0.36 | 1 | 0.73 ± 0.21 |"),
    ("| mountaincar (gravity,force) · policy 7dcc3e1c | fixed-steps | gru |", "| 0.18 ± 0.04 | 0.5 | 0.37 ± 0.02 |"),
    ("| deletion (best alpha < 1) lowers the gap of lstm against alpha = 1 (fixed-steps) |",
     "| +0.024 [-0.071, +0.104] over 2 environment(s) | not detectable at this power |"),
    ("| deletion (best alpha < 1) lowers the gap of lstm against alpha = 1 (authors) |",
     "| -0.090 [-0.138, -0.043] over 1 environment(s) | reproduced |"),
    ("| lunarlander (GRAVITY_X,GRAVITY_Y) · policy c83f99e5 | fixed-steps | lstm |",
     "| 90% (min abs J* 0.2: not averaged) | 0.56 ± 0.09 | 1 | 27.34 ± 11.68 |"),
    # the normalised gap's claims table (the paper's-gap table has the same row prefix)
    ("| deletion (best alpha < 1) lowers the gap of lstm against alpha = 1 (fixed-steps) |",
     "| -0.072 [-0.129, -0.017] over 3 environment(s) | reproduced |"),
]


def test_a_retrained_policys_runs_find_their_artifact_by_digest(tmp_path) -> None:
    """The paper-scale Pendulum (g, l) runs used the SAC seed-0 artifact, which a retraining replaced
    in services/forgetful/policies/ (docs/policies.md): the report reads the value of information
    of the artifact whose digest the runs recorded, kept in policy-attempts/, not the shipped one's."""
    from forgetful.experiments.paper import cell_value_of_information
    from forgetful.experiments.report import _j_star_table
    from forgetful.policy.shipped import shipped_policy_dir
    from forgetful.runtime.config import policy_digest

    root = Path(__file__).resolve().parents[1]
    es = [e for e in load_results(root / "docs" / "results" / "paper" / "pendulum") if e.estimator == "lstm"]
    assert es and {e.policy_digest for e in es} == {"23fab68854a3b5bb"}
    kept = root / "policy-attempts" / "pendulum-g+l-sac-100k-seed0-shipped-before"
    assert policy_digest(kept) == "23fab68854a3b5bb" != policy_digest(shipped_policy_dir("pendulum", "g,l"))
    data, where = _j_star_table(json.loads(es[0].path.read_text()))
    assert Path(where) == kept / "j_star.json"
    assert data == json.loads((kept / "j_star.json").read_text())
    vois = cell_value_of_information(es)
    assert {round(v["share_j_star_beats_default"], 3) for v in vois.values()} == {0.834}
    # a run without a digest keeps the old lookup (its own folder, else the shipped one)
    d = json.loads(es[0].path.read_text())
    d["policy"].pop("digest")
    d["policy"]["dir"] = str(tmp_path / "not-here")
    assert Path(_j_star_table(d)[1]) == shipped_policy_dir("pendulum", "g,l") / "j_star.json"
    d["policy"]["dir"] = str(kept)
    assert Path(_j_star_table(d)[1]) == kept / "j_star.json"


def _results_section_table_lines(root: Path, heading: str) -> list[str]:
    """The table rows (not the separator lines) of docs/results.md's section under ``heading``, up
    to the next heading; at least 8 of them."""
    doc = (root / "docs" / "results.md").read_text()
    start = doc.index(heading)
    section = doc[start:doc.index("\n#", start + 1)]
    table_lines = [line for line in section.splitlines() if line.startswith("|") and not line.startswith("|---")]
    assert len(table_lines) >= 8, table_lines
    return table_lines


def test_docs_results_seed1_pendulum_rows_match_its_report() -> None:
    """docs/results.md's section on the Pendulum (g, l) grid rerun with the seed-1 policy copies its
    table lines from the report of docs/results/paper-pendulum-sac-seed1/, whose runs all used that
    policy (the shipped one) and none of the seed-0 grid's."""
    from forgetful.experiments.report import report_markdown, seed_split
    from forgetful.policy.shipped import shipped_policy_dir
    from forgetful.runtime.config import policy_digest

    root = Path(__file__).resolve().parents[1]
    table_lines = _results_section_table_lines(root, "### The Pendulum grid with the seed-1 policy")
    folder = root / "docs" / "results" / "paper-pendulum-sac-seed1"
    es = load_results(folder)
    # the seed-1 artifact (shipped since 2026-12-19); a later retraining would keep it in policy-attempts/
    assert len(es) == 240 and {e.policy_digest for e in es} == {"a0640877ffbd49ca"}
    assert "a0640877ffbd49ca" in {policy_digest(p.parent) for p in [shipped_policy_dir("pendulum", "g,l") / "x",
                                                                    *(root / "policy-attempts").glob("*/manifest.json")]}
    md = set(report_markdown(es, seed_split(es), "lstm", "docs/results/paper-pendulum-sac-seed1").splitlines())
    old = load_results(root / "docs" / "results" / "paper" / "pendulum")
    md_old = set(report_markdown(old, seed_split(old), "lstm", "docs/results/paper/pendulum").splitlines())
    for line in table_lines:
        # each line is either the new grid's own, or the seed-0 grid's quoted beside it (marked so)
        assert line in md or line in md_old, line
    assert any(line in md and line not in md_old for line in table_lines)


def test_docs_results_mountaincar_policy_seed_rows_match_their_reports() -> None:
    """docs/results.md's section on the MountainCar grid rerun with other seeds of the shipped
    policy's training copies its table lines from the reports of those grids' folders (each run of
    a folder used its one policy, kept in policy-attempts/) or of the seed-0 grid beside them."""
    from forgetful.experiments.report import report_markdown, seed_split
    from forgetful.runtime.config import policy_digest

    root = Path(__file__).resolve().parents[1]
    table_lines = _results_section_table_lines(root, "### The MountainCar grid with more policies")
    reports = {}
    for name in ("paper/mountaincar", *(f"paper-mountaincar-ppo-seed{s}" for s in (1, 2))):
        es = load_results(root / "docs" / "results" / name)
        digests = {e.policy_digest for e in es}
        assert len(es) == 80 and len(digests) == 1, (name, len(es), digests)
        if name != "paper/mountaincar":  # its artifact is kept, and it is not the seed-0 grid's
            kept = [p.parent for p in (root / "policy-attempts").glob(f"mountaincar-*-{name.rsplit('-', 1)[1]}/manifest.json")]
            assert [policy_digest(k) for k in kept] == list(digests), (name, kept)
            assert digests.isdisjoint({e.policy_digest for e in reports["paper/mountaincar"][0]})
        reports[name] = (es, set(report_markdown(es, seed_split(es), "lstm", f"docs/results/{name}").splitlines()))
    own = set().union(*(md for n, (_, md) in reports.items() if n != "paper/mountaincar"))
    for line in table_lines:
        assert any(line in md for _, md in reports.values()), line
    assert any(line in own for line in table_lines)


ACROSS_POLICIES_FOLDERS = ("paper/pendulum", "paper-pendulum-sac-seed1", "paper-pendulum-sac-seed2",
                           "paper/mountaincar", "paper-mountaincar-ppo-seed1", "paper-mountaincar-ppo-seed2",
                           "paper/lunarlander", "paper-lunarlander-ppo-seed1", "paper-lunarlander-ppo-seed2",
                           "paper/acrobot")


def test_docs_results_across_policies_rows_match_the_report() -> None:
    """docs/results/across-policies/tables.md is the report of the ten paper-scale grids read as one
    study (the command docs/results.md gives), and that section's table lines are its lines. Each
    grid's runs used one policy, a shipped artifact or one kept in policy-attempts/."""
    from forgetful.experiments.report import load_studies, report_markdown, seed_split
    from forgetful.policy.shipped import shipped_policy_dir
    from forgetful.runtime.config import policy_digest

    root = Path(__file__).resolve().parents[1]
    table_lines = _results_section_table_lines(root, "### Across policies: the claims with the policy's seed redrawn")
    kept = {policy_digest(p.parent) for p in (root / "policy-attempts").glob("*/manifest.json")}
    kept |= {policy_digest(shipped_policy_dir(env, feats)) for env, feats in
             (("pendulum", "g,l"), ("mountaincar", "gravity,force"), ("lunarlander", "GRAVITY_X,GRAVITY_Y"),
              ("acrobot", "LINK_MASS_1,LINK_LENGTH_1"))}
    for f in ACROSS_POLICIES_FOLDERS:
        if not f.startswith("paper/"):  # the seed-0 grids' policies may have been replaced since
            digests = {e.policy_digest for e in load_results(root / "docs" / "results" / f)}
            assert len(digests) == 1 and digests <= kept, (f, digests)
    es = load_studies([root / "docs" / "results" / f for f in ACROSS_POLICIES_FOLDERS])
    assert len(es) == 240 * 3 + 80 * 3 + 200 + 80 * 2 + 80
    by_env: dict[str, set[str]] = {}
    for e in es:
        by_env.setdefault(e.env, set()).add(e.policy_digest)
    assert {k: len(v) for k, v in by_env.items()} == {"pendulum": 3, "mountaincar": 3, "lunarlander": 3, "acrobot": 1}
    title = ", ".join(f"docs/results/{f}" for f in ACROSS_POLICIES_FOLDERS)
    md = report_markdown(es, seed_split(es), "lstm", title)
    assert md == (root / "docs" / "results" / "across-policies" / "tables.md").read_text()
    across = md[md.index("\n## Across policies"):md.index("\n## Robustness gap per")].splitlines()
    for line in table_lines:
        assert line in across, line
    assert any("over 2 environment(s), 6 policies" in line for line in table_lines)  # paper's gap
    assert any("over 3 environment(s), 9 policies" in line for line in table_lines)  # normalised gap


def test_docs_results_stronger_lander_rows_match_its_report() -> None:
    """docs/results.md's section on the LunarLander runs made with the lander shipped since
    2026-12-24 copies its table lines from the report of
    docs/results/paper-lunarlander-mirror-trained/ (or, marked so, from the seed-0 grid's beside it),
    and all 160 runs (the random-deletion block, the strategy rules at alpha 0.8 and the adaptive
    rule) used that lander: the shipped artifact and its copy in policy-attempts/."""
    from forgetful.experiments.report import report_markdown, seed_split
    from forgetful.policy.shipped import shipped_policy_dir
    from forgetful.runtime.config import policy_digest

    root = Path(__file__).resolve().parents[1]
    table_lines = _results_section_table_lines(root, "### A stronger lander")
    folder = root / "docs" / "results" / "paper-lunarlander-mirror-trained"
    es = load_results(folder)
    kept = root / "policy-attempts" / "lunarlander-GRAVITY_X+GRAVITY_Y-ppo-10m-ft-5m-uniform-ft-5m-val200-ft-5m-mirror-trained"
    digest = policy_digest(kept)
    assert policy_digest(shipped_policy_dir("lunarlander", "GRAVITY_X,GRAVITY_Y")) == digest
    assert len(es) == 160 and {e.policy_digest for e in es} == {digest}
    estimators = ("mlp-wide", "mlp-narrow", "lstm", "gru")
    assert {(e.estimator, e.deletion, e.alpha, e.seed) for e in es} == (
        {(m, "random", a, s) for m in estimators for a in (0.5, 0.8, 0.9, 1.0) for s in range(5)}
        | {(m, d, 0.8, s) for m in estimators for d in ("stale", "uniform", "age-weighted") for s in range(5)}
        | {(m, "adaptive", 1.0, s) for m in estimators for s in range(5)})  # adaptive: no fixed alpha, its config keeps alpha 1
    md = report_markdown(es, seed_split(es), "lstm", "docs/results/paper-lunarlander-mirror-trained")
    assert md == (folder / "tables.md").read_text()
    md = set(md.splitlines())
    old = load_results(root / "docs" / "results" / "paper" / "lunarlander")
    md_old = set(report_markdown(old, seed_split(old), "lstm", "docs/results/paper/lunarlander").splitlines())
    for line in table_lines:
        assert line in md or line in md_old, line
    assert sum(line in md and line not in md_old for line in table_lines) >= 8

def test_docs_results_reruns_match_their_reports() -> None:
    """docs/results.md's "Reruns" section: the rerun verdicts it quotes are the reports' own
    claim cells on docs/results/reruns-2026-12-23/ (alone, and the MountainCar rerun pooled with
    the committed paper-scale folders), and the counts of runs whose gaps changed are recomputed
    here from the committed and the rerun files."""
    from forgetful.experiments.report import report_markdown, seed_split

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "results.md").read_text()
    section = doc[doc.index("### Reruns: the same grids on another day"):]
    section = section[:section.index("\n## ")]
    reruns = root / "docs" / "results" / "reruns-2026-12-23"
    paper = root / "docs" / "results" / "paper"

    def claim_cells(es) -> set[str]:
        md = report_markdown(es, seed_split(es), "lstm", "reruns")
        return {line for line in md.splitlines() if line.startswith("| deletion (best alpha")}

    quoted = {  # folder -> (estimator, cell as the section quotes it, verdict)
        "mountaincar": [("mlp-narrow", "-0.001 [-0.009, +0.006]", "not detectable"),
                        ("mlp-wide", "-0.041 [-0.070, -0.012]", "contradicted"),
                        ("lstm", "-0.111 [-0.242, +0.020]", "not detectable"),
                        ("gru", "-0.052 [-0.084, -0.020]", "reproduced")],
        "mountaincar-ppo-seed2": [("lstm", "+0.002 [-0.023, +0.027]", "not detectable")],
    }
    for folder, cells in quoted.items():
        rows = claim_cells(load_results(reruns / folder))
        for est, cell, verdict in cells:
            assert cell in section, cell
            assert any(f"gap of {est} against" in r and f"| {cell} over 1 environment(s) | {verdict}" in r
                       for r in rows), (folder, est, cell)
    pooled = [e for f in ("pendulum", "lunarlander", "acrobot") for e in load_results(paper / f)]
    pooled += load_results(reruns / "mountaincar")
    assert len(pooled) == 600
    cell = "| -0.053 [-0.134, +0.004] over 3 environment(s) | not detectable at this power |"
    assert any(r.startswith("| deletion (best alpha < 1) lowers the gap of lstm against alpha = 1 (fixed-steps)")
               and cell in r for r in claim_cells(pooled))
    assert "-0.053 [-0.134, +0.004]" in section
    # runs whose gaps changed against the committed grid, and the largest change of a mean gap
    for folder, committed, changed, largest in [("mountaincar", paper / "mountaincar", 37, "0.124"),
                                                ("mountaincar-ppo-seed2", root / "docs" / "results" / "paper-mountaincar-ppo-seed2", 24, "0.088"),
                                                ("acrobot", paper / "acrobot", 38, "0.382")]:
        old = {e.run_id: json.loads(e.path.read_text()) for e in load_results(committed)}
        new = {e.run_id: json.loads(e.path.read_text()) for e in load_results(reruns / folder)}
        assert set(old) == set(new) and len(new) == 80
        moved = [abs(new[k]["robustness_gap"]["mean"] - old[k]["robustness_gap"]["mean"]) for k in new
                 if (new[k]["robustness_gap"]["per_set"], new[k]["normalised_gap"]["per_set"])
                 != (old[k]["robustness_gap"]["per_set"], old[k]["normalised_gap"]["per_set"])]
        assert len(moved) == changed and f"{max(moved):.3f}" == largest, (folder, len(moved), max(moved))
    text = " ".join(section.split())
    assert ("37 of the shipped MountainCar grid's 80 runs, 24 of the seed-2 grid's and 38 of Acrobot's end with "
            "another gap (the largest change of a run's mean gap: 0.124, 0.088 and 0.382)") in text


def test_docs_results_pendulum_rerun_is_identical() -> None:
    """docs/results.md's "Reruns": the rerun of Pendulum's random-deletion block gave every run's gaps
    identical to the committed seed-1 grid's."""
    root = Path(__file__).resolve().parents[1]
    new = {e.run_id: json.loads(e.path.read_text())
           for e in load_results(root / "docs" / "results" / "reruns-2026-12-23" / "pendulum-random")}
    old = {e.run_id: json.loads(e.path.read_text())
           for e in load_results(root / "docs" / "results" / "paper-pendulum-sac-seed1")}
    assert len(new) == 80 and set(new) <= set(old)
    for k, d in new.items():
        for gap in ("robustness_gap", "normalised_gap"):
            assert d[gap]["per_set"] == old[k][gap]["per_set"], (k, gap)
    doc = " ".join((root / "docs" / "results.md").read_text().split())
    assert "gave all 80 runs' gaps identical to the committed ones" in doc


def test_docs_results_lunarlander_rerun_counts() -> None:
    """docs/results.md's "Reruns": the LunarLander random block's 80 runs, rerun, against the
    committed grid: how many end with another gap, the largest changes, the GRU's runs unchanged,
    and the alphas seeds 0-2 choose in each gap (lowest mean over those seeds, alpha < 1)."""
    import statistics

    root = Path(__file__).resolve().parents[1]
    new = {e.run_id: e for e in load_results(root / "docs" / "results" / "reruns-2026-12-23" / "lunarlander-random")}
    old = {e.run_id: e for e in load_results(root / "docs" / "results" / "paper" / "lunarlander")}
    assert len(new) == 80 and set(new) <= set(old)
    assert {e.seed for e in new.values()} == {0, 1, 2, 3, 4} and {e.deletion for e in new.values()} == {"random"}
    changed = [k for k in new if (new[k].gap_per_set, new[k].norm_per_set) != (old[k].gap_per_set, old[k].norm_per_set)]
    moved = [abs(new[k].gap - old[k].gap) for k in changed]
    moved_norm = [abs(new[k].norm_gap - old[k].norm_gap) for k in changed]
    assert len(changed) == 47 and not any(new[k].estimator == "gru" for k in changed)
    assert (f"{max(moved):.3f}", f"{statistics.median(moved):.3f}", f"{max(moved_norm):.3f}") == ("31.817", "8.096", "0.066")

    def chosen(entries, gap: str) -> tuple[float, ...]:
        out = []
        for est in ("mlp-wide", "mlp-narrow", "lstm", "gru"):
            means = {a: statistics.mean(getattr(e, gap) for e in entries
                                        if e.estimator == est and e.alpha == a and e.seed in (0, 1, 2))
                     for a in (0.5, 0.8, 0.9)}
            out.append(min(means, key=means.get))
        return tuple(out)

    same_runs = [old[k] for k in new]
    assert chosen(new.values(), "norm_gap") == chosen(same_runs, "norm_gap") == (0.5, 0.9, 0.9, 0.5)
    assert chosen(new.values(), "gap") == (0.9, 0.5, 0.9, 0.8) and chosen(same_runs, "gap") == (0.8, 0.8, 0.9, 0.8)
    doc = " ".join((root / "docs" / "results.md").read_text().split())
    for quoted in ("47 of the 80 end with another gap", "31.817 (its median 8.096 among the 47)",
                   "of its normalised gap 0.066", "all 20 GRU runs (and 13 others)",
                   "(0.5, 0.9, 0.9, 0.5)", "(mlp-wide 0.8 to 0.9, mlp-narrow 0.8 to 0.5)"):
        assert quoted in doc, quoted


def test_docs_results_lunarlander_rerun_verdicts() -> None:
    """docs/results.md's "Reruns": the held-out verdicts it quotes for the committed LunarLander
    folder with the rerun random block in place of its own, alone and pooled with the committed
    Pendulum, MountainCar and Acrobot folders, are the reports' own claim cells."""
    from forgetful.experiments.report import report_markdown, seed_split

    root = Path(__file__).resolve().parents[1]
    paper = root / "docs" / "results" / "paper"
    rerun = {e.run_id: e for e in load_results(root / "docs" / "results" / "reruns-2026-12-23" / "lunarlander-random")}
    committed = load_results(paper / "lunarlander")
    mixed = [rerun.get(e.run_id, e) for e in committed]
    assert len(mixed) == 200 and sum(e.run_id in rerun for e in mixed) == 80

    def claims(es) -> list[str]:
        md = report_markdown(es, seed_split(es), "lstm", "rerun")
        return [line for line in md.splitlines() if line.startswith("| deletion (best alpha")]

    def cell(rows, est, text, verdict, n):
        return any(f"gap of {est} against alpha = 1 (fixed-steps)" in r
                   and f"| {text} over {n} environment(s) | {verdict}" in r for r in rows)

    alone, before = claims(mixed), claims(committed)
    for est, was, now in [("mlp-wide", ("-0.028 [-0.053, -0.003]", "contradicted"), "+0.002 [-0.000, +0.004]"),
                          ("lstm", ("-0.048 [-0.066, -0.030]", "reproduced"), "+0.004 [-0.066, +0.074]")]:
        assert cell(before, est, *was, 1) and cell(alone, est, now, "not detectable at this power", 1), est
    pooled = mixed + [e for f in ("pendulum", "mountaincar", "acrobot") for e in load_results(paper / f)]
    assert len(pooled) == 600
    assert cell(claims(pooled), "lstm", "-0.055 [-0.126, +0.016]", "not detectable at this power", 3)
    doc = " ".join((root / "docs" / "results.md").read_text().split())
    for quoted in ("-0.028 [-0.053, -0.003]", "+0.002 [-0.000, +0.004]", "-0.048 [-0.066, -0.030]",
                   "+0.004 [-0.066, +0.074]", "-0.055 [-0.126, +0.016]"):
        assert quoted in doc, quoted
