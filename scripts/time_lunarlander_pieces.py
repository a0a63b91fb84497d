"""Microseconds of the Python pieces around Box2D in one lean LunarLander step (docs/benchmarks.md,
"Run children forked with their modules loaded"): the step through gymnasium's wrappers against
the environment's own ``step``, the dispersion draw against a value read from a buffer drawn
ahead, and the observation's ``np.array``. Three rounds of each, one copy, action 0.

    .venv/bin/python scripts/time_lunarlander_pieces.py [STEPS]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "services"))

from forgetful.envs.contextual import make_vec  # noqa: E402


def per_call_us(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


def main(steps: int = 20000) -> None:
    venv = make_vec("lunarlander", [None])
    venv.reset(seed=0)
    wrapped = venv.envs[0]
    env = wrapped.unwrapped

    def stepper(step):
        def one():
            _, _, term, trunc, _ = step(0)
            if term or trunc:
                wrapped.reset()
        return one

    rng = env.np_random
    buf = rng.random(2 * 1000)
    box = {"i": 0}

    def buffered():
        j = box["i"] = (box["i"] + 2) % 2000
        return buf[j], buf[j + 1]

    values = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    for r in range(3):
        print(f"round {r + 1}: step through the wrappers {per_call_us(stepper(wrapped.step), steps):.2f} us, "
              f"the environment's own step {per_call_us(stepper(env.step), steps):.2f} us; "
              f"random(2) {per_call_us(lambda: rng.random(2), 5 * steps):.2f} us, "
              f"a buffered pair {per_call_us(buffered, 5 * steps):.2f} us; "
              f"np.array of 8 floats {per_call_us(lambda: np.array(values, dtype=np.float32), 5 * steps):.2f} us")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:2]))
