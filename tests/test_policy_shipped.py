"""Every shipped universal policy loads and, told the true context, beats the default-context baseline
and a random policy on its evaluation sets."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forgetful.evaluate import default_baseline, random_returns, true_returns
from forgetful.policy import SHIPPED, UniversalPolicy, shipped_policy_dir
from forgetful.policy.shipped import shipped_policies

SHIPPED_NOW = shipped_policies()
ROOT = Path(__file__).resolve().parents[1]
# the lander shipped until 2026-12-24 (PPO 1.2M, unmirrored), which the scripts' tests below read
LANDER_1_2M = ROOT / "policy-attempts" / "lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m-shipped-before"


def test_every_listed_policy_is_shipped():
    for env, feats in SHIPPED:
        d = shipped_policy_dir(env, feats)
        assert (d / "policy.safetensors").stat().st_size < 5_000_000
        assert not any(p.suffix in (".zip", ".pkl", ".pt") for p in d.iterdir())


# Policies whose gain from the true context is too small for this check get a strict expected
# failure here, so the failure stays visible and a retrained policy that does gain turns it into a
# pass. Acrobot (PPO 5M, 256 x 256, attempt 3 of 3): on its 500 evaluation contexts J* beats the
# default context on 64% of them, by 2.5 return points on average (0.6% of the range J* - J_random);
# on this check's 50 fresh contexts x 2 episodes the default context scores -68.8 against J*'s
# -70.6. docs/policies.md says plainly that the context barely matters for Acrobot here.
NO_CONTEXT_GAIN: set[str] = {"acrobot-LINK_MASS_1+LINK_LENGTH_1"}


def _params(check_default: bool):
    out = []
    for env, feats, folder in SHIPPED_NOW:
        marks = ()
        if check_default and folder.name in NO_CONTEXT_GAIN:
            marks = (pytest.mark.xfail(strict=True, reason="policy gains nothing from the true context (see docs/policies.md)"),)
        out.append(pytest.param(env, feats, folder, id=folder.name, marks=marks))
    return out


def _load_checked(env, feats, folder):
    pol = UniversalPolicy.load(folder)
    assert pol.env == env and pol.features == feats
    assert "train-policy" in pol.manifest["command"]
    sets = pol.eval_sets()
    assert len(sets) == 5 and all(len(s) == 100 for s in sets)
    data = pol.j_star_data()
    assert pol.j_star().shape == (5, 100) and data["episodes"] == 10
    # a smaller fresh check: 10 contexts of every set, 2 episodes, other initial states than J*
    sub = np.concatenate([s.values[:10] for s in sets])
    return pol, data, sub


@pytest.mark.parametrize("env,feats,folder", _params(False))
def test_shipped_policy_beats_random(env, feats, folder):
    pol, data, sub = _load_checked(env, feats, folder)
    assert pol.j_star().mean() > np.mean(data["j_random"])
    true = true_returns(pol, sub, episodes=2, seed=11)
    rnd = random_returns(env, feats, sub, episodes=2, seed=11)
    assert true.mean() > rnd.mean(), (true.mean(), rnd.mean())


@pytest.mark.parametrize("env,feats,folder", _params(True))
def test_shipped_policy_beats_default_context(env, feats, folder):
    pol, data, sub = _load_checked(env, feats, folder)
    assert pol.j_star().mean() > np.mean(data["j_default"]), (pol.j_star().mean(), np.mean(data["j_default"]))
    true = true_returns(pol, sub, episodes=2, seed=11)
    dflt = default_baseline(pol, sub, episodes=2, seed=11)
    assert true.mean() > dflt.mean(), (true.mean(), dflt.mean())


# -- value of information and acceptance (issue 15) ---------------------------------------------------

def _own_value_of_information(data: dict) -> dict:
    """Recomputed here, independently of forgetful.policy.value, context by context."""
    js = [x for row in data["j_star"] for x in row]
    jd = [x for row in data["j_default"] for x in row]
    jr = [x for row in data["j_random"] for x in row]
    beats = sum(1 for a, b in zip(js, jd) if a > b) / len(js)
    gains = [(a - b) / (a - r) for a, b, r in zip(js, jd, jr) if a != r]
    return {"share_j_star_beats_default": beats, "mean_gain_over_default": sum(gains) / len(gains),
            "min_abs_j_star": min(abs(a) for a in js), "n_gain_undefined": len(js) - len(gains)}


@pytest.mark.parametrize("env,feats,folder", _params(False))
def test_stored_value_of_information_matches_its_tables(env, feats, folder):
    import json

    data = json.loads((folder / "j_star.json").read_text())
    stored = data["summary"]["value_of_information"]
    own = _own_value_of_information(data)
    assert len(data["j_star"]) == 5 and all(len(r) == 100 for r in data["j_star"])
    for k, v in own.items():
        assert stored[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k


# The issue's acceptance per shipped policy, and the level each shipped artifact measurably reaches
# today (docs/policies.md, "Value of information"). Thresholds the shipped artifact does not meet yet
# are strict expected failures: they stay visible, and a retrained policy that meets them turns the
# xfail into a failure that asks for this table to be updated.
ACCEPTANCE = {  # folder: (issue thresholds, met now?, the level tested as a regression floor)
    # J* mean >= 150 and the 85% share are met since 2026-12-24 (the mirrored lander); min |J*| >= 10 is not
    "lunarlander-GRAVITY_X+GRAVITY_Y": ({"min-share-beats-default": 0.85, "min-j-star-mean": 150, "min-abs-j-star": 10},
                                        False, {"min-share-beats-default": 0.92, "min-j-star-mean": 160,
                                                "min-abs-j-star": 0.69}),
    "pendulum-g+l": ({"min-share-beats-default": 0.85}, True, {"min-share-beats-default": 0.90}),
    # three attempts at the paper's budget missed 70%: docs/policies.md states the measured level
    # of the best (shipped) one as acrobot's threshold, as issue 15 allows
    "acrobot-LINK_MASS_1+LINK_LENGTH_1": ({"min-share-beats-default": 0.64}, True, {"min-share-beats-default": 0.64}),
    "mountaincar-gravity+force": ({"min-share-beats-default": 0.70}, True, {"min-share-beats-default": 0.85}),
    "pendulum-g": ({"min-share-beats-default": 0.70}, True, {"min-share-beats-default": 0.70}),
}


def _check(folder, thresholds: dict, *extra: str):
    from typer.testing import CliRunner

    from forgetful.cli import app

    args = ["policy", "check", str(folder), *extra]
    for k, v in thresholds.items():
        args += [f"--{k}", str(v)]
    return CliRunner().invoke(app, args)


def _acceptance_params(issue: bool):
    out = []
    for _, _, folder in SHIPPED_NOW:
        want, met, floor = ACCEPTANCE[folder.name]
        marks = () if (met or not issue) else (
            pytest.mark.xfail(strict=True, reason="acceptance of issue 15 not met yet (docs/policies.md)"),)
        out.append(pytest.param(folder, want if issue else floor, id=folder.name, marks=marks))
    return out


def test_every_shipped_policy_has_an_acceptance_row():
    assert {f.name for _, _, f in SHIPPED_NOW} == set(ACCEPTANCE)


@pytest.mark.parametrize("folder,thresholds", _acceptance_params(issue=True))
def test_policy_check_issue_acceptance(folder, thresholds):
    r = _check(folder, thresholds)
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize("folder,thresholds", _acceptance_params(issue=False))
def test_policy_check_measured_level(folder, thresholds):
    r = _check(folder, thresholds, "--json")
    assert r.exit_code == 0, r.output
    import json

    out = json.loads(r.stdout)
    assert out["recomputed"] is False and set(out["value_of_information"]) >= {
        "share_j_star_beats_default", "mean_gain_over_default", "min_abs_j_star"}


@pytest.mark.parametrize("env,feats,folder", _params(False))
def test_policy_check_gives_the_wilson_interval_of_the_share(env, feats, folder):
    """The share's 95% interval, recomputed here with the Wilson formula from the stored tables."""
    import json
    import math

    data = json.loads((folder / "j_star.json").read_text())
    n = sum(len(r) for r in data["j_star"])
    p = _own_value_of_information(data)["share_j_star_beats_default"]
    z = 1.959963984540054  # the normal's 97.5% quantile
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    r = _check(folder, {}, "--json")
    assert r.exit_code == 0, r.output
    lo, hi = json.loads(r.stdout)["share_j_star_beats_default_ci95"]
    assert (lo, hi) == (pytest.approx(centre - half, abs=1e-9), pytest.approx(centre + half, abs=1e-9))
    assert lo < p < hi
    text = _check(folder, {}).stdout
    assert f"95% interval (Wilson, over contexts): [{lo:.4g}, {hi:.4g}]" in text


