"""Our cells beside the paper's: its published numbers, and each of its claims checked against ours.

One job: hold the figures of the paper's result tables (``../shared/paper``, Section V "Simulation Results":
the robustness-gap table, the alpha table for UP(lstm), the effect-of-deletion table and the
deletion-strategies table) and put the report's own cells next to them, in the paper's units (its
robustness gap, mean ± std over 5 seeds), then state each claim of the paper as

- ``reproduced``: our 95% paired interval lies wholly on the paper's side of 0;
- ``contradicted``: it lies wholly on the other side;
- ``not detectable at this power``: it contains 0 (the interval says how large an effect could hide);

never from the sign of a mean. The paper tunes alpha on the runs it reports; the "paper's way"
columns do the same (in-sample: the alpha with the lowest mean over all seeds), the verdicts use the
held-out choice of :mod:`.report` (alpha chosen on the selection seeds, scored on the others).

An environment whose policy barely uses the context cannot show an estimator effect: a cell whose
policy's J* beats the default context's return on fewer than :data:`VOI_MIN_SHARE` of the
evaluation contexts (``value_of_information`` of the artifact, issue "Universal policies") is shown
apart and left out of every pooled claim.

The paper's gap divides by |J*|, so a policy whose J* comes near 0 at some evaluation context gives
that gap no scale: one such context sets a set's maximum at whatever size the division makes it. A
cell whose policy's ``min_abs_j_star`` is below :data:`PAPER_GAP_MIN_ABS_J_STAR` (the bound issue
"Universal policies" sets for LunarLander's acceptance for that reason) is shown and marked, and left
out of the averages and claims in the paper's gap; the claims are also checked in the normalised gap
((J* - J_pi) / (J* - J_random), bounded by the policy's own range), where such cells are pooled.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ForgetfulError
from .stats import HELPS, HURTS, NO_DIFF, Interval, paired_interval

REPRODUCED, CONTRADICTED, NOT_DETECTABLE = "reproduced", "contradicted", "not detectable at this power"
VOI_MIN_SHARE = 0.70  # the acceptance threshold for acrobot and mountaincar in docs/policies.md
PAPER_GAP_MIN_ABS_J_STAR = 10.0  # issue "Universal policies": LunarLander's acceptance, min |J*| >= 10

# The paper's feature names for our four classic-control cells (its rows are unordered pairs).
PAPER_ROWS = {
    ("pendulum", frozenset({"g", "l"})): ("Pendulum", "(g,l)"),
    ("pendulum", frozenset({"g"})): ("Pendulum", "g"),
    ("pendulum", frozenset({"l"})): ("Pendulum", "l"),
    ("lunarlander", frozenset({"GRAVITY_X", "GRAVITY_Y"})): ("LunarLander", "G_X,G_Y"),
    ("lunarlander", frozenset({"GRAVITY_Y"})): ("LunarLander", "GRAVITY_Y"),
    ("lunarlander", frozenset({"GRAVITY_X"})): ("LunarLander", "GRAVITY_X"),
    ("acrobot", frozenset({"LINK_MASS_1", "LINK_LENGTH_1"})): ("Acrobot", "(LL1, LM1)"),
    ("acrobot", frozenset({"LINK_MASS_1"})): ("Acrobot", "LINK_MASS_1"),
    ("acrobot", frozenset({"LINK_LENGTH_1"})): ("Acrobot", "LINK_LEN_1"),
    ("mountaincar", frozenset({"gravity", "force"})): ("Mt. Car", "(force, gravity)"),
    ("mountaincar", frozenset({"gravity"})): ("Mt. Car", "gravity"),
    ("mountaincar", frozenset({"force"})): ("Mt. Car", "force"),
}

# Table "Comparison of robustness gap of different models": mean, std over 5 seeds, alpha tuned
# per architecture and environment. Columns: mlp-wide, mlp-narrow, lstm, gru.
_GAP_COLUMNS = ("mlp-wide", "mlp-narrow", "lstm", "gru")
_GAP_ROWS = {
    ("Pendulum", "g"): ((0.80, 0.17), (0.95, 0.29), (0.72, 0.22), (0.72, 0.13)),
    ("Pendulum", "l"): ((1.01, 0.29), (0.87, 0.16), (0.84, 0.14), (0.85, 0.10)),
    ("Pendulum", "(g,l)"): ((1.30, 0.24), (1.49, 0.23), (1.24, 0.36), (1.11, 0.34)),
    ("LunarLander", "GRAVITY_Y"): ((0.18, 0.03), (0.32, 0.05), (0.37, 0.29), (0.55, 0.60)),
    ("LunarLander", "GRAVITY_X"): ((1.47, 0.11), (0.93, 0.14), (0.24, 0.04), (0.21, 0.06)),
    ("LunarLander", "G_X,G_Y"): ((1.4, 0.39), (1.09, 0.55), (0.56, 0.09), (1.28, 0.80)),
    ("Acrobot", "LINK_MASS_1"): ((0.67, 0.07), (0.41, 0.09), (0.32, 0.09), (0.46, 0.16)),
    ("Acrobot", "LINK_LEN_1"): ((0.40, 0.13), (0.61, 0.10), (0.69, 0.21), (0.63, 0.10)),
    ("Acrobot", "(LL1, LM1)"): ((0.70, 0.12), (0.79, 0.23), (0.67, 0.10), (0.69, 0.17)),
    ("Mt. Car", "gravity"): ((0.15, 0.02), (0.16, 0.02), (0.15, 0.03), (0.18, 0.06)),
    ("Mt. Car", "force"): ((0.24, 0.06), (0.24, 0.04), (0.22, 0.03), (0.24, 0.03)),
    ("Mt. Car", "(force, gravity)"): ((0.18, 0.01), (0.21, 0.05), (0.17, 0.10), (0.18, 0.04)),
}
PAPER_GAP = {row: dict(zip(_GAP_COLUMNS, cells)) for row, cells in _GAP_ROWS.items()}
PAPER_GAP_AVERAGE = {"mlp-wide": 0.55, "mlp-narrow": 0.52, "lstm": 0.42, "gru": 0.42}  # over all 17 rows

# Table "Comparing average robustness gap for UP(lstm) for different values of alpha" (each
# environment's gap averaged over its context variations).
PAPER_ALPHA_LSTM = {
    "pendulum": {0.5: 0.95, 0.8: 1.06, 0.9: 0.94, 1.0: 0.93},
    "lunarlander": {0.5: 0.51, 0.8: 0.52, 0.9: 0.39, 1.0: 0.59},
    "acrobot": {0.5: 0.56, 0.8: 0.56, 0.9: 0.58, 1.0: 0.66},
    "mountaincar": {0.5: 0.18, 0.8: 0.2, 0.9: 0.2, 1.0: 0.25},
}

# Table "Effect of data deletion for different architectures": (best alpha in {0.5, 0.8, 0.9}, alpha 1),
# averaged over all environments.
PAPER_DELETION = {"mlp-wide": (0.62, 0.57), "mlp-narrow": (0.53, 0.82), "lstm": (0.43, 0.5), "gru": (0.43, 0.48)}

# Table "Comparing deletion strategies" (alpha 0.8, averaged over environments).
PAPER_STRATEGIES = {"mlp-narrow": {"stale": 0.75, "random": 0.94, "uniform": 0.67},
                    "lstm": {"stale": 0.74, "random": 0.66, "uniform": 0.74},
                    "gru": {"stale": 0.65, "random": 0.66, "uniform": 0.91}}


def paper_row(env: str, features) -> tuple[str, str] | None:
    return PAPER_ROWS.get((env, frozenset(features)))


def claim_label(iv: Interval, paper_direction: str) -> str:
    """``paper_direction``: HELPS (the paper finds the difference below 0) or HURTS (above 0)."""
    if iv.n < 2 or not (np.isfinite(iv.low) and np.isfinite(iv.high)):
        return f"too few pairs (n={iv.n})"
    ours = iv.label
    if ours == NO_DIFF:
        return NOT_DETECTABLE
    return REPRODUCED if ours == paper_direction else CONTRADICTED


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, the number it rests on there, and ours."""

    text: str
    paper: str
    ours: str
    interval: Interval | None
    label: str


