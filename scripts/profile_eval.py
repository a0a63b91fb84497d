"""Where the evaluation of an estimator in the loop spends its time (docs/benchmarks.md, "What
bounds the evaluation"): the environment's own ``step``, the estimator, the policy and the rest.

    .venv/bin/python scripts/profile_eval.py [ENV] [ESTIMATOR] [CONTEXTS]
    .venv/bin/python scripts/profile_eval.py lunarlander lstm 100

Runs ``evaluate_returns`` exactly as a run's evaluation does (10 deterministic episodes per
context, waves of up to 1,000 episodes) with the environment's shipped policy and an untrained
estimator (its weights change how long episodes last, not what a step costs), on the first of
the evaluation sets' contexts (``sample_eval``). Each piece is timed by wrapping its method
with a clock; the wrappers add about 1 us per call. Prints seconds and shares per piece.
gymnasium environments only (Pendulum's NumPy batch is not stepped one copy at a time).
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
from forgetful.evaluate.returns import evaluate_returns  # noqa: E402
from forgetful.policy.shipped import shipped_policies  # noqa: E402
from forgetful.policy.universal import UniversalPolicy  # noqa: E402
from forgetful.rollout.worker import estimator_identity  # noqa: E402
from forgetful.runtime.config import RunConfig  # noqa: E402


def main(env: str = "lunarlander", arch: str = "lstm", contexts: int = 100) -> None:
    torch.set_num_threads(1)
    spec = get_spec(env)
    # the environment's shipped policy with the most features (pendulum: g and l, as in the paper)
    folders = [d for e, _, d in shipped_policies() if e == spec.name]
    if not folders:
        raise ForgetfulError(f"no shipped policy for environment {spec.name!r}")
    folder = max(folders, key=lambda d: d.name.count("+"))
    policy = UniversalPolicy.load(folder)
    feats = tuple(policy.features)
    ctx = sample_eval(spec.name, feats, contexts).values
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

    probe = make_vec(env, [{f: spec.feature(f).default for f in feats}])
    if not steps_one_by_one(probe):
        probe.close()
        raise ForgetfulError(f"{spec.name!r} is stepped as one batch, not one gymnasium copy at a time")
    raw_env = type(probe.envs[0].unwrapped)
    probe.close()
    raw_env.step = timed(f"environment ({raw_env.__name__}.step)", raw_env.step)
    if spec.name == "lunarlander":  # the physics engine's share of the environment's step
        import Box2D

        Box2D.b2World.Step = timed("  of which Box2D's b2World.Step", Box2D.b2World.Step)
    prov = online.EstimatorProvider
    prov.estimate = timed("estimator (estimate)", prov.estimate)
    prov.observe = timed("estimator (observe)", prov.observe)
    type(policy).act = timed("policy (act)", type(policy).act)
    ident = estimator_identity("profile", env, feats, arch, RunConfig().history, policy)  # a run's default window
    torch.manual_seed(0)
    model = build(ident.spec)
    t0 = time.perf_counter()
    evaluate_returns(policy, ctx, lambda c: prov(model, ident.layout, len(c)), 10, 0)
    total = time.perf_counter() - t0
    steps = calls[f"environment ({raw_env.__name__}.step)"]
    print(f"{env} {arch}: {contexts} contexts x 10 episodes, {steps} environment steps, "
          f"{calls['estimator (estimate)']} loop iterations, {total:.2f} s ({total / max(steps, 1) * 1e6:.1f} us a step)")
    for name, s in clock.most_common():
        print(f"  {name}: {s:.2f} s ({s / total:.0%})")
    rest = total - sum(v for k, v in clock.items() if not k.startswith(" "))  # nested pieces counted once
    print(f"  the rest (gymnasium's wrappers, the loop's bookkeeping): {rest:.2f} s ({rest / total:.0%})")


if __name__ == "__main__":
    a = sys.argv[1:]
    try:
        main(*(a[:2]), *(int(x) for x in a[2:3]))
    except (ForgetfulError, ValueError) as e:
        sys.exit(f"profile_eval: {e}")