def test_policy_check_recomputes_when_missing_and_fails_in_one_line(tmp_path):
    import json
    import shutil

    src = shipped_policy_dir("acrobot", ("LINK_MASS_1", "LINK_LENGTH_1"))
    data = json.loads((src / "j_star.json").read_text())
    stored = data["summary"].pop("value_of_information")
    shutil.copytree(src, tmp_path / "a")
    (tmp_path / "a" / "j_star.json").write_text(json.dumps(data))
    r = _check(tmp_path / "a", {}, "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["recomputed"] is True
    assert json.loads(r.stdout)["value_of_information"] == stored
    assert "value_of_information" not in json.loads((tmp_path / "a" / "j_star.json").read_text())["summary"]
    r = _check(tmp_path / "a", {"min-share-beats-default": 0.7, "min-abs-j-star": 10})
    assert r.exit_code == 1
    share = f"{stored['share_j_star_beats_default']:.4g}"  # the shipped acrobot policy's, under 0.7 (as printed)
    assert r.stderr.strip().splitlines() == [
        f"{tmp_path / 'a'} fails the acceptance: share_j_star_beats_default {share} < --min-share-beats-default 0.7"]
    assert f"share_j_star_beats_default: {share}" in r.stdout


def _fresh_sets_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("voi_fresh_sets", ROOT / "scripts" / "voi_fresh_sets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_voi_fresh_sets_script_plays_as_train_policy_did() -> None:
    """On the shipped Pendulum (g, l) policy's own first evaluation set, the script's play gives
    the stored J* and default-context returns (so its fresh sets are measured the same way)."""
    import json

    from forgetful.policy import UniversalPolicy

    folder = shipped_policy_dir("pendulum", ("g", "l"))
    stored = json.loads((folder / "j_star.json").read_text())
    pol = UniversalPolicy.load(folder)
    js, jd = _fresh_sets_script().play(pol, pol.eval_sets()[:1], stored["episodes"])
    # 1e-9 on the CPU that stored the tables (an Intel Xeon). Another CPU rounds the network's
    # float32 products differently in the last bit and the swing-up amplifies that on a few
    # contexts: on an AMD EPYC (2026-12-17) the median context agreed to 1.7e-9 relative and the
    # worst two of 100 to 3.7e-4. A wrong seed, context or episode count moves returns by percents.
    for played, table in ((js, stored["j_star"][0]), (jd, stored["j_default"][0])):
        rel = np.abs(np.ravel(played) - np.asarray(table)) / np.abs(np.asarray(table))
        assert np.median(rel) < 1e-6 and rel.max() < 1e-3, (np.median(rel), rel.max())


def test_voi_fresh_sets_script_reports_fresh_and_pooled_shares() -> None:
    import json

    folder = shipped_policy_dir("pendulum", ("g", "l"))
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "voi_fresh_sets.py"), str(folder), "--sets", "1",
                          "--episodes", "1"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    stored = json.loads((folder / "j_star.json").read_text())["summary"]["value_of_information"]
    assert out["fresh_sets"] == [105] and out["stored_sets"] == [100, 101, 102, 103, 104]
    assert out["stored"]["share"] == stored["share_j_star_beats_default"] and out["stored"]["contexts"] == 500
    assert out["fresh"]["contexts"] == 100 and out["pooled"]["contexts"] == 600
    assert out["pooled"]["share"] == pytest.approx((500 * out["stored"]["share"] + 100 * out["fresh"]["share"]) / 600)
    for k in ("stored", "fresh", "pooled"):
        lo, hi = out[k]["ci95"]
        assert 0 <= lo <= out[k]["share"] <= hi <= 1
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "voi_fresh_sets.py"), str(folder), "--first-seed",
                          "104"], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and bad.stderr.strip().splitlines()[-1].startswith("--first-seed 104 overlaps")