def where(cells) -> str:
    """``N environment(s)`` for the cells pooled, with their number of policies where an environment
    has several (each policy's cell is then a unit of its own, the policies taken as fixed)."""
    from .report import policies_note

    cells = set(cells)
    return f"{len({c[0] for c in cells})} environment(s)" + policies_note(cells)


def _direction(diff: float) -> str:
    return HELPS if diff < 0 else HURTS


def deletion_claims(held: list, voi_ok) -> list[Claim]:
    """Per training protocol and estimator: the paper's effect of deletion (best alpha < 1 minus
    alpha 1, averaged over its environments) against our held-out differences pooled over the
    environments whose policy uses the context (unit: an environment x scoring seed pair). Runs of
    one environment under two protocols are never pooled: they are the same environment and seeds."""
    by_est: dict[tuple[str, str], list] = defaultdict(list)
    for r in held:
        if r.alpha is not None and r.diffs and voi_ok(r.cell):
            by_est[(r.cell[1], r.estimator)].append(r)
    out = []
    protocols = sorted({r.cell[1] for r in held}) or [""]
    for protocol in protocols:
        suffix = f" ({protocol})" if len(protocols) > 1 else ""  # named only where there are several
        for est, (best, one) in PAPER_DELETION.items():
            rows = by_est.get((protocol, est), [])
            d = [x for r in rows for x in r.diffs]
            iv = paired_interval(np.zeros(len(d)), d) if d else Interval(float("nan"), float("nan"), float("nan"), 0)
            word = "lowers" if best < one else "raises"
            out.append(Claim(f"deletion (best alpha < 1) {word} the gap of {est} against alpha = 1{suffix}",
                             f"{best:.2f} vs {one:.2f} ({best - one:+.2f})",
                             f"{iv.text()} over {where(r.cell for r in rows)}" if d else "no runs",
                             iv if d else None, claim_label(iv, _direction(best - one)) if d else "no runs"))
    return out


