"""Paper-style tables and plots from finished runs (every ``result.json`` under a folder).

The unit of replication is the run seed: a cell's "mean ± std" is the mean and standard deviation
(ddof 0, the spread, not an error of the mean) over seeds of each run's own figure, which is
itself the mean over the evaluation sets. A cell without runs is ``—``; a cell with one seed shows
its value and ``± 0`` is not invented (``n=1`` is shown instead).

``deletion: none`` keeps everything, which is random deletion with alpha = 1: the alpha tables
count such runs in the alpha = 1 column (a grid that has both gets both, pooled by seed).

Comparisons (deletion against alpha = 1, a strategy against random) are made only between runs of
the same environment, training protocol and policy, paired by seed, and their verdicts come from
a paired bootstrap interval (:mod:`.stats`), never from the sign of a mean. The best alpha < 1 is
chosen on the selection seeds and scored on the other seeds only (held-out selection), so the
choice never sees the runs it is scored on. Files written before training protocols existed
(no ``config.train_protocol``) count as ``early-stopping``. Several folders can be read as one study
(:func:`load_studies`); where an environment's runs there used several policies, :mod:`.across`
also states each effect as the mean over those policies of the differences made within each.

Two gaps are shown side by side: the paper's (``(J* - J_pi) / |J*|``, max over a set's contexts)
and the normalised gap (``(J* - J_pi) / (J* - J_random)``, the shortfall as a share of what the
true context gains over random actions). A file without ``normalised_gap`` has it recomputed from
its per-context ``eval`` list and the policy's ``j_star.json`` ``j_random`` table where both exist
(and the artifact's J* was the one the run used); otherwise it is ``—``.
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
from ..evaluate.gaps import normalised_gap, robustness_gap
from .stats import HELPS, HURTS, NO_DIFF, Interval, paired_interval

DASH = "—"
ESTIMATOR_ORDER = ("mlp-wide", "mlp-narrow", "lstm", "gru")
STRATEGY_ORDER = ("stale", "random", "uniform")
PLOTS = ("gap_vs_alpha.png", "store_by_origin_round.png", "val_loss.png", "deployment_loss.png",
         "loss_by_origin_round.png")
LEGACY_PROTOCOL = "early-stopping"  # what a file without config.train_protocol was trained under
DEFAULT_SELECT_SEEDS = (0, 1, 2)
METRICS = {"gap": "paper's gap", "norm": "normalised gap"}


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
    protocol: str = LEGACY_PROTOCOL
    policy_digest: str = ""
    gap_per_set: tuple[float, ...] = ()
    norm_gap: float | None = None
    norm_per_set: tuple[float, ...] = ()
    baseline_norm_gap: float | None = None
    norm_source: str = ""  # "file", "recomputed" or why it is missing
    matched_uniform: bool = False  # uniform sized to random's expected survivors (files with a protocol)

    @property
    def envkey(self) -> str:
        return f"{self.env} ({','.join(self.features)})"

    @property
    def cell(self) -> tuple[str, str, str]:
        """What must be equal for two runs to be compared: environment, protocol, policy."""
        return (self.envkey, self.protocol, self.policy_digest)

    @property
    def alpha_key(self) -> float:
        """alpha as the alpha tables see it (``none`` is alpha = 1)."""
        return 1.0 if self.deletion == "none" else round(self.alpha, 6)

    @property
    def as_random(self) -> bool:
        return self.deletion in ("random", "none")

    def value(self, metric: str) -> float | None:
        return self.gap if metric == "gap" else self.norm_gap

    def per_set(self, metric: str) -> tuple[float, ...]:
        return self.gap_per_set if metric == "gap" else self.norm_per_set


def _num(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# -- the normalised gap ---------------------------------------------------------------------------

_JSTAR_CACHE: dict[str, dict | None] = {}


#: where a policy that was shipped once is kept after a retraining replaced it (a checkout only;
#: an installed package has no such folder)
ATTEMPTS = Path(__file__).resolve().parents[3] / "policy-attempts"

_DIGESTS: dict[str, str | None] = {}


def _digest_of(folder: Path) -> str | None:
    from ..runtime.config import policy_digest

    key = str(folder)
    if key not in _DIGESTS:
        try:
            _DIGESTS[key] = policy_digest(folder)
        except (OSError, ForgetfulError):
            _DIGESTS[key] = None
    return _DIGESTS[key]


def _j_star_table(d: dict) -> tuple[dict | None, str]:
    """The policy's ``j_star.json``: of the run's own artifact folder, the shipped one and the
    folders of ``policy-attempts/``, the one whose digest is the run's (a shipped policy retrained
    since is found where its artifact was kept); without such a match, the run's own folder, else
    the shipped one."""
    from ..policy.shipped import shipped_policy_dir

    c = d["config"]
    cands = []
    pdir = (d.get("policy") or {}).get("dir")
    if pdir:
        cands.append(Path(pdir))
    try:
        cands.append(shipped_policy_dir(c["env"], c["features"]))
    except (ForgetfulError, KeyError, ValueError):
        pass
    digest = (d.get("policy") or {}).get("digest")
    if digest:
        kept = sorted(p for p in ATTEMPTS.iterdir() if p.is_dir()) if ATTEMPTS.is_dir() else []
        match = next((p for p in [*cands, *kept] if (p / "j_star.json").is_file() and _digest_of(p) == digest), None)
        if match is not None:
            cands.insert(0, match)
    for p in cands:
        f = p / "j_star.json"
        key = str(f)
        if key not in _JSTAR_CACHE:
            try:
                _JSTAR_CACHE[key] = json.loads(f.read_text())
            except (OSError, ValueError):
                _JSTAR_CACHE[key] = None
        if _JSTAR_CACHE[key] is not None:
            return _JSTAR_CACHE[key], key
    return None, "no j_star.json"


def _artifact_baseline(d: dict, data: dict) -> dict | None:
    """The default context's normalised gap from the artifact alone (its J*, J_default, J_random at
    the first ``contexts_per_set`` contexts), valid only where the run used the artifact's J* and
    J_default (``eval_protocol.j_star_from_artifact``)."""
    proto = d.get("eval_protocol") or {}
    m = proto.get("contexts_per_set")
    if not proto.get("j_star_from_artifact") or not m or "j_default" not in data:
        return None
    try:
        js, jd = [r[:m] for r in data["j_star"]], [r[:m] for r in data["j_default"]]
        # the artifact must be the run's policy: its tables give the default-context robustness
        # gap the run recorded (a policy retrained since, in the same folder, does not)
        ran = [float(v) for v in ((d.get("baseline") or {}).get("robustness_gap") or {}).get("per_set") or ()]
        if not ran or not np.allclose(robustness_gap(js, jd)["per_set"], ran, rtol=1e-9, atol=1e-9):
            return None
        return normalised_gap(js, jd, [r[:m] for r in data["j_random"]])
    except (ForgetfulError, ValueError, TypeError):
        return None


def recompute_normalised(d: dict) -> tuple[dict | None, dict | None, str]:
    """(estimator's, default context's) normalised gap of a result without one, from its ``eval``
    list and the policy's ``j_random`` table, or ``(None, None, why not)``.

    The eval entries are the first ``eval_protocol.contexts_per_set`` contexts of each set, in
    order; the artifact's table is used only if its J* at those contexts is the J* the run used
    (else J_random would belong to another protocol)."""
    ev = d.get("eval") or []
    data, _ = _j_star_table(d)
    if data is None or "j_random" not in data:
        return None, None, "no j_random in the policy's j_star.json"
    if not ev:
        return None, _artifact_baseline(d, data), "no eval list in the file"
    by_set: dict[int, list[dict]] = defaultdict(list)
    for x in ev:
        by_set[int(x["set"])].append(x)
    js, jp, jd, jr = [], [], [], []
    for si in sorted(by_set):
        rows = by_set[si]
        try:
            ref_star = data["j_star"][si][:len(rows)]
            ref_rand = data["j_random"][si][:len(rows)]
        except (IndexError, KeyError, TypeError):
            return None, None, f"j_star.json has no set {si}"
        if len(ref_star) != len(rows) or not np.allclose([r["j_star"] for r in rows], ref_star, rtol=1e-9, atol=1e-9):
            return None, None, "the run's J* is not the artifact's (another evaluation protocol)"
        js.append([r["j_star"] for r in rows]), jp.append([r["j_pi"] for r in rows])
        jd.append([r.get("j_default", float("nan")) for r in rows]), jr.append(ref_rand)
    try:
        est = normalised_gap(js, jp, jr)
    except ForgetfulError as e:
        return None, None, str(e)
    try:
        base = normalised_gap(js, jd, jr) if np.all(np.isfinite(np.asarray(jd, dtype=float))) else None
    except ForgetfulError:
        base = None
    return est, base, "recomputed"


def _per_set(x) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in (x or {}).get("per_set") or ())
    except (TypeError, ValueError):
        return ()


def load_results(folder: str | Path) -> list[Entry]:
    """Every readable ``result.json`` of the study in ``folder``, one entry per run id: where
    ``folder`` has a ``runs/`` subfolder (a sweep's or an export's layout), the study is
    ``runs/<run_id>/result.json`` only, so another study committed below it (``docs/results/paper/``
    inside ``docs/results/``) is not mixed in; otherwise every ``result.json`` below ``folder``."""
    root = Path(folder)
    if not root.is_dir():
        raise ForgetfulError(f"report: {str(root)!r} is not a folder")
    out: dict[str, Entry] = {}
    runs = root / "runs"
    for p in (sorted(runs.glob("*/result.json")) if runs.is_dir() else sorted(root.rglob("result.json"))):
        try:
            d = json.loads(p.read_text())
            c = d["config"]
            base = d.get("baseline") or {}
            ng, bng, src = d.get("normalised_gap"), base.get("normalised_gap"), "file"
            if ng is None:
                ng, bng, src = recompute_normalised(d)
            protocol = str(c.get("train_protocol") or LEGACY_PROTOCOL)
            e = Entry(
                run_id=str(d.get("run_id") or c.get("run_id") or p.parent.name), env=str(c["env"]),
                features=tuple(c["features"]), estimator=str(c["estimator"]), deletion=str(c["deletion"]),
                alpha=float(c["alpha"]), seed=int(c.get("seed", d.get("seed", 0))),
                gap=float(d["robustness_gap"]["mean"]), gap_set_std=float(d["robustness_gap"].get("std", float("nan"))),
                mean_gap=float(d["mean_gap"]["mean"]),
                baseline_gap=_num(base.get("robustness_gap", {}).get("mean")),
                baseline_mean_gap=_num(base.get("mean_gap", {}).get("mean")),
                rounds=tuple(d.get("rounds") or ()), path=p, protocol=protocol,
                policy_digest=str((d.get("policy") or {}).get("digest") or ""),
                gap_per_set=_per_set(d["robustness_gap"]),
                norm_gap=_num((ng or {}).get("mean")), norm_per_set=_per_set(ng),
                baseline_norm_gap=_num((bng or {}).get("mean")), norm_source=src,
                matched_uniform="train_protocol" in c)
        except (OSError, ValueError, KeyError, TypeError):
            continue  # not a forgetful result (or half-written): a report reads what it can
        out.setdefault(e.run_id, e)
    return list(out.values())


def load_studies(folders) -> list[Entry]:
    """The studies of several folders (:func:`load_results` of each) as one: a run found in two of
    them (the same run id and policy) counts once."""
    out: dict[tuple[str, str], Entry] = {}
    for folder in folders:
        for e in load_results(folder):
            out.setdefault((e.run_id, e.policy_digest), e)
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
        groups[(_cell_label(e.cell), e.protocol, e.estimator, e.deletion, e.alpha if e.deletion != "none" else 1.0)].append(e)
    envs = sorted({k[:2] for k in groups})
    ests = _order({k[2] for k in groups}, ESTIMATOR_ORDER)
    rows = []
    for env in envs:
        for est in ests:
            for k in sorted((k for k in groups if k[:2] == env and k[2] == est), key=lambda k: (k[3], k[4])):
                g = groups[k]
                rows.append([env[0], env[1], est, k[3], _alpha_s(k[4]), str(len(g)), fmt([e.gap for e in g]),
                             _f(float(np.mean([e.gap_set_std for e in g]))), fmt([e.mean_gap for e in g]),
                             fmt([e.baseline_gap for e in g]), fmt([e.norm_gap for e in g]),
                             fmt([e.baseline_norm_gap for e in g])])
    return _table(["environment", "protocol", "estimator", "deletion", "alpha", "seeds", "robustness gap",
                   "std over sets (mean)", "mean gap", "default-context gap", "normalised gap",
                   "default-context normalised gap"], rows)


def alpha_table(entries: list[Entry], estimator: str) -> str:
    sel = [e for e in entries if e.estimator == estimator and e.as_random]
    alphas = sorted({e.alpha_key for e in entries if e.as_random})  # columns even where this estimator has none
    cells = sorted({e.cell for e in entries})
    rows = []
    for cell in cells:
        row = [_cell_label(cell), cell[1]]
        for a in alphas:
            row.append(fmt([e.gap for e in sel if e.cell == cell and e.alpha_key == a]))
        rows.append(row)
    return _table(["environment", "protocol"] + [f"alpha {_alpha_s(a)}" for a in alphas], rows if alphas else [])


def _by_seed_mean(es: list[Entry]) -> float | None:
    s = _stats([e.gap for e in es])
    return s[0] if s else None


def strategy_table(entries: list[Entry]) -> str:
    """stale / random / uniform at the alphas where stale or uniform ran, averaged over environments
    of one protocol (an environment counts in a row only if it has all three strategies there).
    Descriptive only (the paper's layout); the verdicts are in the paired table."""
    rows = []
    alphas = sorted({e.alpha for e in entries if e.deletion in ("stale", "uniform")})
    for proto in sorted({e.protocol for e in entries}):
        mine = [e for e in entries if e.protocol == proto]
        for est in _order({e.estimator for e in mine}, ESTIMATOR_ORDER):
            for a in alphas:
                per = {s: [] for s in STRATEGY_ORDER}
                envs_used = []
                for cell in sorted({e.cell for e in mine}):
                    means = {s: _by_seed_mean([e for e in mine if e.estimator == est and e.cell == cell and
                                                e.deletion == s and abs(e.alpha - a) < 1e-9]) for s in STRATEGY_ORDER}
                    if all(v is not None for v in means.values()):
                        for s in STRATEGY_ORDER:
                            per[s].append(means[s])
                        envs_used.append(cell[0].split(" ")[0])
                if not envs_used:
                    continue
                vals = [_f(float(np.mean(per[s]))) for s in STRATEGY_ORDER]
                rows.append([proto, est, _alpha_s(a)] + vals + [str(len(envs_used)), ", ".join(envs_used)])
    return _table(["protocol", "estimator", "alpha", "stale", "random", "uniform", "environments", "which"], rows)


def training_table(entries: list[Entry]) -> str:
    """How much training each (protocol, estimator, deletion, alpha) got: gradient steps per round
    (``rounds[].gradient_steps``, recorded since the training protocols exist) and epochs per round,
    mean and range over every run and round. Under ``fixed-steps`` the steps column must be one
    number; under ``early-stopping`` it moves with the data held."""
    groups: dict[tuple, list[Entry]] = defaultdict(list)
    for e in entries:
        groups[(e.protocol, e.estimator, e.deletion, e.alpha_key)].append(e)
    rank = {x: i for i, x in enumerate(ESTIMATOR_ORDER)}
    rows = []
    for k in sorted(groups, key=lambda k: (k[0], rank.get(k[1], len(rank)), k[1], k[2], k[3])):
        cols = []
        for key in ("gradient_steps", "epochs"):
            v = [x for e in groups[k] for r in e.rounds if (x := _num(r.get(key))) is not None]
            cols.append(f"{np.mean(v):.1f} ({min(v):g}-{max(v):g})" if v else DASH)
        rows.append([k[0], k[1], k[2], _alpha_s(k[3]), str(len(groups[k]))] + cols)
    return _table(["protocol", "estimator", "deletion", "alpha", "runs", "gradient steps per round: mean (range)",
                   "epochs per round: mean (range)"], rows)


def size_table(input_dim: int = 23, output_dim: int = 2) -> str:
    from ..estimator.models import describe

    rows = [[r["name"], f"{r['params']:,}", f"{r['macs']:,}"] for r in describe(input_dim, output_dim)]
    return _table(["estimator", "parameters", "multiply-accumulates per step"], rows)


# -- seeds: which select, which score -----------------------------------------------------------

@dataclass(frozen=True)
class SeedSplit:
    """Selection seeds (the best alpha < 1 is chosen on them) and scoring seeds (the choice is
    scored on them, paired with alpha = 1); disjoint by construction. ``note`` says why a default
    split is impossible (too few seeds in the results); an explicit bad split is an error instead."""

    select: tuple[int, ...]
    score: tuple[int, ...]
    note: str = ""

    @property
    def ok(self) -> bool:
        return bool(self.select) and bool(self.score)

    def describe(self) -> str:
        return (f"selection seeds {', '.join(map(str, self.select)) or DASH}; "
                f"scoring seeds {', '.join(map(str, self.score)) or DASH}")


def parse_seeds(text: str, flag: str) -> tuple[int, ...]:
    """``"0,1,2"`` -> ``(0, 1, 2)``; anything else is a one-line error naming ``flag`` and the value."""
    parts = [p.strip() for p in str(text).split(",")]
    if not str(text).strip() or any(not p for p in parts):
        raise ForgetfulError(f"{flag} {text!r} is empty or has an empty item; give seeds like 0,1,2")
    out = []
    for p in parts:
        try:
            out.append(int(p))
        except ValueError:
            raise ForgetfulError(f"{flag} {text!r}: {p!r} is not a seed (an integer)") from None
    if len(set(out)) != len(out):
        raise ForgetfulError(f"{flag} {text!r} names a seed twice")
    return tuple(out)


def seed_split(entries: list[Entry], select: tuple[int, ...] | None = None,
               score: tuple[int, ...] | None = None) -> SeedSplit:
    """The split the report uses. Explicit seeds must exist in the results and must not overlap;
    the default is selection 0-2 (those present) and scoring on every other seed present."""
    present = sorted({e.seed for e in entries})
    have = ", ".join(map(str, present)) or "none"
    for flag, seeds in (("--select-seeds", select), ("--score-seeds", score)):
        if seeds is not None:
            if not seeds:
                raise ForgetfulError(f"{flag} is empty; give at least one seed")
            missing = [s for s in seeds if s not in present]
            if missing:
                raise ForgetfulError(f"{flag} {','.join(map(str, seeds))}: no run in the results has seed "
                                     f"{', '.join(map(str, missing))} (seeds present: {have})")
    if select is not None and score is not None:
        both = sorted(set(select) & set(score))
        if both:
            raise ForgetfulError(f"--select-seeds {','.join(map(str, select))} and --score-seeds "
                                 f"{','.join(map(str, score))} overlap in seed {', '.join(map(str, both))}: "
                                 "a seed used to choose alpha cannot score the choice")
    if select is None and score is None:
        sel = tuple(s for s in DEFAULT_SELECT_SEEDS if s in present)
        sc = tuple(s for s in present if s not in sel)
        note = "" if sel and sc else (f"no held-out split: the default selection seeds 0-2 leave "
                                      f"{'no selection seed' if not sel else 'no seed to score on'} "
                                      f"(seeds present: {have}); pass --select-seeds")
        return SeedSplit(sel, sc, note)
    if select is None:
        select = tuple(s for s in present if s not in score)
    if score is None:
        score = tuple(s for s in present if s not in select)
    if not select:
        raise ForgetfulError(f"--score-seeds {','.join(map(str, score))} leaves no seed to select on (seeds present: {have})")
    if not score:
        raise ForgetfulError(f"--select-seeds {','.join(map(str, select))} leaves no seed to score on (seeds present: {have})")
    return SeedSplit(tuple(select), tuple(score))


# -- comparisons --------------------------------------------------------------------------------

def policies_note(cells) -> str:
    """`` (K policies)`` where the cells pooled hold more policies than environments, else ``""``."""
    cells = set(cells)
    return f" ({len(cells)} policies)" if len(cells) > len({c[0] for c in cells}) else ""


def _cell_label(cell: tuple[str, str, str]) -> str:
    env, _, digest = cell
    return env + (f" · policy {digest[:8]}" if digest else "")


def _by_seed(es: list[Entry], metric: str) -> dict[int, float]:
    """seed -> the metric (mean over duplicates of a seed, e.g. ``none`` beside random alpha 1)."""
    acc: dict[int, list[float]] = defaultdict(list)
    for e in es:
        v = e.value(metric)
        if v is not None and math.isfinite(v):
            acc[e.seed].append(v)
    return {s: float(np.mean(v)) for s, v in acc.items()}


def _sets_by_seed(es: list[Entry], metric: str) -> dict[int, tuple[float, ...]]:
    out: dict[int, tuple[float, ...]] = {}
    for e in sorted(es, key=lambda e: e.run_id):
        if e.per_set(metric) and e.seed not in out:
            out[e.seed] = e.per_set(metric)
    return out


def _pairs(a: dict, b: dict, seeds) -> tuple[list[float], list[float]]:
    keys = [s for s in seeds if s in a and s in b]
    return [a[s] for s in keys], [b[s] for s in keys]


def _set_pairs(a: dict, b: dict, seeds) -> tuple[list[float], list[float]]:
    xa, xb = [], []
    for s in seeds:
        if s in a and s in b and len(a[s]) == len(b[s]):
            xa += list(a[s])
            xb += list(b[s])
    return xa, xb


@dataclass(frozen=True)
class HeldOut:
    """Deletion against alpha = 1 in one cell and estimator, for one metric: the alpha chosen on
    the selection seeds and the paired interval of (chosen - alpha 1) on the scoring seeds only."""

    cell: tuple[str, str, str]
    estimator: str
    metric: str
    alpha: float | None
    insample_alpha: float | None
    alpha1_mean: float | None
    chosen_mean: float | None
    by_seed: Interval
    by_set: Interval
    diffs: tuple[float, ...] = ()  # chosen - alpha 1 per scoring seed (the pooled table's units)


def _choose(cands: dict[float, dict[int, float]], seeds) -> float | None:
    means = {a: np.mean([v[s] for s in seeds if s in v]) for a, v in cands.items() if any(s in v for s in seeds)}
    return min(means, key=lambda a: (means[a], a)) if means else None


def held_out(entries: list[Entry], split: SeedSplit, metric: str = "gap") -> list[HeldOut]:
    """Per (cell, estimator) of random-deletion runs with alpha = 1 and some alpha < 1."""
    out = []
    cells = sorted({e.cell for e in entries if e.as_random})
    for cell in cells:
        sel = [e for e in entries if e.cell == cell and e.as_random]
        for est in _order({e.estimator for e in sel}, ESTIMATOR_ORDER):
            mine = [e for e in sel if e.estimator == est]
            one = _by_seed([e for e in mine if e.alpha_key == 1.0], metric)
            cands = {a: _by_seed([e for e in mine if e.alpha_key == a], metric)
                     for a in sorted({e.alpha_key for e in mine}) if a < 1}
            cands = {a: v for a, v in cands.items() if v}
            if not one or not cands:
                continue
            insample = _choose(cands, sorted({s for v in cands.values() for s in v}))
            a = _choose(cands, split.select) if split.ok else None
            if a is None:
                empty = Interval(float("nan"), float("nan"), float("nan"), 0)
                out.append(HeldOut(cell, est, metric, None, insample, None, None, empty, empty))
                continue
            x, y = _pairs(one, cands[a], split.score)
            sa = _sets_by_seed([e for e in mine if e.alpha_key == 1.0], metric)
            sb = _sets_by_seed([e for e in mine if e.alpha_key == a], metric)
            xs, ys = _set_pairs(sa, sb, split.score)
            out.append(HeldOut(cell, est, metric, a, insample,
                               float(np.mean(x)) if x else None, float(np.mean(y)) if y else None,
                               paired_interval(x, y), paired_interval(xs, ys),
                               tuple(float(q - p) for p, q in zip(x, y))))
    return out


def held_out_table(rows: list[HeldOut]) -> str:
    body = []
    for r in rows:
        body.append([_cell_label(r.cell), r.cell[1], r.estimator,
                     _alpha_s(r.alpha) if r.alpha is not None else DASH,
                     _alpha_s(r.insample_alpha) if r.insample_alpha is not None else DASH,
                     _f(r.alpha1_mean, 3), _f(r.chosen_mean, 3), r.by_seed.text(), r.by_seed.label if r.alpha is not None else DASH,
                     r.by_set.text(), r.by_set.label if r.alpha is not None else DASH])
    return _table(["environment", "protocol", "estimator", "alpha chosen (selection seeds)", "in-sample choice (all seeds)",
                   "alpha = 1 (scoring seeds)", "chosen alpha (scoring seeds)", "difference [95% CI], unit: seed",
                   "verdict (seeds)", "difference [95% CI], unit: set x seed", "verdict (sets)"], body)


def pooled_table(rows: list[HeldOut], keep=lambda cell: True) -> str:
    """Per protocol and estimator, the held-out differences of every environment pooled: the unit
    resampled is an (environment, scoring seed) pair. Cells for which ``keep`` is false (those
    whose policy barely uses the context) stay out of the pool."""
    groups: dict[tuple[str, str], list[HeldOut]] = defaultdict(list)
    for r in rows:
        if r.alpha is not None and r.diffs and keep(r.cell):
            groups[(r.cell[1], r.estimator)].append(r)
    body = []
    rank = {e: i for i, e in enumerate(ESTIMATOR_ORDER)}
    for (proto, est) in sorted(groups, key=lambda k: (k[0], rank.get(k[1], len(rank)), k[1])):
        rs = groups[(proto, est)]
        d = [x for r in rs for x in r.diffs]
        iv = paired_interval(np.zeros(len(d)), d)
        n = str(len({r.cell[0] for r in rs})) + policies_note(r.cell for r in rs)
        body.append([proto, est, n, str(len(d)), iv.text(), iv.label])
    return _table(["protocol", "estimator", "environments", "units (environment x scoring seed)",
                   "difference [95% CI]", "verdict"], body)


MAX_SPLITS = 20


def split_sensitivity(entries: list[Entry], split: SeedSplit, metric: str = "gap") -> str:
    """The held-out verdict under every split of the seeds present into as many selection seeds as
    ``split`` has and scoring seeds for the rest (at most ``MAX_SPLITS`` splits): how much a cell's
    verdict depends on which seeds were held out. The splits reuse the same runs, so their counts
    are not independent evidence; they are a robustness check of one split's verdict."""
    from itertools import combinations

    present = sorted({e.seed for e in entries})
    k = len(split.select)
    combos = list(combinations(present, k)) if split.ok and 0 < k < len(present) else []
    if not combos or len(combos) > MAX_SPLITS:
        return _table(["environment", "protocol", "estimator", "splits", "helps", "hurts",
                       "no detectable difference", "alphas chosen"], [])
    counts: dict[tuple, dict[str, int]] = {}
    chosen: dict[tuple, dict[float, int]] = {}
    for sel in combos:
        sp = SeedSplit(tuple(sel), tuple(s for s in present if s not in sel))
        for r in held_out(entries, sp, metric):
            key = (r.cell, r.estimator)
            c = counts.setdefault(key, defaultdict(int))
            c[r.by_seed.label if r.alpha is not None else DASH] += 1
            if r.alpha is not None:
                chosen.setdefault(key, defaultdict(int))[r.alpha] += 1
    body = []
    for key, c in counts.items():
        ch = chosen.get(key, {})
        body.append([_cell_label(key[0]), key[0][1], key[1], str(sum(c.values())), str(c.get(HELPS, 0)),
                     str(c.get(HURTS, 0)), str(c.get(NO_DIFF, 0)),
                     ", ".join(f"{_alpha_s(a)}: {n}" for a, n in sorted(ch.items())) or DASH])
    return _table(["environment", "protocol", "estimator", "splits", "helps", "hurts",
                   "no detectable difference", "alphas chosen"], body)


@dataclass(frozen=True)
class StrategyDiff:
    """A strategy against random deletion at the same alpha, paired by seed (every seed: no choice
    is made, so none is held out)."""

    cell: tuple[str, str, str]
    estimator: str
    alpha: float
    strategy: str
    metric: str
    random_mean: float | None
    strategy_mean: float | None
    by_seed: Interval
    data_ratio: float | None  # trained trajectories summed over rounds, strategy / random, mean over seeds
    matched: bool | None  # uniform only: sized to random's expected survivors
    last_ratio: float | None = None  # the same in the last round (the set the evaluated estimator saw last)
    pairs: tuple[tuple[float, float], ...] = ()  # (random, strategy) per seed, the interval's data


def _trained(e: Entry, last: bool = False) -> float | None:
    rs = sorted(e.rounds, key=lambda r: r.get("round", 0))
    v = [_num(r.get("trained_trajectories")) for r in (rs[-1:] if last else rs)]
    return float(sum(v)) if v and all(x is not None for x in v) else None


def _ratio(a: list[Entry], b: list[Entry], seeds, last: bool) -> float | None:
    """mean over seeds of trained(b) / trained(a) (first run of each seed)."""
    out = []
    for sd in seeds:
        ta = [_trained(e, last) for e in a if e.seed == sd]
        tb = [_trained(e, last) for e in b if e.seed == sd]
        if ta and tb and ta[0] and tb[0] is not None:
            out.append(tb[0] / ta[0])
    return float(np.mean(out)) if out else None


STRATEGIES_VS_RANDOM = ("stale", "uniform", "age-weighted")  # paired with random at their own alpha
ADAPTIVE_AGAINST = (0.8, 1.0)  # adaptive (its alpha is its set's largest) is paired with random at these


def strategy_diffs(entries: list[Entry], metric: str = "gap") -> list[StrategyDiff]:
    out = []
    for cell in sorted({e.cell for e in entries}):
        here = [e for e in entries if e.cell == cell]
        for est in _order({e.estimator for e in here}, ESTIMATOR_ORDER):
            mine = [e for e in here if e.estimator == est]
            pairs = [(a, s, [e for e in mine if e.deletion == s and abs(e.alpha - a) < 1e-9])
                     for a in sorted({e.alpha for e in mine if e.deletion in STRATEGIES_VS_RANDOM})
                     for s in STRATEGIES_VS_RANDOM]
            adaptive = [e for e in mine if e.deletion == "adaptive"]
            pairs += [(a, "adaptive", adaptive) for a in ADAPTIVE_AGAINST if adaptive]
            for a, s, es in pairs:
                if not es:
                    continue
                rnd = [e for e in mine if e.as_random and abs(e.alpha_key - a) < 1e-9]
                r_by, s_by = _by_seed(rnd, metric), _by_seed(es, metric)
                x, y = _pairs(r_by, s_by, sorted(set(r_by) & set(s_by)))
                both = sorted({e.seed for e in rnd} & {e.seed for e in es})
                out.append(StrategyDiff(cell, est, a, s, metric, float(np.mean(x)) if x else None,
                                        float(np.mean(y)) if y else None, paired_interval(x, y),
                                        _ratio(rnd, es, both, False),
                                        all(e.matched_uniform for e in es) if s == "uniform" else None,
                                        _ratio(rnd, es, both, True), tuple(zip(x, y))))
    return out


def strategy_diff_table(rows: list[StrategyDiff]) -> str:
    body = []
    for r in rows:
        data = (DASH if r.data_ratio is None or r.last_ratio is None else
                f"{100 * (r.last_ratio - 1):+.0f}% / {100 * (r.data_ratio - 1):+.0f}%")
        if r.strategy == "uniform":
            data += " (matched)" if r.matched else " (unmatched)"
        body.append([_cell_label(r.cell), r.cell[1], r.estimator, _alpha_s(r.alpha), r.strategy,
                     str(r.by_seed.n), _f(r.random_mean, 3), _f(r.strategy_mean, 3), r.by_seed.text(),
                     r.by_seed.label if r.by_seed.n else DASH, data])
    return _table(["environment", "protocol", "estimator", "alpha", "strategy", "seeds", "random", "strategy",
                   "strategy - random [95% CI], unit: seed", "verdict",
                   "trained trajectories vs random: last round / all rounds"], body)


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


def _alpha_lines(entries: list[Entry], path: Path, has, points, what: str, xlabel: str, ylabel: str) -> None:
    """One panel per (environment, protocol, estimator) whose files ``has`` a round figure, one line
    per alpha of random deletion: the mean over seeds of ``points(entry) -> [(x, value)]``."""
    plt = _plt()
    sel, panels = _panels(entries, has)
    if not panels:
        fig, ax = plt.subplots(figsize=(5, 3))
        _empty(ax, f"no {what} in these results\n(the runs predate it)")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return
    ncol = min(4, len(panels))
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.0 * ncol, 3.2 * nrow), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (cell, est) in zip(axes.flat, panels):
        mine = [e for e in sel if e.cell == cell and e.estimator == est]
        for a in sorted({e.alpha_key for e in mine}):
            per: dict[int, list[float]] = defaultdict(list)
            for e in (x for x in mine if x.alpha_key == a):
                for x, v in points(e):
                    per[x].append(v)
            if per:
                xs = sorted(per)
                ax.plot(xs, [np.mean(per[k]) for k in xs], marker="o", label=f"alpha {_alpha_s(a)}")
        _integer_x(ax)
        ax.set_yscale("log"), ax.set_xlabel(xlabel), ax.set_ylabel(ylabel)
        ax.set_title(f"{cell[0].split(' ')[0]} · {est} · {cell[1]}", fontsize=9)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_deployment_loss(entries: list[Entry], path: Path) -> None:
    """Deployment loss (phi_i's MSE on fresh trajectories collected with phi_i in the loop, never
    trained on) against round, one line per alpha of random deletion (mean over seeds), one panel
    per (environment, protocol, estimator) whose files carry it."""
    def points(e: Entry):
        return [(int(r["round"]), v) for r in e.rounds if (v := _num(r.get("deployment_loss"))) is not None]

    _alpha_lines(entries, path, lambda r: _num(r.get("deployment_loss")) is not None, points, "deployment_loss",
                 "round i", "deployment MSE of phi_i")


