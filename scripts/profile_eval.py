"""Where the evaluation of an estimator in the loop spends its time (docs/benchmarks.md, "What
bounds the evaluation"): the environment's own ``step``, the estimator, the policy and the rest.

    .venv/bin/python scripts/profile_eval.py [ENV] [ESTIMATOR] [CONTEXTS]
    .venv/bin/python scripts/profile_eval.py lunarlander lstm 100

Runs ``evaluate_returns`` exactly as a run's evaluation does (10 deterministic episodes per
context, waves of up to 1,000 episodes) with the environment's shipped policy and an untrained
estimator (its weights change how long episodes last, not what a step costs), on the first of
the evaluation sets' contexts (``sample_eval``). Each piece is timed by wrapping its method
with a clock; the wrappers add about 1 us per call. Prints seconds and shares per piece, then
the evaluation's ceiling: the time of the physics (LunarLander's ``b2World.Step``; elsewhere the
environment's whole ``step``) and of the two networks alone, each piece less its clock's own cost
(measured on an empty call), and how many times that ceiling the evaluation takes.
gymnasium environments only. Where ``make_vec`` steps the environment as one NumPy batch
(Pendulum, Acrobot, MountainCar) or with lean copies (LunarLander), the same evaluation runs twice
in the call, with those and with gymnasium's own copies, and the script prints the ratio of their
times and whether the two gave the same returns to the bit.
"""

from __future__ import annotations

import collections
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "services"))

from forgetful.envs.contextual import make_vec, steps_one_by_one  # noqa: E402
from forgetful.envs.registry import get_spec  # noqa: E402
from forgetful.envs.sampling import sample_eval  # noqa: E402
from forgetful.errors import ForgetfulError  # noqa: E402
from forgetful.estimator import online  # noqa: E402
from forgetful.estimator.models import build  # noqa: E402
from forgetful.evaluate import returns  # noqa: E402
from forgetful.policy.shipped import shipped_policies  # noqa: E402
from forgetful.policy.universal import UniversalPolicy  # noqa: E402
from forgetful.rollout.worker import estimator_identity  # noqa: E402
from forgetful.runtime.config import RunConfig  # noqa: E402


#: the clock around LunarLander's physics, nested in the environment's step (its leading spaces say so)
BOX2D = "  of which Box2D's b2World.Step"


def main(env: str = "lunarlander", arch: str = "lstm", contexts: int = 100) -> None:
    """Profile the evaluation; where ``make_vec`` gives a NumPy batch or lean copies, profile them
    beside gymnasium's own copies in the same call and print the ratio and whether the returns agree."""
    torch.set_num_threads(1)
    spec = get_spec(env)
    if spec.backend != "gymnasium":
        raise ForgetfulError(f"{spec.name!r} is not a gymnasium environment")
    # the environment's shipped policy with the most features (pendulum: g and l, as in the paper)
    folders = [d for e, _, d in shipped_policies() if e == spec.name]
    if not folders:
        raise ForgetfulError(f"no shipped policy for environment {spec.name!r}")
    folder = max(folders, key=lambda d: d.name.count("+"))
    policy = UniversalPolicy.load(folder)
    feats = tuple(policy.features)
    ctx = sample_eval(spec.name, feats, contexts).values
    default = [{f: spec.feature(f).default for f in feats}]
    ours, theirs = make_vec(env, default), make_vec(env, default, gymnasium_copies=True)
    two = _stepped(ours) is not _stepped(theirs)  # a NumPy batch or lean copies: ours beside gymnasium's
    batch = not steps_one_by_one(ours)
    label = "the NumPy batch" if batch else f"the lean copies ({_stepped(ours).__name__})"
    ours.close()
    theirs.close()
    runs = [(label, False), ("gymnasium's copies", True)] if two else [("gymnasium's copies", False)]
    results = {}
    for name, gymnasium_copies in runs:
        results[name] = _profile(env, arch, policy, feats, ctx, gymnasium_copies, name)
    if two:
        (tb, jb), (tg, jg) = results[label], results["gymnasium's copies"]
        print(f"{env} {arch}: {label} {'takes' if batch else 'take'} {tb:.2f} s, gymnasium's copies {tg:.2f} s: "
              f"{tg / tb:.2f}x; returns identical: {bool(np.array_equal(jb, jg))}")


