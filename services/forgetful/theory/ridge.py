"""Deleting one training point in ridge regression: the paper's Section VI, computed exactly.

Setup (the paper's, with its notation). Training features ``x_i`` (rows of ``x``, shape (N, d)) lie on
the sphere of radius ``R``; training labels are noisy, ``y_i = w*^T x_i + n_i`` with
``n_i ~ Normal(0, sigma^2)``; test labels are clean and test features have ``E[x x^T] = I``, so the test
loss of a parameter is exactly ``L(w) = ||w - w*||^2``. The training objective is

    F_S(w) = sum_i (w^T x_i - y_i)^2 + lam * ||w||^2,    w_hat = argmin F_S = A^{-1} X y,

with ``M = X X^T = x^T x`` (d x d), ``A = M + lam I`` and ``SNR = R^2 ||w*||^2 / sigma^2``.

Deletion path (the object the theorem differentiates along). For a point ``i`` and ``t in [0, 1]``,

    F_{S,t,i}(w) = F_S(w) - t * (w^T x_i - y_i)^2,      w_i(t) = argmin F_{S,t,i},   f_i(t) = L(w_i(t)),

i.e. the weight of point ``i`` in the loss goes from 1 (t = 0, the full fit) to 0 (t = 1, the point
deleted: ``w_i(1) = w_hat_{-i}``). For ridge the path is closed form (Sherman-Morrison):
``w_i(t) = w_hat - s_i(t) v_i`` with ``v_i = A^{-1} x_i e_i``, ``e_i = y_i - x_i^T w_hat`` (the training
residual), ``h_i = x_i^T A^{-1} x_i`` (the hat-matrix leverage, ``0 <= h_i < 1``) and
``s_i(t) = t / (1 - t h_i)``. Hence every leave-one-out fit comes from one factorisation, no N refits.

Quantities:
- ``D`` of Theorem 1 for a realised sample, ``grad L(w_hat)^T H_0^{-1} (-1/lam sum_i grad l(w_hat; z_i))``
  with ``H_0 = 2A`` (:func:`d_sample`); it satisfies ``mean_i f_i'(0) = -(lam / N) D`` exactly.
- The paper's closed form ``D = 2 sum_j mu_j (sigma^2 - lam w~_j^2) / (mu_j + lam)^3`` (:func:`d_closed_form`)
  with ``M = U diag(mu) U^T`` and ``w~ = U^T w*``. It is *not* the realised ``D``: it equals the expectation
  of :func:`d_sample` over the training-label noise, features held fixed. That is how this module
  reads the paper's ridge specialisation: every ridge statement is in expectation over label noise,
  conditional on the features.
- The paper's ``C`` (its eq. for ridge, taken as printed; its derivation is omitted in the paper)
  (:func:`c_closed_form`), Theorem 1's condition ``lam D > C N / 2`` (:func:`theorem_condition`) and
  the corollary's conditions on ``k1, k2, k3`` (:func:`corollary_conditions`).
- The exact change of the test loss on deleting one point chosen uniformly,
  ``E_i[L(w_hat_{-i})] - L(w_hat)``, for a realised sample (:func:`loo_change`) and in expectation over
  the label noise (:func:`expected_loo_change`, closed form: the change is a quadratic in the noise).
- A map over ``(lam, SNR)`` of where deleting one point helps, with the theorem's and the
  corollary's sufficient regions over it (:func:`ridge_map`, :func:`plot_map`).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import ForgetfulError


class TheoryError(ForgetfulError):
    """A bad setting for the ridge analysis (the message names the value and the valid range)."""


# ----------------------------------------------------------------------------------------------
# configuration and data


@dataclass(frozen=True)
class RidgeConfig:
    """One ridge-regression deletion analysis: the problem, the point studied, and the map's grid."""

    n: int = 200
    """Number of training points N (>= 2)."""
    d: int = 20
    """Feature dimension d (>= 1)."""
    radius: float = 1.0
    """R: every training feature vector has norm exactly R (> 0)."""
    w_norm: float = 1.0
    """||w*||: the true parameter is a random direction scaled to this norm (> 0)."""
    sigma: float = 3.0
    """Training-label noise standard deviation at the studied point (>= 0)."""
    lam: float = 100.0
    """Regularisation strength lambda at the studied point (> 0)."""
    seed: int = 0
    """Seeds the features, w* and the one realised noise draw; everything else is exact."""
    k1: float = 0.05
    """Corollary constant k1 (> 0)."""
    k2: float = 0.1
    """Corollary constant k2 (> 0)."""
    k3: float = 0.05
    """Corollary constant k3 (> 0)."""
    lam_grid: tuple[float, ...] = tuple(float(v) for v in np.logspace(-2, 4, 49))
    """lambda values of the map (each > 0), any order; stored sorted."""
    snr_grid: tuple[float, ...] = tuple(float(v) for v in np.logspace(-5, 2, 57))
    """SNR values of the map (each > 0); sigma^2 = R^2 ||w*||^2 / SNR."""

    def __post_init__(self) -> None:
        def bad(name: str, value, rule: str) -> TheoryError:
            return TheoryError(f"{name} = {value!r} is invalid: {rule}")

        if not isinstance(self.n, numbers.Integral) or self.n < 2:
            raise bad("n", self.n, "the number of training points must be an integer >= 2")
        if not isinstance(self.d, numbers.Integral) or self.d < 1:
            raise bad("d", self.d, "the dimension must be an integer >= 1")
        for name in ("radius", "w_norm", "lam", "k1", "k2", "k3"):
            v = getattr(self, name)
            if not (isinstance(v, numbers.Real) and math.isfinite(v) and v > 0):
                raise bad(name, v, "must be a finite number > 0")
        if not (math.isfinite(self.sigma) and self.sigma >= 0):
            raise bad("sigma", self.sigma, "the noise standard deviation must be a finite number >= 0")
        for name in ("lam_grid", "snr_grid"):
            g = getattr(self, name)
            if len(g) < 1 or not all(math.isfinite(v) and v > 0 for v in g):
                raise bad(name, g, "needs at least one value, every value finite and > 0")
            object.__setattr__(self, name, tuple(sorted(float(v) for v in g)))

    @property
    def snr(self) -> float:
        """SNR of the studied point (inf when sigma = 0)."""
        s2 = self.sigma ** 2
        return math.inf if s2 == 0 else self.radius ** 2 * self.w_norm ** 2 / s2


