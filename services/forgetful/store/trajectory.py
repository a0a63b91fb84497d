"""Trajectory values, the per-run schema, and the protobuf codec.

The codec is the only way a trajectory becomes bytes: a ``forgetful.v1.Trajectory`` protobuf message
whose arrays are raw little-endian bytes plus a dtype from a closed list and a shape. Decoding never
executes anything from the payload (no pickle), and checks every array's length against its
dtype and shape before building it, so a truncated or hostile value becomes a :class:`CorruptEntry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from google.protobuf.message import DecodeError

from ..proto import trajectory_pb2 as pb
from .errors import CorruptEntry, SchemaError

#: Codec version written into every message; decode refuses any other.
FORMAT_VERSION = 1

# Closed list of array dtypes the codec reads. Object, string, void (structured) and datetime
# dtypes are absent on purpose: none of them is plain numbers, and some can hide code or pointers.
_DTYPES: dict[str, np.dtype] = {
    s: np.dtype(s)
    for s in ("|b1", "|u1", "|i1", "<u2", "<i2", "<f2", "<u4", "<i4", "<f4", "<u8", "<i8", "<f8", "<c8", "<c16")
}
_MAX_NDIM = 32

# Pickle protocol 2+ streams start with PROTO (0x80) and the protocol number; naming them in the
# error makes a planted pickle recognisable in logs (it is refused either way, never unpickled).
_PICKLE_PREFIXES = tuple(bytes([0x80, p]) for p in range(2, 6))


def _le_dtype(dt: np.dtype) -> np.dtype:
    """The little-endian twin of a numeric dtype (single-byte types have no byte order)."""
    return dt.newbyteorder("<") if dt.byteorder == ">" or (dt.byteorder == "=" and not np.little_endian) else dt


def encode_array(a: np.ndarray, out: pb.Array) -> None:
    """Fill ``out`` with ``a`` as C-order little-endian bytes; refuses non-numeric dtypes."""
    a = np.asarray(a)
    dt = _le_dtype(a.dtype)
    key = dt.str
    if key not in _DTYPES:
        raise SchemaError(f"array dtype {a.dtype} cannot be stored; numeric dtypes only ({', '.join(_DTYPES)})")
    if dt != a.dtype:
        a = a.astype(dt)
    out.data = np.ascontiguousarray(a).tobytes()
    out.dtype = key
    out.shape.extend(a.shape)


def decode_array(m: pb.Array, what: str) -> np.ndarray:
    """Rebuild an array from ``m`` after checking dtype, shape and byte length; a writable copy."""
    dt = _DTYPES.get(m.dtype)
    if dt is None:
        raise CorruptEntry(f"{what}: dtype {m.dtype!r} is not one the codec reads")
    shape = tuple(m.shape)
    if len(shape) > _MAX_NDIM or any(d < 0 for d in shape):
        raise CorruptEntry(f"{what}: invalid shape {shape}")
    n = math.prod(shape)
    if n * dt.itemsize != len(m.data):
        raise CorruptEntry(f"{what}: {len(m.data)} bytes do not hold shape {shape} of {dt}")
    a = np.frombuffer(m.data, dtype=dt).reshape(shape)
    # frombuffer views the message's immutable bytes; callers (the learner) may normalise in place.
    return a.astype(dt.newbyteorder("="), copy=True)


@dataclass(eq=False)
class Trajectory:
    """One episode (or the fragment of it that fit in the round) collected by one rollout actor.

    Invariants (checked against the run's :class:`TrajectorySchema` on every ``store.add``):
    ``observations`` has T+1 rows (s_0..s_T, the final observation included), ``actions`` and
    ``rewards`` have T rows, T >= 1; ``context`` holds one raw value per feature; ``terminated`` and
    ``truncated`` describe the last step. The id depends only on (round, actor, episode), so writing
    the same trajectory again replaces it instead of duplicating it.
    """

    run_id: str
    round: int
    actor: int
    episode: int
    weights_version: int
    env: str
    features: tuple[str, ...]
    context: np.ndarray
    seed: int
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    truncated: bool
    context_estimates: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.features = tuple(self.features)
        self.context = np.asarray(self.context, dtype=np.float64)

    @property
    def id(self) -> str:
        """Deterministic id within the run: ``r{round}-a{actor}-e{episode}``."""
        return trajectory_id(self.round, self.actor, self.episode)

    @property
    def steps(self) -> int:
        """Number of environment steps T (= number of actions)."""
        return int(len(self.actions))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Trajectory):
            return NotImplemented
        scalars = ("run_id", "round", "actor", "episode", "weights_version", "env", "features", "seed",
                   "terminated", "truncated")
        if any(getattr(self, k) != getattr(other, k) for k in scalars):
            return False
        if (self.context_estimates is None) != (other.context_estimates is None):
            return False
        arrays = ["context", "observations", "actions", "rewards"]
        if self.context_estimates is not None:
            arrays.append("context_estimates")
        for k in arrays:
            a, b = np.asarray(getattr(self, k)), np.asarray(getattr(other, k))
            if a.dtype != b.dtype or a.shape != b.shape or not np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"):
                return False
        return True


def trajectory_id(round: int, actor: int, episode: int) -> str:
    """The id of the trajectory collected in ``round`` by ``actor`` as its ``episode``-th episode."""
    return f"r{int(round)}-a{int(actor)}-e{int(episode)}"


@dataclass(frozen=True)
class TrajectorySchema:
    """What every trajectory of a run looks like; declared once per run and stored in Redis."""

    env: str
    """Environment name every trajectory must carry."""
    features: tuple[str, ...]
    """Context feature names, in order (the length of ``context``)."""
    obs_shape: tuple[int, ...]
    """Shape of one observation, without the time axis."""
    obs_dtype: str
    """NumPy dtype name of observations, e.g. ``"float32"``."""
    action_shape: tuple[int, ...]
    """Shape of one action, without the time axis; ``()`` for discrete actions."""
    action_dtype: str
    """NumPy dtype name of actions: ``"float32"`` (continuous) or ``"int64"`` (discrete)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "features", tuple(str(f) for f in self.features))
        object.__setattr__(self, "obs_shape", tuple(int(d) for d in self.obs_shape))
        object.__setattr__(self, "action_shape", tuple(int(d) for d in self.action_shape))
        for name in ("obs_dtype", "action_dtype"):
            v = getattr(self, name)
            try:
                dt = np.dtype(v)
            except TypeError as e:
                raise SchemaError(f"schema {name} {v!r} is not a NumPy dtype") from e
            if _le_dtype(dt).str not in _DTYPES:
                raise SchemaError(f"schema {name} {v!r} is not a storable numeric dtype")
            object.__setattr__(self, name, dt.name)
        if not self.env:
            raise SchemaError("schema env must be a non-empty environment name")
        if any(d < 0 for d in self.obs_shape + self.action_shape):
            raise SchemaError(f"schema shapes must be non-negative: obs {self.obs_shape}, action {self.action_shape}")

    @classmethod
    def of(cls, traj: Trajectory) -> "TrajectorySchema":
        """The schema ``traj`` follows (as a template for declaring a run's schema)."""
        obs, act = np.asarray(traj.observations), np.asarray(traj.actions)
        return cls(env=traj.env, features=tuple(traj.features), obs_shape=obs.shape[1:],
                   obs_dtype=obs.dtype.name, action_shape=act.shape[1:], action_dtype=act.dtype.name)

    @cached_property
    def _obs_dt(self) -> np.dtype:
        return np.dtype(self.obs_dtype)

    @cached_property
    def _act_dt(self) -> np.dtype:
        return np.dtype(self.action_dtype)

    def to_bytes(self) -> bytes:
        """Protobuf ``TrajectorySchema`` bytes (as stored under the run's schema key)."""
        m = pb.TrajectorySchema(env=self.env, features=self.features, obs_shape=self.obs_shape,
                                obs_dtype=self.obs_dtype, action_shape=self.action_shape,
                                action_dtype=self.action_dtype)
        return m.SerializeToString(deterministic=True)

    @classmethod
    def from_bytes(cls, data: bytes) -> "TrajectorySchema":
        m = pb.TrajectorySchema()
        try:
            m.ParseFromString(data)
            return cls(env=m.env, features=tuple(m.features), obs_shape=tuple(m.obs_shape), obs_dtype=m.obs_dtype,
                       action_shape=tuple(m.action_shape), action_dtype=m.action_dtype)
        except (DecodeError, SchemaError) as e:
            raise CorruptEntry(f"stored schema does not decode: {e}") from e

    def to_dict(self) -> dict:
        return {"env": self.env, "features": list(self.features), "obs_shape": list(self.obs_shape),
                "obs_dtype": self.obs_dtype, "action_shape": list(self.action_shape),
                "action_dtype": self.action_dtype}

    def check(self, t: Trajectory, run_id: str | None = None) -> None:
        """Raise :class:`SchemaError` naming the first field of ``t`` that breaks this schema."""
        tid = _safe_id(t)

        def bad(msg: str) -> SchemaError:
            return SchemaError(f"trajectory {tid}: {msg}")

        if run_id is not None and t.run_id != run_id:
            raise bad(f"run_id {t.run_id!r} is not this store's run {run_id!r}")
        for name in ("round", "actor", "episode", "weights_version", "seed"):
            v = getattr(t, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise bad(f"{name} must be a non-negative integer, got {v!r}")
        if int(t.seed) >= 2**64:
            raise bad(f"seed {t.seed} does not fit in 64 bits")
        if int(t.round) >= 2**31:
            raise bad(f"round {t.round} is too large (the index holds rounds below 2**31)")
        if t.env != self.env:
            raise bad(f"env {t.env!r} differs from the run's {self.env!r}")
        if tuple(t.features) != self.features:
            raise bad(f"features {tuple(t.features)} differ from the run's {self.features}")
        F = len(self.features)
        ctx = np.asarray(t.context)
        if ctx.shape != (F,):
            raise bad(f"context shape {ctx.shape} should be ({F},)")
        for name, want_dtype, tail in (("observations", self._obs_dt, self.obs_shape),
                                       ("actions", self._act_dt, self.action_shape)):
            a = getattr(t, name)
            if not isinstance(a, np.ndarray):
                raise bad(f"{name} must be a numpy array, got {type(a).__name__}")
            if a.dtype != want_dtype:  # np.dtype == str compares as dtypes
                raise bad(f"{name} dtype {a.dtype.name} differs from the run's {want_dtype.name}")
            if a.shape[1:] != tail or a.ndim != len(tail) + 1:
                raise bad(f"{name} shape {a.shape} should be (n, {', '.join(map(str, tail))})".replace(", )", ")"))
        T = len(t.actions)
        if T < 1:
            raise bad("has no steps (actions is empty)")
        if T >= 2**21:
            raise bad(f"has {T} steps; the index holds trajectories shorter than 2**21 steps")
        if len(t.observations) != T + 1:
            raise bad(f"observations has {len(t.observations)} rows; T+1 = {T + 1} expected (s_0..s_T)")
        r = t.rewards
        if not isinstance(r, np.ndarray) or r.dtype != np.float32 or r.shape != (T,):
            raise bad(f"rewards must be float32 of shape ({T},), got "
                      f"{getattr(r, 'dtype', type(r).__name__)} {getattr(r, 'shape', '')}")
        ce = t.context_estimates
        if ce is not None and (not isinstance(ce, np.ndarray) or ce.dtype != np.float32 or ce.shape != (T, F)):
            raise bad(f"context_estimates must be None or float32 of shape ({T}, {F}), got "
                      f"{getattr(ce, 'dtype', type(ce).__name__)} {getattr(ce, 'shape', '')}")
        if not isinstance(t.terminated, (bool, np.bool_)) or not isinstance(t.truncated, (bool, np.bool_)):
            raise bad("terminated and truncated must be booleans")


def _safe_id(t: object) -> str:
    try:
        return t.id  # type: ignore[attr-defined]
    except Exception:
        return "<no id>"


def _varint_slow(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


_SMALL_VARINTS = tuple(_varint_slow(i) for i in range(1 << 14))  # tags, dims, small counts: one lookup


def _varint(n: int) -> bytes:
    """Protobuf base-128 varint of a non-negative int."""
    return _SMALL_VARINTS[n] if n < 16384 else _varint_slow(n)


# Array field 2 (dtype) of each storable dtype, keyed by the little-endian dtype itself.
_DTYPE_FIELDS = {dt: b"\x12" + _varint(len(k)) + k.encode() for k, dt in _DTYPES.items()}


def _array_field(number: int, a: np.ndarray) -> list:
    """Wire-format parts of ``Array`` field ``number`` holding ``a``, without copying its data.

    The parts are exactly what protobuf's own serialiser emits (field order 1, 2, 3; an empty
    ``data`` omitted as proto3 does), which tests/test_store_codec.py checks byte for byte.
    """
    if not isinstance(a, np.ndarray):
        a = np.asarray(a)
    dtype_field = _DTYPE_FIELDS.get(a.dtype)
    if dtype_field is None or not a.flags.c_contiguous:  # big-endian, strided or not storable
        dt = _le_dtype(a.dtype)
        if dt.str not in _DTYPES:
            raise SchemaError(f"array dtype {a.dtype} cannot be stored; numeric dtypes only ({', '.join(_DTYPES)})")
        a = np.ascontiguousarray(a, dtype=dt)
        dtype_field = _DTYPE_FIELDS[a.dtype]
    n = a.nbytes
    tail = dtype_field
    if a.ndim:
        packed = b"".join([_varint(d) for d in a.shape])
        tail += b"\x1a" + _varint(len(packed)) + packed
    data = memoryview(a.reshape(-1).view(np.uint8)) if n else b""
    head = (b"\x0a" + _varint(n)) if n else b""
    return [_varint((number << 3) | 2), _varint(len(head) + n + len(tail)), head, data, tail]


@lru_cache(maxsize=256)
def _constant_fields(run_id: str, env: str, features: tuple[str, ...]) -> tuple[bytes, bytes]:
    """Wire bytes of fields 1-2 (format_version, run_id) and 7-8 (env, features)."""
    a = pb.Trajectory(format_version=FORMAT_VERSION, run_id=run_id).SerializeToString()
    b = pb.Trajectory(env=env, features=features).SerializeToString()
    return a, b


def encode(t: Trajectory) -> bytes:
    """Protobuf bytes of ``t`` (arrays as raw little-endian bytes). Does not check a schema.

    The large array payloads are spliced into the message instead of being copied into protobuf
    objects and serialised again: the result is byte-identical to ``SerializeToString`` of the same
    message (see :func:`encode_reference`), at about a fifth of the cost for a 92 KB trajectory.
    """
    return b"".join(encode_parts(t))


def encode_parts(t: Trajectory) -> list:
    """The pieces (bytes and memoryviews of the arrays) whose concatenation is :func:`encode`."""
    # Fields 1-10 in field order, proto3 style (zero scalars and empty fields left out). The
    # per-run constant fields are encoded once and cached.
    run_part, env_part = _constant_fields(t.run_id, t.env, tuple(t.features))
    head = [run_part]
    for tag, v in ((b"\x18", t.round), (b"\x20", t.actor), (b"\x28", t.episode), (b"\x30", t.weights_version)):
        v = int(v)
        if v:
            head += (tag, _varint(v if v > 0 else v + 2**64))  # int64: negatives as 10-byte varints
    head.append(env_part)
    ctx = np.ascontiguousarray(t.context, dtype="<f8")
    if ctx.size:
        head += (b"\x4a", _varint(ctx.nbytes), ctx.tobytes())
    if int(t.seed):
        head += (b"\x50", _varint(int(t.seed)))
    flags = (b"\x70\x01" if t.terminated else b"") + (b"\x78\x01" if t.truncated else b"")
    parts = [*head, *_array_field(11, t.observations), *_array_field(12, t.actions), *_array_field(13, t.rewards),
             flags]
    if t.context_estimates is not None:
        parts += _array_field(16, t.context_estimates)
    # Coalesce the small pieces between the array payloads: fewer, larger copies downstream.
    out, small = [], []
    for p in parts:
        if isinstance(p, memoryview):
            if small:
                out.append(b"".join(small))
                small = []
            out.append(p)
        elif p:
            small.append(p)
    if small:
        out.append(b"".join(small))
    return out


def encode_reference(t: Trajectory) -> bytes:
    """The same bytes as :func:`encode`, built the plain protobuf way (the codec tests' oracle)."""
    m = pb.Trajectory(format_version=FORMAT_VERSION, run_id=t.run_id, round=int(t.round), actor=int(t.actor),
                      episode=int(t.episode), weights_version=int(t.weights_version), env=t.env,
                      features=t.features, context=np.asarray(t.context, dtype=np.float64).tolist(),
                      seed=int(t.seed), terminated=bool(t.terminated), truncated=bool(t.truncated))
    encode_array(t.observations, m.observations)
    encode_array(t.actions, m.actions)
    encode_array(t.rewards, m.rewards)
    if t.context_estimates is not None:
        encode_array(t.context_estimates, m.context_estimates)
    return m.SerializeToString(deterministic=True)


def decode(data: bytes) -> Trajectory:
    """The trajectory in ``data``; :class:`CorruptEntry` if it is not a valid codec message.

    Only structure is checked here (version, arrays, T+1 observations); the run's schema is checked
    by the store. A pickle stream is named as such in the error and never unpickled.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CorruptEntry(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if data.startswith(_PICKLE_PREFIXES):
        raise CorruptEntry("value is a pickle stream; refused (the store never unpickles)")
    m = pb.Trajectory()
    try:
        m.ParseFromString(data)
    except DecodeError as e:
        raise CorruptEntry(f"not a Trajectory message ({len(data)} bytes): {e}") from e
    if m.format_version != FORMAT_VERSION:
        raise CorruptEntry(f"format_version {m.format_version} is not {FORMAT_VERSION}")
    for name in ("observations", "actions", "rewards"):
        if not m.HasField(name):
            raise CorruptEntry(f"field {name} is missing")
    obs = decode_array(m.observations, "observations")
    act = decode_array(m.actions, "actions")
    rew = decode_array(m.rewards, "rewards")
    est = decode_array(m.context_estimates, "context_estimates") if m.HasField("context_estimates") else None
    if obs.ndim < 1 or act.ndim < 1 or len(obs) != len(act) + 1 or rew.shape != (len(act),):
        raise CorruptEntry(f"inconsistent lengths: observations {obs.shape}, actions {act.shape}, rewards {rew.shape}")
    return Trajectory(run_id=m.run_id, round=m.round, actor=m.actor, episode=m.episode,
                      weights_version=m.weights_version, env=m.env, features=tuple(m.features),
                      context=np.array(m.context, dtype=np.float64), seed=m.seed, observations=obs,
                      actions=act, rewards=rew, terminated=m.terminated, truncated=m.truncated,
                      context_estimates=est)
