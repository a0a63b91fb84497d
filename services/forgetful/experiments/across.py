"""The paper's claims with the policy as a random factor, where a grid was run with several policies.

One job: every other table of the report compares runs of one policy, so its intervals cover the
estimators' seeds for that policy only. Where the same grid was run for one environment with
several policies (the same training command with other seeds: ``forgetful report`` given each
grid's folder), this part states the effect of deletion and of the strategies as the mean over
those policies, with a two-stage bootstrap interval that redraws the policies and then the seeds
within each drawn policy (:func:`.stats.nested_interval`). An environment with one policy has no
spread between policies to measure, so it is left out here; the gates of the other pooled claims
(the policy uses the context; in the paper's gap, its J* stays away from 0) apply to each policy.
"""

from __future__ import annotations

from collections import defaultdict

from .paper import (
    PAPER_DELETION,
    PAPER_STRATEGIES,
    Claim,
    _direction,
    cell_value_of_information,
    claim_label,
    pooled_in,
)
from .report import DASH, ESTIMATOR_ORDER, METRICS, _alpha_s, _table
from .stats import Interval, nested_interval

MIN_POLICIES = 2  # an environment enters with at least this many policies that pass the gates


def _rank(est: str) -> int:
    return ESTIMATOR_ORDER.index(est) if est in ESTIMATOR_ORDER else len(ESTIMATOR_ORDER)


def _groups(items) -> dict:
    """``(cell, estimator, alpha, differences)`` items -> (protocol, estimator) -> environment ->
    [(policy digest, alpha, differences)], only environments with at least :data:`MIN_POLICIES`."""
    out: dict = defaultdict(lambda: defaultdict(list))
    for cell, est, alpha, d in items:
        out[(cell[1], est)][cell[0]].append((cell[2], alpha, d))
    return {k: {env: sorted(ps) for env, ps in v.items() if len(ps) >= MIN_POLICIES} for k, v in out.items()}


def _deletion_groups(held: list, keep) -> dict:
    """Held-out rows: the alpha chosen on the selection seeds, the differences per scoring seed."""
    return _groups((r.cell, r.estimator, r.alpha, r.diffs) for r in held
                   if r.alpha is not None and r.diffs and keep(r.cell))


def _strategy_groups(diffs: list, keep, metric: str, strategy: str, alpha: float = 0.8) -> dict:
    """A strategy against random at ``alpha``: differences (strategy - random) per seed."""
    return _groups((r.cell, r.estimator, r.alpha, tuple(b - a for a, b in r.pairs)) for r in diffs
                   if r.strategy == strategy and abs(r.alpha - alpha) < 1e-9 and r.metric == metric
                   and r.pairs and keep(r.cell))


def _interval(envs: dict) -> Interval:
    return nested_interval([[d for _, _, d in ps] for ps in envs.values()])


def _where(envs: dict) -> str:
    return f"{len(envs)} environment(s), {sum(len(ps) for ps in envs.values())} policies"


def deletion_table(held: list, keep) -> str:
    """Per environment, protocol and estimator: each policy's chosen alpha and mean held-out
    difference, and their mean over policies with its two-stage interval."""
    groups = _deletion_groups(held, keep)
    body = []
    for proto, est in sorted(groups, key=lambda k: (k[0], _rank(k[1]), k[1])):
        for env, ps in sorted(groups[(proto, est)].items()):
            iv = _interval({env: ps})
            per = "; ".join(f"{dg[:8] or DASH} ({_alpha_s(a)}): {sum(d) / len(d):+.3f}" for dg, a, d in ps)
            body.append([env, proto, est, str(len(ps)), per, iv.text(), iv.label])
    return _table(["environment", "protocol", "estimator", "policies",
                   "per policy: digest (alpha chosen on the selection seeds): mean difference on the scoring seeds",
                   "mean over policies [95% CI], policies then seeds redrawn", "verdict"], body)


