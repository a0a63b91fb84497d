"""Sweeps: a YAML grid of runs, executed in parallel against one Ray cluster and one Redis.

A sweep file has four top-level keys (any other is refused)::

    name: repro-pendulum          # optional label
    parallel: 2                   # optional default for --parallel
    settings:                     # RunConfig fields shared by every run
      rounds: 4
      samples_per_round: 5000
    grid:                         # one block, or a list of blocks; each block is a cross product
      - env: pendulum
        features: [[g, l]]        # a list of feature sets (a set: a list or "g,l")
        estimator: [lstm, gru]
        deletion: random
        alpha: [0.5, 0.8, 0.9, 1.0]
        seed: [0, 1, 2]

Every key of ``settings`` and of a block is a :class:`~forgetful.runtime.config.RunConfig` field
(``run_id`` and ``policy_digest`` are the sweep's to set, and where the runs run is its
``--redis`` and ``--ray-address``); a block value
that is a list is an axis, a scalar is one value, and a block overrides ``settings``. Runs are the
union of the blocks' products, deduplicated by run id. Sweeps default to ``actors: 1`` so that
several runs fit on a few cores.

How runs execute (and why): each run is a separate process running ``python -m
forgetful.experiments.sweep child`` (forked with its modules imported, ``children.py``), a Ray
*driver* that joins the sweep's cluster (its rollout and learner actors run there) and the sweep's
Redis. A run that crashes, leaks memory or is killed cannot take the sweep or other runs
with it, its log is its own file, and resuming it is exactly ``forgetful run --resume``
(``Run.resume``, one ``RunState``). Nesting the coordinator inside a Ray task would save a process
start per run but would put a long-lived driver inside a worker slot and couple failures. Children
die with the sweep (``PR_SET_PDEATHSIG`` on their parent, the fork server, which exits with it).

Invariants:
  * the folder of a run is ``DIR/runs/<run_id>/``; ``result.json`` there means finished, and a
    finished run is never started again;
  * ``state.json`` without ``result.json`` means interrupted: the run is resumed from its last
    completed round, which needs the Redis data of that run. The sweep's embedded Redis therefore
    keeps its append-only file in ``DIR/redis/`` and reloads it when the sweep is started again;
  * one sweep process per folder at a time (``DIR/sweep.lock``).
"""

from __future__ import annotations

import ctypes
import fcntl
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import typer

from ..errors import ForgetfulError
from ..runtime.config import DeployConfig, RunConfig
from ..runtime.options import command
from ..runtime.reports import RESULT_FILE
from ..runtime.services import ServiceOptions, Services
from ..runtime.state import STATE_FILE, RunState
from .children import Child, start_child
from .utilisation import CpuSampler

#: Top-level keys of a sweep file.
SWEEP_KEYS = ("name", "parallel", "settings", "grid")
#: RunConfig fields the sweep itself sets for every run (where runs run, DeployConfig, is the
#: sweep's too: its --redis and --ray-address).
MANAGED = ("run_id", "policy_digest")
#: Settings a sweep changes from RunConfig's defaults (unless the file sets them).
SWEEP_DEFAULTS = {"actors": 1}

CONFIG_FILE = "config.json"
LOG_FILE = "run.log"


class SweepConfigError(ForgetfulError):
    """A sweep file that cannot be used; the message names the file, the key and the bad value."""


def run_keys() -> tuple[str, ...]:
    return tuple(f.name for f in fields(RunConfig) if f.name not in MANAGED)