def _panels(entries: list[Entry], has) -> tuple[list[Entry], list[tuple]]:
    sel = [e for e in entries if e.as_random and any(has(r) for r in e.rounds)]
    rank = {x: i for i, x in enumerate(ESTIMATOR_ORDER)}
    return sel, sorted({(e.cell, e.estimator) for e in sel}, key=lambda k: (k[0], rank.get(k[1], len(rank)), k[1]))


def plot_loss_by_origin(entries: list[Entry], path: Path) -> None:
    """The last round's estimator, scored on each origin round's surviving trajectories
    (``rounds[-1].loss_by_origin_round``), one line per alpha (mean over seeds): whether the
    estimator the run ends with fits old rounds' data differently from recent rounds'."""
    def points(e: Entry):
        last = max(e.rounds, key=lambda r: r.get("round", 0))
        return [(int(o), float(v)) for o, v in (last.get("loss_by_origin_round") or {}).items()
                if _num(v) is not None]

    _alpha_lines(entries, path, lambda r: bool(r.get("loss_by_origin_round")), points, "loss_by_origin_round",
                 "origin round of the data", "MSE of the last estimator")


# -- the report ---------------------------------------------------------------------------------

def _norm_note(entries: list[Entry]) -> str:
    n_file = sum(e.norm_source == "file" for e in entries)
    n_re = sum(e.norm_source == "recomputed" for e in entries)
    missing = defaultdict(int)
    for e in entries:
        if e.norm_source not in ("file", "recomputed"):
            missing[e.norm_source] += 1
    txt = f"Normalised gap: from the file in {n_file} runs, recomputed from `eval` and `j_random` in {n_re}"
    if missing:
        txt += "; missing in " + ", ".join(f"{n} ({why})" for why, n in sorted(missing.items()))
    n_base = sum(e.baseline_norm_gap is not None for e in entries)
    return txt + (f". Default-context normalised gap in {n_base} runs (from the artifact's J*, J_default and "
                  "J_random where the file has no eval list; contexts where J* does not beat J_random have no "
                  "gain to lose and are left out of a set's maximum).")


