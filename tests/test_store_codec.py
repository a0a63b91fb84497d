"""The trajectory codec: exact round trips for arbitrary shapes and dtypes, and refusal of bad bytes."""

from __future__ import annotations

import pickle

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from forgetful.proto import trajectory_pb2 as pb
from forgetful.store import CorruptEntry, SchemaError, Trajectory, TrajectorySchema, decode, encode
from forgetful.store.testing import make_trajectory
from forgetful.store.trajectory import decode_array, encode_array, encode_reference

DTYPES = ["bool", "uint8", "int8", "uint16", "int16", "float16", "uint32", "int32", "float32", "uint64", "int64",
          "float64", "complex64", "complex128"]
dtypes = st.sampled_from(DTYPES).flatmap(
    lambda d: st.sampled_from([np.dtype(d), np.dtype(d).newbyteorder(">")]) if np.dtype(d).itemsize > 1
    else st.just(np.dtype(d)))


@settings(max_examples=150, deadline=None)
@given(hnp.arrays(dtypes, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)))
def test_array_round_trip(a):
    """Any numeric array, either byte order, any shape (zero-size and 0-d included), comes back equal."""
    m = pb.Array()
    encode_array(a, m)
    assert m.dtype.startswith(("<", "|"))  # stored little-endian
    b = decode_array(pb.Array.FromString(m.SerializeToString()), "x")
    assert b.shape == a.shape and b.dtype == a.dtype.newbyteorder("=")
    assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
    assert b.flags.writeable


@st.composite
def trajectories(draw):
    T = draw(st.integers(1, 12))
    obs_shape = tuple(draw(st.lists(st.integers(0, 4), max_size=3)))
    obs_dtype = draw(st.sampled_from(["float32", "float64", "uint8", "int16"]))
    discrete = draw(st.booleans())
    act_shape = () if discrete else tuple(draw(st.lists(st.integers(1, 3), min_size=1, max_size=2)))
    act_dtype = "int64" if discrete else draw(st.sampled_from(["float32", "float64"]))
    F = draw(st.integers(0, 3))
    floats = dict(allow_nan=True, allow_infinity=True)
    return Trajectory(
        run_id=draw(st.text(min_size=1, max_size=20)), round=draw(st.integers(0, 2**31 - 1)),
        actor=draw(st.integers(0, 1000)), episode=draw(st.integers(0, 10**6)),
        weights_version=draw(st.integers(0, 2**62)), env=draw(st.text(min_size=1, max_size=30)),
        features=tuple(draw(st.lists(st.text(max_size=8), min_size=F, max_size=F))),
        context=np.array(draw(st.lists(st.floats(**floats), min_size=F, max_size=F)), dtype=np.float64),
        seed=draw(st.integers(0, 2**64 - 1)),
        observations=draw(hnp.arrays(np.dtype(obs_dtype), (T + 1, *obs_shape))),
        actions=draw(hnp.arrays(np.dtype(act_dtype), (T, *act_shape))),
        rewards=draw(hnp.arrays(np.float32, (T,), elements=st.floats(width=32, **floats))),
        terminated=draw(st.booleans()), truncated=draw(st.booleans()),
        context_estimates=draw(st.none() | hnp.arrays(np.float32, (T, F))))


@settings(max_examples=150, deadline=None)
@given(trajectories())
def test_trajectory_round_trip(t):
    data = encode(t)
    # The zero-copy encoder emits exactly what protobuf's serialiser would.
    assert data == encode_reference(t)
    u = decode(data)
    assert u == t and u.id == t.id and u.steps == t.steps
    TrajectorySchema.of(t).check(u)  # the decoded value satisfies the schema of the original


def test_corrupt_values_are_refused_without_execution(tmp_path):
    t = make_trajectory(T=20)
    good = encode(t)
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    bad = {
        "truncated": good[: len(good) // 2],
        "random": np.random.default_rng(0).bytes(500),
        "empty": b"",
        "pickle": pickle.dumps(Evil()),
        "pickle-of-trajectory": pickle.dumps(t),
    }
    for name, data in bad.items():
        with pytest.raises(CorruptEntry):
            decode(data)
    assert not marker.exists()  # the pickle was never unpickled
    # A message whose array length disagrees with its shape (a planted oversized shape).
    m = pb.Trajectory.FromString(good)
    m.observations.shape[0] = 10**6
    with pytest.raises(CorruptEntry, match="do not hold shape"):
        decode(m.SerializeToString())
    m = pb.Trajectory.FromString(good)
    m.actions.dtype = "|O"
    with pytest.raises(CorruptEntry, match="dtype"):
        decode(m.SerializeToString())
    m = pb.Trajectory.FromString(good)
    m.format_version = 99
    with pytest.raises(CorruptEntry, match="format_version"):
        decode(m.SerializeToString())


def test_schema_check_names_the_bad_field():
    t = make_trajectory()
    s = TrajectorySchema.of(t)
    assert s == TrajectorySchema.from_bytes(s.to_bytes())
    cases = {
        "observations dtype float64": dict(observations=t.observations.astype(np.float64)),
        "observations shape": dict(observations=np.zeros((6, 4), np.float32)),
        "T\\+1": dict(observations=np.zeros((5, 3), np.float32)),
        "actions dtype": dict(actions=t.actions.astype(np.float64)),
        "features": dict(features=("g", "l")),
        "env": dict(env="Acrobot-v1"),
        "context shape": dict(context=np.zeros(3)),
        "rewards": dict(rewards=t.rewards.astype(np.float64)),
        "context_estimates": dict(context_estimates=np.zeros((5, 3), np.float32)),
        "episode": dict(episode=-1),
    }
    for msg, change in cases.items():
        u = make_trajectory()
        for k, v in change.items():
            setattr(u, k, v)
        with pytest.raises(SchemaError, match=msg):
            s.check(u)
    with pytest.raises(SchemaError, match="object"):
        TrajectorySchema("e", (), (3,), "object", (), "int64")
