"""Mean return per context over deterministic episodes, many contexts x episodes in one batch.

Reproducibility invariant: episode ``e`` of context ``m`` always starts from the reset seed
:func:`episode_seed` ``(seed, m, e)``, whatever the batch size or the order of the work. So J*(c)
and J_pi(c) computed with the same ``seed`` compare the same initial states. A fixed seed and batch
give bit-identical numbers; another batch size gives the same episodes up to float32 round-off in
the batched network (matrix products of a different row count). The Brax batch is seeded per wave,
so there the numbers depend on the batch size too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from ..envs import ContextSet, get_spec, make_vec, seeds_per_copy, set_contexts, steps_one_by_one
from ..errors import ForgetfulError
from .providers import ContextProvider

DEFAULT_BATCH = 1000


class ActingPolicy(Protocol):
    env: str
    features: tuple[str, ...]
    discrete: bool

    def act(self, states: np.ndarray, contexts_norm: np.ndarray, deterministic: bool = True,
            rng: np.random.Generator | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class EvalConfig:
    """How returns are measured.

    Attributes:
        episodes: deterministic episodes per context (the mean is J(c)); 10 as in the reference.
        seed: base of every episode's reset seed (see :func:`episode_seed`).
        batch: env slots stepped together; ``None`` means min(contexts x episodes, 1000).
    """

    episodes: int = 10
    seed: int = 0
    batch: int | None = None


def episode_seed(seed: int, context_index: int, episode: int) -> int:
    """The reset seed of one (context, episode): independent of how the work is batched."""
    return int(np.random.SeedSequence([int(seed), int(context_index), int(episode)]).generate_state(1)[0])


class RandomPolicy:
    """Uniformly random actions from a seeded generator (the floor every trained policy must beat)."""

    def __init__(self, env: str, features: Sequence[str], seed: int = 0):
        from ..envs import make

        self.env = env
        self.features = tuple(features)
        e = make(env)
        self._space = e.action_space
        e.close()
        import gymnasium as gym

        self.discrete = isinstance(self._space, gym.spaces.Discrete)
        self._rng = np.random.default_rng(seed)

    def act(self, states, contexts_norm, deterministic=True, rng=None):
        n = len(states)
        if self.discrete:
            return self._rng.integers(int(self._space.n), size=n).astype(np.int64)
        lo, hi = self._space.low, self._space.high
        return self._rng.uniform(lo, hi, size=(n,) + lo.shape).astype(np.float32)


def _raw(contexts: ContextSet | np.ndarray, n_features: int) -> np.ndarray:
    vals = contexts.values if isinstance(contexts, ContextSet) else np.asarray(contexts, dtype=np.float64)
    if vals.ndim != 2 or vals.shape[1] != n_features or len(vals) == 0:
        raise ForgetfulError(f"contexts must be a non-empty (M, {n_features}) array; got shape {vals.shape}")
    return vals


def evaluate_returns(policy: ActingPolicy, contexts: ContextSet | np.ndarray,
                     provider_factory: Callable[[np.ndarray], ContextProvider], episodes: int = 10,
                     seed: int = 0, batch: int | None = None, max_steps: int | None = None,
                     seed_ids: Sequence[int] | None = None) -> np.ndarray:
    """Mean undiscounted return per context, (M,), over ``episodes`` deterministic episodes each.

    Work is cut into waves of ``batch`` (context, episode) slots. In each wave every slot starts a
    fresh episode (the provider's ``reset`` is called once, for all slots of the wave) and runs to
    termination or truncation; a slot that finished is no longer stepped (or, in a batch that is
    stepped whole - Brax, a NumPy batch - its results are ignored): the provider still sees
    its last observation, and action 0, until the wave ends, but is asked for the running
    slots' estimates only (Brax, whose jitted policy keeps the batch's shape: every slot's).
    ``provider_factory`` receives the wave's raw contexts (N, F), N <= batch, and returns the
    provider for that wave.
    ``max_steps`` (optional) cuts every episode after that many steps (for quick checks).
    ``seed_ids`` (default ``0..M-1``) is the context index each row's reset seeds derive from.
    """
    if isinstance(contexts, ContextSet) and tuple(contexts.features) != tuple(policy.features):
        raise ForgetfulError(f"contexts vary {contexts.features}, the policy {policy.features}")
    if episodes <= 0:
        raise ForgetfulError(f"episodes must be positive, got {episodes}")
    spec = get_spec(policy.env)
    feats = tuple(policy.features)
    raw = _raw(contexts, len(feats))
    M = len(raw)
    ids = np.arange(M) if seed_ids is None else np.asarray(seed_ids, dtype=np.int64)
    if ids.shape != (M,) or np.any(ids < 0):
        raise ForgetfulError(f"seed_ids must be {M} non-negative integers; got shape {ids.shape}")
    jobs = [(m, e) for e in range(episodes) for m in range(M)]
    n = int(batch or min(len(jobs), DEFAULT_BATCH))
    if n <= 0:
        raise ForgetfulError(f"batch must be positive, got {batch}")
    n = min(n, len(jobs))
    totals = np.zeros(M, dtype=np.float64)

    def ctx_dicts(rows: np.ndarray) -> list[dict[str, float]]:
        return [dict(zip(feats, map(float, r))) for r in rows]

    first = ctx_dicts(raw[[jobs[i][0] for i in range(n)]])
    if spec.backend == "brax":
        # A Brax batch is jit-compiled for its size (tens of seconds on CPU): keep it for reuse.
        key = (spec.name, n)
        venv = _BRAX_BATCHES.get(key) or _BRAX_BATCHES.setdefault(key, make_vec(policy.env, first))
    else:
        venv = make_vec(policy.env, first)
    stepwise = steps_one_by_one(venv)  # SyncVectorEnv: step the active copies one by one
    per_copy = seeds_per_copy(venv)  # reset seeds per slot (SyncVectorEnv, the NumPy batches)
    fixed_shape = spec.backend == "brax"  # a jitted policy: keep the batch shape fixed (no recompiles)
    try:
        for w0 in range(0, len(jobs), n):
            wave = jobs[w0:w0 + n]
            k = len(wave)
            rows = np.array([m for m, _ in wave] + [wave[0][0]] * (n - k))
            wave_raw = raw[rows]
            set_contexts(venv, ctx_dicts(wave_raw))
            active = np.zeros(n, dtype=bool)
            active[:k] = True
            if per_copy:
                seeds: list[int | None] = [episode_seed(seed, ids[m], e) for m, e in wave] + [None] * (n - k)
                obs, _ = venv.reset(seed=seeds, options={"reset_mask": active.copy()})
            else:
                obs, _ = venv.reset(seed=_wave_seed(seed, w0))
            obs = np.asarray(obs, dtype=np.float32).copy()
            # The provider sees only the wave's real slots (the last wave may not fill the batch).
            provider = provider_factory(wave_raw[:k])
            provider.reset(np.ones(k, dtype=bool), obs[:k].copy())
            ret = np.zeros(n, dtype=np.float64)
            t = 0
            while active.any():
                # the provider estimates the running episodes' slots only (a jitted policy: all of them)
                running = None if fixed_shape else np.flatnonzero(active)
                idx = np.arange(n) if running is None else running
                c = np.asarray(provider.estimate(obs[:k].copy(), running), dtype=np.float32)
                expected = (k if running is None else len(running), len(feats))
                if c.shape != expected:
                    raise ForgetfulError(f"the context provider returned shape {c.shape}; expected {expected}")
                if fixed_shape:
                    c = np.concatenate([c, np.repeat(c[:1], n - k, axis=0)])
                a_act = policy.act(obs[idx], c, deterministic=True)
                actions = np.zeros((n,) + a_act.shape[1:], dtype=a_act.dtype)
                actions[idx] = a_act
                provider.observe(actions[:k].copy())
                t += 1
                cut = max_steps is not None and t >= max_steps
                if stepwise:
                    for j, i in enumerate(idx):
                        o, r, term, trunc, _ = venv.envs[i].step(a_act[j])
                        obs[i] = o
                        ret[i] += r
                        if term or trunc or cut:
                            active[i] = False
                else:  # one call for the whole batch; finished slots keep their last observation
                    o, r, term, trunc, _ = venv.step(actions)
                    obs[active] = np.asarray(o, dtype=np.float32)[active]
                    ret[active] += np.asarray(r, dtype=np.float64)[active]
                    active &= ~(np.asarray(term, bool) | np.asarray(trunc, bool) | cut)
            np.add.at(totals, rows[:k], ret[:k])
    finally:
        if spec.backend != "brax":
            venv.close()
    return totals / episodes


_BRAX_BATCHES: dict[tuple[str, int], object] = {}


def _wave_seed(seed: int, wave_start: int) -> int:
    return int(np.random.SeedSequence(int(seed), spawn_key=(int(wave_start),)).generate_state(1)[0])


def evaluate_sets(policy: ActingPolicy, sets: Sequence[ContextSet], provider_factory, episodes: int = 10,
                  seed: int = 0, batch: int | None = None, max_steps: int | None = None) -> np.ndarray:
    """J per set and context, (S, M): all sets in ONE batched evaluation.

    Context ``i`` of every set draws its episodes' reset seeds from index ``i`` (as if each set were
    evaluated alone); J* and every J_pi are computed this way, so they share initial states.
    """
    for s in sets:
        if tuple(s.features) != tuple(policy.features) or s.env != policy.env:
            raise ForgetfulError(f"a set of {s.env} {s.features} cannot evaluate a policy of "
                                 f"{policy.env} {tuple(policy.features)}")
    sizes = {len(s) for s in sets}
    if len(sizes) != 1:
        raise ForgetfulError(f"evaluation sets must have equal sizes; got {sorted(sizes)}")
    allc = np.concatenate([s.values for s in sets])
    m = sizes.pop()
    out = evaluate_returns(policy, allc, provider_factory, episodes, seed, batch, max_steps,
                           seed_ids=np.tile(np.arange(m), len(sets)))
    return out.reshape(len(sets), -1)


def default_baseline(policy: ActingPolicy, contexts: ContextSet | np.ndarray, episodes: int = 10,
                     seed: int = 0, batch: int | None = None, max_steps: int | None = None) -> np.ndarray:
    """J of K told the default context everywhere (the non-adaptive reference), (M,)."""
    from .providers import default_context_factory

    spec = get_spec(policy.env)
    return evaluate_returns(policy, contexts, default_context_factory(spec, tuple(policy.features)),
                            episodes, seed, batch, max_steps)


def true_returns(policy: ActingPolicy, contexts: ContextSet | np.ndarray, episodes: int = 10,
                 seed: int = 0, batch: int | None = None, max_steps: int | None = None) -> np.ndarray:
    """J*(c): K told the true context, (M,)."""
    from .providers import true_context_factory

    spec = get_spec(policy.env)
    return evaluate_returns(policy, contexts, true_context_factory(spec, tuple(policy.features)),
                            episodes, seed, batch, max_steps)


def random_returns(env: str, features: Sequence[str], contexts: ContextSet | np.ndarray, episodes: int = 10,
                   seed: int = 0, batch: int | None = None, max_steps: int | None = None) -> np.ndarray:
    """J of uniformly random actions (the floor), (M,)."""
    from .providers import true_context_factory

    rp = RandomPolicy(env, features, seed)
    return evaluate_returns(rp, contexts, true_context_factory(get_spec(env), tuple(features)),
                            episodes, seed, batch, max_steps)