@dataclass(frozen=True)
class RidgeData:
    """Fixed features and true parameter; the label noise is drawn separately (or integrated out).

    Invariants: ``x`` is (N, d) with every row of norm ``radius``; ``||w_star|| = w_norm``.
    """

    x: np.ndarray
    w_star: np.ndarray
    radius: float

    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    @property
    def d(self) -> int:
        return int(self.x.shape[1])

    def sigma_for_snr(self, snr: float) -> float:
        return math.sqrt(self.radius ** 2 * float(self.w_star @ self.w_star) / snr)

    def labels(self, sigma: float, rng: np.random.Generator) -> np.ndarray:
        """Noisy training labels ``x w* + sigma * Normal(0, 1)``."""
        return self.x @ self.w_star + sigma * rng.standard_normal(self.n)


def make_data(n: int, d: int, radius: float = 1.0, w_norm: float = 1.0, seed: int = 0) -> RidgeData:
    """Features uniform on the sphere of radius ``radius`` and ``w*`` a uniform direction of norm ``w_norm``."""
    RidgeConfig(n=n, d=d, radius=radius, w_norm=w_norm)  # validation only
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, d))
    x *= radius / np.linalg.norm(x, axis=1, keepdims=True)
    w = rng.standard_normal(d)
    w *= w_norm / np.linalg.norm(w)
    return RidgeData(x=x, w_star=w, radius=float(radius))


# ----------------------------------------------------------------------------------------------
# fits, the deletion path, and the test loss


def clean_test_loss(w: np.ndarray, w_star: np.ndarray) -> float:
    """``L(w) = E_test[(w^T x - w*^T x)^2] = ||w - w*||^2`` (clean labels, ``E[x x^T] = I``)."""
    r = np.asarray(w) - np.asarray(w_star)
    return float(r @ r)


def ridge_fit(x: np.ndarray, y: np.ndarray, lam: float, weights: np.ndarray | None = None) -> np.ndarray:
    """``argmin_w sum_i c_i (w^T x_i - y_i)^2 + lam ||w||^2`` by a direct solve (``c_i = 1`` by default).

    This is the brute-force reference: the closed forms below never call it.
    """
    c = np.ones(len(y)) if weights is None else np.asarray(weights, dtype=float)
    a = (x * c[:, None]).T @ x + lam * np.eye(x.shape[1])
    return np.linalg.solve(a, x.T @ (c * y))


def path_weights(n: int, i: int, t: float) -> np.ndarray:
    """Per-point loss weights of ``F_{S,t,i}``: 1 everywhere except ``1 - t`` on point ``i``."""
    c = np.ones(n)
    c[i] = 1.0 - t
    return c


@dataclass(frozen=True)
class _Fit:
    """One factorisation of ``A = M + lam I`` and what every leave-one-out quantity is built from."""

    w_hat: np.ndarray   # (d,)
    z: np.ndarray       # (N, d): rows A^{-1} x_i
    h: np.ndarray       # (N,): leverages x_i^T A^{-1} x_i
    e: np.ndarray       # (N,): residuals y_i - x_i^T w_hat


