"""How busy a sweep keeps the machine's cores: a sampler of its process tree's CPU time.

A sweep's work runs in processes it starts (the run children, Ray's GCS, raylet and the workers
raylet spawns, the embedded redis-server), all descendants of the sweep process. ``CpuSampler``
sums their CPU time (user + system) once a second in a background thread, keeping the last
figure of a process that has exited, and compares it with the wall time and the cores:
``tree_core_share`` is the share of ``cores x wall`` the sweep's processes used, and
``machine_busy_share`` the share the whole machine was busy (other tenants' processes included,
so a figure above the tree's means someone else used the cores too). ``windows_below_half`` is
the share of 10-second windows in which the tree used less than half the cores: an idle gap
between runs, or a phase that leaves a core unused, shows up there.

The sample misses at most the last second of a process that exits between two samples, so the
tree's figure is a slight undercount, never an overcount. Wall time is read from ``time.time()``,
the clock of the sweep's per-run seconds, so that the slot share compares like with like (on
this VM the monotonic clock fell 43 s behind it over a 1.5-hour sweep).
"""

from __future__ import annotations

import os
import threading
import time

WINDOW_S = 10.0


class CpuSampler:
    """Samples the CPU time of this process's descendants; ``summary()`` after ``stop()``."""

    def __init__(self, interval_s: float = 1.0, root_pid: int | None = None):
        import psutil

        self._psutil = psutil
        self._root = psutil.Process(root_pid or os.getpid())
        self._interval = interval_s
        self._seen: dict[tuple[int, float], float] = {}  # (pid, create time) -> CPU seconds
        self._series: list[tuple[float, float]] = []  # (wall, tree CPU seconds)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="cpu-sampler", daemon=True)
        self._t0 = 0.0
        self._machine0 = None
        self._machine1 = None

    def __enter__(self) -> "CpuSampler":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        self._t0 = time.time()
        self._machine0 = self._psutil.cpu_times()
        self._sample()
        self._thread.start()

    def stop(self) -> None:
        if self._thread.is_alive():
            self._stop.set()
            self._thread.join()
        self._sample()
        self._machine1 = self._psutil.cpu_times()

    def _loop(self) -> None:
        while not self._stop.wait(self._interval):
            self._sample()

    def _sample(self) -> None:
        ps = self._psutil
        try:
            procs = self._root.children(recursive=True)
        except ps.Error:
            procs = []
        for p in procs:
            try:
                with p.oneshot():
                    t = p.cpu_times()
                    key = (p.pid, p.create_time())
                self._seen[key] = t.user + t.system
            except ps.Error:
                continue  # exited between the listing and the read: its last sample stands
        self._series.append((time.time() - self._t0, sum(self._seen.values())))

    def summary(self) -> dict:
        """The figures above, rounded; empty when fewer than two samples were taken."""
        if len(self._series) < 2 or self._machine0 is None or self._machine1 is None:
            return {}
        cores = self._psutil.cpu_count() or 1
        wall = self._series[-1][0]
        cpu = self._series[-1][1] - self._series[0][1]
        m0, m1 = self._machine0, self._machine1
        total = sum(m1) - sum(m0)
        idle = (m1.idle + getattr(m1, "iowait", 0.0)) - (m0.idle + getattr(m0, "iowait", 0.0))
        below, windows = 0, 0
        start = 0
        for i, (t, c) in enumerate(self._series):
            if t - self._series[start][0] >= WINDOW_S:
                span = t - self._series[start][0]
                windows += 1
                below += (c - self._series[start][1]) / span < cores / 2
                start = i
        return {"wall_seconds": round(wall, 1), "cores": cores,
                "tree_cpu_seconds": round(cpu, 1),
                "tree_core_share": round(cpu / (wall * cores), 3) if wall > 0 else 0.0,
                "machine_busy_share": round(1.0 - idle / total, 3) if total > 0 else 0.0,
                "windows": windows,
                "windows_below_half": round(below / windows, 3) if windows else 0.0}