def deletion_claims(held: list, keep) -> list[Claim]:
    """The paper's deletion claims, per protocol and estimator, pooled over every environment with
    several policies (the mean over environments of the mean over their policies)."""
    groups = _deletion_groups(held, keep)
    out = []
    for proto in sorted({p for p, _ in groups}):
        for est, (best, one) in PAPER_DELETION.items():
            envs = groups.get((proto, est), {})
            word = "lowers" if best < one else "raises"
            text = f"deletion (best alpha < 1) {word} the gap of {est} against alpha = 1 ({proto})"
            out.append(_claim(text, f"{best:.2f} vs {one:.2f} ({best - one:+.2f})", envs, best - one))
    return out


def strategy_claims(diffs: list, keep, metric: str) -> list[Claim]:
    """The paper's strategy claims (stale and uniform against random at alpha 0.8), the same way."""
    out = []
    protos = sorted({r.cell[1] for r in diffs})
    for proto in protos:
        for est, row in PAPER_STRATEGIES.items():
            for s in ("stale", "uniform"):
                envs = _strategy_groups(diffs, keep, metric, s).get((proto, est), {})
                diff = row[s] - row["random"]
                word = "lower" if diff < 0 else "higher"
                out.append(_claim(f"{s} deletion gives {est} a {word} gap than random (alpha 0.8, {proto})",
                                  f"{row[s]:.2f} vs {row['random']:.2f} ({diff:+.2f})", envs, diff))
    return out


def _claim(text: str, paper: str, envs: dict, paper_diff: float) -> Claim:
    if not envs:
        return Claim(text, paper, "no environment with several policies", None, DASH)
    iv = _interval(envs)
    return Claim(text, paper, f"{iv.text()} over {_where(envs)}", iv, claim_label(iv, _direction(paper_diff)))


def claims_table(claims: list[Claim]) -> str:
    rows = [[c.text, c.paper, c.ours, c.label] for c in claims if c.interval is not None]
    return _table(["the paper's claim", "paper", "ours: mean over policies [95% CI], policies then seeds redrawn",
                   "verdict"], rows)


def several_policies(entries) -> list[str]:
    """The environments (sorted) whose runs here used more than one policy under one protocol."""
    seen: dict = defaultdict(set)
    for e in entries:
        seen[(e.envkey, e.protocol)].add(e.policy_digest)
    return sorted({env for (env, _), ds in seen.items() if len(ds) >= MIN_POLICIES})


def section(entries, held: dict, diffs: dict, vois: dict | None = None) -> list[str]:
    """The report's "across policies" part as Markdown blocks, or nothing where no environment's
    runs used several policies. ``held`` / ``diffs``: metric -> held-out rows / strategy differences;
    ``vois``: :func:`.paper.cell_value_of_information` of ``entries`` where the caller has it."""
    envs = several_policies(entries)
    if not envs:
        return []
    if vois is None:
        vois = cell_value_of_information(entries)
    head = ("Every other table compares runs of one policy: its intervals cover the estimators' seeds "
            f"for that policy. These environments were run with several policies: {', '.join(envs)}. "
            "Here each effect is the mean over an environment's policies of that policy's own difference "
            "(deletion: the alpha chosen on its selection seeds, scored on its scoring seeds against alpha 1; "
            "strategies: against random at alpha 0.8 on every seed), pooled as the mean over environments. "
            "The interval is a two-stage percentile bootstrap (9,999 resamples, seed 0): environments fixed, "
            "their policies redrawn with replacement, then each drawn policy's seeds. With two or three "
            "policies it spans about the range of their means, so a verdict needs every policy to agree. "
            "It draws only from the policies trained here: with so few, it understates how far another "
            "policy could land (a bootstrap over k units keeps (k - 1) / k of their variance), so a verdict "
            "says that these policies agree, not that every policy would. "
            "An environment enters with at least two policies that pass the other pooled claims' gates "
            "(the policy uses the context; in the paper's gap, J* stays away from 0).")
    parts = ["## Across policies", head]
    for metric, name in METRICS.items():
        keep = pooled_in(vois, metric)
        claims = deletion_claims(held[metric], keep) + strategy_claims(diffs[metric], keep, metric)
        parts += [f"### Effect of deletion per environment, across policies ({name})",
                  deletion_table(held[metric], keep),
                  f"### The paper's claims across policies ({name})", claims_table(claims)]
    return parts


__all__ = ["MIN_POLICIES", "claims_table", "deletion_claims", "deletion_table", "section", "several_policies",
           "strategy_claims"]