def report_markdown(entries: list[Entry], split: SeedSplit, estimator: str = "lstm", title: str = "") -> str:
    """Every table of the report as one Markdown document (what ``tables.md`` holds)."""
    seeds = sorted({e.seed for e in entries})
    protos = sorted({e.protocol for e in entries})
    unmatched = sorted({e.cell[0].split(" ")[0] for e in entries if e.deletion == "uniform" and not e.matched_uniform})
    parts = [
        f"# forgetful report: {title}",
        f"{len(entries)} runs; environments: {', '.join(sorted({e.envkey for e in entries})) or DASH}; "
        f"training protocols: {', '.join(protos) or DASH}; seeds: {', '.join(map(str, seeds)) or DASH}. "
        "Cells: mean ± std over seeds of each run's figure (the mean over its evaluation sets); `—`: no runs. "
        + _norm_note(entries),
    ]
    from .paper import section

    # each metric's held-out rows and strategy differences (bootstraps) are computed once, for the
    # "beside the paper" part and for the tables below
    held = {metric: held_out(entries, split, metric) for metric in METRICS}
    diffs = {metric: strategy_diffs(entries, metric) for metric in METRICS}
    parts += section(entries, split, held["gap"], diffs["gap"], held["norm"], diffs["norm"])
    from .across import section as across_policies
    from .paper import PAPER_GAP_MIN_ABS_J_STAR, cell_value_of_information, context_blind_envs, near_zero_envs, pooled_in

    vois = cell_value_of_information(entries)
    parts += across_policies(entries, held, diffs, vois)
    parts += [
        "## Robustness gap per environment, estimator, deletion and alpha",
        main_table(entries),
        f"## Alpha tuning ({estimator}, random deletion; `none` counts as alpha 1)",
        alpha_table(entries, estimator),
    ]
    head = (f"Held-out selection: {split.describe()}. The best alpha < 1 is the lowest mean over the "
            "selection seeds (of the same gap as the table); it is scored on the scoring seeds only, "
            "paired by seed with alpha = 1 (difference = chosen - alpha 1; 'helps': the whole interval "
            "is below 0, deletion lowered the gap; 'hurts': wholly above 0). 95% paired percentile bootstrap (scipy.stats.bootstrap, 9,999 resamples, seed 0). "
            "Verdicts come from the interval only. Primary unit: the run seed (independent runs). "
            "Secondary unit: (scoring seed, evaluation set) pairs: the sets of one run share one "
            "estimator, so they are not independent and that interval is narrower than the evidence "
            "warrants; read it as a sensitivity check, never alone. The in-sample column is the choice "
            "the old report made (all seeds), shown to see whether holding seeds out changes it.")
    if split.ok and len(split.score) <= 3:
        head += (f" **Only {len(split.score)} scoring seed(s)**: a percentile interval over "
                 f"{len(split.score)} pairs spans about their range, so 'helps' or 'hurts' by seed means only "
                 "that every scoring seed agrees in sign; 'no detectable difference' is the expected verdict "
                 "for all but consistent effects.")
    if not split.ok:
        head += " " + split.note + "."
    apart, near_zero = context_blind_envs(vois), near_zero_envs(vois)
    pool_note = ("Unit resampled: an (environment, scoring seed) difference, each environment's alpha "
                 "chosen on its own selection seeds. Environments differ in scale (the paper's gap on "
                 "LunarLander is many times the others'), so the paper's-gap pool is dominated by the "
                 "largest; the normalised gap is comparable across environments. Environments whose "
                 "policy barely uses the context are left out of the pool"
                 + (f" (here: {', '.join(apart)})." if apart else ".")
                 + f" The paper's-gap pool also leaves out environments whose policy's J* comes within "
                 f"{PAPER_GAP_MIN_ABS_J_STAR:g} of 0 (that gap divides by abs J*)"
                 + (f" (here: {', '.join(near_zero)})." if near_zero else "."))
    for metric, name in METRICS.items():
        rows = held[metric]
        parts += [f"## Effect of deletion, held out ({name}): best alpha < 1 against alpha = 1 (random deletion)",
                  head, held_out_table(rows),
                  f"### Pooled over environments ({name})",
                  pool_note,
                  pooled_table(rows, pooled_in(vois, metric)),
                  f"### Every split of the seeds ({name})",
                  f"The same held-out verdict (unit: seed) under every way of choosing {len(split.select)} "
                  "selection seeds from the seeds present, the rest scoring. The splits reuse the same runs, "
                  "so the counts are not independent evidence: they show how much one split's verdict "
                  "depends on which seeds were held out.",
                  split_sensitivity(entries, split, metric)]
    strat_head = ("Paired by seed over every seed that has both runs (no alpha is chosen here, so no "
                  "seed is held out); difference = strategy - random at the same alpha, 95% paired "
                  "percentile bootstrap, verdict from the interval ('helps': the strategy's gap is lower "
                  "than random's over the whole interval). 'trained trajectories vs random': "
                  "trajectories the learner was handed in the last round (the set the evaluated estimator "
                  "finished on) and summed over all rounds, against random's at the same seed, mean over seeds. "
                  "`adaptive` chooses its alpha per boundary; its alpha column is the random-deletion alpha "
                  "it is paired with (0.8, the strategies' alpha, and 1, no deletion).")
    if unmatched:
        strat_head += (f" Uniform in {', '.join(unmatched)} is **unmatched**: those files predate the "
                       "matched uniform (it sampled a fraction alpha of everything collected, so it saw "
                       "more data than random).")
    parts += ["## Deletion strategies, paired against random (paper's gap)", strat_head,
              strategy_diff_table(diffs["gap"]),
              "## Deletion strategies, paired against random (normalised gap)",
              strategy_diff_table(diffs["norm"]),
              "## Deletion strategies (mean over environments that have all three; descriptive)",
              strategy_table(entries),
              "## Training amount per round",
              "Under `fixed-steps` every run of a comparison takes the same number of gradient steps; "
              "`early-stopping` runs epochs over whatever the store holds, so their amount of training "
              "moves with alpha (files from before the protocols record epochs, not steps).",
              training_table(entries),
              "## Estimator sizes (input 23, output 2)",
              size_table(23, 2),
              "## Plots",
              "\n".join(f"![{p}]({p})" for p in PLOTS)]
    return "\n\n".join(parts) + "\n"


