"""The report's "Beside the paper" part: the paper's numbers as transcribed, and each claim's
verdict read from our interval, with cells whose policy barely uses the context kept apart."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from forgetful.experiments import paper
from forgetful.experiments.report import build_report, held_out, load_results, seed_split, strategy_diffs
from forgetful.runtime.config import policy_digest

from test_report import _plant

TEX = Path(__file__).resolve().parents[2] / "shared" / "paper" / "data-deletion-adaptive-rl.tex"


@pytest.mark.skipif(not TEX.is_file(), reason=f"the paper's source is not at {TEX}")
def test_transcribed_numbers_equal_the_papers_tables() -> None:
    tex = TEX.read_text()
    main = tex[tex.index(r"\label{tab:robustness_gap_comparison}") - 4000:tex.index(r"\label{tab:robustness_gap_comparison}")]
    cells = {}
    for line in main.splitlines():
        nums = re.findall(r"([0-9.]+) \$\\pm\$ ([0-9.]+)", line)
        name = line.split("&")[1].strip().replace("\\_", "_") if line.count("&") >= 4 else None
        if name and len(nums) == 4:
            cells[name] = [(float(m), float(s)) for m, s in nums]
    names = {"(g,l)": ("Pendulum", "(g,l)"), "G_X,G_Y": ("LunarLander", "G_X,G_Y"),
             "(LL1, LM1)": ("Acrobot", "(LL1, LM1)"), "(force, gravity)": ("Mt. Car", "(force, gravity)"),
             "GRAVITY_Y": ("LunarLander", "GRAVITY_Y"), "LINK_MASS_1": ("Acrobot", "LINK_MASS_1")}
    for tex_name, row in names.items():
        assert [paper.PAPER_GAP[row][e] for e in ("mlp-wide", "mlp-narrow", "lstm", "gru")] == cells[tex_name], tex_name
    alpha = tex[tex.index(r"\label{tab:tune data_retain_frac}") - 1200:tex.index(r"\label{tab:tune data_retain_frac}")]
    for env, name in (("pendulum", "Pendulum"), ("lunarlander", "LunarLander"), ("acrobot", "Acrobot"),
                      ("mountaincar", "Mt. Car")):
        line = next(x for x in alpha.splitlines() if x.strip().startswith(name + " "))
        vals = [float(v) for v in re.findall(r"([0-9]+\.[0-9]+)", line)]
        assert vals == [paper.PAPER_ALPHA_LSTM[env][a] for a in (0.5, 0.8, 0.9, 1.0)], env
    effect = tex[tex.index(r"\label{tab:effect of data deletion}") - 800:tex.index(r"\label{tab:effect of data deletion}")]
    for est, name in (("mlp-wide", "mlp(wide)"), ("mlp-narrow", "mlp(narrow)"), ("lstm", "lstm"), ("gru", "gru")):
        line = next(x for x in effect.splitlines() if f"UP({name})" in x)
        assert tuple(float(v) for v in re.findall(r"([0-9]+\.[0-9]+)", line)) == paper.PAPER_DELETION[est], est


def _artifact(root: Path, share: float, j_star_near_zero: bool = False) -> tuple[str, str]:
    """A policy folder whose J* beats the default context on ``share`` of 100 contexts (and, with
    ``j_star_near_zero``, whose J* is 0.5 at the first context, -100 elsewhere)."""
    d = root / f"policy-{share}{'-near-zero' if j_star_near_zero else ''}"
    d.mkdir(parents=True)
    (d / "manifest.json").write_text(json.dumps({"format": "test", "share": share, "near_zero": j_star_near_zero}))
    js = np.full((1, 100), -100.0)
    if j_star_near_zero:
        js[0, 0] = 0.5
    jd = np.where(np.arange(100) < share * 100, -150.0, -90.0)[None]
    (d / "j_star.json").write_text(json.dumps({"j_star": js.tolist(), "j_default": jd.tolist(),
                                               "j_random": np.full((1, 100), -1000.0).tolist()}))
    return str(d), policy_digest(d)


def _runs(root: Path, env, features, pol, estimator, gaps: dict) -> None:
    for (deletion, a), per_seed in gaps.items():
        for s, g in enumerate(per_seed):
            _plant(root, env=env, features=features, estimator=estimator, deletion=deletion, alpha=a, seed=s,
                   gap=g, protocol="fixed-steps", policy={"dir": pol[0], "digest": pol[1], "algo": "ddpg"})


def test_claims_are_read_from_intervals_and_context_blind_cells_stay_apart(tmp_path) -> None:
    uses = _artifact(tmp_path / "art", 0.9)
    blind = _artifact(tmp_path / "art", 0.3)
    res = tmp_path / "res"
    helps = {("random", 1.0): [1.0, 1.0, 1.0, 1.0, 1.1], ("random", 0.5): [0.5, 0.6, 0.5, 0.4, 0.5]}
    # lstm and mlp-wide: deletion lowers the gap on the policy that uses the context
    _runs(res, "pendulum", ("g", "l"), uses, "lstm", {**helps, ("random", 0.8): [2.0] * 5,
                                                      ("stale", 0.8): [2.5, 2.6, 2.4, 2.7, 2.5]})
    _runs(res, "pendulum", ("g", "l"), uses, "mlp-wide", helps)
    # gru: one scoring seed each way
    _runs(res, "pendulum", ("g", "l"), uses, "gru", {("random", 1.0): [1.0] * 5,
                                                     ("random", 0.5): [0.5, 0.5, 0.5, 1.5, 0.5]})
    # on the context-blind policy deletion hurts the lstm badly: it must not enter the pooled claim
    _runs(res, "acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"), blind, "lstm",
          {("random", 1.0): [1.0] * 5, ("random", 0.5): [9.0, 9.1, 9.0, 9.2, 9.3]})
    es = load_results(res)
    split = seed_split(es)
    vois = paper.cell_value_of_information(es)
    shares = sorted(v["share_j_star_beats_default"] for v in vois.values())
    assert shares == [pytest.approx(0.3), pytest.approx(0.9)]
    held = held_out(es, split, "gap")
    ok = {c: paper.uses_context(v) for c, v in vois.items()}
    claims = {c.text: c for c in paper.deletion_claims(held, lambda c: ok[c] is not False)}
    lstm = claims["deletion (best alpha < 1) lowers the gap of lstm against alpha = 1"]
    assert lstm.label == paper.REPRODUCED and lstm.interval.n == 2 and lstm.interval.high < 0
    wide = claims["deletion (best alpha < 1) raises the gap of mlp-wide against alpha = 1"]
    assert wide.label == paper.CONTRADICTED  # the paper: 0.62 vs 0.57, deletion hurt the wide MLP
    gru = claims["deletion (best alpha < 1) lowers the gap of gru against alpha = 1"]
    assert gru.label == paper.NOT_DETECTABLE and gru.interval.low < 0 < gru.interval.high
    # the same claims with the blind cell pooled in would flip the lstm's verdict: the gate matters
    pooled_all = {c.text: c for c in paper.deletion_claims(held, lambda c: True)}
    assert pooled_all[lstm.text].label != paper.REPRODUCED
    strat = {c.text: c for c in paper.strategy_claims(strategy_diffs(es, "gap"), lambda c: ok[c] is not False)}
    stale = strat["stale deletion gives lstm a higher gap than random (alpha 0.8)"]
    assert stale.label == paper.REPRODUCED and stale.interval.n == 5 and stale.interval.mean == pytest.approx(0.54)
    # the report prints it: the blind cell last and marked, the claims with their verdicts
    build_report(res)
    md = (res / "tables.md").read_text()
    rows = [x for x in md.splitlines() if x.startswith("| ") and "| fixed-steps | " in x
            and ("J* beats default" not in x)]
    gap_rows = rows[:4]
    assert [r.split(" | ")[2] for r in gap_rows] == ["mlp-wide", "lstm", "gru", "lstm"]
    assert gap_rows[-1].startswith("| acrobot") and "30% (barely uses it: shown apart)" in gap_rows[-1]
    assert "| 1.24 ± 0.36 |" in gap_rows[1]  # the paper's pendulum (g,l) lstm cell beside ours
    # the held-out pools leave the blind cell out as well: the lstm pools one environment, not two
    # (the planted files carry no normalised gap, so only the paper's-gap pool has rows)
    for name in ("paper's gap", "normalised gap"):
        pool = md.split(f"### Pooled over environments ({name})")[1].split("###")[0]
        assert "left out of the pool (here: acrobot (LINK_MASS_1,LINK_LENGTH_1))" in pool
    pool = md.split("### Pooled over environments (paper's gap)")[1].split("###")[0]
    lstm_pool = next(x for x in pool.splitlines() if x.startswith("| fixed-steps | lstm |"))
    assert lstm_pool.split(" | ")[2:4] == ["1", "2"], lstm_pool
    # the alpha table (UP(lstm)) lists the blind cell last too, although "acrobot" sorts first
    alpha_part = md.split("### Alpha tuning, UP(lstm)")[1].split("###")[0]
    alpha_rows = [x for x in alpha_part.splitlines() if x.startswith("| ") and "| fixed-steps | " in x]
    assert len(alpha_rows) == 2 and alpha_rows[0].startswith("| pendulum") and alpha_rows[1].startswith("| acrobot")
    line = next(x for x in md.splitlines() if x.startswith(f"| {lstm.text} |"))
    assert line.endswith("| reproduced |") and "0.43 vs 0.50 (-0.07)" in line


def test_a_policy_whose_j_star_nears_zero_stays_out_of_the_papers_gap_claims_only(tmp_path) -> None:
    """The paper's gap divides by abs J*: where the policy's J* comes within 10 of 0 (LunarLander's
    shipped lander), that gap has no scale, so its cells are marked and left out of the averages
    and claims in the paper's gap, and pooled in the normalised gap's claims."""
    uses = _artifact(tmp_path / "art", 0.9)
    near_zero = _artifact(tmp_path / "art", 0.9, j_star_near_zero=True)
    res = tmp_path / "res"
    planted = {  # (env, features, policy): {alpha: (paper's gap per seed, normalised gap per seed)}
        ("pendulum", ("g", "l"), uses): {1.0: ([1.0, 1.0, 1.0, 1.0, 1.1], [0.5] * 5),
                                         0.5: ([0.5, 0.6, 0.5, 0.4, 0.5], [0.3, 0.3, 0.3, 0.25, 0.3])},
        # deletion raises the paper's gap tenfold here and lowers the normalised gap
        ("lunarlander", ("GRAVITY_X", "GRAVITY_Y"), near_zero): {
            1.0: ([10.0, 10.0, 10.0, 10.0, 10.5], [0.5] * 5), 0.5: ([90.0, 91.0, 90.0, 92.0, 93.0], [0.2] * 5)},
    }
    for (env, feats, pol), by_alpha in planted.items():
        for a, (gaps, norms) in by_alpha.items():
            for s, (g, n) in enumerate(zip(gaps, norms)):
                _plant(res, env=env, features=feats, estimator="lstm", alpha=a, seed=s, gap=g, protocol="fixed-steps",
                       policy={"dir": pol[0], "digest": pol[1], "algo": "ppo"},
                       normalised_gap={"mean": n, "std": 0.0, "per_set": [n] * 5})
    es = load_results(res)
    split = seed_split(es)
    vois = paper.cell_value_of_information(es)
    assert sorted(paper.paper_gap_scaled(v) for v in vois.values()) == [False, True]
    assert paper.near_zero_envs(vois) == ["lunarlander (GRAVITY_X,GRAVITY_Y)"]
    lstm = "deletion (best alpha < 1) lowers the gap of lstm against alpha = 1"
    gap_claim = {c.text: c for c in paper.deletion_claims(held_out(es, split, "gap"), paper.pooled_in(vois, "gap"))}[lstm]
    assert gap_claim.label == paper.REPRODUCED and gap_claim.interval.n == 2  # pendulum's two scoring seeds only
    ungated = {c.text: c for c in paper.deletion_claims(held_out(es, split, "gap"), lambda c: True)}[lstm]
    assert ungated.label != paper.REPRODUCED  # pooled in, the lander's paper's gap would swamp the verdict
    norm_claim = {c.text: c for c in paper.deletion_claims(held_out(es, split, "norm"), paper.pooled_in(vois, "norm"))}[lstm]
    assert norm_claim.label == paper.REPRODUCED and norm_claim.interval.n == 4  # both environments
    build_report(res)
    md = (res / "tables.md").read_text()
    row = next(x for x in md.splitlines() if x.startswith("| lunarlander (GRAVITY_X,GRAVITY_Y) · policy ")
               and "| fixed-steps | lstm |" in x)
    assert "| 90% (min abs J* 0.5: not averaged) |" in row
    effect = md.split("### Effect of deletion per estimator")[1].split("###")[0]
    assert next(x for x in effect.splitlines() if x.startswith("| fixed-steps | lstm |")).endswith("| pendulum |")
    for name, n_env in (("paper's gap", "1"), ("normalised gap", "2")):
        pool = md.split(f"### Pooled over environments ({name})")[1].split("###")[0]
        assert next(x for x in pool.splitlines() if x.startswith("| fixed-steps | lstm |")).split(" | ")[2] == n_env
    assert "of 0 (that gap divides by abs J*) (here: lunarlander (GRAVITY_X,GRAVITY_Y))." in md
    norm_part = md.split("### The paper's claims, checked in the normalised gap")[1].split("##")[0]
    line = next(x for x in norm_part.splitlines() if x.startswith(f"| {lstm} |"))
    assert "over 2 environment(s)" in line and line.endswith("| reproduced |"), line


def test_claims_never_pool_one_environment_across_training_protocols(tmp_path) -> None:
    """The same environment and seeds under two protocols are one environment, not two: each
    protocol gets its own claim, over its own pairs."""
    uses = _artifact(tmp_path / "art", 0.9)
    res = tmp_path / "res"
    for protocol in ("fixed-steps", "authors"):
        for (deletion, a), per_seed in {("random", 1.0): [1.0, 1.0, 1.0, 1.0, 1.1],
                                        ("random", 0.5): [0.5, 0.6, 0.5, 0.4, 0.5]}.items():
            for s, g in enumerate(per_seed):
                _plant(res, env="pendulum", features=("g", "l"), estimator="lstm", deletion=deletion, alpha=a, seed=s,
                       gap=g, protocol=protocol, policy={"dir": uses[0], "digest": uses[1], "algo": "ddpg"})
    es = load_results(res)
    held = held_out(es, seed_split(es), "gap")
    claims = {c.text: c for c in paper.deletion_claims(held, lambda c: True)}
    for protocol in ("authors", "fixed-steps"):
        c = claims[f"deletion (best alpha < 1) lowers the gap of lstm against alpha = 1 ({protocol})"]
        assert c.interval.n == 2 and c.ours.endswith("over 1 environment(s)"), c  # 2 scoring seeds, 1 env
    assert not any(t.endswith("against alpha = 1") for t in claims)  # no pooled claim across protocols
