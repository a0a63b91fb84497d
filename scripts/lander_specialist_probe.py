"""A probe, not a shipped path: can PPO land where LunarLander's sideways gravity is strong?
(docs/policies.md, "LunarLander: where the landers fail").

    .venv/bin/python scripts/lander_specialist_probe.py train STEPS OUT
    .venv/bin/python scripts/lander_specialist_probe.py train-uniform STEPS OUT
    .venv/bin/python scripts/lander_specialist_probe.py compare ARTIFACT [ARTIFACT ...]

``train`` trains a *specialist*: `forgetful train-policy`'s PPO lander (the shipped lander's
rl-zoo settings), except that its training and validation contexts are drawn uniformly from
GRAVITY_X in [3, 5] and GRAVITY_Y in [-15, -5] instead of the universal policy's distribution.
It scores J* on evaluation set 100 only, the first set of every artifact, with the same contexts
and initial states. Run it again with a larger STEPS on a copy of OUT to continue from OUT's
checkpoint.

``train-uniform`` trains a universal lander the same way, except that its training and
validation contexts are drawn as the evaluation contexts are (``--context-sampling uniform`` of
`forgetful train-policy`: uniform over the whole evaluation range, from seed 0 and the validation
seed instead of the evaluation seeds 100-104) rather than from the authors' normal around the
default, which holds the hard sideways gravities less often; it scores J* on all five evaluation
sets with the default-context and random baselines, as `forgetful train-policy` does. (The
artifact in policy-attempts/ was trained before that option existed, with the same draws put in
place of ``sample_train``; its manifest therefore has no ``context_sampling`` key.)

``compare`` prints, for each artifact, J* on the contexts of set 100 with GRAVITY_X in [3, 5].
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "services"))
BAND = (3.0, 5.0)


def train(steps: int, out: Path) -> None:
    import forgetful.policy.train as T
    from forgetful.envs import ContextSet

    def hard(env, feats, n, seed, sampling="authors"):  # stands in for sample_train: training, validation
        rng = np.random.default_rng(seed)
        vals = np.column_stack([rng.uniform(*BAND, n), rng.uniform(-15.0, -5.0, n)])
        return ContextSet(env, tuple(feats), vals, int(seed), "train")

    T.sample_train = hard
    resume = out / "checkpoint" if (out / "checkpoint").exists() else None
    T.train_policy(T.PolicyConfig(
        env="lunarlander", features="GRAVITY_X,GRAVITY_Y", out=out, algo="ppo", steps=steps, seed=0,
        n_eval_sets=1, eval_set_size=100, val_contexts=16, checkpoint_every=250_000, progress=False,
        overwrite=resume is not None, resume=resume,
        command=f"scripts/lander_specialist_probe.py train {steps} {out} (GRAVITY_X in [3, 5])"))


def train_uniform(steps: int, out: Path) -> None:
    import forgetful.policy.train as T

    resume = out / "checkpoint" if (out / "checkpoint").exists() else None
    T.train_policy(T.PolicyConfig(
        env="lunarlander", features="GRAVITY_X,GRAVITY_Y", out=out, algo="ppo", steps=steps, seed=0,
        context_sampling="uniform", val_contexts=16, checkpoint_every=250_000, progress=False,
        overwrite=resume is not None, resume=resume,
        command=f"scripts/lander_specialist_probe.py train-uniform {steps} {out} (contexts drawn as the evaluation's)"))


def compare(folders: list[str]) -> None:
    for f in folders:
        d = json.loads(Path(f, "j_star.json").read_text())
        ctx = np.asarray(json.loads(Path(f, "eval_contexts.json").read_text())[0]["values"])
        js = np.asarray(d["j_star"][0], dtype=np.float64)
        m = (ctx[:, 0] >= BAND[0]) & (ctx[:, 0] <= BAND[1])
        print(json.dumps({"policy": Path(f).name, "set": d["sets"][0], "contexts": int(m.sum()),
                          "j_star_mean": round(float(js[m].mean()), 1), "j_star_min": round(float(js[m].min()), 1),
                          "abs_j_star_below_10": int((np.abs(js[m]) < 10).sum())}))


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "train":
        train(int(sys.argv[2]), Path(sys.argv[3]))
    elif len(sys.argv) >= 4 and sys.argv[1] == "train-uniform":
        train_uniform(int(sys.argv[2]), Path(sys.argv[3]))
    elif len(sys.argv) >= 3 and sys.argv[1] == "compare":
        compare(sys.argv[2:])
    else:
        raise SystemExit(__doc__.split("\n\n")[1])