def build_report(folder, estimator: str = "lstm", out: str | Path | None = None,
                 select_seeds: tuple[int, ...] | None = None, score_seeds: tuple[int, ...] | None = None) -> list[Path]:
    """Write ``tables.md`` and the plots of every result under ``folder`` (a folder, or a list of
    folders read as one study: then ``out`` is required); returns the paths written.

    ``select_seeds`` / ``score_seeds``: the held-out split (default: select on 0-2, score on the
    rest); explicit seeds absent from the results, or overlapping, are a ForgetfulError."""
    from ..estimator.models import ARCHITECTURES

    folders = [Path(f) for f in folder] if isinstance(folder, (list, tuple)) else [Path(folder)]
    if not folders:
        raise ForgetfulError("report: no folder given")
    if len(folders) > 1 and out is None:
        raise ForgetfulError(f"report: --out is required with several folders ({len(folders)} given: "
                             f"{', '.join(map(str, folders))})")
    if estimator not in ARCHITECTURES:
        raise ForgetfulError(f"--estimator {estimator!r} is unknown; valid: {', '.join(ARCHITECTURES)}")
    entries = load_studies(folders)
    split = seed_split(entries, select_seeds, score_seeds)
    dest = Path(out) if out is not None else folders[0]
    dest.mkdir(parents=True, exist_ok=True)
    written = [dest / "tables.md"]
    tmp = dest / "tables.md.tmp"
    tmp.write_text(report_markdown(entries, split, estimator, ", ".join(map(str, folders))))
    os.replace(tmp, dest / "tables.md")
    plot_gap_vs_alpha(entries, dest / PLOTS[0])
    plot_store_by_origin(entries, estimator, dest / PLOTS[1])
    plot_val_loss(entries, dest / PLOTS[2])
    plot_deployment_loss(entries, dest / PLOTS[3])
    plot_loss_by_origin(entries, dest / PLOTS[4])
    written += [dest / p for p in PLOTS]
    return written


