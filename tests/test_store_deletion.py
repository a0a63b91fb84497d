"""Property tests of the deletion strategies: the server-side script equals the Python plan, and the
plan has the promised properties (exact count, oldest-first for stale, nothing for uniform/none)."""

from __future__ import annotations

import uuid
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from forgetful.store import Deletion, EmbeddedRedis, TrajectorySchema, TrajectoryStore, plan_deletion
from forgetful.store.deletion import XorShift128, floyd_sample, keep_positions, seed_words
from forgetful.store.testing import make_trajectory


@pytest.fixture(scope="module")
def client():
    with EmbeddedRedis() as e:
        yield e.client()


alphas = st.one_of(st.sampled_from([1.0, 0.5, 0.8, 0.1]), st.floats(min_value=0.01, max_value=1.0))
deletions = st.builds(Deletion.parse, st.sampled_from(["random", "stale", "uniform", "none"]), alphas)


@settings(max_examples=40, deadline=None)
@given(sizes=st.lists(st.integers(0, 40), min_size=1, max_size=4), deletion=deletions,
       seed=st.integers(0, 2**63), round=st.integers(1, 50), lengths=st.lists(st.integers(1, 3), min_size=1))
def test_server_boundary_equals_python_plan(client, sizes, deletion, seed, round, lengths):
    rid = "p-" + uuid.uuid4().hex[:12]
    s = TrajectoryStore(client, rid, seed=seed)
    tmpl = make_trajectory(rid, T=1, obs_dim=1)
    s.declare_schema(TrajectorySchema.of(tmpl))
    members = []
    for r, n in enumerate(sizes, start=1):
        trajs = [make_trajectory(rid, r, i % 3, i // 3, T=lengths[i % len(lengths)], obs_dim=1) for i in range(n)]
        s.add(trajs)
        members += [(t.id, r, t.steps) for t in trajs]
    try:
        rep = s.end_round(round, deletion)
        plan = plan_deletion(members, deletion, seed, round)
        assert list(rep.deleted_ids) == plan
        N = len(members)
        assert rep.before == N and rep.deleted == deletion.delete_count(N) == len(set(plan))
        survivors = set(s.ids())
        assert survivors == {i for i, _, _ in members} - set(plan)
        assert s.members() == sorted(((i, r, t) for i, r, t in members if i not in set(plan)),
                                     key=lambda m: (m[1], m[2], m[0].encode()))
        if deletion.name in ("uniform", "none"):
            assert not plan
        if deletion.name == "stale" and plan and survivors:
            rounds = {i: r for i, r, _ in members}
            assert max(rounds[i] for i in plan) <= min(rounds[i] for i in survivors)
        assert sum(s.count_by_round().values()) == N - rep.deleted
    finally:
        s.drop()


@settings(max_examples=200, deadline=None)
@given(n=st.integers(0, 500), frac=st.floats(0, 1), words=st.tuples(*[st.integers(0, 2**32 - 1)] * 4))
def test_floyd_sample_is_k_distinct_sorted_positions(n, frac, words):
    k = int(frac * n)
    if not any(words):
        words = (1, 0, 0, 0)
    got = floyd_sample(XorShift128(words), n, k)
    assert len(got) == k == len(set(got)) and got == sorted(got) and all(0 <= p < n for p in got)


def test_plan_is_uniform_over_positions():
    """Each of 20 positions is deleted in about k/n of 3000 seeded plans (5 standard deviations)."""
    n, k, runs = 20, 7, 3000
    counts = Counter()
    members = [(f"id{i:02d}", 1, 1 + i % 2) for i in range(n)]
    for seed in range(runs):
        counts.update(plan_deletion(members, Deletion.random(1 - k / n), seed, 1))
    p = k / n
    sd = (runs * p * (1 - p)) ** 0.5
    assert len(counts) == n and all(abs(c - runs * p) < 5 * sd for c in counts.values())


def test_seed_words_depend_on_seed_round_and_purpose():
    w = seed_words(1, 2, "random")
    assert w != seed_words(2, 2, "random") != seed_words(1, 3, "random") and w != seed_words(1, 2, "stale")
    assert len(keep_positions(10, 0.5, 0, 1)) == 5 and keep_positions(10, 1.0, 0, 1) == list(range(10))