def _fit(x: np.ndarray, y: np.ndarray, lam: float) -> _Fit:
    a = x.T @ x + lam * np.eye(x.shape[1])
    chol = np.linalg.cholesky(a)
    solve = lambda b: np.linalg.solve(chol.T, np.linalg.solve(chol, b))  # noqa: E731
    w_hat = solve(x.T @ y)
    z = solve(x.T).T
    h = np.einsum("ij,ij->i", x, z)
    return _Fit(w_hat=w_hat, z=z, h=h, e=y - x @ w_hat)


def path_point(x: np.ndarray, y: np.ndarray, lam: float, i: int, t: float) -> np.ndarray:
    """``w_i(t)`` on the deletion path, closed form: ``w_hat - t/(1 - t h_i) * A^{-1} x_i e_i``."""
    f = _fit(x, y, lam)
    s = t / (1.0 - t * f.h[i])
    return f.w_hat - s * f.z[i] * f.e[i]


def loo_changes(x: np.ndarray, y: np.ndarray, w_star: np.ndarray, lam: float) -> np.ndarray:
    """Exact ``L(w_hat_{-i}) - L(w_hat)`` for every ``i`` from one factorisation (no refits).

    With ``delta = w_hat - w*``, ``v_i = A^{-1} x_i e_i`` and ``s_i = 1/(1 - h_i)`` the deleted fit is
    ``w_hat - s_i v_i``, so the change is ``-2 s_i delta^T v_i + s_i^2 ||v_i||^2``.
    """
    f = _fit(x, y, lam)
    delta = f.w_hat - w_star
    s = 1.0 / (1.0 - f.h)
    return -2.0 * s * (f.z @ delta) * f.e + s ** 2 * np.einsum("ij,ij->i", f.z, f.z) * f.e ** 2


def loo_change(x: np.ndarray, y: np.ndarray, w_star: np.ndarray, lam: float) -> float:
    """``E_{i ~ U[N]}[L(w_hat_{-i})] - L(w_hat)`` for the realised sample (negative: deletion helps)."""
    return float(loo_changes(x, y, w_star, lam).mean())


def brute_force_loo_change(x: np.ndarray, y: np.ndarray, w_star: np.ndarray, lam: float) -> float:
    """The same quantity by N + 1 refits (reference for tests; O(N) solves)."""
    base = clean_test_loss(ridge_fit(x, y, lam), w_star)
    keep = np.ones(len(y), dtype=bool)
    out = []
    for i in range(len(y)):
        keep[i] = False
        out.append(clean_test_loss(ridge_fit(x[keep], y[keep], lam), w_star) - base)
        keep[i] = True
    return float(np.mean(out))


def path_second_derivatives(x: np.ndarray, y: np.ndarray, w_star: np.ndarray, lam: float,
                            t: np.ndarray) -> np.ndarray:
    """Exact ``f_i''(t)`` for every point ``i`` (rows) at the times ``t`` (columns).

    ``f_i(t) = ||delta - s(t) v_i||^2`` with ``s = t/(1-th)``, ``s' = 1/(1-th)^2``, ``s'' = 2h/(1-th)^3``:
    ``f'' = -2 s'' delta^T v + 2 (s'^2 + s s'') ||v||^2``. Lemma 2 of the paper bounds ``|f_i''|`` by C.
    """
    f = _fit(x, y, lam)
    delta = f.w_hat - w_star
    dv = ((f.z @ delta) * f.e)[:, None]
    vv = (np.einsum("ij,ij->i", f.z, f.z) * f.e ** 2)[:, None]
    h = f.h[:, None]
    t = np.asarray(t, dtype=float)[None, :]
    q = 1.0 - t * h
    s, s1, s2 = t / q, 1.0 / q ** 2, 2.0 * h / q ** 3
    return -2.0 * s2 * dv + 2.0 * (s1 ** 2 + s * s2) * vv


# ----------------------------------------------------------------------------------------------
# Theorem 1 and the corollary


def d_sample(x: np.ndarray, y: np.ndarray, w_star: np.ndarray, lam: float) -> float:
    """Theorem 1's ``D`` for the realised sample, straight from its definition.

    ``grad L(w) = 2 (w - w*)``, ``grad l(w; z_i) = 2 (w^T x_i - y_i) x_i``, ``H_0 = 2 (M + lam I)``.
    Invariant (Lemma 1): ``mean_i f_i'(0) = -(lam / N) * D``.
    """
    w_hat = ridge_fit(x, y, lam)
    grad_l = 2.0 * (x @ w_hat - y)[:, None] * x
    h0 = 2.0 * (x.T @ x + lam * np.eye(x.shape[1]))
    return float(2.0 * (w_hat - w_star) @ np.linalg.solve(h0, -grad_l.sum(axis=0) / lam))