def strategy_claims(diffs: list, voi_ok, metric: str = "gap") -> list[Claim]:
    """Per training protocol and estimator of the paper's strategy table: each of stale and uniform
    against random at alpha 0.8, pooled over our environments whose policy uses the context (unit:
    environment x seed; one protocol at a time, as for deletion), in ``metric`` ("gap": the paper's,
    "norm": normalised)."""
    out = []
    protocols = sorted({r.cell[1] for r in diffs}) or [""]
    for protocol in protocols:
        suffix = f" ({protocol})" if len(protocols) > 1 else ""
        for est, row in PAPER_STRATEGIES.items():
            for s in ("stale", "uniform"):
                d = []
                cells = []
                for r in diffs:
                    if (r.cell[1] == protocol and r.estimator == est and r.strategy == s
                            and abs(r.alpha - 0.8) < 1e-9 and r.metric == metric and voi_ok(r.cell) and r.pairs):
                        d += [b - a for a, b in r.pairs]
                        cells.append(r.cell)
                diff = row[s] - row["random"]
                word = "lower" if diff < 0 else "higher"
                text = f"{s} deletion gives {est} a {word} gap than random (alpha 0.8){suffix}"
                if not d:
                    out.append(Claim(text, f"{row[s]:.2f} vs {row['random']:.2f} ({diff:+.2f})", "no runs", None,
                                     "no runs"))
                    continue
                iv = paired_interval(np.zeros(len(d)), d)
                out.append(Claim(text, f"{row[s]:.2f} vs {row['random']:.2f} ({diff:+.2f})",
                                 f"{iv.text()} over {where(cells)}", iv, claim_label(iv, _direction(diff))))
    return out


def claims_table(claims: list[Claim]) -> str:
    from .report import _table

    return _table(["the paper's claim", "paper", "ours: difference [95% CI], unit: environment x seed", "verdict"],
                  [[c.text, c.paper, c.ours, c.label] for c in claims])


# -- the value of information of a cell's policy -----------------------------------------------

def cell_value_of_information(entries) -> dict:
    """cell -> the ``value_of_information`` of the policy its runs used, or ``None`` where it cannot
    be read for that very policy (no ``j_star.json``, or a file without a policy digest, or an
    artifact whose digest is not the runs' one: the policy was retrained since)."""
    import json

    from ..policy.value import artifact_value
    from ..runtime.config import policy_digest
    from .report import _j_star_table

    out: dict = {}
    for e in entries:
        if e.cell in out:
            continue
        out[e.cell] = None
        if not e.policy_digest:
            continue
        try:
            data, where = _j_star_table(json.loads(e.path.read_text()))
            if data is None:
                continue
            folder = Path(where).parent
            if policy_digest(folder) != e.policy_digest:
                continue
            out[e.cell] = artifact_value(folder)[0]
        except (OSError, ValueError, KeyError, TypeError, ForgetfulError):  # unknown, never a broken report
            out[e.cell] = None
    return out


def uses_context(voi: dict | None) -> bool | None:
    if voi is None:
        return None
    return float(voi.get("share_j_star_beats_default", 0.0)) >= VOI_MIN_SHARE


