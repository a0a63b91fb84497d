"""The ridge deletion analysis checked against brute force, and the digits experiment end to end.

Every closed form is compared with an independent computation: refits with per-point loss weights
(the deletion path), N explicit leave-one-out refits, and exact Gaussian expectations by a cubature
rule (the quantities are quadratics in the label noise, for which the rule is exact), so a wrong
exponent or sign in a formula fails these tests.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from forgetful.errors import ForgetfulError
from forgetful.theory import digits as G
from forgetful.theory import ridge as R


def _noise_points(n: int, sigma: float) -> list[np.ndarray]:
    """2N noise vectors +-sigma sqrt(N) e_k: their average of any quadratic q(n) is E q(n) for
    n ~ Normal(0, sigma^2 I), exactly (the first and second moments match, odd terms cancel)."""
    pts = []
    for k in range(n):
        e = np.zeros(n)
        e[k] = sigma * math.sqrt(n)
        pts += [e, -e]
    return pts


def _mean_path_loss(x, y, w_star, lam, t):
    """mean_i L(w_i(t)) by brute-force weighted refits (weight of point i = 1 - t)."""
    n = len(y)
    return np.mean([R.clean_test_loss(R.ridge_fit(x, y, lam, R.path_weights(n, i, t)), w_star) for i in range(n)])


def _fd_slope(x, y, w_star, lam, h=1e-4):
    return (_mean_path_loss(x, y, w_star, lam, h) - _mean_path_loss(x, y, w_star, lam, -h)) / (2 * h)


REGIMES = [(0.3, 0.5), (3.0, 0.5), (3.0, 20.0), (0.0, 5.0), (10.0, 80.0)]  # (sigma, lambda)


@pytest.mark.parametrize("sigma,lam", REGIMES)
def test_d_matches_finite_difference_along_deletion_path(sigma, lam):
    data = R.make_data(9, 3, radius=1.3, w_norm=0.8, seed=4)
    n = data.n
    y = data.labels(sigma, np.random.default_rng(1))
    # Realised sample: mean_i f_i'(0) = -(lam / N) D (Lemma 1), D from its definition.
    assert _fd_slope(data.x, y, data.w_star, lam) == pytest.approx(-lam / n * R.d_sample(data.x, y, data.w_star, lam),
                                                                   rel=1e-5, abs=1e-10)
    # The paper's closed form is the same derivative in expectation over the label noise.
    mean_y = data.x @ data.w_star
    fd = np.mean([_fd_slope(data.x, mean_y + e, data.w_star, lam) for e in _noise_points(n, sigma)])
    closed = -lam / n * R.d_closed_form(data.x, data.w_star, sigma, lam)
    assert fd == pytest.approx(closed, rel=1e-5, abs=1e-10)


def test_d_changes_sign_with_noise():
    """Noise makes deletion a descent direction (D > 0), clean labels make it an ascent one."""
    data = R.make_data(30, 4, seed=2)
    assert R.d_closed_form(data.x, data.w_star, 0.0, 10.0) < 0
    assert R.d_closed_form(data.x, data.w_star, 5.0, 10.0) > 0


def test_path_and_second_derivative_closed_forms():
    data = R.make_data(8, 3, seed=5)
    y = data.labels(1.5, np.random.default_rng(3))
    lam, n = 0.7, data.n
    for i in (0, 5):
        for t in (0.0, 0.4, 1.0):
            ref = R.ridge_fit(data.x, y, lam, R.path_weights(n, i, t))
            np.testing.assert_allclose(R.path_point(data.x, y, lam, i, t), ref, rtol=1e-9, atol=1e-12)
    ts = np.array([0.1, 0.5, 0.9])
    f2 = R.path_second_derivatives(data.x, y, data.w_star, lam, ts)
    h = 1e-3
    for i in (1, 6):
        f = lambda t: R.clean_test_loss(R.ridge_fit(data.x, y, lam, R.path_weights(n, i, t)), data.w_star)  # noqa: E731
        fd = np.array([(f(t + h) - 2 * f(t) + f(t - h)) / h ** 2 for t in ts])
        np.testing.assert_allclose(f2[i], fd, rtol=1e-4, atol=1e-8)


@pytest.mark.parametrize("sigma,lam", REGIMES)
def test_exact_loo_change_matches_brute_force_refits(sigma, lam):
    data = R.make_data(11, 4, seed=7)
    y = data.labels(sigma, np.random.default_rng(2))
    exact = R.loo_change(data.x, y, data.w_star, lam)
    assert exact == pytest.approx(R.brute_force_loo_change(data.x, y, data.w_star, lam), rel=1e-8, abs=1e-13)
    # Per point, too.
    base = R.clean_test_loss(R.ridge_fit(data.x, y, lam), data.w_star)
    per = [R.clean_test_loss(R.ridge_fit(np.delete(data.x, i, 0), np.delete(y, i), lam), data.w_star) - base
           for i in range(data.n)]
    np.testing.assert_allclose(R.loo_changes(data.x, y, data.w_star, lam), per, rtol=1e-8, atol=1e-13)
    # The closed-form noise expectation against the exact cubature over brute-force refits.
    mean_y = data.x @ data.w_star
    cub = np.mean([R.brute_force_loo_change(data.x, mean_y + e, data.w_star, lam)
                   for e in _noise_points(data.n, sigma)])
    assert R.expected_loo_change(data.x, data.w_star, sigma, lam) == pytest.approx(cub, rel=1e-7, abs=1e-12)
    ne = R.noise_expectation(data.x, data.w_star, lam)
    cub_loss = np.mean([R.clean_test_loss(R.ridge_fit(data.x, mean_y + e, lam), data.w_star)
                        for e in _noise_points(data.n, sigma)])
    assert ne.loss(sigma) == pytest.approx(cub_loss, rel=1e-9)


def test_corollary_example_constant():
    c = R.corollary_constant(0.05, 0.1, 0.05)
    assert round(c, 2) == 0.44
    assert c == pytest.approx(2 * 0.95 / 1.05 ** 3 - 1.2, rel=1e-12)
    assert R.corollary_constant(0.5, 0.5, 0.5) < 0  # constants that fail the condition


def _corollary_problem():
    """N = 20 points in d = 50 (mu_max small), lambda = 80 R^2, SNR = 1e-4: inside the corollary."""
    data = R.make_data(20, 50, radius=1.0, w_norm=1.0, seed=11)
    return data, 80.0, data.sigma_for_snr(1e-4)


def test_corollary_regime_deletion_lowers_expected_test_loss():
    data, lam, sigma = _corollary_problem()
    mu_max = float(np.linalg.eigvalsh(data.x.T @ data.x)[-1])
    cor = R.corollary_conditions(mu_max, data.radius, 1e-4, lam, 0.05, 0.1, 0.05)
    assert cor.holds, cor
    thm = R.theorem_condition(data.x, data.w_star, data.radius, sigma, lam)
    assert thm.holds  # the corollary is sufficient for the theorem
    change = R.expected_loo_change(data.x, data.w_star, sigma, lam)
    loss = R.noise_expectation(data.x, data.w_star, lam).loss(sigma)
    assert change < 0 and -change / loss > 1e-3  # a visible relative drop, not rounding
    assert change <= -thm.lam_d / data.n + thm.c / 2  # and at least as large as Theorem 1 promises
    # Measured: brute-force deletion on independent noise draws, mean change 5 standard errors below 0.
    rng = np.random.default_rng(0)
    draws = np.array([R.brute_force_loo_change(data.x, data.labels(sigma, rng), data.w_star, lam)
                      for _ in range(300)])
    se = draws.std(ddof=1) / math.sqrt(len(draws))
    assert draws.mean() < -5 * se
    assert draws.mean() == pytest.approx(change, abs=4 * se)


@pytest.mark.parametrize("lam", [0.01, 1.0, 80.0, 1e4])
def test_noiseless_deletion_does_not_help(lam):
    data, _, _ = _corollary_problem()
    y = data.x @ data.w_star
    assert R.brute_force_loo_change(data.x, y, data.w_star, lam) > 0
    assert R.expected_loo_change(data.x, data.w_star, 0.0, lam) > 0
    assert R.d_closed_form(data.x, data.w_star, 0.0, lam) < 0
    assert not R.theorem_condition(data.x, data.w_star, data.radius, 0.0, lam).holds


def test_map_sufficient_regions_lie_inside_measured_region():
    cfg = R.RidgeConfig(n=40, d=8, seed=3, lam_grid=R.grid(1e-1, 1e4, 16, "lambda"),
                        snr_grid=R.grid(1e-6, 10, 16, "SNR"))
    m = R.ridge_map(cfg)
    s = m.summary()
    assert 0 < s["measured_helps"] < s["cells"]
    assert s["theorem_cells"] > 0 and s["corollary_cells"] > 0
    assert s["theorem_cells_not_helping"] == 0
    assert s["corollary_cells_outside_theorem"] == 0
    assert s["c_bound_fails_in_theorem_region"] == 0  # the paper's C bounds the expected curvature there
    assert s["first_order_wrong_sign"] > 0  # D > 0 alone is not enough: the curvature term matters
    # Spot-check one cell of the map against the point function.
    a, b = 10, 3
    sig = math.sqrt(cfg.radius ** 2 * cfg.w_norm ** 2 / m.snr_grid[b])
    data = R.make_data(cfg.n, cfg.d, seed=cfg.seed)
    assert m.change[a, b] == pytest.approx(R.expected_loo_change(data.x, data.w_star, sig, m.lam_grid[a]), rel=1e-9)


def test_bad_settings_name_the_value():
    with pytest.raises(ForgetfulError, match="lam = -1"):
        R.RidgeConfig(lam=-1.0)
    with pytest.raises(ForgetfulError, match="SNR range"):
        R.grid(10, 1, 5, "SNR")
    with pytest.raises(ForgetfulError, match="k2"):
        R.corollary_conditions(1.0, 1.0, 0.1, 10.0, 0.05, 0.0, 0.05)


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "forgetful.cli", "theory", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_cli_ridge_json_tiny(tmp_path):
    out = _cli("ridge", "--n", "12", "--d", "3", "--sigma", "2", "--lambda", "5", "--lambda-points", "4",
               "--snr-points", "3", "--json", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert set(res) >= {"theorem", "corollary", "expected", "realised", "map_summary", "c_check"}
    assert res["corollary"]["constant"] == pytest.approx(R.corollary_constant(0.05, 0.1, 0.05))
    assert res["map_summary"]["cells"] == 12
    saved = json.loads((tmp_path / "ridge_map.json").read_text())
    assert np.asarray(saved["map"]["change"]).shape == (4, 3)
    assert (tmp_path / "ridge_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_ridge_bad_input_is_one_line():
    out = _cli("ridge", "--n", "1", "--json")
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "n = 1" in out.stderr


def test_digits_end_to_end_tiny(tmp_path):
    cfg = G.DigitsConfig(seeds=(0, 1), weight_decays=(0.0, 0.01), dropouts=(0.5,), steps=40, hidden=16)
    res = G.run_digits(cfg)
    assert [(r["regulariser"], r["strength"]) for r in res["rows"]] == G.settings(cfg)
    sz = res["sizes"]
    assert sz["excluded"] == round(0.05 * sz["train"]) and sz["train_excluded"] == sz["train"] - sz["excluded"]
    for r in res["rows"]:
        assert r["seeds"] == 2
        assert r["full_acc_mean"] > 0.9  # 0 vs 1 is learnt even in 40 steps
        assert r["acc_diff_mean"] == pytest.approx(r["excluded_acc_mean"] - r["full_acc_mean"])
    # Deterministic given the seed: one pair rerun alone reproduces its values exactly.
    again = G.run_digits(G.DigitsConfig(seeds=(1,), weight_decays=(0.01,), dropouts=(), steps=40, hidden=16))
    for k, v in again["per_seed"]["weight_decay=0.01"].items():
        assert v == [res["per_seed"]["weight_decay=0.01"][k][1]]
    paths = G.write_digits(res, tmp_path)
    md = (tmp_path / "digits_exclusion.md").read_text()
    assert md == G.digits_table_markdown(json.loads((tmp_path / "digits_exclusion.json").read_text()))
    assert md.count("\n| weight decay |") == 2 and md.count("\n| dropout |") == 1
    assert open(paths["png"], "rb").read(4) == b"\x89PNG"


def test_digits_cli_tiny(tmp_path):
    out = _cli("digits", "--out", str(tmp_path), "--seeds", "1", "--steps", "10", "--hidden", "8",
               "--weight-decays", "0", "--dropouts", "")
    assert out.returncode == 0, out.stderr
    assert "| weight decay | 0 |" in out.stdout
    assert (tmp_path / "digits_exclusion.png").exists()
    bad = _cli("digits", "--out", str(tmp_path), "--test-classes", "0,7")
    assert bad.returncode == 2 and "test_classes" in bad.stderr


def test_digits_bad_config():
    with pytest.raises(ForgetfulError, match="test_classes"):
        G.DigitsConfig(test_classes=(3,))
    with pytest.raises(ForgetfulError, match="dropouts"):
        G.DigitsConfig(dropouts=(1.0,))
    with pytest.raises(ForgetfulError, match="rows"):
        G.digits_table_markdown({})


def test_expected_second_derivative_matches_cubature():
    data = R.make_data(9, 3, seed=8)
    sigma, lam = 2.5, 4.0
    ts = np.array([0.0, 0.3, 1.0])
    mean_y = data.x @ data.w_star
    cub = np.mean([R.path_second_derivatives(data.x, mean_y + e, data.w_star, lam, ts).mean(axis=0)
                   for e in _noise_points(data.n, sigma)], axis=0)
    got = R.noise_expectation(data.x, data.w_star, lam).second_derivative(sigma, ts)
    np.testing.assert_allclose(got, cub, rtol=1e-8)
    # Taylor with integral remainder reproduces the exact expected change.
    tt = np.linspace(0, 1, 20001)
    f2 = R.noise_expectation(data.x, data.w_star, lam).second_derivative(sigma, tt)
    remainder = np.trapezoid((1 - tt) * f2, tt)
    first = -lam / data.n * R.d_closed_form(data.x, data.w_star, sigma, lam)
    assert first + remainder == pytest.approx(R.expected_loo_change(data.x, data.w_star, sigma, lam), rel=1e-5)


def test_points_table_markdown_rows():
    cfg = R.RidgeConfig(n=30, d=5, seed=1)
    md = R.points_table_markdown(cfg, [(1.0, 1e-2), (500.0, 1e-5)])
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert len(rows) == 2 and rows[0].startswith("| 1 | 0.01 |")
