"""The trajectory store: protobuf-encoded trajectories in Redis, with round-wise deletion.

Usage::

    client, embedded = connect()                  # or connect("redis://host:6379")
    store = TrajectoryStore(client, "run-1", seed=0)
    store.declare_schema(TrajectorySchema.of(traj))
    store.add([traj, ...])
    train_on = store.training_set(round=1, deletion=Deletion.random(0.8))
    store.end_round(1, Deletion.random(0.8))

See ``docs/store.md`` for the key layout, deletion semantics and durability choices.
"""

from .deletion import STRATEGIES, Deletion, RoundDeletion, plan_deletion
from .errors import CorruptEntry, SchemaError, StoreError
from .redis_store import TrajectoryStore, list_runs
from .server import EmbeddedRedis, check_no_eviction, connect, redact_url
from .trajectory import Trajectory, TrajectorySchema, decode, encode, trajectory_id

__all__ = [
    "STRATEGIES", "CorruptEntry", "Deletion", "EmbeddedRedis", "RoundDeletion", "SchemaError", "StoreError",
    "Trajectory", "TrajectorySchema", "TrajectoryStore", "check_no_eviction", "connect", "decode", "encode",
    "list_runs", "plan_deletion", "redact_url", "trajectory_id",
]
