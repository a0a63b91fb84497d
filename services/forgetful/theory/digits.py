"""The paper's supervised exclusion experiment (Section VI-B), offline on scikit-learn's digits.

Protocol (the paper's MNIST arm, scaled to the 8x8 digits that ship with scikit-learn):
- Out-of-distribution data is an extra class: the model is trained on digits ``train_classes``
  ({0, 1, 2}) and tested only on digits ``test_classes`` ({0, 1}); a test image predicted as any
  other trained class (a 2) counts as wrong (arg-max over all trained classes).
- Split, per seed: of every test class, ``test_fraction`` of its images (stratified) are held out for
  testing; the rest, and the same fraction of every train-only class, form the training set
  (``train_per_class`` optionally caps each class, to make the task less saturated). Pixels / 16.
- Model: an MLP ``64 -> hidden -> hidden -> len(train_classes)`` with ReLU, trained full-batch with
  Adam for a fixed number of steps on the mean cross-entropy, regularised either by weight decay
  (``wd * sum ||W||^2`` over the weight matrices, biases excluded, added to the mean loss) or by
  dropout after each hidden layer, at several strengths.
- Arms, per (regulariser, strength, seed): ``full`` trains on the whole training set, ``excluded``
  on the training set with ``round(exclude_fraction * N)`` (5%) points removed uniformly at random.
  Both arms share the split, the initial weights and the number of optimiser steps, so the paired
  difference ``excluded - full`` isolates the exclusion.

Everything is seeded; with ``torch.set_num_threads(1)`` a run is deterministic on one machine.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import ForgetfulError


class DigitsError(ForgetfulError):
    """A bad setting for the digits exclusion experiment (the message names it and the valid range)."""


@dataclass(frozen=True)
class DigitsConfig:
    """The digits exclusion experiment; defaults are the committed run of ``docs/theory.md``."""

    train_classes: tuple[int, ...] = (0, 1, 2)
    """Digits the model is trained on (and classifies among)."""
    test_classes: tuple[int, ...] = (0, 1)
    """Digits it is tested on: a non-empty subset of ``train_classes``."""
    test_fraction: float = 0.5
    """Fraction of each class's images held out (only test-class held-out images are used), in (0, 1)."""
    train_per_class: int | None = None
    """Optional cap on training images per class (None: all that the split leaves)."""
    hidden: int = 32
    """Width of both hidden layers."""
    steps: int = 300
    """Full-batch Adam steps (the same in both arms)."""
    lr: float = 0.01
    """Adam learning rate."""
    exclude_fraction: float = 0.05
    """Fraction of the training set excluded at random in the ``excluded`` arm, in (0, 1)."""
    weight_decays: tuple[float, ...] = (0.0, 1e-3, 3e-3, 1e-2, 2e-2, 3e-2, 5e-2)
    """Weight-decay strengths (dropout 0)."""
    dropouts: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 0.9)
    """Dropout probabilities (weight decay 0)."""
    seeds: tuple[int, ...] = tuple(range(10))
    """One paired comparison per seed and setting."""

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> DigitsError:
            return DigitsError(f"{name} = {getattr(self, name)!r} is invalid: {rule}")

        tr, te = self.train_classes, self.test_classes
        if len(tr) < 2 or len(set(tr)) != len(tr) or not all(isinstance(c, int) and 0 <= c <= 9 for c in tr):
            raise bad("train_classes", "need at least two distinct digits in 0..9")
        if not te or len(set(te)) != len(te) or not set(te) <= set(tr):
            raise bad("test_classes", f"need distinct digits, all among train_classes {tr}")
        if not 0 < self.test_fraction < 1:
            raise bad("test_fraction", "must lie strictly between 0 and 1")
        if self.train_per_class is not None and self.train_per_class < 2:
            raise bad("train_per_class", "must be None or >= 2")
        if self.hidden < 1 or self.steps < 1 or not self.lr > 0:
            raise DigitsError(f"hidden = {self.hidden}, steps = {self.steps}, lr = {self.lr} are invalid: "
                              "need hidden >= 1, steps >= 1, lr > 0")
        if not 0 < self.exclude_fraction < 1:
            raise bad("exclude_fraction", "must lie strictly between 0 and 1")
        if any(not (math.isfinite(w) and w >= 0) for w in self.weight_decays):
            raise bad("weight_decays", "every strength must be finite and >= 0")
        if any(not 0 <= p < 1 for p in self.dropouts):
            raise bad("dropouts", "every probability must lie in [0, 1)")
        if not self.weight_decays and not self.dropouts:
            raise DigitsError("weight_decays and dropouts are both empty: give at least one strength")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise bad("seeds", "need at least one seed, no repeats")