def sweep_run_id(cfg: RunConfig) -> str:
    """The run id a sweep gives ``cfg``: the settings-derived id, with ``+`` (feature separator) as ``_``.

    Stable across sweep restarts, so a run's folder and its Redis namespace are found again.
    """
    rid = re.sub(r"[^A-Za-z0-9._-]", "_", replace(cfg, run_id="").derived_run_id())
    return rid[:128]


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep file.

    Attributes:
        name: label of the sweep (the file's stem unless ``name`` is given).
        source: the file it was read from.
        runs: every run, validated, with its sweep run id; unique run ids, in file order.
        parallel: the file's default for the number of runs at once (0: not given).
    """

    name: str
    source: str
    runs: tuple[RunConfig, ...]
    parallel: int = 0


def _features(value, where: str):
    if isinstance(value, str):
        return tuple(f.strip() for f in value.split(",") if f.strip())
    if isinstance(value, (list, tuple)) and value and all(isinstance(f, str) for f in value):
        return tuple(value)
    raise SweepConfigError(f"{where}: features={value!r} must be a feature set: a list of names or 'f1,f2'")


def _alpha_set(value, where: str):
    try:
        if isinstance(value, str):
            return tuple(float(v) for v in value.split(",") if v.strip())
        if isinstance(value, (list, tuple)) and value and not any(isinstance(v, (list, tuple, bool)) for v in value):
            return tuple(float(v) for v in value)
    except ValueError:
        pass
    raise SweepConfigError(f"{where}: alpha_set={value!r} must be one set of alphas: a list of numbers or 'a1,a2'")


def _scalar(key: str, value, where: str):
    if key == "features":
        return _features(value, where)
    if key == "alpha_set":
        return _alpha_set(value, where)
    if isinstance(value, (dict, list, tuple)) or value is None:
        raise SweepConfigError(f"{where}: {key}={value!r} must be a single value")
    return value


def _axis(key: str, value, where: str) -> list:
    if key == "features":
        if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
            return [_features(v, where) for v in value]
        if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            return [_features(v, where) for v in value]  # each string is one set: [g, "g,l"]
        return [_features(value, where)]
    if key == "alpha_set":  # like features: a list of numbers is one set, a list of lists an axis
        if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
            return [_alpha_set(v, where) for v in value]
        return [_alpha_set(value, where)]
    if isinstance(value, list):
        if not value:
            raise SweepConfigError(f"{where}: {key} is an empty list")
        return [_scalar(key, v, where) for v in value]
    return [_scalar(key, value, where)]


def parse_sweep(data, source: str = "<sweep>", check_policies: bool = True) -> SweepSpec:
    """Expand and validate sweep data (the YAML document as Python objects)."""
    if not isinstance(data, dict):
        raise SweepConfigError(f"{source}: a sweep file is a mapping with keys {', '.join(SWEEP_KEYS)}; "
                               f"got {type(data).__name__}")
    unknown = [k for k in data if k not in SWEEP_KEYS]
    if unknown:
        raise SweepConfigError(f"{source}: unknown key {unknown[0]!r}; valid top-level keys: {', '.join(SWEEP_KEYS)}")
    allowed = run_keys()
    settings = data.get("settings") or {}
    if not isinstance(settings, dict):
        raise SweepConfigError(f"{source}: settings must be a mapping of run settings, got {settings!r}")
    base = dict(SWEEP_DEFAULTS)
    for k, v in settings.items():
        if k not in allowed:
            raise SweepConfigError(f"{source}: settings: unknown run setting {k!r}; valid: {', '.join(allowed)}")
        base[k] = _scalar(k, v, f"{source}: settings")
    grid = data.get("grid")
    if grid is None:
        raise SweepConfigError(f"{source}: no 'grid' (a mapping of run settings to lists, or a list of them)")
    blocks = grid if isinstance(grid, list) else [grid]
    if not blocks:
        raise SweepConfigError(f"{source}: grid is an empty list")
    parallel = data.get("parallel", 0)
    if not isinstance(parallel, int) or isinstance(parallel, bool) or parallel < 0:
        raise SweepConfigError(f"{source}: parallel={parallel!r} must be a positive integer")

    runs: dict[str, RunConfig] = {}
    wheres: dict[tuple, str] = {}
    for bi, block in enumerate(blocks, 1):
        where = f"{source}: grid block {bi}"
        if not isinstance(block, dict) or not block:
            raise SweepConfigError(f"{where} must be a non-empty mapping of run settings, got {block!r}")
        axes = []
        for k, v in block.items():
            if k not in allowed:
                raise SweepConfigError(f"{where}: unknown run setting {k!r}; valid: {', '.join(allowed)}")
            axes.append((k, _axis(k, v, where)))
        keys = [k for k, _ in axes]
        for combo in itertools.product(*[vals for _, vals in axes]):
            d = {**base, **dict(zip(keys, combo))}
            label = " ".join(f"{k}={v if not isinstance(v, tuple) else ','.join(map(str, v))}" for k, v in zip(keys, combo))
            try:
                cfg = RunConfig(**d).validated()
                cfg = replace(cfg, run_id=sweep_run_id(cfg)).validated()
            except (ForgetfulError, TypeError, ValueError) as e:
                raise SweepConfigError(f"{where} ({label}): {e}") from None
            runs.setdefault(cfg.run_id, cfg)
            wheres.setdefault((cfg.env, cfg.features, cfg.policy), f"{where} ({label})")
    if check_policies:  # after every value is checked: a missing policy is the costlier fix
        from ..runtime.coordinator import resolve_policy_dir

        for cfg in runs.values():
            key = (cfg.env, cfg.features, cfg.policy)
            if key in wheres:
                try:
                    resolve_policy_dir(cfg)
                except ForgetfulError as e:
                    raise SweepConfigError(f"{wheres[key]}: {e}") from None
                del wheres[key]
    name = data.get("name") or Path(source).stem
    if not isinstance(name, str):
        raise SweepConfigError(f"{source}: name={name!r} must be a string")
    return SweepSpec(name=name, source=source, runs=tuple(runs.values()), parallel=parallel)


def load_sweep(path: str | Path, check_policies: bool = True) -> SweepSpec:
    """Read, expand and validate a sweep YAML file (errors: :class:`SweepConfigError`, one line)."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise SweepConfigError(f"sweep file {str(p)!r} not found")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise SweepConfigError(f"{p}: invalid YAML{at}: {problem}") from None
    return parse_sweep(data, str(p), check_policies)


# -- execution ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class SweepOptions:
    """How to execute a sweep.

    Attributes:
        out: the sweep folder (``runs/<run_id>/`` per run, ``redis/``, ``sweep.json``).
        redis: Redis URL shared by all runs; empty: an embedded server with its AOF in ``out/redis``.
        ray_address: Ray cluster the runs join; empty: a local cluster started for the sweep.
        parallel: runs at once (0: the file's ``parallel``, else half the cores, at least 1).
        keep_data: keep a finished run's trajectories in Redis (default: dropped once result.json is written).
        report: write ``tables.md`` and plots at the end.

    A sweep started again on the same ``out`` skips every run that has its ``result.json`` and
    launches all the others, those whose earlier attempt failed included (from their ``state.json``
    where one exists); no option leaves failed runs out.
    """

    out: Path
    redis: str = ""
    ray_address: str = ""
    parallel: int = 0
    keep_data: bool = False
    report: bool = True


@dataclass
class RunStatus:
    cfg: RunConfig
    dir: Path
    state: str = "queued"  # queued, running, done, skipped, failed, interrupted
    proc: Child | None = None
    started: float = 0.0
    seconds: float = 0.0
    message: str = ""
    resumed: bool = False


@dataclass
class SweepSummary:
    total: int
    done: int
    skipped: int
    failed: list[str] = field(default_factory=list)
    interrupted: bool = False

    @property
    def ok(self) -> bool:
        return not self.failed and not self.interrupted


def _last_line(path: Path, limit: int = 4096) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - limit))
            lines = [ln.strip() for ln in f.read().decode(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return re.sub(r"\s+cli\.py:\d+$", "", lines[-1]) if lines else ""


def _error_line(path: Path) -> str:
    """The most telling line of a failed run's log: its ``error:`` line, else its last line."""
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    for ln in reversed(text):
        if ln.startswith("error:") or re.match(r"^[A-Za-z_.]+(Error|Exception): ", ln):
            return ln.strip()
    return _last_line(path)


class Sweep:
    """Executes a :class:`SweepSpec` into ``options.out``; see the module docstring for the invariants."""

    def __init__(self, spec: SweepSpec, options: SweepOptions, console=None):
        from rich.console import Console

        self.spec = spec
        self.opt = replace(options, out=Path(options.out).resolve())
        self.console = console or Console(stderr=True)
        self.runs = [RunStatus(cfg, self.opt.out / "runs" / cfg.run_id) for cfg in spec.runs]
        par = self.opt.parallel or spec.parallel or max(1, (os.cpu_count() or 2) // 2)
        self.parallel = max(1, par)
        self._redis_url = self.opt.redis
        self._ray_address = self.opt.ray_address

    # -- runs ------------------------------------------------------------------------------------
    def _launch(self, rs: RunStatus) -> None:
        rs.dir.mkdir(parents=True, exist_ok=True)
        cfg_file = rs.dir / CONFIG_FILE
        cfg_file.write_text(json.dumps(rs.cfg.to_dict(), indent=1))
        rs.resumed = (rs.dir / STATE_FILE).exists()
        env = dict(os.environ)
        env.setdefault("OMP_NUM_THREADS", "1")  # evaluation runs in the driver; cores are shared
        env.pop("RAY_ADDRESS", None)
        args = ["child", str(rs.dir), "--redis", self._redis_url, "--ray-address", self._ray_address]
        with open(rs.dir / LOG_FILE, "ab") as log:
            log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} {'resume' if rs.resumed else 'start'}\n".encode())
        rs.proc = start_child(args, str(rs.dir / LOG_FILE), env)
        rs.state, rs.started = "running", time.time()

    def _finished(self, rs: RunStatus, rc: int) -> None:
        rs.seconds = time.time() - rs.started
        rs.proc = None
        if rc == 0 and (rs.dir / RESULT_FILE).exists():
            rs.state = "done"
            try:
                res = json.loads((rs.dir / RESULT_FILE).read_text())
                rs.message = f"gap {res['robustness_gap']['mean']:.3f} ± {res['robustness_gap']['std']:.3f}"
            except (OSError, ValueError, KeyError):
                rs.message = ""
            if not self.opt.keep_data:
                self._drop(rs.cfg.run_id)
            self.console.log(f"[green]done[/] {rs.cfg.run_id} {rs.message} ({rs.seconds:.0f} s)")
        else:
            rs.state = "failed"
            rs.message = f"exit {rc}: {_error_line(rs.dir / LOG_FILE)}"
            self.console.log(f"[red]failed[/] {rs.cfg.run_id} {rs.message} (log: {rs.dir / LOG_FILE})")

    def _drop(self, run_id: str) -> None:
        from ..store import TrajectoryStore, connect

        try:
            client, _ = connect(self._redis_url)
            try:
                TrajectoryStore(client, run_id).drop()
            finally:
                client.close()
        except ForgetfulError as e:
            self.console.log(f"could not drop the data of {run_id}: {e}")

    def _render(self):
        from rich.console import Group
        from rich.table import Table

        counts = {s: sum(r.state == s for r in self.runs) for s in ("queued", "running", "done", "skipped", "failed")}
        finished = counts["done"] + counts["skipped"] + counts["failed"]
        total = len(self.runs)
        width = 30
        filled = int(width * finished / total) if total else width
        head = (f"sweep {self.spec.name}: [bold]{finished}/{total}[/] finished  "
                f"[{'#' * filled}{'.' * (width - filled)}]  done {counts['done']} · skipped {counts['skipped']} · "
                f"running {counts['running']} · queued {counts['queued']} · "
                f"{'[red]' if counts['failed'] else ''}failed {counts['failed']}{'[/]' if counts['failed'] else ''}")
        t = Table("running", "for", "now", box=None, pad_edge=False)
        now = time.time()
        for r in self.runs:
            if r.state == "running":
                t.add_row(r.cfg.run_id + (" (resumed)" if r.resumed else ""), f"{now - r.started:.0f} s",
                          _last_line(r.dir / LOG_FILE)[-70:])
        return Group(head, t) if counts["running"] else Group(head)

    def execute(self) -> SweepSummary:
        out = self.opt.out
        out.mkdir(parents=True, exist_ok=True)
        lock = open(out / "sweep.lock", "w")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ForgetfulError(f"another sweep is running in {out} (it holds {out / 'sweep.lock'})") from None
        for rs in self.runs:
            if (rs.dir / RESULT_FILE).exists():
                rs.state = "skipped"
        skipped = sum(r.state == "skipped" for r in self.runs)
        pending = [r for r in self.runs if r.state == "queued"]
        self.console.log(f"sweep {self.spec.name}: {len(self.runs)} runs, {skipped} already finished, "
                         f"{sum((r.dir / STATE_FILE).exists() for r in pending)} to resume, "
                         f"{self.parallel} at once -> {out}")
        interrupted = False
        self.utilisation: dict = {}
        try:
            if pending:
                per_run = max(r.cfg.actors for r in self.runs) + 1  # rollout actors + the learner
                # The embedded Redis keeps its AOF in DIR/redis, so a restarted sweep reloads it
                # (the runs that were interrupted need their data back); a given Ray cluster is
                # joined by the child runs only.
                opts = ServiceOptions(redis=self.opt.redis, redis_dir=out / "redis",
                                      ray_address=self.opt.ray_address, ray=not self.opt.ray_address,
                                      num_cpus=max(os.cpu_count() or 1, self.parallel * per_run))
                with CpuSampler() as cpu, Services(opts) as svc:
                    self._redis_url, self._ray_address = svc.redis_url, svc.ray_address
                    try:
                        self._run_all(pending)
                    finally:
                        self._stop_children()  # before the services they use go
                        cpu.stop()
                        self.utilisation = self._utilisation(cpu.summary())
        except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM/SIGHUP (services.Interrupted)
            interrupted = True
            self.console.log(f"sweep interrupted ({e or 'SIGINT'}): stopping running runs; run the same command "
                             "again to resume")
        finally:
            summary = SweepSummary(total=len(self.runs), done=sum(r.state == "done" for r in self.runs),
                                   skipped=skipped, failed=[r.cfg.run_id for r in self.runs if r.state == "failed"],
                                   interrupted=interrupted)
            self._write_status(summary)
            lock.close()
        if self.opt.report and any((r.dir / RESULT_FILE).exists() for r in self.runs):
            from .report import build_report

            written = build_report(out)
            self.console.log(f"report: {out / 'tables.md'} and {len(written) - 1} plots")
        return summary

    def _run_all(self, pending: list[RunStatus]) -> None:
        from rich.live import Live

        queue = list(pending)
        with Live(self._render(), console=self.console, refresh_per_second=2, transient=False) as live:
            while queue or any(r.state == "running" for r in self.runs):
                for rs in self.runs:
                    if rs.state == "running" and rs.proc is not None and rs.proc.poll() is not None:
                        self._finished(rs, rs.proc.returncode)
                while queue and sum(r.state == "running" for r in self.runs) < self.parallel:
                    self._launch(queue.pop(0))
                live.update(self._render())
                time.sleep(0.5)
        if not self.console.is_terminal:
            self.console.line()

    def _utilisation(self, cpu: dict) -> dict:
        """This invocation's use of the cores (``utilisation`` in sweep.json; see utilisation.py),
        plus ``slot_share``: the share of ``parallel x wall`` that a run occupied a slot."""
        if not cpu:
            return {}
        ran = sum(r.seconds for r in self.runs if r.state in ("done", "failed", "interrupted") and r.started)
        cpu["parallel"] = self.parallel
        cpu["slot_share"] = round(ran / (cpu["wall_seconds"] * self.parallel), 3) if cpu["wall_seconds"] else 0.0
        self.console.log(f"cores: the sweep's processes used {cpu['tree_core_share']:.0%} of {cpu['cores']} cores "
                         f"over {cpu['wall_seconds']:.0f} s (the machine was busy {cpu['machine_busy_share']:.0%}); "
                         f"runs filled {cpu['slot_share']:.0%} of {self.parallel} slots")
        return cpu

    def _stop_children(self) -> None:
        live = [r for r in self.runs if r.state == "running" and r.proc is not None]
        for r in live:
            r.proc.terminate()
        deadline = time.time() + 20
        for r in live:
            try:
                r.proc.wait(timeout=max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                r.proc.kill()
                r.proc.wait()
            if (r.dir / RESULT_FILE).exists():  # it had finished (result.json is written atomically)
                self._finished(r, 0)
            else:
                r.state, r.proc, r.seconds = "interrupted", None, time.time() - r.started

    def _write_status(self, summary: SweepSummary) -> None:
        data = {"name": self.spec.name, "source": self.spec.source, "total": summary.total,
                "finished_now": summary.done, "skipped": summary.skipped, "failed": summary.failed,
                "interrupted": summary.interrupted, "utilisation": self.utilisation,
                "runs": [{"run_id": r.cfg.run_id, "state": r.state, "started": r.started or None,
                          "seconds": round(r.seconds, 1), "message": r.message} for r in self.runs]}
        tmp = self.opt.out / "sweep.json.tmp"
        tmp.write_text(json.dumps(data, indent=1))
        os.replace(tmp, self.opt.out / "sweep.json")


# -- the child process: one run ----------------------------------------------------------------

def _die_with_parent(parent: int) -> None:
    """Ask Linux to SIGTERM this process when the sweep dies (no orphans running on)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        return
    if parent and os.getppid() != parent:  # the parent died before prctl took effect
        sys.exit(143)


def run_child(run_dir: Path, deploy: DeployConfig) -> dict:
    """Run (or resume) the run whose ``config.json`` is in ``run_dir`` on the sweep's Redis and
    Ray cluster (``deploy.redis``, ``deploy.ray_address``); returns its result.

    Resume needs the run's data in Redis: when ``state.json`` lists completed rounds but the store
    has lost the weights of the last one (a Redis that was wiped), the run starts over, and says so.
    A run that died before completing its first round left partial data: that is dropped first.
    """
    from ..estimator.table import WeightsTable
    from ..runtime.config import split_saved
    from ..runtime.coordinator import Run
    from ..store import TrajectoryStore, connect

    run_dir = Path(run_dir)
    cfg, _ = split_saved(json.loads((run_dir / CONFIG_FILE).read_text()))
    client, _ = connect(deploy.redis)
    try:
        store = TrajectoryStore(client, cfg.run_id)
        latest = WeightsTable(store).latest_version()
        completed = RunState.load(run_dir).completed_rounds if RunState.exists(run_dir) else []
        if completed and latest >= max(completed):
            print(f"resuming after round {max(completed)} (weights version {latest} in the store)", flush=True)
            return Run.resume(run_dir, deploy, _say).execute()
        if completed:
            print(f"state.json lists rounds {completed} but the store has weights version {latest}: "
                  "its data is gone, starting over", flush=True)
        removed = store.drop()
        if removed:
            print(f"dropped {removed} keys left by an earlier attempt of {cfg.run_id}", flush=True)
        (run_dir / STATE_FILE).unlink(missing_ok=True)
    finally:
        client.close()
    return Run(cfg, run_dir, _say, deploy).execute()


def _say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


_child_app = typer.Typer(add_completion=False, pretty_exceptions_enable=False,
                         help="(internal) the child processes of forgetful sweep")


@_child_app.callback()
def _child_root() -> None:
    """(internal) the child processes of forgetful sweep."""


def _child_extra() -> list:
    import inspect

    kw = inspect.Parameter.KEYWORD_ONLY
    return [inspect.Parameter("run_dir", kw, annotation=Path,
                              default=typer.Argument(..., help="The run's folder (its config.json).")),
            inspect.Parameter("parent_pid", kw, annotation=int,
                              default=typer.Option(0, help="The sweep's pid (this process dies with it)."))]


@_child_app.command("child")
@command(DeployConfig, extra=_child_extra())
def _child(configs: dict, run_dir: Path, parent_pid: int) -> None:
    """Run one run of a sweep (where it runs: the DeployConfig options; the sweep gives --redis and
    --ray-address, the rest come from the user's FORGETFUL_* variables)."""
    _die_with_parent(parent_pid)
    try:
        res = run_child(run_dir, configs["DeployConfig"])
    except ForgetfulError as e:
        print(f"error: {e}", flush=True)
        raise typer.Exit(2) from None
    print(f"[{time.strftime('%H:%M:%S')}] finished: robustness gap {res['robustness_gap']['mean']:.3f}", flush=True)


if __name__ == "__main__":
    _child_app(prog_name="python -m forgetful.experiments.sweep")