def test_voi_by_distance_script_agrees_with_the_stored_share() -> None:
    """scripts/voi_by_distance.py (docs/policies.md's Pendulum breakdown) on the shipped Pendulum
    (g, l) artifact: its share of contexts where J* beats the default equals the stored one, and
    its distance bands cover every context."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    folder = Path(__file__).resolve().parents[1] / "services" / "forgetful" / "policies" / "pendulum-g+l"
    script = Path(__file__).resolve().parents[1] / "scripts" / "voi_by_distance.py"
    out = json.loads(subprocess.run([sys.executable, str(script), str(folder)], capture_output=True, text=True,
                                    check=True, timeout=60).stdout)
    stored = json.loads((folder / "j_star.json").read_text())["summary"]["value_of_information"]
    assert out["contexts"] == stored["n_contexts"] == sum(b["contexts"] for b in out["bands"])
    assert out["beats"] == pytest.approx(stored["share_j_star_beats_default"])
    assert 0 < out["near_ties"] < 1 and 0 <= out["beats_outside_near_ties"] <= 1


def test_voi_by_feature_script_agrees_with_the_stored_summary() -> None:
    """scripts/voi_by_feature.py (docs/policies.md's LunarLander breakdown) on the 1.2M lander
    shipped until 2026-12-24: its bins cover every context, and pooled back they give the stored
    share, J* mean and the count of contexts with |J*| < 10; that lander's row of docs/policies.md's
    table is what the script prints."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    import numpy as np

    root = Path(__file__).resolve().parents[1]
    folder = LANDER_1_2M
    run = subprocess.run([sys.executable, str(root / "scripts" / "voi_by_feature.py"), "GRAVITY_X=-5,-3,-1,1,3,5",
                          str(folder)], capture_output=True, text=True, check=True, timeout=60)
    out = json.loads(run.stdout)
    data = json.loads((folder / "j_star.json").read_text())
    stored = data["summary"]["value_of_information"]
    bins = out["bins"]
    n = sum(b["contexts"] for b in bins)
    assert out["contexts"] == stored["n_contexts"] == n == 500
    assert sum(b["beats"] * b["contexts"] for b in bins) / n == pytest.approx(stored["share_j_star_beats_default"])
    js = np.concatenate([np.asarray(r, dtype=np.float64) for r in data["j_star"]])
    assert sum(b["j_star_mean"] * b["contexts"] for b in bins) / n == pytest.approx(js.mean())
    assert sum(b["abs_j_star_below_10"] for b in bins) == int((np.abs(js) < 10).sum())
    row = "| PPO 1.2M (shipped until 2026-12-24) | " + " | ".join(
        f"{b['j_star_mean']:.1f}, {'p10 ' if i == 0 else ''}{b['j_star_p10']:.1f}, "
        f"{'default ' if i == 0 else ''}{b['j_default_mean']:.1f}, {100 * b['beats']:.0f}%, {b['abs_j_star_below_10']}"
        for i, b in enumerate(bins)) + " |"
    assert row in (root / "docs" / "policies.md").read_text()
    bad = subprocess.run([sys.executable, str(root / "scripts" / "voi_by_feature.py"), "GRAVITY_Z=0,1",
                          str(folder)], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "GRAVITY_Z" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_lander_rest_probe_sets_the_real_lander_down_and_reports_its_outcome() -> None:
    """scripts/lander_rest_probe.py (docs/policies.md, "LunarLander: where the landers fail"): at
    the default gravity every set-down comes to rest on the pad (Box2D put the body to sleep, the
    environment ended the episode), under strong sideways gravity none does, and the outcome is the
    environment's own: the lander slid or went down, never a rest."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("lander_rest_probe", root / "scripts" / "lander_rest_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    assert probe.rest_found(0.0, -10.0) == len(probe.VARIANTS)
    assert probe.rest_found(5.0, -5.0) == 0
    kind, steps = probe.rest_outcome(5.0, -5.0)
    assert kind in ("slid out", "hull down") and 0 < steps < probe.STEPS
    kind, steps = probe.rest_outcome(0.0, -10.0)
    assert kind == "rest" and steps < probe.STEPS


def test_paired_policies_script_agrees_with_the_stored_tables() -> None:
    """scripts/paired_policies.py (docs/policies.md, "Warm starts from the 10M lander") on the 1.2M
    lander shipped until 2026-12-24 and its seed-1 twin: its figures are the stored tables' (each
    share is the stored summary's, the mean difference is that of the stored J* means, and the
    change in share is the discordant contexts' balance); artifacts of other evaluation contexts
    are refused with one line."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    script = str(root / "scripts" / "paired_policies.py")
    shipped = LANDER_1_2M
    seed1 = root / "policy-attempts" / "lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m-seed1"
    run = subprocess.run([sys.executable, script, str(shipped), str(seed1)], capture_output=True, text=True,
                         check=True, timeout=60)
    out = json.loads(run.stdout)
    a, b = (json.loads((d / "j_star.json").read_text())["summary"] for d in (shipped, seed1))
    assert out["contexts"] == 500
    assert out["share_before"] == round(a["value_of_information"]["share_j_star_beats_default"], 3)
    assert out["share_after"] == round(b["value_of_information"]["share_j_star_beats_default"], 3)
    assert out["j_star_difference"] == pytest.approx(b["j_star"] - a["j_star"], abs=0.01)
    assert out["ci95"][0] < out["j_star_difference"] < out["ci95"][1]
    assert (out["won_only_after"] - out["won_only_before"]) / 500 == pytest.approx(
        out["share_after"] - out["share_before"], abs=1e-3)
    assert 0 < out["mcnemar_p"] <= 1
    bad = subprocess.run([sys.executable, script, str(shipped), str(root / "services" / "forgetful" / "policies" /
                                                                     "pendulum-g+l")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "different evaluation contexts" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_near_zero_contexts_script_agrees_with_the_stored_tables() -> None:
    """scripts/near_zero_contexts.py (docs/policies.md, "LunarLander: where the landers fail") on the
    three 1.2M landers: each count of |J*| < 10 is the stored table's, the contexts below it for
    some lander are counted once, and every context it names as under 10 for all is so in each table;
    artifacts of other evaluation contexts are refused with one line."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    import numpy as np

    root = Path(__file__).resolve().parents[1]
    script = str(root / "scripts" / "near_zero_contexts.py")
    landers = [LANDER_1_2M,
               *(root / "policy-attempts" / f"lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m-seed{s}" for s in (1, 2))]
    run = subprocess.run([sys.executable, script, *map(str, landers)], capture_output=True, text=True, check=True,
                         timeout=60)
    out = json.loads(run.stdout)
    j = np.stack([np.ravel(json.loads((d / "j_star.json").read_text())["j_star"]) for d in landers])
    assert out["contexts"] == 500 and list(out["below"].values()) == [int(n) for n in (np.abs(j) < 10).sum(1)]
    assert out["below_for_any"] == int((np.abs(j) < 10).any(0).sum()) == sum(out["below_for_how_many"].values())
    assert max(out["below"].values()) <= out["below_for_any"] <= sum(out["below"].values())
    n_every = out["under_threshold_for_every"]
    assert n_every == len(out["those_contexts"]["best_j_star"]) > 0
    assert all(b <= 10 for b in out["those_contexts"]["best_j_star"])  # below 10, rounded to 0.1
    lo, hi = out["those_contexts"]["abs_feature_ranges"]["GRAVITY_X"]
    assert 0 <= lo <= hi <= 5
    looser = json.loads(subprocess.run([sys.executable, script, "--threshold", "50", *map(str, landers)],
                                       capture_output=True, text=True, check=True, timeout=60).stdout)
    assert looser["below_for_any"] >= out["below_for_any"] and looser["under_threshold_for_every"] >= n_every
    bad = subprocess.run([sys.executable, script, str(landers[0]),
                          str(root / "services" / "forgetful" / "policies" / "pendulum-g+l")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "different evaluation contexts" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
