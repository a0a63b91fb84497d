"""A recurrent estimator's round of training on one environment's real trajectories, timed, its
weights saved (docs/benchmarks.md, "Recurrent steps over each batch's own length").

    .venv/bin/python scripts/time_recurrent_round.py CONFIG OUT [STEPS]
    PYTHONPATH=/path/to/worktree/services .venv/bin/python scripts/time_recurrent_round.py \
        configs/paper-lunarlander-mirror-trained.yaml /tmp/before 40000

For the lstm and the gru of CONFIG's first random-deletion runs: a detached rollout worker
collects STEPS steps of round 1 (the true context; seeded, so the same trajectories in every
call), then the run's protocol trains one estimator on all of them (``train_round``, twice, each
from the same seeded initial weights) and three together on three subsets (``train_rounds_together``,
the adaptive rule's candidates; once to compile, once timed). Prints the seconds and the
trajectories' lengths; writes OUT-ESTIMATOR.npz (the weights and losses), so that two code
versions, run one after the other through PYTHONPATH, can be compared to the bit
(``numpy.array_equal`` on every array).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from forgetful.envs import get_spec, normalise
from forgetful.estimator.models import build
from forgetful.estimator.training import make_example, train_round, train_rounds_together
from forgetful.experiments.sweep import load_sweep
from forgetful.policy import UniversalPolicy
from forgetful.rollout.worker import RolloutWorker, WorkerConfig


def main(config: str, out: str, steps: int = 40000) -> None:
    torch.set_num_threads(1)
    runs = load_sweep(config).runs
    for est in ("gru", "lstm"):
        cfg = next(r for r in runs if r.estimator == est and r.deletion == "random")
        policy = UniversalPolicy.load(cfg.policy_dir())
        worker = RolloutWorker(WorkerConfig(run_id="time", actor=0, env=cfg.env, features=cfg.features,
                                            policy_dir=str(cfg.policy_dir()), estimator=est, history=cfg.history,
                                            num_envs=cfg.envs_per_actor, seed=cfg.seed),
                               None, policy.train_contexts().values)
        try:
            trajs = worker.collect(1, steps, store=False).kept
        finally:
            worker.close()
        spec = get_spec(cfg.env)
        ex = [make_example(worker.ident.layout, t.observations, t.actions,
                           normalise(spec, cfg.features, t.context[None, :])[0]) for t in trajs]
        lengths = np.array([len(e.x) for e in ex])
        tcfg = cfg.train_config()
        torch.manual_seed(0)
        state = {k: v.clone() for k, v in build(worker.ident.spec).state_dict().items()}

        def fresh():
            m = build(worker.ident.spec)
            m.load_state_dict(state)
            return m
        train_round(fresh(), True, ex[:20], [], tcfg, round_seed=7)  # compiles what it can
        single = []
        for _ in range(2):
            model = fresh()
            t0 = time.perf_counter()
            rep = train_round(model, True, ex, [], tcfg, round_seed=3)
            single.append(time.perf_counter() - t0)
        subsets = [ex, ex[::2], ex[1::2]]
        train_rounds_together([fresh() for _ in subsets], True, subsets, [[]] * 3, tcfg, round_seed=3)
        group = [fresh() for _ in subsets]
        t0 = time.perf_counter()
        reps = train_rounds_together(group, True, subsets, [[]] * 3, tcfg, round_seed=3)
        together = time.perf_counter() - t0
        arrays = {k: v.numpy() for k, v in model.state_dict().items()}
        arrays.update({f"g{i}.{k}": v.numpy() for i, m in enumerate(group) for k, v in m.state_dict().items()})
        arrays["loss"] = np.array([rep.train_loss] + [r.train_loss for r in reps])
        np.savez(f"{out}-{est}.npz", **arrays)
        print(f"{est}: {len(ex)} trajectories (median {int(np.median(lengths))} steps, "
              f"{(lengths >= lengths.max()).mean():.0%} at the longest, {lengths.max()}); {tcfg.steps} steps "
              f"of batch {tcfg.batch_size}: one model {single[0]:.2f} / {single[1]:.2f} s, "
              f"three together {together:.2f} s",
              flush=True)


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__.split("\n\n")[1])
    main(sys.argv[1], sys.argv[2], *(int(a) for a in sys.argv[3:]))
