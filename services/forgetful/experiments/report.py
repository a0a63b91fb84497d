"""Paper-style tables and plots from finished runs (every ``result.json`` under a folder).

The unit of replication is the run seed: a cell's "mean ± std" is the mean and standard deviation
(ddof 0, the spread, not an error of the mean) over seeds of each run's own figure, which is
itself the mean over the evaluation sets. A cell without runs is ``—``; a cell with one seed shows
its value and ``± 0`` is not invented (``n=1`` is shown instead).

``deletion: none`` keeps everything, which is random deletion with alpha = 1: the alpha tables
count such runs in the alpha = 1 column (a grid that has both gets both, pooled by seed).
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ForgetfulError

DASH = "—"
ESTIMATOR_ORDER = ("mlp-wide", "mlp-narrow", "lstm", "gru")
STRATEGY_ORDER = ("stale", "random", "uniform")
PLOTS = ("gap_vs_alpha.png", "store_by_origin_round.png", "val_loss.png")


@dataclass(frozen=True)
class Entry:
    """One finished run, reduced to what the report reads."""

    run_id: str
    env: str
    features: tuple[str, ...]
    estimator: str
    deletion: str
    alpha: float
    seed: int
    gap: float
    gap_set_std: float
    mean_gap: float
    baseline_gap: float | None
    baseline_mean_gap: float | None
    rounds: tuple[dict, ...]
    path: Path

    @property
    def envkey(self) -> str:
        return f"{self.env} ({','.join(self.features)})"

    @property
    def alpha_key(self) -> float:
        """alpha as the alpha tables see it (``none`` is alpha = 1)."""
        return 1.0 if self.deletion == "none" else round(self.alpha, 6)

    @property
    def as_random(self) -> bool:
        return self.deletion in ("random", "none")


def _num(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def load_results(folder: str | Path) -> list[Entry]:
    """Every readable ``result.json`` under ``folder`` (recursively), one entry per run id."""
    root = Path(folder)
    if not root.is_dir():
        raise ForgetfulError(f"report: {str(root)!r} is not a folder")
    out: dict[str, Entry] = {}
    for p in sorted(root.rglob("result.json")):
        try:
            d = json.loads(p.read_text())
            c = d["config"]
            e = Entry(
                run_id=str(d.get("run_id") or c.get("run_id") or p.parent.name), env=str(c["env"]),
                features=tuple(c["features"]), estimator=str(c["estimator"]), deletion=str(c["deletion"]),
                alpha=float(c["alpha"]), seed=int(c.get("seed", d.get("seed", 0))),
                gap=float(d["robustness_gap"]["mean"]), gap_set_std=float(d["robustness_gap"].get("std", float("nan"))),
                mean_gap=float(d["mean_gap"]["mean"]),
                baseline_gap=_num((d.get("baseline") or {}).get("robustness_gap", {}).get("mean")),
                baseline_mean_gap=_num((d.get("baseline") or {}).get("mean_gap", {}).get("mean")),
                rounds=tuple(d.get("rounds") or ()), path=p)
        except (OSError, ValueError, KeyError, TypeError):
            continue  # not a forgetful result (or half-written): a report reads what it can
        out.setdefault(e.run_id, e)
    return list(out.values())


# -- formatting ---------------------------------------------------------------------------------

def _stats(values) -> tuple[float, float, int] | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return None
    a = np.asarray(v, dtype=np.float64)
    return float(a.mean()), float(a.std()), len(v)


def fmt(values, digits: int = 2) -> str:
    """``mean ± std`` over ``values`` (``n=1`` for a single value, ``—`` for none)."""
    s = _stats(values)
    if s is None:
        return DASH
    m, sd, n = s
    if n == 1:
        return f"{m:.{digits}f} (n=1)"
    return f"{m:.{digits}f} ± {sd:.{digits}f}"


def _f(x, digits: int = 2) -> str:
    return DASH if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    if not rows:
        lines.append("| " + " | ".join(DASH for _ in header) + " |")
    return "\n".join(lines)


def _order(items, order) -> list:
    items = set(items)
    return [x for x in order if x in items] + sorted(x for x in items if x not in order)


def _alpha_s(a: float) -> str:
    return f"{a:g}"


# -- tables -------------------------------------------------------------------------------------

def main_table(entries: list[Entry]) -> str:
    groups: dict[tuple, list[Entry]] = defaultdict(list)
    for e in entries:
        groups[(e.envkey, e.estimator, e.deletion, e.alpha if e.deletion != "none" else 1.0)].append(e)
    envs = sorted({k[0] for k in groups})
    ests = _order({k[1] for k in groups}, ESTIMATOR_ORDER)
    rows = []
    for env in envs:
        for est in ests:
            for k in sorted((k for k in groups if k[0] == env and k[1] == est), key=lambda k: (k[2], k[3])):
                g = groups[k]
                rows.append([env, est, k[2], _alpha_s(k[3]), str(len(g)), fmt([e.gap for e in g]),
                             _f(float(np.mean([e.gap_set_std for e in g]))), fmt([e.mean_gap for e in g]),
                             fmt([e.baseline_gap for e in g])])
    return _table(["environment", "estimator", "deletion", "alpha", "seeds", "robustness gap",
                   "std over sets (mean)", "mean gap", "default-context gap"], rows)


def alpha_table(entries: list[Entry], estimator: str) -> str:
    sel = [e for e in entries if e.estimator == estimator and e.as_random]
    alphas = sorted({e.alpha_key for e in entries if e.as_random})  # columns even where this estimator has none
    envs = sorted({e.envkey for e in entries})
    rows = []
    for env in envs:
        row = [env]
        for a in alphas:
            row.append(fmt([e.gap for e in sel if e.envkey == env and e.alpha_key == a]))
        rows.append(row)
    return _table(["environment"] + [f"alpha {_alpha_s(a)}" for a in alphas], rows if alphas else [])


def _by_seed_mean(es: list[Entry]) -> float | None:
    s = _stats([e.gap for e in es])
    return s[0] if s else None


def deletion_effect_table(entries: list[Entry]) -> tuple[str, dict]:
    """Per estimator: per environment the best alpha < 1 (lowest mean gap over seeds, random
    deletion) against alpha = 1, then both averaged over the environments that have both."""
    rows, data = [], {}
    envs = sorted({e.envkey for e in entries})
    for est in _order({e.estimator for e in entries}, ESTIMATOR_ORDER):
        best_vals, one_vals, chosen = [], [], []
        for env in envs:
            sel = [e for e in entries if e.estimator == est and e.envkey == env and e.as_random]
            one = _by_seed_mean([e for e in sel if e.alpha_key == 1.0])
            cands = {a: _by_seed_mean([e for e in sel if e.alpha_key == a]) for a in {e.alpha_key for e in sel} if a < 1}
            cands = {a: v for a, v in cands.items() if v is not None}
            if one is None or not cands:
                continue
            a_best = min(cands, key=cands.get)
            best_vals.append(cands[a_best]), one_vals.append(one), chosen.append(f"{env.split(' ')[0]} {_alpha_s(a_best)}")
        if best_vals:
            b, o = float(np.mean(best_vals)), float(np.mean(one_vals))
            data[est] = {"best_alpha_lt1": b, "alpha1": o, "envs": len(best_vals)}
            rows.append([est, _f(b), _f(o), _f(b - o), str(len(best_vals)), ", ".join(chosen)])
        else:
            rows.append([est, DASH, DASH, DASH, "0", DASH])
    return _table(["estimator", "best alpha < 1", "alpha = 1", "difference", "environments", "best alpha per env"],
                  rows), data


def strategy_table(entries: list[Entry]) -> str:
    """stale / random / uniform at the alphas where stale or uniform ran, averaged over environments
    (an environment counts in a row only if it has all three strategies there)."""
    rows = []
    alphas = sorted({e.alpha for e in entries if e.deletion in ("stale", "uniform")})
    for est in _order({e.estimator for e in entries}, ESTIMATOR_ORDER):
        for a in alphas:
            per = {s: [] for s in STRATEGY_ORDER}
            envs_used = []
            for env in sorted({e.envkey for e in entries}):
                means = {s: _by_seed_mean([e for e in entries if e.estimator == est and e.envkey == env and
                                            e.deletion == s and abs(e.alpha - a) < 1e-9]) for s in STRATEGY_ORDER}
                if all(v is not None for v in means.values()):
                    for s in STRATEGY_ORDER:
                        per[s].append(means[s])
                    envs_used.append(env.split(" ")[0])
            cells = [_f(float(np.mean(per[s]))) if per[s] else DASH for s in STRATEGY_ORDER]
            rows.append([est, _alpha_s(a)] + cells + [str(len(envs_used)), ", ".join(envs_used) or DASH])
    return _table(["estimator", "alpha", "stale", "random", "uniform", "environments", "which"], rows)


def strategy_detail_table(entries: list[Entry]) -> str:
    """The same per environment, mean ± std over seeds."""
    rows = []
    alphas = sorted({e.alpha for e in entries if e.deletion in ("stale", "uniform")})
    for env in sorted({e.envkey for e in entries}):
        for est in _order({e.estimator for e in entries}, ESTIMATOR_ORDER):
            for a in alphas:
                cells = [fmt([e.gap for e in entries if e.estimator == est and e.envkey == env and e.deletion == s
                              and abs(e.alpha - a) < 1e-9]) for s in STRATEGY_ORDER]
                if any(c != DASH for c in cells):
                    rows.append([env, est, _alpha_s(a)] + cells)
    return _table(["environment", "estimator", "alpha", "stale", "random", "uniform"], rows)


def size_table(input_dim: int = 23, output_dim: int = 2) -> str:
    from ..estimator.models import describe

    rows = [[r["name"], f"{r['params']:,}", f"{r['macs']:,}"] for r in describe(input_dim, output_dim)]
    return _table(["estimator", "parameters", "multiply-accumulates per step"], rows)


# -- plots --------------------------------------------------------------------------------------

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _integer_x(ax) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def _empty(ax, text="no runs"):
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="gray")
    ax.set_xticks([]), ax.set_yticks([])


def plot_gap_vs_alpha(entries: list[Entry], path: Path) -> None:
    plt = _plt()
    envs = sorted({e.envkey for e in entries}) or ["(none)"]
    fig, axes = plt.subplots(1, len(envs), figsize=(4.2 * len(envs), 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        sel = [e for e in entries if e.envkey == env and e.as_random]
        drew = False
        for est in _order({e.estimator for e in sel}, ESTIMATOR_ORDER):
            alphas = sorted({e.alpha_key for e in sel if e.estimator == est})
            st = [_stats([e.gap for e in sel if e.estimator == est and e.alpha_key == a]) for a in alphas]
            if alphas:
                ax.errorbar(alphas, [s[0] for s in st], yerr=[s[1] for s in st], marker="o", capsize=3, label=est)
                drew = True
        if drew:
            ax.set_xlabel("alpha (kept fraction per round)"), ax.set_ylabel("robustness gap")
            ax.legend(fontsize=8)
        else:
            _empty(ax)
        ax.set_title(env + " · random deletion", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_store_by_origin(entries: list[Entry], estimator: str, path: Path) -> None:
    """Left: what one run's learner held, by origin round, in each round (stacked). Right: the
    measured survival fraction held(o, r) / collected(o) against alpha^(r - o), per alpha."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    sel = [e for e in entries if e.deletion == "random" and e.rounds]
    pick = [e for e in sel if e.estimator == estimator] or sel
    lt1 = [e for e in pick if e.alpha < 1] or pick
    if lt1:
        ex = sorted(lt1, key=lambda e: (abs(e.alpha - 0.8), e.envkey, e.seed))[0]
        rounds = [r["round"] for r in ex.rounds]
        origins = sorted({int(o) for r in ex.rounds for o in (r.get("store_by_origin_round") or {})})
        bottom = np.zeros(len(rounds))
        for o in origins:
            h = np.array([float((r.get("store_by_origin_round") or {}).get(str(o), 0)) for r in ex.rounds])
            a1.bar(rounds, h, bottom=bottom, label=f"from round {o}")
            bottom += h
        _integer_x(a1)
        a1.set_xlabel("round (learner's view: after collection, before deletion)"), a1.set_ylabel("trajectories held")
        a1.set_title(f"{ex.envkey} {ex.estimator} random alpha {_alpha_s(ex.alpha)} seed {ex.seed}", fontsize=9)
        a1.legend(fontsize=7)
    else:
        _empty(a1)
    drew = False
    for a in sorted({e.alpha for e in sel}):
        ages: dict[int, list[float]] = defaultdict(list)
        for e in (x for x in sel if x.alpha == a):
            collected = {r["round"]: r.get("collected_trajectories") for r in e.rounds}
            for r in e.rounds:
                for o, n in (r.get("store_by_origin_round") or {}).items():
                    c = collected.get(int(o))
                    if c:
                        ages[r["round"] - int(o)].append(n / c)
        if not ages:
            continue
        x = sorted(ages)
        line = a2.plot(x, [np.mean(ages[k]) for k in x], marker="o", label=f"measured, alpha {_alpha_s(a)}")[0]
        xx = np.arange(0, max(x) + 1)
        a2.plot(xx, a ** xx, ls="--", color=line.get_color(), label=f"alpha^age, {_alpha_s(a)}")
        drew = True
    if drew:
        _integer_x(a2)
        a2.set_xlabel("age in rounds"), a2.set_ylabel("fraction of a round's trajectories still held")
        a2.set_title("survival under random deletion (all runs)", fontsize=9)
        a2.legend(fontsize=6, ncol=2)
    else:
        _empty(a2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_val_loss(entries: list[Entry], path: Path) -> None:
    """Estimator loss per round, mean over runs, per environment (validation loss where the
    estimator keeps a validation split, dashed training loss beside it)."""
    plt = _plt()
    envs = sorted({e.envkey for e in entries}) or ["(none)"]
    fig, axes = plt.subplots(1, len(envs), figsize=(4.2 * len(envs), 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        drew = False
        sel = [e for e in entries if e.envkey == env]
        for ci, est in enumerate(_order({e.estimator for e in sel}, ESTIMATOR_ORDER)):
            for key, ls in (("val_loss", "-"), ("train_loss", ":")):
                per: dict[int, list[float]] = defaultdict(list)
                for e in sel:
                    if e.estimator != est:
                        continue
                    for r in e.rounds:
                        v = _num(r.get(key))
                        if v is not None:
                            per[int(r["round"])].append(v)
                if per:
                    x = sorted(per)
                    ax.plot(x, [np.mean(per[k]) for k in x], ls=ls, marker="o" if ls == "-" else None,
                            color=f"C{ci}", label=f"{est} {'val' if key == 'val_loss' else 'train'}")
                    drew = True
        if drew:
            ax.set_yscale("log"), ax.set_xlabel("round"), ax.set_ylabel("MSE (normalised context)")
            _integer_x(ax)
            ax.legend(fontsize=6)
        else:
            _empty(ax)
        ax.set_title(env, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- the report ---------------------------------------------------------------------------------

def build_report(folder: str | Path, estimator: str = "lstm", out: str | Path | None = None) -> list[Path]:
    """Write ``tables.md`` and the plots of every result under ``folder``; returns the paths written."""
    from ..estimator.models import ARCHITECTURES

    if estimator not in ARCHITECTURES:
        raise ForgetfulError(f"--estimator {estimator!r} is unknown; valid: {', '.join(ARCHITECTURES)}")
    entries = load_results(folder)
    dest = Path(out) if out is not None else Path(folder)
    dest.mkdir(parents=True, exist_ok=True)
    effect, _ = deletion_effect_table(entries)
    seeds = sorted({e.seed for e in entries})
    parts = [
        f"# forgetful report: {Path(folder)}",
        f"{len(entries)} runs; environments: {', '.join(sorted({e.envkey for e in entries})) or DASH}; "
        f"seeds: {', '.join(map(str, seeds)) or DASH}. Cells: mean ± std over seeds of each run's figure "
        "(the mean over its evaluation sets); `—`: no runs.",
        "## Robustness gap per environment, estimator, deletion and alpha",
        main_table(entries),
        f"## Alpha tuning ({estimator}, random deletion; `none` counts as alpha 1)",
        alpha_table(entries, estimator),
        "## Effect of deletion: best alpha < 1 against alpha = 1 (random deletion, mean over environments)",
        "Best alpha chosen per environment by the lowest mean over seeds (an optimistic choice: it is "
        "selected on the same evaluation it is scored on).",
        effect,
        "## Deletion strategies (mean over environments that have all three)",
        strategy_table(entries),
        "### Per environment",
        strategy_detail_table(entries),
        "## Estimator sizes (input 23, output 2)",
        size_table(23, 2),
        "## Plots",
        "\n".join(f"![{p}]({p})" for p in PLOTS),
    ]
    written = [dest / "tables.md"]
    tmp = dest / "tables.md.tmp"
    tmp.write_text("\n\n".join(parts) + "\n")
    os.replace(tmp, dest / "tables.md")
    plot_gap_vs_alpha(entries, dest / PLOTS[0])
    plot_store_by_origin(entries, estimator, dest / PLOTS[1])
    plot_val_loss(entries, dest / PLOTS[2])
    written += [dest / p for p in PLOTS]
    return written


def export_results(src: str | Path, dst: str | Path, keep_eval: bool = False) -> list[Path]:
    """Copy every result.json under ``src`` to ``dst/runs/<run_id>/result.json`` (for committing),
    without the per-context ``eval`` list unless ``keep_eval``; the report needs none of it."""
    written = []
    for e in load_results(src):
        d = json.loads(e.path.read_text())
        if not keep_eval:
            d.pop("eval", None)
        p = Path(dst) / "runs" / e.run_id / "result.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(d, indent=1))
        written.append(p)
    return written


__all__ = ["Entry", "build_report", "export_results", "load_results", "fmt", "main_table", "alpha_table",
           "deletion_effect_table", "strategy_table", "size_table"]