def eval_maxima(ev: list[dict]) -> list[dict]:
    """Per evaluation set (in set order), its ``eval`` entry with the largest (J* - J_pi) / |J*|:
    the context that sets the set's robustness gap."""
    by_set: dict[int, list[dict]] = defaultdict(list)
    for x in ev:
        by_set[int(x["set"])].append(x)
    return [max(rows, key=lambda x: (x["j_star"] - x["j_pi"]) / abs(x["j_star"])) for _, rows in sorted(by_set.items())]


def export_results(src: str | Path, dst: str | Path, keep_eval: bool = False) -> list[Path]:
    """Copy every result.json under ``src`` to ``dst/runs/<run_id>/result.json`` (for committing),
    without the per-context ``eval`` list unless ``keep_eval``; the report needs none of it. What
    is dropped keeps, as ``eval_max``, the entry of each evaluation set whose shortfall
    (J* - J_pi) / |J*| set that set's robustness gap (the per-set gaps stay in
    ``robustness_gap.per_set``)."""
    written = []
    for e in load_results(src):
        d = json.loads(e.path.read_text())
        if not keep_eval and d.get("eval"):
            d["eval_max"] = eval_maxima(d["eval"])
        if not keep_eval:
            d.pop("eval", None)
        p = Path(dst) / "runs" / e.run_id / "result.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(d, indent=1))
        written.append(p)
    return written


__all__ = ["Entry", "HeldOut", "SeedSplit", "StrategyDiff", "build_report", "eval_maxima", "export_results", "load_results", "fmt",
           "held_out", "held_out_table", "main_table", "alpha_table", "normalised_gap", "parse_seeds",
           "recompute_normalised", "report_markdown", "seed_split", "split_sensitivity", "training_table", "strategy_diffs", "strategy_table", "size_table"]
