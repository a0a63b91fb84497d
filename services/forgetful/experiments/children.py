"""How a sweep starts its runs' child processes: forked from a server that has their modules imported.

Every run child imports the same modules before its first round (torch, Ray, the store, the run
loop, the rollout and learner classes it hands to Ray), about 2.7 CPU-s each on the 2-core
development machine, and a sweep's cores are busy, so each of those seconds lengthens the grid
(docs/benchmarks.md, "Run children forked with their modules loaded"). The sweep therefore starts
one multiprocessing fork server that imports :data:`CHILD_PRELOAD` once, and forks each child from
it. A child is still its own process, as one started with ``python -m forgetful.experiments.sweep
child`` would be (that command line stays the way to run one by hand): it runs the same
command, with the environment the sweep gives it, its output in the run's log, and it dies with
its parent, the fork server, which exits when the sweep does.

Two things keep a fork safe: no preloaded module imports JAX (multithreaded once imported; the
runs' learners are Ray actors, which Ray starts in processes of its own), and the server is
started with ``OMP_NUM_THREADS=1``, which OpenMP reads when torch loads it, before any child exists.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys

#: Modules every run child needs, imported once by the fork server.
CHILD_PRELOAD = ("forgetful.experiments.sweep", "forgetful.runtime.coordinator", "forgetful.learner.learner",
                 "forgetful.rollout.worker", "forgetful.metrics", "forgetful.policy", "forgetful.store",
                 "forgetful.estimator.table")
#: Environment the fork server starts with (read when its modules load; the children's too).
SERVER_ENV = {"OMP_NUM_THREADS": "1"}


class Child:
    """A forked run child, with the part of ``subprocess.Popen``'s interface the sweep uses."""

    def __init__(self, process: multiprocessing.process.BaseProcess):
        self._p = process

    @property
    def pid(self) -> int | None:
        return self._p.pid

    @property
    def returncode(self) -> int | None:
        """The exit status once it has exited (``-N`` for signal N, as Popen's), else None."""
        return self._p.exitcode

    def poll(self) -> int | None:
        return self._p.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._p.join(timeout)
        if self._p.exitcode is None:
            raise subprocess.TimeoutExpired(f"run child {self._p.pid}", timeout)
        return self._p.exitcode

    def terminate(self) -> None:
        self._p.terminate()

    def kill(self) -> None:
        self._p.kill()


def _context():
    """The fork-server context, its server started (once per process) with :data:`SERVER_ENV`."""
    from multiprocessing import forkserver

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(CHILD_PRELOAD))  # only read when the server starts
    saved = {k: os.environ.get(k) for k in SERVER_ENV}
    os.environ.update({k: os.environ.get(k) or v for k, v in SERVER_ENV.items()})
    try:
        forkserver.ensure_running()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return ctx


def start_child(args: list[str], log_path: str, env: dict[str, str]) -> Child:
    """Fork ``python -m forgetful.experiments.sweep ARGS`` from the fork server, with environment
    ``env`` and stdout and stderr appended to ``log_path``; the child dies with the fork server."""
    proc = _context().Process(target=_forked_main, args=(list(args), str(log_path), dict(env)),
                              name="forgetful-run", daemon=True)
    proc.start()
    return Child(proc)


def _forked_main(args: list[str], log_path: str, env: dict[str, str]) -> None:
    """In the forked child: its output to the run's log, its environment, then the child command."""
    from multiprocessing import forkserver

    # A forked child holds the write end of the pipe whose closing tells the fork server that its
    # clients are gone: let go of it, so that the server exits with the sweep and this child, whose
    # parent it is, gets its death signal.
    os.close(forkserver._forkserver._forkserver_alive_fd)
    forkserver._forkserver._forkserver_alive_fd = None
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.environ.clear()
    os.environ.update(env)
    from .sweep import _child_app

    _child_app(args=[*args, "--parent-pid", str(os.getppid())], prog_name="python -m forgetful.experiments.sweep")


__all__ = ["CHILD_PRELOAD", "Child", "start_child"]
