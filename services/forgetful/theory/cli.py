"""``forgetful theory``: the ridge-regression deletion analysis and the digits exclusion experiment.

Parsing only; the work is in :mod:`forgetful.theory.ridge` and :mod:`forgetful.theory.digits`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..errors import ForgetfulError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="The paper's Section VI: the ridge deletion analysis and the digits exclusion experiment.")


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip() != "")
    except ValueError:
        raise ForgetfulError(f"{name} = {text!r} is invalid: give comma-separated integers, e.g. 0,1,2") from None


def _floats(text: str, name: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip() != "")
    except ValueError:
        raise ForgetfulError(f"{name} = {text!r} is invalid: give comma-separated numbers, e.g. 0,0.01,0.1") from None


def _fmt(v: float) -> str:
    return f"{v:.6g}"


@app.command("ridge", help=(
    "At one (lambda, sigma): the paper's D and C, Theorem 1's condition lambda D > C N / 2, the "
    "corollary's conditions for k1, k2, k3, and the exact expected change of the test loss on deleting "
    "one uniformly chosen training point. With --out: the map over (lambda, SNR) of where deletion "
    "helps (ridge_map.json + ridge_map.png)."))
def ridge_cmd(
    n: int = typer.Option(200, "--n", help="Number of training points N."),
    d: int = typer.Option(20, "--d", help="Feature dimension d."),
    radius: float = typer.Option(1.0, "--radius", help="R: the norm of every training feature vector."),
    w_norm: float = typer.Option(1.0, "--w-norm", help="||w*||, the norm of the true parameter."),
    sigma: float = typer.Option(3.0, "--sigma", help="Training-label noise std at the studied point."),
    lam: float = typer.Option(100.0, "--lambda", help="Regularisation strength at the studied point."),
    seed: int = typer.Option(0, "--seed", help="Seeds the features, w* and the realised noise draw."),
    k1: float = typer.Option(0.05, "--k1", help="Corollary constant k1."),
    k2: float = typer.Option(0.1, "--k2", help="Corollary constant k2."),
    k3: float = typer.Option(0.05, "--k3", help="Corollary constant k3."),
    lam_min: float = typer.Option(1e-2, "--lambda-min", help="Map: smallest lambda."),
    lam_max: float = typer.Option(1e4, "--lambda-max", help="Map: largest lambda."),
    lam_points: int = typer.Option(49, "--lambda-points", help="Map: lambda values (log-spaced)."),
    snr_min: float = typer.Option(1e-5, "--snr-min", help="Map: smallest SNR."),
    snr_max: float = typer.Option(1e2, "--snr-max", help="Map: largest SNR."),
    snr_points: int = typer.Option(57, "--snr-points", help="Map: SNR values (log-spaced)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write ridge_map.json and ridge_map.png here."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON (the point analysis and the map summary)."),
) -> None:
    """Ridge regression: D, C, Theorem 1, the corollary, the exact leave-one-out change, the map."""
    from . import ridge as R

    cfg = R.RidgeConfig(n=n, d=d, radius=radius, w_norm=w_norm, sigma=sigma, lam=lam, seed=seed,
                        k1=k1, k2=k2, k3=k3, lam_grid=R.grid(lam_min, lam_max, lam_points, "lambda"),
                        snr_grid=R.grid(snr_min, snr_max, snr_points, "SNR"))
    res = R.analyse(cfg)
    res.pop("config")
    m = R.ridge_map(cfg)
    res["map_summary"] = m.summary()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        payload = {"config": R.config_dict(cfg), "point": res, "map": m.to_json()}
        (out / "ridge_map.json").write_text(json.dumps(payload, separators=(",", ":")))
        R.plot_map(m, out / "ridge_map.png")
        res["files"] = [str(out / "ridge_map.json"), str(out / "ridge_map.png")]
    if as_json:
        typer.echo(json.dumps(res, indent=1))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table("quantity", "value", title=f"ridge N={n} d={d} R={radius:g} ||w*||={w_norm:g} "
                                           f"sigma={sigma:g} lambda={lam:g} (SNR={cfg.snr:.4g})")
    th, co, ex, re = res["theorem"], res["corollary"], res["expected"], res["realised"]
    rows = [
        ("D (paper closed form = E_noise D)", _fmt(th["d"])), ("D (realised sample)", _fmt(re["d"])),
        ("C (paper)", _fmt(th["c"])),
        ("Theorem 1: lambda D  vs  C N / 2", f"{_fmt(th['lam_d'])} vs {_fmt(th['c_n_half'])} -> "
                                              f"{'holds' if th['holds'] else 'fails'}"),
        ("corollary constant 2(1-k3)/(1+k1)^3-(1+2k2)", _fmt(co["constant"])),
        ("corollary: lambda/R^2 range", f"{_fmt(co['lam_over_r2_lower'])} < {_fmt(co['lam_over_r2'])} < "
                                         f"{_fmt(co['lam_over_r2_upper'])} -> {co['lambda_in_range']}"),
        ("corollary: SNR < constant/3", f"{_fmt(co['snr'])} < {_fmt(co['snr_upper'])} -> {co['snr_ok']}"),
        ("corollary holds", str(co["holds"])),
        ("E L(w) (full data)", _fmt(ex["test_loss"])),
        ("E[E_i L(w_-i) - L(w)] exact", f"{_fmt(ex['loo_change'])} ({100 * ex['loo_relative_change']:+.4f}%)"),
        ("first-order -lambda D / N", _fmt(ex["first_order_change"])),
        ("realised E_i L(w_-i) - L(w)", _fmt(re["loo_change"])),
        ("deletion helps (expected)", str(ex["deletion_helps"])),
        ("map cells where deletion helps", f"{res['map_summary']['measured_helps']} / {res['map_summary']['cells']}"),
        ("map cells: theorem / corollary", f"{res['map_summary']['theorem_cells']} / "
                                          f"{res['map_summary']['corollary_cells']}"),
    ]
    for k, v in rows:
        t.add_row(k, v)
    Console().print(t)
    for f in res.get("files", []):
        typer.echo(f"wrote {f}")


@app.command("digits")
def digits_cmd(
    out: Path = typer.Option(..., "--out", help="Write digits_exclusion.{json,md,png} here."),
    seeds: int = typer.Option(10, "--seeds", help="Number of seeds (0..seeds-1)."),
    weight_decays: str = typer.Option("0,0.001,0.003,0.01,0.02,0.03,0.05", "--weight-decays",
                                      help="Comma-separated weight-decay strengths ('' for none)."),
    dropouts: str = typer.Option("0,0.25,0.5,0.75,0.9", "--dropouts",
                                 help="Comma-separated dropout probabilities ('' for none)."),
    train_classes: str = typer.Option("0,1,2", "--train-classes", help="Digits trained on."),
    test_classes: str = typer.Option("0,1", "--test-classes", help="Digits tested on (subset of the trained)."),
    exclude_fraction: float = typer.Option(0.05, "--exclude-fraction", help="Fraction excluded at random."),
    test_fraction: float = typer.Option(0.5, "--test-fraction", help="Fraction of each class held out."),
    train_per_class: Optional[int] = typer.Option(None, "--train-per-class", help="Cap on training images per class."),
    hidden: int = typer.Option(32, "--hidden", help="Hidden width of the MLP."),
    steps: int = typer.Option(300, "--steps", help="Full-batch Adam steps."),
    lr: float = typer.Option(0.01, "--lr", help="Adam learning rate."),
    as_json: bool = typer.Option(False, "--json", help="Print the result JSON instead of the table."),
) -> None:
    """The supervised exclusion experiment on scikit-learn's digits: full data against 5% excluded."""
    from .digits import DigitsConfig, digits_table_markdown, run_digits, write_digits

    if seeds < 1:
        raise ForgetfulError(f"--seeds = {seeds} is invalid: need at least 1")
    cfg = DigitsConfig(train_classes=_ints(train_classes, "--train-classes"),
                       test_classes=_ints(test_classes, "--test-classes"), test_fraction=test_fraction,
                       train_per_class=train_per_class, hidden=hidden, steps=steps, lr=lr,
                       exclude_fraction=exclude_fraction, weight_decays=_floats(weight_decays, "--weight-decays"),
                       dropouts=_floats(dropouts, "--dropouts"), seeds=tuple(range(seeds)))
    res = run_digits(cfg)
    paths = write_digits(res, out)
    if as_json:
        typer.echo(json.dumps(res, indent=1))
        return
    typer.echo(digits_table_markdown(res))
    typer.echo(f"{res['seconds']:.1f} s; wrote " + ", ".join(paths.values()))
