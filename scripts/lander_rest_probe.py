"""Can a lander stay at rest on the helipad at a given gravity? A physics probe, no policy
(docs/policies.md, "LunarLander: where the landers fail").

    .venv/bin/python scripts/lander_rest_probe.py [ARTIFACT]

LunarLander pays +100 and ends the episode when the lander's body falls asleep in Box2D (it stops
moving), and -100 when it leaves the screen or its hull touches the ground. Firing an engine wakes
the body (gymnasium applies every engine impulse with wake=True), so the +100 needs the lander to
stand still on its legs, engines off, for Box2D's time to sleep. Whether the legs can hold it
still depends on the gravity: a strong downward gravity overcomes the legs' spring torque and lets
the hull down onto the ground, and a sideways one makes it slide.

This script measures it: for each context it resets the real environment (the project's
contextual LunarLander, the gravity written as in training), moves the lander and its legs
straight down until the legs are a few centimetres above the helipad, stops every body, and steps
with "do nothing" (action 0) for up to 500 steps. It tries VARIANTS (5 drop heights from 0 to 10 cm x 5 reset
seeds, which differ in the legs' state at the drop) and counts a context as "rest found" when any
of them fell asleep. A context where none did is one where this way of setting down fails, not a
proof that no way succeeds.

It prints the outcome on a grid of contexts, and, given lander artifacts, for their 500 evaluation
contexts: how many have a rest found, and each artifact's J* on those with and without.
"""

from __future__ import annotations

import json
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np

from forgetful.envs import make

STEPS = 500


#: (drop height above the helipad in metres, reset seed) of each attempt to set the lander down
VARIANTS = [(h, s) for h in (0.0, 0.01, 0.02, 0.05, 0.10) for s in range(5)]


def rest_outcome(gx: float, gy: float, seed: int = 0, drop: float = 0.05) -> tuple[str, int]:
    """('rest', steps) when the lander on the pad fell asleep; else 'slid out', 'hull down' or
    'still moving' after STEPS steps."""
    env = make("lunarlander", context={"GRAVITY_X": gx, "GRAVITY_Y": gy}, seed=seed)
    u = env.unwrapped
    bodies = [u.lander, *u.legs]
    low = min((b.transform * v)[1] for b in u.legs for f in b.fixtures for v in f.shape.vertices)
    dy = (u.helipad_y + drop) - low
    for b in bodies:
        b.position = (b.position[0], b.position[1] + dy)
        b.linearVelocity = (0.0, 0.0)
        b.angularVelocity = 0.0
    try:
        for t in range(1, STEPS + 1):
            _, reward, terminated, truncated, _ = env.step(0)
            if terminated:
                if not u.lander.awake:
                    return "rest", t
                return ("hull down" if u.game_over else "slid out"), t
            if truncated:
                break
        return "still moving", STEPS
    finally:
        env.close()


@lru_cache(maxsize=None)
def rest_found(gx: float, gy: float) -> int:
    """How many of VARIANTS fell asleep on the pad (0: no rest found)."""
    return sum(rest_outcome(gx, gy, seed=s, drop=h)[0] == "rest" for h, s in VARIANTS)


def grid() -> None:
    print(f"attempts of {len(VARIANTS)} that came to rest on the pad (drop heights x reset seeds)")
    gxs = [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0]
    gys = [-15.0, -14.0, -13.0, -12.0, -11.0, -10.0, -7.5, -5.0]
    print("GRAVITY_Y \\ GRAVITY_X: " + " ".join(f"{x:>14}" for x in gxs))
    for gy in gys:
        print(f"{gy:>22}: " + " ".join(f"{rest_found(gx, gy):>14}" for gx in gxs))


def artifact(folder: Path) -> None:
    man = json.loads((folder / "manifest.json").read_text())
    sets = json.loads((folder / "eval_contexts.json").read_text())
    data = json.loads((folder / "j_star.json").read_text())
    ix, iy = man["features"].index("GRAVITY_X"), man["features"].index("GRAVITY_Y")
    ctx = np.concatenate([np.asarray(s["values"], dtype=np.float64) for s in sets])
    js = np.concatenate([np.asarray(r, dtype=np.float64) for r in data["j_star"]])
    rest = np.array([rest_found(float(c[ix]), float(c[iy])) > 0 for c in ctx])
    ratio = np.abs(ctx[:, ix]) / np.abs(ctx[:, iy])
    print(f"{folder.name}: {len(ctx)} evaluation contexts; a rest on the pad found at {int(rest.sum())} "
          f"({rest.mean():.1%}); without one, GRAVITY_Y from {ctx[~rest, iy].min():.2f} to {ctx[~rest, iy].max():.2f}, "
          f"|GRAVITY_X| / |GRAVITY_Y| from {ratio[~rest].min():.3f}")
    for name, m in (("rest found", rest), ("no rest found", ~rest)):
        if m.any():
            print(f"  {name}: {int(m.sum())} contexts, J* mean {js[m].mean():.1f}, p10 {np.percentile(js[m], 10):.1f}, "
                  f"max {js[m].max():.1f}, abs J* < 10 at {int((np.abs(js[m]) < 10).sum())}")


if __name__ == "__main__":
    grid()
    for arg in sys.argv[1:]:
        artifact(Path(arg))
