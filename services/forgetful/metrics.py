"""Prometheus metrics of one run: the one small interface the runtime records through.

:class:`RunMetrics` is the interface; `prometheus_client` is its implementation. Each instance owns
a private :class:`~prometheus_client.CollectorRegistry` (never the process-global one), so several
runs in one process, and tests, never see each other's series.

Invariants:

* Every series carries the constant labels ``run_id``, ``env``, ``estimator`` and ``strategy``;
  the only other labels are ``phase`` (five fixed values), ``origin_round`` (one per round of the
  run) and ``kind`` (``adaptive`` | ``baseline``). No label ever holds a trajectory or episode id.
* Every series known to exist is exported from construction on: counters and histograms at zero,
  ``forgetful_round`` and ``forgetful_weights_version`` at zero (nothing collected, no weights yet).
  Gauges whose value is not measured yet (losses, throughputs, robustness gap) read NaN rather
  than zero: a zero loss or a zero gap would be a false claim, NaN is "no value" to Grafana.
* Only the run's driver records (``runtime/round_loop.py``; ``runtime/services.py`` serves the
  endpoint). Actors (rollout workers, the learner) return their counts and timings with their
  results and the round loop calls these methods, so a single process owns the endpoint and every
  figure is attributed to the round the driver is in (see docs/deploy.md).
"""

from __future__ import annotations

import contextlib
import math
import operator
import os
import threading
import time
from collections.abc import Iterator, Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.exposition import generate_latest, start_http_server

from .errors import ForgetfulError

#: The phases of a round timed by ``forgetful_phase_duration_seconds``.
PHASES: tuple[str, ...] = ("collect", "train", "publish", "delete", "evaluate")

#: Constant labels of every series, in this order.
BASE_LABELS: tuple[str, ...] = ("run_id", "env", "estimator", "strategy")

#: Environment variable naming the address :meth:`RunMetrics.serve` binds when none is given.
#: The default is loopback; containers (docker compose) set ``0.0.0.0`` so Prometheus can scrape.
ADDR_ENV = "FORGETFUL_METRICS_ADDR"

# Phase buckets span a millisecond publish to a half-hour collect on a slow cluster.
_PHASE_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
                  120.0, 300.0, 600.0, 1800.0)
# Lags are whole rounds; 0 is the healthy case, anything above a few is a stuck weight source.
_LAG_BUCKETS = (0, 1, 2, 3, 4, 6, 8, 16)

_NAN = float("nan")

#: Upper bound, in seconds, on :meth:`RunMetrics.await_final_scrape`'s wait.
FINAL_SCRAPE_MAX_WAIT = 60.0