def context_blind_envs(vois: dict) -> list[str]:
    """The environments (sorted) of the cells in ``vois`` whose policy barely uses the context."""
    return sorted({c[0] for c, v in vois.items() if uses_context(v) is False})


def paper_gap_scaled(voi: dict | None) -> bool | None:
    """False where the policy's J* comes within :data:`PAPER_GAP_MIN_ABS_J_STAR` of 0 at some
    evaluation context (the paper's gap, which divides by |J*|, has no scale there); None if unknown."""
    if voi is None or voi.get("min_abs_j_star") is None:
        return None
    return float(voi["min_abs_j_star"]) >= PAPER_GAP_MIN_ABS_J_STAR


def near_zero_envs(vois: dict) -> list[str]:
    """The environments (sorted) whose policy uses the context but whose J* comes near 0."""
    return sorted({c[0] for c, v in vois.items() if uses_context(v) is not False and paper_gap_scaled(v) is False})


def pooled_in(vois: dict, metric: str = "gap"):
    """The gate of every average and pooled claim in ``metric``: a cell enters if its policy uses the
    context and, in the paper's gap, if that gap has a scale there (:func:`paper_gap_scaled`)."""
    def ok(cell) -> bool:
        v = vois.get(cell)
        return uses_context(v) is not False and (metric != "gap" or paper_gap_scaled(v) is not False)
    return ok


def _voi_text(voi: dict | None) -> str:
    if voi is None:
        return "unknown"
    share = float(voi["share_j_star_beats_default"])
    if share < VOI_MIN_SHARE:
        return f"{100 * share:.0f}% (barely uses it: shown apart)"
    if paper_gap_scaled(voi) is False:
        return f"{100 * share:.0f}% (min abs J* {float(voi['min_abs_j_star']):.1f}: not averaged)"
    return f"{100 * share:.0f}%"


# -- tables ------------------------------------------------------------------------------------

def gap_table(entries, held: list, vois: dict) -> str:
    """The paper's robustness-gap table, cell by cell: its mean ± std (alpha tuned on the reported
    runs) beside ours tuned the same way (in-sample) and ours held out (scoring seeds only)."""
    from .report import DASH, ESTIMATOR_ORDER, _alpha_s, _cell_label, _f, _order, _table, fmt

    by = {(r.cell, r.estimator): r for r in held}
    rows = []
    cells = sorted({e.cell for e in entries if e.as_random},
                   key=lambda c: (uses_context(vois.get(c)) is False, c))
    for cell in cells:
        mine = [e for e in entries if e.cell == cell and e.as_random]
        env, feats = mine[0].env, mine[0].features
        prow = paper_row(env, feats)
        for est in _order({e.estimator for e in mine}, ESTIMATOR_ORDER):
            es = [e for e in mine if e.estimator == est]
            alphas = sorted({e.alpha_key for e in es})
            means = {a: float(np.mean([e.gap for e in es if e.alpha_key == a])) for a in alphas}
            best = min(means, key=lambda a: (means[a], a))
            paper = PAPER_GAP.get(prow, {}).get(est) if prow else None
            h = by.get((cell, est))
            rows.append([_cell_label(cell), cell[1], est, _voi_text(vois.get(cell)),
                         f"{paper[0]:.2f} ± {paper[1]:.2f}" if paper else DASH,
                         _alpha_s(best), fmt([e.gap for e in es if e.alpha_key == best]),
                         _alpha_s(h.alpha) if h is not None and h.alpha is not None else DASH,
                         _f(h.chosen_mean) if h is not None else DASH,
                         fmt([e.gap for e in es if e.alpha_key == 1.0])])
    return _table(["environment", "protocol", "estimator", "J* beats default (policy)",
                   "paper: tuned alpha, mean ± std", "ours: in-sample best alpha (the paper's way)",
                   "ours at it, mean ± std", "ours: alpha chosen on selection seeds",
                   "ours at it, scoring seeds", "ours at alpha 1"], rows)