def _stepped(venv):
    """The class whose ``step`` moves the copies: the environment's (copies stepped one by one) or the batch's."""
    return type(venv.envs[0].unwrapped) if steps_one_by_one(venv) else type(venv)


def _profile(env, arch, policy, feats, ctx, gymnasium_copies: bool, label: str):
    spec = get_spec(env)
    clock, calls = collections.Counter(), collections.Counter()

    def timed(name, f):
        def g(*a, **k):
            t = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                clock[name] += time.perf_counter() - t
                calls[name] += 1
        return g

    saved = []

    def patch(owner, attr, name):
        saved.append((owner, attr, getattr(owner, attr)))
        setattr(owner, attr, timed(name, getattr(owner, attr)))

    probe = make_vec(env, [{f: spec.feature(f).default for f in feats}], gymnasium_copies=gymnasium_copies)
    stepwise = steps_one_by_one(probe)
    stepped = _stepped(probe)
    probe.close()
    env_key = f"environment ({stepped.__name__}.step)"
    patch(stepped, "step", env_key)
    if spec.name == "lunarlander":  # the physics engine's share of the environment's step
        import Box2D

        patch(Box2D.b2World, "Step", BOX2D)
    prov = online.EstimatorProvider
    patch(prov, "estimate", "estimator (estimate)")
    patch(prov, "observe", "estimator (observe)")
    patch(type(policy), "act", "policy (act)")
    patch(returns, "make_vec", "making the environments")
    if gymnasium_copies:
        unpatched = saved[-1][2]
        returns.make_vec = timed("making the environments",
                                 lambda *a, **k: unpatched(*a, **{**k, "gymnasium_copies": True}))
    per_call = _clock_cost(timed)
    del clock["empty"], calls["empty"]
    ident = estimator_identity("profile", env, feats, arch, RunConfig().history, policy)  # a run's default window
    torch.manual_seed(0)
    model = build(ident.spec)
    try:
        t0 = time.perf_counter()
        j = returns.evaluate_returns(policy, ctx, lambda c: prov(model, ident.layout, len(c)), 10, 0)
        total = time.perf_counter() - t0
    finally:
        for owner, attr, f in reversed(saved):
            setattr(owner, attr, f)
    loops = calls["estimator (estimate)"]
    what = (f"{calls[env_key]} environment steps ({total / max(calls[env_key], 1) * 1e6:.1f} us a step)" if stepwise
            else f"{calls[env_key]} batch steps")
    print(f"{env} {arch}, {label}: {len(ctx)} contexts x 10 episodes, {what}, {loops} loop iterations, {total:.2f} s")
    for name, s in clock.most_common():
        print(f"  {name}: {s:.2f} s ({s / total:.0%})")
    rest = total - sum(v for k, v in clock.items() if not k.startswith(" "))  # nested pieces counted once
    print(f"  the rest (gymnasium's wrappers, the loop's bookkeeping): {rest:.2f} s ({rest / total:.0%})")
    physics = BOX2D if BOX2D in clock else env_key
    floor = {k: max(clock[k] - calls[k] * per_call, 0.0)
             for k in (physics, "estimator (estimate)", "estimator (observe)", "policy (act)")}
    ceiling = sum(floor.values())
    print(f"  ceiling, the physics ({physics.strip().removeprefix('of which ')}) and the networks alone, "
          f"less {per_call * 1e6:.2f} us a clock: {ceiling:.2f} s; the evaluation takes {total / ceiling:.2f}x that")
    return total, j


def _clock_cost(timed) -> float:
    """Seconds one clock wrapper adds to a call: an empty call with and without it, the least of 20
    timings of 2,000 calls each."""
    def least(f) -> float:
        best = float("inf")
        for _ in range(20):
            t = time.perf_counter()
            for _ in range(2000):
                f()
            best = min(best, (time.perf_counter() - t) / 2000)
        return best

    def nothing() -> None:
        return None

    return max(least(timed("empty", nothing)) - least(nothing), 0.0)


if __name__ == "__main__":
    a = sys.argv[1:]
    try:
        main(*(a[:2]), *(int(x) for x in a[2:3]))
    except (ForgetfulError, ValueError) as e:
        sys.exit(f"profile_eval: {e}")
