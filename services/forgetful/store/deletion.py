"""Deletion strategies as values, and the reproducible plan of what a round boundary deletes.

A :class:`Deletion` is declared once per run and handed to the store; the store applies it at each
round boundary inside one Lua script (see ``redis_store.py``). The choice of *which* trajectories go
is a pure function of (the set of stored ids with their origin rounds, run seed, round, strategy):

- ids are ordered canonically by (origin round, steps T, id bytewise) - the order of the store's
  sorted-set index, whose score is ``round * 2**21 + T``;
- ``k = floor((1 - alpha) * N + 1/2)`` trajectories are deleted: an exact count, not a coin per
  trajectory, so every round keeps the same fraction and a run is comparable across seeds;
- ``random``: k positions drawn uniformly without replacement (Floyd's algorithm) from 0..N-1;
- ``stale``: the k oldest by origin round; within the one origin round that is only partly deleted,
  the positions are drawn as for random (a fixed tie-break such as "lowest id first" would always
  delete actor 0's episodes first);
- ``adaptive``: random deletion with the alpha chosen at that boundary from a declared set (the
  learner chooses it on the freshest round's held-out trajectories; see ``learner/adaptive.py``);
- ``age-weighted`` deletes nothing: the learner draws its minibatches with each trajectory weighted
  by alpha^(age in rounds), so each round contributes in expectation what random deletion keeps,
  without losing the old data for good;
- ``uniform`` and ``none`` delete nothing. Uniform instead trains, each round, on a fresh seeded
  uniform sample over everything ever collected, of exactly as many trajectories as random
  deletion at the same alpha would hold at that round (:func:`matched_count`), so that the two
  are compared at equal amounts of data.

The random numbers come from xorshift128 seeded with 128 bits of SHA-256 of (seed, round, strategy),
implemented identically here and in Lua (Redis ships LuaBitOp), so the Python function
:func:`plan_deletion` is both the specification and the test oracle of the server-side script.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

from ..errors import ForgetfulError

STRATEGIES = ("random", "stale", "uniform", "none", "age-weighted", "adaptive")
#: The default set ``adaptive`` chooses alpha from.
DEFAULT_ALPHA_SET = (0.5, 0.8, 0.9, 1.0)
_M32 = 0xFFFFFFFF


def _check_alpha(alpha: object) -> float:
    if isinstance(alpha, bool):
        raise ForgetfulError(f"alpha {alpha!r} is not a number; it must be in (0, 1]")
    if not isinstance(alpha, (int, float)):
        try:
            alpha = float(alpha)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise ForgetfulError(f"alpha {alpha!r} is not a number; it must be in (0, 1]") from None
    a = float(alpha)
    if not math.isfinite(a) or not (0.0 < a <= 1.0):
        raise ForgetfulError(f"alpha {alpha!r} is outside (0, 1]: it is the fraction of trajectories kept")
    return a


@dataclass(frozen=True)
class Deletion:
    """A deletion strategy with its keep fraction ``alpha`` in (0, 1].

    Build with :meth:`random`, :meth:`stale`, :meth:`uniform`, :meth:`none`, :meth:`age_weighted`,
    :meth:`adaptive` or :meth:`parse`.
    """

    name: str
    """One of :data:`STRATEGIES`."""
    alpha: float
    """Fraction kept per round (random/stale/adaptive), trained on (uniform) or the weight decay per
    round of age (age-weighted); 1.0 for none. For a declared ``adaptive`` it is the largest of
    :attr:`alpha_set`; a boundary applies the alpha chosen there."""
    alpha_set: tuple[float, ...] = ()
    """``adaptive`` only: the alphas it chooses from, ascending."""

    def __post_init__(self) -> None:
        if self.name not in STRATEGIES:
            raise ForgetfulError(f"deletion strategy {self.name!r} is unknown; choose one of {', '.join(STRATEGIES)}")
        object.__setattr__(self, "alpha", _check_alpha(self.alpha))
        if self.name == "none" and self.alpha != 1.0:
            object.__setattr__(self, "alpha", 1.0)
        if self.alpha_set:
            if self.name != "adaptive":
                raise ForgetfulError(f"alpha-set is for the adaptive strategy only, not {self.name!r}")
            object.__setattr__(self, "alpha_set", tuple(sorted({_check_alpha(a) for a in self.alpha_set})))

    @classmethod
    def age_weighted(cls, alpha: float) -> "Deletion":
        """Nothing is deleted; minibatches weight each trajectory by alpha^(age in rounds)."""
        return cls("age-weighted", alpha)

    @classmethod
    def adaptive(cls, alpha_set=DEFAULT_ALPHA_SET) -> "Deletion":
        """Random deletion whose alpha is chosen at each boundary from ``alpha_set``."""
        alphas = tuple(alpha_set)
        if not alphas:
            raise ForgetfulError("alpha-set is empty: adaptive needs at least one alpha to choose from")
        checked = tuple(_check_alpha(a) for a in alphas)
        return cls("adaptive", max(checked), checked)

    def chosen(self, alpha: float) -> "Deletion":
        """The boundary deletion of a declared ``adaptive`` once ``alpha`` (one of its set) is chosen."""
        a = _check_alpha(alpha)
        if self.name != "adaptive" or a not in self.alpha_set:
            raise ForgetfulError(f"alpha {alpha!r} is not one of {self}'s choices")
        return Deletion("adaptive", a)

    def age_weight(self, age: int) -> float:
        """The sampling weight of a trajectory ``age`` rounds old (1 unless age-weighted)."""
        return self.alpha ** int(age) if self.name == "age-weighted" else 1.0

    @classmethod
    def random(cls, alpha: float) -> "Deletion":
        """Each round boundary deletes round((1-alpha)*N) stored trajectories chosen uniformly."""
        return cls("random", alpha)

    @classmethod
    def stale(cls, alpha: float) -> "Deletion":
        """Each round boundary deletes the same count as random, oldest origin round first."""
        return cls("stale", alpha)

    @classmethod
    def uniform(cls, alpha: float) -> "Deletion":
        """Nothing is deleted; each round trains on a fresh seeded uniform sample of all rounds, as
        many trajectories as random(alpha) would hold then (:func:`matched_count`)."""
        return cls("uniform", alpha)

    @classmethod
    def none(cls) -> "Deletion":
        """Nothing is deleted and everything is trained on."""
        return cls("none", 1.0)

    @classmethod
    def parse(cls, name: str, alpha: float = 1.0, alpha_set=None) -> "Deletion":
        """The strategy called ``name`` with keep fraction ``alpha`` (validated even for none);
        ``adaptive`` chooses from ``alpha_set`` (default :data:`DEFAULT_ALPHA_SET`) instead."""
        key = str(name).strip().lower()
        if key not in STRATEGIES:
            raise ForgetfulError(f"deletion strategy {name!r} is unknown; choose one of {', '.join(STRATEGIES)}")
        a = _check_alpha(alpha)
        if key == "adaptive":
            return cls.adaptive(alpha_set or DEFAULT_ALPHA_SET)
        if alpha_set:
            raise ForgetfulError(f"alpha-set is for the adaptive strategy only, not {key!r}")
        return cls.none() if key == "none" else cls(key, a)

    @property
    def deletes(self) -> bool:
        """Whether a round boundary removes anything under this strategy."""
        return self.name in ("random", "stale", "adaptive") and self.alpha < 1.0

    def delete_count(self, n: int) -> int:
        """How many of ``n`` stored trajectories a boundary deletes (0 unless :attr:`deletes`)."""
        return _round_half_up((1.0 - self.alpha) * n) if self.deletes else 0

    def __str__(self) -> str:
        if self.name == "adaptive" and self.alpha_set:
            return f"adaptive({','.join(f'{a:g}' for a in self.alpha_set)})"
        return "none" if self.name == "none" else f"{self.name}({self.alpha:g})"

    def to_spec(self) -> str:
        """A canonical text form, what the store records as the run's declared deletion:
        ``name(alpha)``, ``none``, or ``adaptive[a1,a2,...]`` for a declared adaptive."""
        if self.name == "adaptive" and self.alpha_set:
            return f"adaptive[{','.join(repr(a) for a in self.alpha_set)}]"
        return "none" if self.name == "none" else f"{self.name}({self.alpha!r})"

    @classmethod
    def from_spec(cls, spec: str) -> "Deletion":
        """The inverse of :meth:`to_spec`."""
        text = str(spec).strip()
        try:
            if text == "none":
                return cls.none()
            if text.startswith("adaptive[") and text.endswith("]"):
                return cls.adaptive([float(v) for v in text[len("adaptive["):-1].split(",")])
            name, _, rest = text.partition("(")
            if rest.endswith(")"):
                return cls(name, float(rest[:-1]))
        except ValueError:
            pass
        raise ForgetfulError(f"deletion {spec!r} is not of the form name(alpha), none or adaptive[a1,...]")


@dataclass(frozen=True)
class RoundDeletion:
    """What one round boundary did. Stored in Redis, so a repeated ``end_round`` returns it again."""

    round: int
    """The round whose end this was."""
    strategy: str
    """Strategy name applied."""
    alpha: float
    """Its alpha."""
    before: int
    """Trajectories stored when the boundary ran: the population the plan was drawn from."""
    deleted: int
    """Trajectories deleted."""
    remaining: int
    """Trajectories left right after the boundary (``before - deleted``)."""
    deleted_ids: tuple[str, ...] = field(default=(), repr=False)
    """The deleted ids in canonical (origin round, steps, id) order."""

    def to_dict(self, with_ids: bool = False) -> dict:
        d = {"round": self.round, "strategy": self.strategy, "alpha": self.alpha, "before": self.before,
             "deleted": self.deleted, "remaining": self.remaining}
        if with_ids:
            d["deleted_ids"] = list(self.deleted_ids)
        return d


def _round_half_up(x: float) -> int:
    # The Lua script computes the same expression with the same IEEE doubles.
    return int(math.floor(x + 0.5))


def seed_words(seed: int, round: int, purpose: str) -> tuple[int, int, int, int]:
    """Four non-zero-state 32-bit words for xorshift128, from (run seed, round, purpose)."""
    h = hashlib.sha256(f"forgetful-deletion:{int(seed)}:{int(round)}:{purpose}".encode()).digest()
    w = tuple(int.from_bytes(h[i:i + 4], "little") for i in range(0, 16, 4))
    if not any(w):  # xorshift's one forbidden state; SHA-256 makes it practically impossible
        w = (1, 0, 0, 0)
    return w  # type: ignore[return-value]


class XorShift128:
    """Marsaglia's xorshift128, 32-bit outputs; mirrored bit for bit by the Lua script."""

    def __init__(self, words: Sequence[int]):
        self.x, self.y, self.z, self.w = (int(v) & _M32 for v in words)

    def next(self) -> int:
        t = (self.x ^ (self.x << 11)) & _M32
        self.x, self.y, self.z = self.y, self.z, self.w
        self.w = (self.w ^ (self.w >> 19) ^ t ^ (t >> 8)) & _M32
        return self.w

    def below(self, n: int) -> int:
        """Uniform integer in [0, n) by rejection (no modulo bias); n <= 2**32."""
        limit = (2**32 // n) * n
        while True:
            r = self.next()
            if r < limit:
                return r % n


def floyd_sample(rng: XorShift128, n: int, k: int) -> list[int]:
    """k distinct positions of 0..n-1, uniformly, in O(k) time and memory (Floyd), ascending."""
    chosen: set[int] = set()
    for j in range(n - k, n):
        t = rng.below(j + 1)
        chosen.add(j if t in chosen else t)
    return sorted(chosen)


def plan_deletion(members: Iterable[tuple[str, int, int]], deletion: Deletion, seed: int, round: int) -> list[str]:
    """The ids a boundary deletes from the stored ``members`` ((id, origin round, steps) triples).

    The specification of the server-side script: same inputs, same ids, in canonical order.
    """
    full = sorted(((int(r), int(t), i) for i, r, t in members), key=lambda p: (p[0], p[1], p[2].encode()))
    order = [(r, i) for r, _, i in full]
    n = len(order)
    k = deletion.delete_count(n)
    if k == 0:
        return []
    rng = XorShift128(seed_words(seed, round, deletion.name))
    if deletion.name in ("random", "adaptive"):
        return [order[p][1] for p in floyd_sample(rng, n, k)]
    # stale: rounds strictly older than the boundary member's round go entirely; the boundary round
    # gives up the rest, drawn at random among its members.
    boundary = order[k - 1][0]
    m = sum(1 for r, _ in order if r < boundary)
    c = sum(1 for r, _ in order if r == boundary)
    picked = [m + p for p in floyd_sample(rng, c, k - m)]
    return [i for _, i in order[:m]] + [order[p][1] for p in picked]


def keep_positions(n: int, alpha: float, seed: int, round: int, purpose: str = "uniform") -> list[int]:
    """Positions 0..n-1 of a seeded random alpha fraction (n - round((1-alpha) n) of them), ascending."""
    drop = _round_half_up((1.0 - _check_alpha(alpha)) * n)
    return sample_positions(n, n - drop, seed, round, purpose)


def sample_positions(n: int, k: int, seed: int, round: int, purpose: str = "uniform") -> list[int]:
    """``k`` of the positions 0..n-1, a seeded uniform sample without replacement, ascending."""
    if not 0 <= k <= n:
        raise ForgetfulError(f"cannot sample {k} of {n} positions")
    if k == n:
        return list(range(n))
    rng = XorShift128(seed_words(seed, round, purpose))
    return floyd_sample(rng, n, k)


def matched_count(collected: dict[int, int], alpha: float, round: int) -> int:
    """How many trajectories random deletion at ``alpha`` would hold when ``round`` trains.

    ``collected`` maps origin round r to n_r, the trajectories collected in r. Random deletion
    trains round i on N_i = n_i + (N_{i-1} - round((1 - alpha) N_{i-1})) (each boundary deletes an
    exact count, :meth:`Deletion.delete_count`); this is that recursion, so it equals random's
    count exactly for the same n_r and is within rounding of the expected survivors
    sum_r alpha^(i-r) n_r.
    """
    d = Deletion.random(alpha)
    held = 0
    for r in range(1, int(round) + 1):
        if r > 1:
            held -= d.delete_count(held)
        held += int(collected.get(r, 0))
    return held