def _spectrum(x: np.ndarray, w_star: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``mu`` (eigenvalues of M, ascending, clipped at 0), ``U`` and ``w~ = U^T w*``."""
    mu, u = np.linalg.eigh(x.T @ x)
    return np.clip(mu, 0.0, None), u, u.T @ w_star


def d_closed_form(x: np.ndarray, w_star: np.ndarray, sigma: float, lam: float) -> float:
    """The paper's ``D = 2 sum_j mu_j (sigma^2 - lam w~_j^2) / (mu_j + lam)^3``.

    Equals ``E_noise[d_sample(x, y, w*, lam)]`` with the features fixed (checked in the tests).
    """
    mu, _, wt = _spectrum(x, w_star)
    return float(2.0 * np.sum(mu * (sigma ** 2 - lam * wt ** 2) / (mu + lam) ** 3))


def c_closed_form(radius: float, w_norm: float, sigma: float, lam: float) -> float:
    """The paper's ridge ``C = 2 [3 R^4 ||w*||^2 / lam^2 + sigma^2 (R^2/lam^2 + 19/4 R^4/lam^3 + 3/4 R^6/lam^4)]``."""
    r2, s2 = radius ** 2, sigma ** 2
    return 2.0 * (3.0 * r2 ** 2 * w_norm ** 2 / lam ** 2
                  + s2 * (r2 / lam ** 2 + 4.75 * r2 ** 2 / lam ** 3 + 0.75 * r2 ** 3 / lam ** 4))


@dataclass(frozen=True)
class TheoremCheck:
    """Theorem 1 at one point: ``holds`` iff ``lam_d > c_n_half`` (then deletion provably helps)."""

    d: float
    c: float
    lam_d: float
    c_n_half: float
    holds: bool


def theorem_condition(x: np.ndarray, w_star: np.ndarray, radius: float, sigma: float, lam: float) -> TheoremCheck:
    """``lam * D > C * N / 2`` with the paper's ridge closed forms of ``D`` and ``C``."""
    d = d_closed_form(x, w_star, sigma, lam)
    c = c_closed_form(radius, float(np.linalg.norm(w_star)), sigma, lam)
    n = x.shape[0]
    return TheoremCheck(d=d, c=c, lam_d=lam * d, c_n_half=c * n / 2.0, holds=bool(lam * d > c * n / 2.0))


def corollary_constant(k1: float, k2: float, k3: float) -> float:
    """``2 (1 - k3) / (1 + k1)^3 - (1 + 2 k2)``; the corollary needs it > 0 (0.441 at 0.05, 0.1, 0.05)."""
    return 2.0 * (1.0 - k3) / (1.0 + k1) ** 3 - (1.0 + 2.0 * k2)


@dataclass(frozen=True)
class CorollaryCheck:
    """The corollary's three conditions at one point; ``holds`` iff all three do.

    ``lam_over_r2_lower < lam / R^2 < lam_over_r2_upper`` is the lambda range (eq. lambda range),
    ``snr < snr_upper`` the SNR condition, ``constant > 0`` the condition on k1, k2, k3.
    """

    constant: float
    constant_positive: bool
    lam_over_r2: float
    lam_over_r2_lower: float
    lam_over_r2_upper: float
    lambda_in_range: bool
    snr: float
    snr_upper: float
    snr_ok: bool
    holds: bool


def corollary_conditions(mu_max: float, radius: float, snr: float, lam: float,
                         k1: float, k2: float, k3: float) -> CorollaryCheck:
    """The corollary: ``max{mu_max/(k1 R^2), 19/(4 k2), sqrt(3/(4 k2))} < lam/R^2 < k3/SNR`` and
    ``SNR < constant / 3`` with ``constant = corollary_constant(k1, k2, k3) > 0``."""
    for name, v in (("k1", k1), ("k2", k2), ("k3", k3)):
        if not v > 0:
            raise TheoryError(f"{name} = {v!r} is invalid: the corollary's constants must be > 0")
    const = corollary_constant(k1, k2, k3)
    r2 = radius ** 2
    lower = max(mu_max / (k1 * r2), 19.0 / (4.0 * k2), math.sqrt(3.0 / (4.0 * k2)))
    upper = math.inf if snr == 0 else k3 / snr
    lr = lam / r2
    in_range = lower < lr < upper
    snr_ok = snr < const / 3.0
    return CorollaryCheck(constant=const, constant_positive=const > 0, lam_over_r2=lr,
                          lam_over_r2_lower=lower, lam_over_r2_upper=upper, lambda_in_range=in_range,
                          snr=snr, snr_upper=const / 3.0, snr_ok=snr_ok,
                          holds=bool(const > 0 and in_range and snr_ok))


# ----------------------------------------------------------------------------------------------
# exact expectations over the label noise


@dataclass(frozen=True)
class NoiseExpectation:
    """Noise-expected quantities at one lambda, each as ``a + sigma^2 * b`` (features fixed).

    ``change_*``: ``E_noise E_i[L(w_hat_{-i})] - E_noise L(w_hat)``; ``loss_*``: ``E_noise L(w_hat)``.
    Per point ``i`` (arrays): ``h`` the leverage, ``E[delta^T v_i] = dv_0 + sigma^2 dv_1`` and
    ``E[||v_i||^2] = vv_0 + sigma^2 vv_1`` (``v_i = A^{-1} x_i e_i``, ``delta = w_hat - w*``).
    """

    lam: float
    change_0: float
    change_1: float
    loss_0: float
    loss_1: float
    h: np.ndarray
    dv_0: np.ndarray
    dv_1: np.ndarray
    vv_0: np.ndarray
    vv_1: np.ndarray

    def change(self, sigma: float) -> float:
        return self.change_0 + sigma ** 2 * self.change_1

    def loss(self, sigma: float) -> float:
        return self.loss_0 + sigma ** 2 * self.loss_1

    def second_derivative(self, sigma: float, t: np.ndarray) -> np.ndarray:
        """``E_noise mean_i f_i''(t)`` at the times ``t``: what the remainder of Theorem 1's Taylor step
        averages (``E Delta = -(lam/N) D + int_0^1 (1 - t) E mean_i f_i''(t) dt``)."""
        t = np.asarray(t, dtype=float)[None, :]
        h = self.h[:, None]
        dv = (self.dv_0 + sigma ** 2 * self.dv_1)[:, None]
        vv = (self.vv_0 + sigma ** 2 * self.vv_1)[:, None]
        q = 1.0 - t * h
        s, s1, s2 = t / q, 1.0 / q ** 2, 2.0 * h / q ** 3
        return np.mean(-2.0 * s2 * dv + 2.0 * (s1 ** 2 + s * s2) * vv, axis=0)


def noise_expectation(x: np.ndarray, w_star: np.ndarray, lam: float,
                      spectrum: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> NoiseExpectation:
    """Exact noise expectation of the leave-one-out change, in the eigenbasis of M.

    With ``y = X^T w* + n``: ``delta^T z_i = a_i + p_i^T n`` (``a_i = -lam z_i^T A^{-1} w*``, ``p_i`` the
    i-th column of ``P = X^T A^{-2} X``) and ``e = Q y`` with ``Q = I - X^T A^{-1} X`` (``c = Q X^T w*``).
    The per-point change ``-2 s_i (delta^T z_i) e_i + s_i^2 ||z_i||^2 e_i^2`` is quadratic in ``n``, so
    ``E = -2 s_i (a_i c_i + sigma^2 (PQ)_ii) + s_i^2 ||z_i||^2 (c_i^2 + sigma^2 (Q^2)_ii)``.
    ``E L(w_hat) = lam^2 sum_j w~_j^2/(mu_j+lam)^2 + sigma^2 sum_j mu_j/(mu_j+lam)^2``. O(N^2 d) per lambda.
    """
    mu, u, wt = spectrum if spectrum is not None else _spectrum(x, w_star)
    b = x @ u                                   # rows: x_i in the eigenbasis
    inv = 1.0 / (mu + lam)
    hat = (b * inv) @ b.T
    p = (b * inv ** 2) @ b.T
    q = np.eye(x.shape[0]) - hat
    h = np.diag(hat)
    s = 1.0 / (1.0 - h)
    zz = np.einsum("ij,ij->i", b * inv, b * inv)
    a = -lam * (b * inv ** 2) @ wt
    c = q @ (b @ wt)
    pq = np.einsum("ij,ji->i", p, q)
    qq = np.einsum("ij,ij->i", q, q)
    dv0, dv1, vv0, vv1 = a * c, pq, zz * c ** 2, zz * qq
    ch0 = np.mean(-2.0 * s * dv0 + s ** 2 * vv0)
    ch1 = np.mean(-2.0 * s * dv1 + s ** 2 * vv1)
    return NoiseExpectation(lam=float(lam), change_0=float(ch0), change_1=float(ch1),
                            loss_0=float(lam ** 2 * np.sum(wt ** 2 * inv ** 2)),
                            loss_1=float(np.sum(mu * inv ** 2)), h=h, dv_0=dv0, dv_1=dv1, vv_0=vv0, vv_1=vv1)


def expected_loo_change(x: np.ndarray, w_star: np.ndarray, sigma: float, lam: float) -> float:
    """``E_noise[E_i L(w_hat_{-i}) - L(w_hat)]``, exact (features fixed)."""
    return noise_expectation(x, w_star, lam).change(sigma)


# ----------------------------------------------------------------------------------------------
# one studied point and the (lambda, SNR) map


def analyse(cfg: RidgeConfig) -> dict:
    """Every quantity of the analysis at ``(cfg.lam, cfg.sigma)``, JSON-ready.

    ``realised`` uses one noise draw from ``cfg.seed``; ``expected`` integrates the noise out exactly.
    ``c_check`` compares the paper's ``C`` with the measured ``sup_t |f_i''(t)|`` of the realised sample
    (t on a 65-point grid), as a maximum over ``i`` (what Lemma 2 claims C bounds) and as a mean over
    ``i``, and with ``sup_t |E_noise mean_i f_i''(t)|``: the quantity C must bound for the ridge
    statement read in expectation over the noise (what the Taylor step then needs).
    """
    data = make_data(cfg.n, cfg.d, cfg.radius, cfg.w_norm, cfg.seed)
    rng = np.random.default_rng([cfg.seed, 1])
    y = data.labels(cfg.sigma, rng)
    mu, _, _ = _spectrum(data.x, data.w_star)
    thm = theorem_condition(data.x, data.w_star, cfg.radius, cfg.sigma, cfg.lam)
    cor = corollary_conditions(float(mu[-1]), cfg.radius, cfg.snr, cfg.lam, cfg.k1, cfg.k2, cfg.k3)
    ne = noise_expectation(data.x, data.w_star, cfg.lam)
    w_hat = ridge_fit(data.x, y, cfg.lam)
    d_real = d_sample(data.x, y, data.w_star, cfg.lam)
    t_grid = np.linspace(0.0, 1.0, 65)
    f2 = np.abs(path_second_derivatives(data.x, y, data.w_star, cfg.lam, t_grid))
    ef2 = float(np.abs(ne.second_derivative(cfg.sigma, t_grid)).max())
    exp_change, exp_loss = ne.change(cfg.sigma), ne.loss(cfg.sigma)
    return {
        "config": config_dict(cfg),
        "snr": cfg.snr,
        "mu_max": float(mu[-1]),
        "trace_m": float(mu.sum()),
        "theorem": asdict(thm),
        "corollary": asdict(cor),
        "expected": {
            "test_loss": exp_loss,
            "loo_change": exp_change,
            "loo_relative_change": exp_change / exp_loss if exp_loss > 0 else 0.0,
            "first_order_change": -cfg.lam * thm.d / cfg.n,
            "theorem_bound_on_change": -thm.lam_d / cfg.n + thm.c / 2.0,
            "deletion_helps": bool(exp_change < 0),
        },
        "realised": {
            "test_loss": clean_test_loss(w_hat, data.w_star),
            "loo_change": loo_change(data.x, y, data.w_star, cfg.lam),
            "d": d_real,
            "first_order_change": -cfg.lam * d_real / cfg.n,
        },
        "c_check": {"c_paper": thm.c,
                    "sup_t_expected_mean_f2": ef2, "expectation_bound_holds": bool(ef2 <= thm.c),
                    "max_i_sup_t_abs_f2": float(f2.max()),
                    "mean_i_sup_t_abs_f2": float(f2.max(axis=1).mean()),
                    "uniform_bound_holds": bool(f2.max() <= thm.c),
                    "average_bound_holds": bool(f2.max(axis=1).mean() <= thm.c)},
    }


def config_dict(cfg: RidgeConfig) -> dict:
    """The config as JSON-ready plain data (grids as lists)."""
    d = asdict(cfg)
    d["lam_grid"] = list(cfg.lam_grid)
    d["snr_grid"] = list(cfg.snr_grid)
    return d


@dataclass(frozen=True)
class RidgeMap:
    """Arrays over ``lam_grid`` (rows) x ``snr_grid`` (columns), features fixed by the seed.

    ``change``: exact noise-expected change of the test loss on deleting one uniform point;
    ``relative``: the same divided by the expected full-data test loss; ``theorem``: Theorem 1's
    condition holds; ``corollary``: the corollary's conditions hold; ``first_order``: ``-lam D / N``;
    ``c_bounds``: the paper's C bounds ``sup_t |E_noise mean_i f_i''(t)|`` (t on a 33-point grid), the
    curvature the remainder of the expected Taylor step needs bounded.
    """

    lam_grid: np.ndarray
    snr_grid: np.ndarray
    change: np.ndarray
    relative: np.ndarray
    first_order: np.ndarray
    theorem: np.ndarray
    corollary: np.ndarray
    c_bounds: np.ndarray
    mu_max: float
    n: int
    d: int
    radius: float
    w_norm: float
    k: tuple[float, float, float] = field(default=(0.05, 0.1, 0.05))

    def summary(self) -> dict:
        """Counts of grid cells, and whether every sufficient-region cell is a measured-help cell."""
        helps = self.change < 0
        return {
            "cells": int(helps.size),
            "measured_helps": int(helps.sum()),
            "theorem_cells": int(self.theorem.sum()),
            "corollary_cells": int(self.corollary.sum()),
            "theorem_cells_not_helping": int((self.theorem & ~helps).sum()),
            "corollary_cells_not_helping": int((self.corollary & ~helps).sum()),
            "corollary_cells_outside_theorem": int((self.corollary & ~self.theorem).sum()),
            "first_order_helps": int((self.first_order < 0).sum()),
            "first_order_wrong_sign": int(((self.first_order < 0) != helps).sum()),
            "c_bound_fails": int((~self.c_bounds).sum()),
            "c_bound_fails_in_theorem_region": int((~self.c_bounds & self.theorem).sum()),
        }

    def to_json(self) -> dict:
        return {
            "lam_grid": self.lam_grid.tolist(), "snr_grid": self.snr_grid.tolist(),
            "change": _sig(self.change), "relative_change": _sig(self.relative),
            "first_order_change": _sig(self.first_order),
            "theorem_holds": self.theorem.tolist(), "corollary_holds": self.corollary.tolist(),
            "c_bounds_expected_f2": self.c_bounds.tolist(),
            "mu_max": self.mu_max, "n": self.n, "d": self.d, "radius": self.radius,
            "w_norm": self.w_norm, "k1_k2_k3": list(self.k), "summary": self.summary(),
        }


def _sig(a: np.ndarray, digits: int = 7) -> list:
    """Nested lists of floats rounded to ``digits`` significant digits (keeps the JSON small)."""
    return np.vectorize(lambda v: float(f"{v:.{digits}g}"), otypes=[float])(a).tolist()


def ridge_map(cfg: RidgeConfig) -> RidgeMap:
    """The map of where deleting one point helps, over ``cfg.lam_grid x cfg.snr_grid``."""
    data = make_data(cfg.n, cfg.d, cfg.radius, cfg.w_norm, cfg.seed)
    spec = _spectrum(data.x, data.w_star)
    mu = spec[0]
    lams, snrs = np.asarray(cfg.lam_grid), np.asarray(cfg.snr_grid)
    sig = np.array([data.sigma_for_snr(s) for s in snrs])
    shape = (len(lams), len(snrs))
    change, rel, first = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    thm, cor, cok = np.zeros(shape, bool), np.zeros(shape, bool), np.zeros(shape, bool)
    ts = np.linspace(0.0, 1.0, 33)
    for a, lam in enumerate(lams):
        ne = noise_expectation(data.x, data.w_star, lam, spec)
        for b, (snr, s) in enumerate(zip(snrs, sig)):
            change[a, b] = ne.change(s)
            rel[a, b] = change[a, b] / ne.loss(s)
            t = theorem_condition(data.x, data.w_star, cfg.radius, s, lam)
            first[a, b] = -lam * t.d / cfg.n
            thm[a, b] = t.holds
            cok[a, b] = bool(np.abs(ne.second_derivative(s, ts)).max() <= t.c)
            cor[a, b] = corollary_conditions(float(mu[-1]), cfg.radius, snr, lam, cfg.k1, cfg.k2, cfg.k3).holds
    return RidgeMap(lam_grid=lams, snr_grid=snrs, change=change, relative=rel, first_order=first,
                    theorem=thm, corollary=cor, c_bounds=cok, mu_max=float(mu[-1]), n=cfg.n, d=cfg.d,
                    radius=cfg.radius, w_norm=cfg.w_norm, k=(cfg.k1, cfg.k2, cfg.k3))


def plot_map(m: RidgeMap, path: str | Path) -> Path:
    """PNG of the relative change (blue: deletion helps) with the measured boundary and the
    theorem's and corollary's sufficient regions drawn over it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import SymLogNorm
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lx = m.lam_grid / m.radius ** 2
    xx, yy = np.meshgrid(lx, m.snr_grid, indexing="ij")
    fig, ax = plt.subplots(figsize=(7.2, 5.2), dpi=110)
    lim = float(np.nanmax(np.abs(m.relative))) or 1.0
    pc = ax.pcolormesh(xx, yy, m.relative, shading="nearest", cmap="RdBu_r",
                       norm=SymLogNorm(linthresh=1e-4, vmin=-lim, vmax=lim))
    fig.colorbar(pc, ax=ax, label="relative change of expected test loss\n(E_i L(w_-i) - L(w)) / L(w)")
    handles = []
    if (m.change < 0).any() and (m.change >= 0).any():
        ax.contour(xx, yy, m.change, levels=[0.0], colors="k", linewidths=1.6)
    handles.append(Line2D([], [], color="k", lw=1.6, label="measured boundary (change = 0)"))
    if (m.first_order < 0).any() and (m.first_order >= 0).any():
        ax.contour(xx, yy, m.first_order, levels=[0.0], colors="0.35", linewidths=1.2, linestyles="--")
    handles.append(Line2D([], [], color="0.35", lw=1.2, ls="--", label="first order: D = 0"))
    for mask, colour, hatch, label in ((m.theorem, "gold", "//", "Theorem 1: lam D > C N / 2"),
                                       (m.corollary, "lime", "\\\\", "corollary (k1, k2, k3)")):
        if mask.any():
            ax.contourf(xx, yy, mask.astype(float), levels=[0.5, 1.5], colors="none", hatches=[hatch])
            ax.contour(xx, yy, mask.astype(float), levels=[0.5], colors=colour, linewidths=2.0)
        handles.append(Patch(facecolor="none", edgecolor=colour, hatch=hatch,
                             label=label + ("" if mask.any() else " (empty on this grid)")))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("lambda / R^2")
    ax.set_ylabel("SNR = R^2 ||w*||^2 / sigma^2")
    k1, k2, k3 = m.k
    ax.set_title(f"ridge: deleting one uniform point (N={m.n}, d={m.d}); k=({k1:g}, {k2:g}, {k3:g})",
                 fontsize=10)
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def points_table_markdown(cfg: RidgeConfig, points: Sequence[tuple[float, float]]) -> str:
    """A markdown table of the exact analysis at ``(lam, snr)`` points, features and ``w*`` of ``cfg``.

    Columns: lambda/R^2, SNR, E L(w_hat), the exact expected change and its relative size, the first-order
    prediction ``-lam D / N``, Theorem 1's two sides and the corollary's verdict.
    """
    data = make_data(cfg.n, cfg.d, cfg.radius, cfg.w_norm, cfg.seed)
    mu_max = float(np.linalg.eigvalsh(data.x.T @ data.x)[-1])
    lines = ["| lambda/R^2 | SNR | E L(w) | E change (exact) | relative | first order -lambda D/N | "
             "lambda D | C N/2 | Theorem 1 | corollary |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|:-:|:-:|"]
    for lam, snr in points:
        sig = data.sigma_for_snr(snr)
        ne = noise_expectation(data.x, data.w_star, lam)
        t = theorem_condition(data.x, data.w_star, cfg.radius, sig, lam)
        c = corollary_conditions(mu_max, cfg.radius, snr, lam, cfg.k1, cfg.k2, cfg.k3)
        ch, loss = ne.change(sig), ne.loss(sig)
        lines.append(f"| {lam / cfg.radius ** 2:g} | {snr:g} | {loss:.4g} | {ch:+.3e} | {100 * ch / loss:+.3f}% | "
                     f"{-lam * t.d / cfg.n:+.3e} | {t.lam_d:.3g} | {t.c_n_half:.3g} | "
                     f"{'yes' if t.holds else 'no'} | {'yes' if c.holds else 'no'} |")
    return "\n".join(lines) + "\n"


def grid(lo: float, hi: float, points: int, name: str) -> tuple[float, ...]:
    """A log-spaced grid from ``lo`` to ``hi`` (both > 0, ``lo <= hi``, ``points >= 1``)."""
    if not (lo > 0 and hi > 0 and lo <= hi):
        raise TheoryError(f"{name} range [{lo!r}, {hi!r}] is invalid: need 0 < min <= max")
    if points < 1:
        raise TheoryError(f"{name} points = {points!r} is invalid: need at least 1")
    return tuple(float(v) for v in np.logspace(math.log10(lo), math.log10(hi), points))


__all__: Sequence[str] = (
    "CorollaryCheck", "NoiseExpectation", "RidgeConfig", "RidgeData", "RidgeMap", "TheoremCheck",
    "TheoryError", "analyse", "brute_force_loo_change", "c_closed_form", "clean_test_loss", "config_dict",
    "corollary_conditions", "corollary_constant", "d_closed_form", "d_sample", "expected_loo_change", "grid",
    "loo_change", "loo_changes", "make_data", "noise_expectation", "path_point", "path_second_derivatives",
    "path_weights", "plot_map", "points_table_markdown", "ridge_fit", "ridge_map", "theorem_condition",
)
