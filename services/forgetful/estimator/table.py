"""Versioned estimator weights in Redis, beside the run's trajectories.

Layout (all under the run's namespace, see ``TrajectoryStore.keys.meta``):
``weights:latest`` (decimal version), ``weights:<v>:manifest`` (protobuf ``WeightsManifest``),
``weights:<v>:blob`` (safetensors). A publish writes the three keys in one MULTI/EXEC guarded by
WATCH on ``latest``, so a reader never sees a version whose blob is not there yet.

Invariants: version ``v`` can only be published when ``latest == v - 1`` (never skipped); a second
publish of the same version is accepted only when it carries the identical blob (a learner that
restarted after publishing), otherwise refused (never published twice with different contents).
"""

from __future__ import annotations

import redis

from ..store import TrajectoryStore
from .weights import WeightsError, parse_manifest


class WeightsTable:
    """Publish and read versioned weights of one run (the learner writes, actors read)."""

    def __init__(self, store: TrajectoryStore):
        self.client = store.client
        self._latest = store.keys.meta("weights:latest")
        self._key = lambda v, part: store.keys.meta(f"weights:{int(v)}:{part}")

    def latest_version(self) -> int:
        v = self.client.get(self._latest)
        return int(v) if v is not None else 0

    def publish(self, version: int, manifest: bytes, blob: bytes) -> bool:
        """Publish ``version``; returns False when that exact version and blob were already there."""
        m = parse_manifest(manifest)
        if int(m.version) != int(version):
            raise WeightsError(f"manifest says version {m.version}, publishing as {version}")
        with self.client.pipeline(transaction=True) as pipe:  # explicit: a RedisCluster defaults to none
            while True:
                try:
                    pipe.watch(self._latest)
                    raw = pipe.get(self._latest)
                    latest = int(raw) if raw is not None else 0
                    if version == latest and version > 0:
                        if pipe.get(self._key(version, "blob")) == blob:
                            pipe.reset()
                            return False
                        raise WeightsError(f"weights version {version} is already published with other contents")
                    if version != latest + 1:
                        raise WeightsError(f"weights version {version} would skip or repeat: latest is {latest}")
                    pipe.multi()
                    pipe.set(self._key(version, "manifest"), manifest)
                    pipe.set(self._key(version, "blob"), blob)
                    pipe.set(self._latest, str(int(version)))
                    pipe.execute()
                    return True
                except redis.WatchError:
                    continue

    def get(self, version: int) -> tuple[bytes, bytes]:
        """(manifest, blob) of ``version``; a :class:`WeightsError` when it is not published."""
        with self.client.pipeline(transaction=False) as p:
            p.get(self._key(version, "manifest"))
            p.get(self._key(version, "blob"))
            manifest, blob = p.execute()
        if manifest is None or blob is None:
            raise WeightsError(f"weights version {version} is not published")
        return manifest, blob