def _split(cfg: DigitsConfig, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Train/test arrays for one seed; labels are indices into ``cfg.train_classes``."""
    from sklearn.datasets import load_digits

    ds = load_digits()
    rng = np.random.default_rng([seed, 0])
    tr_idx, te_idx = [], []
    for c in cfg.train_classes:
        idx = rng.permutation(np.flatnonzero(ds.target == c))
        k = int(round(cfg.test_fraction * len(idx)))
        train_part = idx[k:]
        if cfg.train_per_class is not None:
            train_part = train_part[: cfg.train_per_class]
        tr_idx.append(train_part)
        if c in cfg.test_classes:
            te_idx.append(idx[:k])
    tr, te = np.concatenate(tr_idx), np.concatenate(te_idx)
    lab = {c: j for j, c in enumerate(cfg.train_classes)}
    to_y = lambda ix: np.array([lab[int(t)] for t in ds.target[ix]], dtype=np.int64)  # noqa: E731
    x = (ds.data / 16.0).astype(np.float32)
    return x[tr], to_y(tr), x[te], to_y(te)


def _train_eval(cfg: DigitsConfig, x: np.ndarray, y: np.ndarray, xt: np.ndarray, yt: np.ndarray,
                wd: float, p: float, seed: int) -> tuple[float, float]:
    """Train one MLP (initial weights from ``seed``), return (test accuracy, test cross-entropy)."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    k = len(cfg.train_classes)
    model = nn.Sequential(nn.Linear(x.shape[1], cfg.hidden), nn.ReLU(), nn.Dropout(p),
                          nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(), nn.Dropout(p),
                          nn.Linear(cfg.hidden, k))
    weights = [m.weight for m in model if isinstance(m, nn.Linear)]
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    xb, yb = torch.from_numpy(x), torch.from_numpy(y)
    lossf = nn.CrossEntropyLoss()
    model.train()
    for _ in range(cfg.steps):
        opt.zero_grad()
        loss = lossf(model(xb), yb)
        if wd > 0:
            loss = loss + wd * sum((w ** 2).sum() for w in weights)
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        logits = model(torch.from_numpy(xt))
        acc = float((logits.argmax(1) == torch.from_numpy(yt)).float().mean())
        nll = float(lossf(logits, torch.from_numpy(yt)))
    return acc, nll


def settings(cfg: DigitsConfig) -> list[tuple[str, float]]:
    """(regulariser, strength) pairs in report order."""
    return [("weight_decay", float(w)) for w in cfg.weight_decays] + [("dropout", float(p)) for p in cfg.dropouts]


def run_digits(cfg: DigitsConfig, progress=None) -> dict:
    """Run every (setting, seed) pair in both arms; JSON-ready result with per-seed values and summaries.

    ``progress``, if given, is called with (done, total) after each paired comparison.
    """
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    sets = settings(cfg)
    per_seed = {f"{r}={s:g}": {"full_acc": [], "excluded_acc": [], "full_nll": [], "excluded_nll": []}
                for r, s in sets}
    total, done = len(sets) * len(cfg.seeds), 0
    sizes = {}
    for seed in cfg.seeds:
        x, y, xt, yt = _split(cfg, seed)
        n_ex = int(round(cfg.exclude_fraction * len(y)))
        if n_ex < 1 or n_ex >= len(y):
            raise DigitsError(f"exclude_fraction = {cfg.exclude_fraction} excludes {n_ex} of {len(y)} "
                              "training images: need at least 1 and fewer than all")
        keep = np.sort(np.random.default_rng([seed, 1]).permutation(len(y))[n_ex:])
        sizes = {"train": int(len(y)), "train_excluded": int(len(keep)), "test": int(len(yt)),
                 "excluded": n_ex}
        for reg, s in sets:
            wd, p = (s, 0.0) if reg == "weight_decay" else (0.0, s)
            a_full, l_full = _train_eval(cfg, x, y, xt, yt, wd, p, seed)
            a_ex, l_ex = _train_eval(cfg, x[keep], y[keep], xt, yt, wd, p, seed)
            rec = per_seed[f"{reg}={s:g}"]
            rec["full_acc"].append(a_full)
            rec["excluded_acc"].append(a_ex)
            rec["full_nll"].append(l_full)
            rec["excluded_nll"].append(l_ex)
            done += 1
            if progress is not None:
                progress(done, total)
    rows = []
    for reg, s in sets:
        rec = per_seed[f"{reg}={s:g}"]
        fa, ea = np.array(rec["full_acc"]), np.array(rec["excluded_acc"])
        fl, el = np.array(rec["full_nll"]), np.array(rec["excluded_nll"])
        da, dl = ea - fa, el - fl
        m = len(fa)
        rows.append({
            "regulariser": reg, "strength": s, "seeds": m,
            "full_acc_mean": float(fa.mean()), "full_acc_std": float(fa.std(ddof=1)) if m > 1 else 0.0,
            "excluded_acc_mean": float(ea.mean()), "excluded_acc_std": float(ea.std(ddof=1)) if m > 1 else 0.0,
            "acc_diff_mean": float(da.mean()),
            "acc_diff_se": float(da.std(ddof=1) / math.sqrt(m)) if m > 1 else 0.0,
            "acc_wins": int((da > 0).sum()), "acc_losses": int((da < 0).sum()),
            "full_nll_mean": float(fl.mean()), "excluded_nll_mean": float(el.mean()),
            "nll_diff_mean": float(dl.mean()),
            "nll_diff_se": float(dl.std(ddof=1) / math.sqrt(m)) if m > 1 else 0.0,
        })
    cfg_d = asdict(cfg)
    return {"config": cfg_d, "sizes": sizes, "rows": rows, "per_seed": per_seed,
            "seconds": time.perf_counter() - t0,
            "versions": _versions()}


def _versions() -> dict:
    import sklearn
    import torch

    return {"numpy": np.__version__, "torch": torch.__version__, "scikit-learn": sklearn.__version__}


def digits_table_markdown(result: dict) -> str:
    """The result as a markdown table (accuracies in %, mean +/- std over seeds; paired differences
    ``excluded - full`` as mean +/- standard error; wins/losses count seeds where exclusion was
    better/worse in accuracy). ``result`` is what :func:`run_digits` returns or its JSON file."""
    if "rows" not in result:
        raise DigitsError("not a digits result: it has no 'rows' (pass what run_digits returns or its JSON)")
    cfg, sz = result["config"], result.get("sizes", {})
    head = (f"Train digits {tuple(cfg['train_classes'])}, test digits {tuple(cfg['test_classes'])}; "
            f"{sz.get('train', '?')} training images ({sz.get('excluded', '?')} excluded in the 5% arm), "
            f"{sz.get('test', '?')} test images; {len(cfg['seeds'])} seeds.\n\n")
    lines = ["| regulariser | strength | full acc (%) | 5% excluded acc (%) | diff acc (pp) | "
             "wins/losses | full NLL | excluded NLL | diff NLL |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        lines.append(
            f"| {r['regulariser'].replace('_', ' ')} | {r['strength']:g} | "
            f"{100 * r['full_acc_mean']:.2f} +/- {100 * r['full_acc_std']:.2f} | "
            f"{100 * r['excluded_acc_mean']:.2f} +/- {100 * r['excluded_acc_std']:.2f} | "
            f"{100 * r['acc_diff_mean']:+.2f} +/- {100 * r['acc_diff_se']:.2f} | "
            f"{r['acc_wins']}/{r['acc_losses']} | {r['full_nll_mean']:.4f} | {r['excluded_nll_mean']:.4f} | "
            f"{r['nll_diff_mean']:+.4f} +/- {r['nll_diff_se']:.4f} |")
    return head + "\n".join(lines) + "\n"


def plot_digits(result: dict, path: str | Path) -> Path:
    """PNG in the paper's style: test accuracy (top) and test cross-entropy (bottom) against the
    regularisation strength, full data (blue) and 5% excluded (red), mean +/- std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    regs = [r for r in ("weight_decay", "dropout") if any(row["regulariser"] == r for row in result["rows"])]
    fig, axes = plt.subplots(2, len(regs), figsize=(5.2 * len(regs), 6.4), dpi=110, squeeze=False)
    for j, reg in enumerate(regs):
        rows = [r for r in result["rows"] if r["regulariser"] == reg]
        pos = np.arange(len(rows))
        labels = [f"{r['strength']:g}" for r in rows]
        for key, ax, scale in (("acc", axes[0, j], 100.0), ("nll", axes[1, j], 1.0)):
            for arm, colour, dx in (("full", "tab:blue", -0.06), ("excluded", "tab:red", 0.06)):
                vals = np.array([result["per_seed"][f"{reg}={r['strength']:g}"][f"{arm}_{key}"] for r in rows])
                sd = vals.std(axis=1, ddof=1) if vals.shape[1] > 1 else np.zeros(len(rows))
                ax.errorbar(pos + dx, scale * vals.mean(axis=1), yerr=scale * sd, color=colour, marker="o",
                            capsize=3, label="full data" if arm == "full" else "5% excluded")
            if key == "acc":  # std bars of near-perfect accuracies would otherwise run past 100%
                ax.set_ylim(top=min(ax.get_ylim()[1], 100.25))
            ax.set_xticks(pos, labels)
            ax.set_xlabel("weight decay" if reg == "weight_decay" else "dropout probability")
            ax.set_ylabel("test accuracy (%)" if key == "acc" else "test cross-entropy")
            ax.grid(alpha=0.3)
        axes[0, j].set_title(f"digits {tuple(result['config']['train_classes'])} -> "
                             f"{tuple(result['config']['test_classes'])}, {reg.replace('_', ' ')}", fontsize=10)
        axes[0, j].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_digits(result: dict, out: str | Path, stem: str = "digits_exclusion") -> dict[str, str]:
    """Write ``STEM.json``, ``STEM.md`` (the table) and ``STEM.png`` under ``out``; returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / f"{stem}.json", "md": out / f"{stem}.md", "png": out / f"{stem}.png"}
    paths["json"].write_text(json.dumps(result, indent=1))
    paths["md"].write_text(digits_table_markdown(result))
    plot_digits(result, paths["png"])
    return {k: str(v) for k, v in paths.items()}


__all__: Sequence[str] = ("DigitsConfig", "DigitsError", "digits_table_markdown", "plot_digits", "run_digits",
                          "settings", "write_digits")