class _ScrapeClock:
    """The registry as the HTTP exposition sees it, noting the time of every scrape.

    Only the endpoint's reads are counted (in-process reads go to the registry itself), so the
    time is that of Prometheus's last scrape (or a person's curl), which is what
    :meth:`RunMetrics.await_final_scrape` needs to know whether anyone is scraping.
    """

    def __init__(self, registry: CollectorRegistry) -> None:
        self._registry = registry
        self._cond = threading.Condition()
        self.last: float | None = None  # time.monotonic() of the last scrape

    def _tick(self) -> None:
        with self._cond:
            self.last = time.monotonic()
            self._cond.notify_all()

    def collect(self):
        self._tick()
        return self._registry.collect()

    def restricted_registry(self, names):
        self._tick()
        return self._registry.restricted_registry(names)

    def wait_after(self, since: float, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a scrape later than ``since``; True when one came."""
        with self._cond:
            return self._cond.wait_for(lambda: self.last is not None and self.last > since, timeout)


def policy_lag_of(round: int, weights_version: int) -> int:  # noqa: A002 - the domain word
    """Policy lag, in rounds, of a trajectory collected in ``round`` with ``weights_version``.

    Round ``i`` acts with the weights published at the end of round ``i - 1`` (version ``i - 1``;
    version 0 stands for "no estimator yet, true context" in round 1). The lag is therefore
    ``round - 1 - weights_version``: 0 when the actor used the newest weights, k when it acted on
    weights k rounds old. A negative lag (weights newer than the round allows) is a bug upstream.
    """
    return round - 1 - weights_version


class RunMetrics:
    """Metrics of one run, served over HTTP for Prometheus and readable back in tests.

    Thread-safe: `prometheus_client` metrics lock internally, and the local state (origin rounds
    ever exported, last weights version, readers' corrupt-entry tallies) is guarded by a lock.
    Pass ``registry`` only to collect into a registry of your own; two instances cannot share one
    (their series would clash).
    """

    def __init__(self, run_id: str, env: str, estimator: str, strategy: str,
                 registry: CollectorRegistry | None = None) -> None:
        for name, value in (("run_id", run_id), ("env", env), ("estimator", estimator),
                            ("strategy", strategy)):
            if not isinstance(value, str) or not value:
                raise ForgetfulError(f"metrics label {name} must be a non-empty string, got {value!r}")
        self._base = {"run_id": run_id, "env": env, "estimator": estimator, "strategy": strategy}
        self.registry = registry if registry is not None else CollectorRegistry(auto_describe=True)
        self._lock = threading.Lock()
        self._origin_rounds: set[int] = set()
        self._last_version = 0
        self._corrupt_tallies: dict[str, int] = {}
        self._server = None
        self._thread: threading.Thread | None = None
        self._clock: _ScrapeClock | None = None
        r, b = self.registry, BASE_LABELS

        def gauge(name: str, doc: str, extra: tuple[str, ...] = ()) -> Gauge:
            return Gauge(name, doc, b + extra, registry=r)

        self._round = gauge("forgetful_round", "Round the run is in (0 before round 1 starts).")
        self._rounds_planned = gauge("forgetful_rounds_planned", "Rounds the run is configured for.")
        self._step_budget = gauge("forgetful_round_step_budget",
                                  "Environment steps collected per round (the round's budget).")
        self._run_start = gauge("forgetful_run_start_timestamp_seconds",
                                "Unix time the run's metrics were created.")
        self._run_end = gauge("forgetful_run_end_timestamp_seconds",
                              "Unix time the run finished (0 while it runs).")
        self._round_start = gauge("forgetful_round_start_timestamp_seconds",
                                  "Unix time the current round started.")
        self._written = Counter("forgetful_trajectories_written",
                                "Whole trajectories written to the store.", b, registry=r)
        self._steps = Counter("forgetful_env_steps",
                              "Environment steps in trajectories written to the store.", b, registry=r)
        self._deleted = Counter("forgetful_trajectories_deleted",
                                "Trajectories removed by the deletion strategy at round ends.", b,
                                registry=r)
        self._corrupt = Counter("forgetful_store_corrupt_entries",
                                "Store entries skipped because they failed to decode or validate.", b,
                                registry=r)
        self._store = gauge("forgetful_store_trajectories",
                            "Trajectories held by the store, by the round that collected them.",
                            ("origin_round",))
        self._train_loss = gauge("forgetful_estimator_train_loss",
                                 "Estimator training loss after the round's training (NaN before).")
        self._val_loss = gauge("forgetful_estimator_val_loss",
                               "Estimator validation loss after the round's training (NaN if none).")
        self._phase = Histogram("forgetful_phase_duration_seconds", "Duration of a phase of a round.",
                                b + ("phase",), buckets=_PHASE_BUCKETS, registry=r)
        self._version = gauge("forgetful_weights_version",
                              "Newest estimator weights version published (0: none yet).")
        self._lag = Histogram("forgetful_policy_lag_rounds",
                              "Policy lag of incoming trajectories: round - 1 - weights version.",
                              b, buckets=_LAG_BUCKETS, registry=r)
        self._rollout_tp = gauge("forgetful_rollout_env_steps_per_second",
                                 "Environment steps per second of the last collect phase, all actors.")
        self._learner_tp = gauge("forgetful_learner_samples_per_second",
                                 "Training samples per second of the last train phase.")
        self._gap = gauge("forgetful_robustness_gap",
                          "Mean robustness gap over evaluation sets (kind: adaptive or baseline).",
                          ("kind",))

        # Export every series known to exist (see module docstring for the NaN gauges).
        for m in (self._round, self._version, self._run_end):
            m.labels(**self._base).set(0)
        for m in (self._rounds_planned, self._step_budget, self._round_start, self._train_loss,
                  self._val_loss, self._rollout_tp, self._learner_tp):
            m.labels(**self._base).set(_NAN)
        for m in (self._written, self._steps, self._deleted, self._corrupt, self._lag):
            m.labels(**self._base)
        for p in PHASES:
            self._phase.labels(**self._base, phase=p)
        for kind in ("adaptive", "baseline"):
            self._gap.labels(**self._base, kind=kind).set(_NAN)
        self._run_start.labels(**self._base).set(time.time())

    # -- serving -------------------------------------------------------------------------------

    def serve(self, port: int, addr: str | None = None) -> int:
        """Start the HTTP exposition on ``addr:port`` (port 0 picks a free one); return the port.

        ``addr`` defaults to ``$FORGETFUL_METRICS_ADDR`` or, unset, ``127.0.0.1``: the endpoint is
        private to the machine unless a deployment opens it on purpose. One server per instance.
        """
        if self._server is not None:
            raise ForgetfulError(f"metrics already served on port {self._server.server_port}")
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ForgetfulError(f"--metrics-port must be an integer in 0..65535, got {port!r}")
        addr = addr or os.environ.get(ADDR_ENV) or "127.0.0.1"
        clock = _ScrapeClock(self.registry)
        try:
            self._server, self._thread = start_http_server(port, addr=addr, registry=clock)
        except OSError as e:
            raise ForgetfulError(f"cannot serve metrics on {addr}:{port}: {e.strerror or e} "
                                 "(choose another --metrics-port, or 0 for a free one)") from e
        self._clock = clock
        return int(self._server.server_port)

    @property
    def port(self) -> int | None:
        """The port being served, or None."""
        return None if self._server is None else int(self._server.server_port)

    def await_final_scrape(self, max_wait: float = FINAL_SCRAPE_MAX_WAIT) -> bool:
        """Wait until the endpoint is scraped once more, at most ``max_wait`` seconds, so that what
        was recorded last (the robustness gap, the run's end time) reaches Prometheus before the
        run's process exits. Returns True when a scrape came after the call.

        An endpoint not served, never scraped, or last scraped more than ``max_wait`` ago has
        nobody scraping it and returns at once. The default bound covers Prometheus's default
        scrape interval (1 minute); the shipped deployment scrapes every 5 s.
        """
        clock = self._clock
        if clock is None or self._server is None or clock.last is None:
            return False
        now = time.monotonic()
        if now - clock.last > max_wait:
            return False
        return clock.wait_after(now, float(max_wait))

    def stop(self) -> None:
        """Stop the HTTP exposition (idempotent). The registry and its values stay readable."""
        server, thread, self._server, self._thread = self._server, self._thread, None, None
        if server is not None:
            server.shutdown()
            server.server_close()
        if thread is not None:
            thread.join(timeout=5)

    def __enter__(self) -> RunMetrics:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- recording -----------------------------------------------------------------------------

    def planned(self, rounds: int, samples_per_round: int) -> None:
        """Record the run's plan (rounds and per-round step budget), for progress panels."""
        self._rounds_planned.labels(**self._base).set(_nonneg("rounds", rounds))
        self._step_budget.labels(**self._base).set(_nonneg("samples_per_round", samples_per_round))

    def round_started(self, round: int) -> None:  # noqa: A002
        """Enter ``round`` (1-based): sets ``forgetful_round`` and the round's start timestamp."""
        self._round.labels(**self._base).set(_nonneg("round", round))
        self._round_start.labels(**self._base).set(time.time())

    def run_finished(self) -> None:
        """Mark the run finished (sets ``forgetful_run_end_timestamp_seconds``)."""
        self._run_end.labels(**self._base).set(time.time())

    def trajectories_written(self, n: int, steps: int) -> None:
        """Add ``n`` whole trajectories holding ``steps`` environment steps to the written totals."""
        self._written.labels(**self._base).inc(_nonneg("trajectories written", n))
        self._steps.labels(**self._base).inc(_nonneg("environment steps", steps))

    def trajectories_deleted(self, n: int) -> None:
        """Add ``n`` trajectories removed by the run's deletion strategy."""
        self._deleted.labels(**self._base).inc(_nonneg("trajectories deleted", n))

    def corrupt_entries(self, n: int) -> None:
        """Add ``n`` store entries that readers skipped as undecodable or invalid."""
        self._corrupt.labels(**self._base).inc(_nonneg("corrupt entries", n))

    def corrupt_entries_tally(self, reader: str, total: int) -> None:
        """Record ``reader``'s running tally of skipped store entries (the learner's
        ``corrupt_skipped``, which is :attr:`TrajectoryStore.skipped_corrupt` of its store object).

        The counter rises by what the tally gained since ``reader``'s last call. A tally below the
        last one means the reader started again from zero (a restarted actor has a new store
        object), so all of it is new: the same rule Prometheus applies to a counter that resets.
        """
        total = _nonneg("corrupt entries tally", total)
        with self._lock:
            last = self._corrupt_tallies.get(reader, 0)
            self._corrupt_tallies[reader] = total
        self._corrupt.labels(**self._base).inc(total - last if total >= last else total)

    def store_composition(self, by_origin_round: Mapping[int, int]) -> None:
        """Set the store's holdings by origin round (keys: ints or decimal strings); rounds exported
        before and now absent read 0.

        Keeping vanished rounds at 0 (rather than dropping the series) lets a panel show a round
        being deleted down to nothing instead of a line that just stops.
        """
        # Keys may arrive as decimal strings after a JSON round trip ({"1": 10}).
        clean = {_nonneg("origin round", int(k) if isinstance(k, str) and k.isdigit() else k):
                 _nonneg("trajectory count", v) for k, v in by_origin_round.items()}
        with self._lock:
            self._origin_rounds |= clean.keys()
            for k in sorted(self._origin_rounds):
                self._store.labels(**self._base, origin_round=str(k)).set(clean.get(k, 0))

    def losses(self, train: float, val: float | None) -> None:
        """Set the estimator's training loss and validation loss (``None``: no validation, NaN)."""
        self._train_loss.labels(**self._base).set(float(train))
        self._val_loss.labels(**self._base).set(_NAN if val is None else float(val))

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time the enclosed block as phase ``name`` (observed even when the block raises)."""
        self._check_phase(name)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._phase.labels(**self._base, phase=name).observe(time.perf_counter() - t0)

    def observe_phase(self, name: str, seconds: float) -> None:
        """Record a phase duration measured elsewhere (e.g. returned by an actor)."""
        self._check_phase(name)
        if not seconds >= 0:
            raise ForgetfulError(f"phase duration must be >= 0 seconds, got {seconds!r}")
        self._phase.labels(**self._base, phase=name).observe(float(seconds))

    def weights_version(self, v: int) -> None:
        """Set the newest published weights version; it may never go backwards."""
        v = _nonneg("weights version", v)
        with self._lock:
            if v < self._last_version:
                raise ForgetfulError(f"weights version went backwards: {v} after {self._last_version}")
            self._last_version = v
            self._version.labels(**self._base).set(v)

    def policy_lag(self, lags: list[int]) -> None:
        """Observe the policy lag of each incoming trajectory (see :func:`policy_lag_of`)."""
        h = self._lag.labels(**self._base)
        for lag in lags:
            h.observe(_nonneg("policy lag (rounds; negative means weights newer than the round)",
                              lag))

    def rollout_throughput(self, steps_per_second: float) -> None:
        """Set the collect phase's environment steps per second, summed over actors."""
        self._rollout_tp.labels(**self._base).set(_nonneg_f("rollout throughput", steps_per_second))

    def learner_throughput(self, samples_per_second: float) -> None:
        """Set the train phase's samples per second."""
        self._learner_tp.labels(**self._base).set(_nonneg_f("learner throughput", samples_per_second))

    def robustness_gap(self, mean: float, baseline: float | None = None) -> None:
        """Set the final mean robustness gap, and the non-adaptive baseline's when known."""
        self._gap.labels(**self._base, kind="adaptive").set(float(mean))
        if baseline is not None:
            self._gap.labels(**self._base, kind="baseline").set(float(baseline))

    # -- reading back --------------------------------------------------------------------------

    def sample(self, name: str, labels: Mapping[str, str] | None = None) -> float | None:
        """Value of sample ``name`` (full sample name, e.g. ``forgetful_env_steps_total`` or
        ``forgetful_phase_duration_seconds_count``) with the base labels plus ``labels``; None
        when there is no such series."""
        return self.registry.get_sample_value(name, {**self._base, **{k: str(v) for k, v in
                                                                     (labels or {}).items()}})

    def exposition(self) -> bytes:
        """The registry in Prometheus text format (what the HTTP endpoint serves)."""
        return generate_latest(self.registry)

    def family_names(self) -> set[str]:
        """Names of every metric family, with counters' ``_total`` included (as exposed)."""
        names = set()
        for fam in self.registry.collect():
            names.add(fam.name + "_total" if fam.type == "counter" else fam.name)
        return names

    @staticmethod
    def _check_phase(name: str) -> None:
        if name not in PHASES:
            raise ForgetfulError(f"unknown phase {name!r}; valid phases: {', '.join(PHASES)}")


def _nonneg(what: str, v: object) -> int:
    # operator.index accepts Python and numpy integers but not floats or bools-as-flags.
    try:
        i = operator.index(v)
    except TypeError:
        i = -1
    if isinstance(v, bool) or i < 0:
        raise ForgetfulError(f"{what} must be a non-negative integer, got {v!r}")
    return i


def _nonneg_f(what: str, v: float) -> float:
    v = float(v)
    if math.isnan(v) or v < 0:
        raise ForgetfulError(f"{what} must be a non-negative number, got {v!r}")
    return v