def alpha_table(entries, vois: dict, estimator: str = "lstm") -> str:
    """The paper's alpha table for UP(lstm) beside ours (mean over seeds; the paper's rows are
    averaged over an environment's context variations, ours are its one variation, (g,l) etc.)."""
    from .report import DASH, _alpha_s, _cell_label, _table

    alphas = (0.5, 0.8, 0.9, 1.0)
    rows = []
    for cell in sorted({e.cell for e in entries if e.estimator == estimator and e.as_random},
                       key=lambda c: (uses_context(vois.get(c)) is False, c)):  # apart cells last
        es = [e for e in entries if e.cell == cell and e.estimator == estimator and e.as_random]
        paper = PAPER_ALPHA_LSTM.get(es[0].env, {})
        ours = {a: [e.gap for e in es if abs(e.alpha_key - a) < 1e-9] for a in alphas}
        mean = {a: float(np.mean(v)) for a, v in ours.items() if v}
        row = [_cell_label(cell), cell[1], _voi_text(vois.get(cell))]
        for a in alphas:
            p = paper.get(a)
            row.append(f"{p:.2f} / {mean[a]:.2f}" if p is not None and a in mean else
                       (f"{p:.2f} / {DASH}" if p is not None else (f"{DASH} / {mean[a]:.2f}" if a in mean else DASH)))
        pb = min(paper, key=lambda a: (paper[a], a)) if paper else None
        ob = min(mean, key=lambda a: (mean[a], a)) if mean else None
        row += [_alpha_s(pb) if pb is not None else DASH, _alpha_s(ob) if ob is not None else DASH]
        rows.append(row)
    return _table(["environment", "protocol", "J* beats default (policy)"]
                  + [f"alpha {_alpha_s(a)}: paper / ours" for a in alphas]
                  + ["paper's best alpha", "ours (in-sample)"], rows)


def deletion_table(entries, vois: dict) -> str:
    """The paper's effect-of-deletion table computed the paper's way on our runs: per estimator, the
    mean over environments (those :func:`pooled_in` the paper's gap) of the in-sample best alpha < 1
    and of alpha 1."""
    from .report import DASH, ESTIMATOR_ORDER, _table

    rows = []
    for proto in sorted({e.protocol for e in entries}):
        for est in ESTIMATOR_ORDER:
            best, one, used = [], [], []
            for cell in sorted({e.cell for e in entries if e.protocol == proto}):
                if not pooled_in(vois)(cell):
                    continue
                es = [e for e in entries if e.cell == cell and e.estimator == est and e.as_random]
                m = {a: float(np.mean([e.gap for e in es if e.alpha_key == a])) for a in {e.alpha_key for e in es}}
                lower = {a: v for a, v in m.items() if a < 1}
                if 1.0 in m and lower:
                    best.append(min(lower.values()))
                    one.append(m[1.0])
                    used.append(es[0].env)
            p = PAPER_DELETION[est]
            rows.append([proto, est, f"{p[0]:.2f}", f"{p[1]:.2f}",
                         f"{np.mean(best):.2f}" if best else DASH, f"{np.mean(one):.2f}" if one else DASH,
                         ", ".join(used) or DASH])
    return _table(["protocol", "estimator", "paper: best alpha < 1", "paper: alpha 1",
                   "ours: best alpha < 1 (in-sample)", "ours: alpha 1", "our environments"], rows)


def strategies_table(entries, vois: dict) -> str:
    """The paper's strategy table (alpha 0.8, mean over environments) beside ours, with the two
    rules the paper does not have."""
    from .report import DASH, ESTIMATOR_ORDER, _table

    ours_s = ("stale", "random", "uniform", "age-weighted", "adaptive")
    rows = []
    for proto in sorted({e.protocol for e in entries}):
        for est in ESTIMATOR_ORDER:
            per = {s: [] for s in ours_s}
            used = []
            for cell in sorted({e.cell for e in entries if e.protocol == proto}):
                if not pooled_in(vois)(cell):
                    continue
                here = [e for e in entries if e.cell == cell and e.estimator == est]
                m = {s: [e.gap for e in here if e.deletion == s and (s == "adaptive" or abs(e.alpha - 0.8) < 1e-9)]
                     for s in ours_s}
                if not (m["random"] and (m["stale"] or m["uniform"])):
                    continue
                used.append(here[0].env)
                for s in ours_s:
                    if m[s]:
                        per[s].append(float(np.mean(m[s])))
            if not used:
                continue
            paper = PAPER_STRATEGIES.get(est, {})
            row = [proto, est]
            for s in ("stale", "random", "uniform"):
                row.append((f"{paper[s]:.2f}" if s in paper else DASH) + " / "
                           + (f"{np.mean(per[s]):.2f}" if len(per[s]) == len(used) else DASH))
            row += [f"{np.mean(per[s]):.2f}" if len(per[s]) == len(used) else DASH for s in ("age-weighted", "adaptive")]
            rows.append(row + [", ".join(used)])
    return _table(["protocol", "estimator", "stale: paper / ours", "random: paper / ours", "uniform: paper / ours",
                   "age-weighted (ours)", "adaptive (ours)", "our environments"], rows)


def section(entries, split, held: list, diffs: list, held_norm: list, diffs_norm: list) -> list[str]:
    """The report's "beside the paper" part: its tables and claims, as Markdown blocks (``held`` and
    ``diffs``: held-out and strategy differences in the paper's gap; ``*_norm``: normalised)."""
    vois = cell_value_of_information(entries)
    apart, near_zero = context_blind_envs(vois), near_zero_envs(vois)
    head = ("The paper's numbers (its Section 5 tables) beside ours, in the paper's gap "
            "((J* - J_pi) / |J*|, max over a set's contexts). The paper tunes alpha on the runs it reports; "
            "'in-sample' columns do the same on ours, the held-out columns choose alpha on the selection "
            f"seeds ({split.describe()}) and score on the others. A cell whose policy's J* beats the "
            f"default context on fewer than {100 * VOI_MIN_SHARE:.0f}% of the evaluation contexts barely "
            "uses the context, so no estimator can matter there: such cells are listed last, marked, and "
            "left out of every average and pooled claim"
            + (f" (here: {', '.join(apart)})." if apart else ".")
            + f" A cell whose policy's J* comes within {PAPER_GAP_MIN_ABS_J_STAR:g} of 0 at some evaluation "
            "context (min abs J*) gives the paper's gap, which divides by abs J*, no scale: it is marked and "
            "left out of the averages and claims in the paper's gap, and pooled in the normalised gap's claims"
            + (f" (here: {', '.join(near_zero)})." if near_zero else "."))
    claims_head = ("Each claim: the paper's number, ours as a 95% paired bootstrap interval (held-out "
                   "alpha for deletion, every seed for strategies; unit: environment x seed, pooled over "
                   "the environments whose policy uses the context and whose J* stays away from 0), and the verdict: 'reproduced' where "
                   "the whole interval is on the paper's side of 0, 'contradicted' where it is wholly on "
                   "the other side, 'not detectable at this power' where it contains 0.")
    norm = (deletion_claims(held_norm, pooled_in(vois, "norm"))
            + strategy_claims(diffs_norm, pooled_in(vois, "norm"), "norm"))
    norm_head = ("The same claims (the paper's direction, its numbers in its own gap) with our differences in the "
                 "normalised gap ((J* - J_pi) / (J* - J_random), max over a set's contexts), comparable across "
                 "environments, pooled over every environment whose policy uses the context"
                 + (f", {', '.join(near_zero)} included." if near_zero else "."))
    return ["## Beside the paper", head,
            "### Robustness gap per environment and estimator (the paper's main table)", gap_table(entries, held, vois),
            "### Alpha tuning, UP(lstm) (the paper's alpha table; mean over seeds)", alpha_table(entries, vois),
            "### Effect of deletion per estimator (the paper's way: in-sample best alpha)", deletion_table(entries, vois),
            "### Deletion strategies at alpha 0.8 (mean over environments)", strategies_table(entries, vois),
            "### The paper's claims, checked", claims_head,
            claims_table(deletion_claims(held, pooled_in(vois, "gap")) + strategy_claims(diffs, pooled_in(vois, "gap"))),
            "### The paper's claims, checked in the normalised gap"] + (
        [norm_head, claims_table(norm)] if any(c.interval for c in norm) else
        ["No run here carries its estimator's normalised gap (`normalised_gap` in `result.json`, or an "
         "`eval` list to recompute it from), so these claims cannot be checked in it."])


__all__ = ["CONTRADICTED", "Claim", "NOT_DETECTABLE", "PAPER_ALPHA_LSTM", "PAPER_DELETION", "PAPER_GAP",
           "PAPER_GAP_AVERAGE", "PAPER_GAP_MIN_ABS_J_STAR", "PAPER_ROWS", "PAPER_STRATEGIES", "REPRODUCED",
           "VOI_MIN_SHARE", "claim_label", "cell_value_of_information", "claims_table", "context_blind_envs",
           "deletion_claims", "near_zero_envs", "paper_gap_scaled", "paper_row", "pooled_in", "section",
           "strategy_claims", "uses_context"]
