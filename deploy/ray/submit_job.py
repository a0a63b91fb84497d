#!/usr/bin/env python3
"""Submit ``forgetful run`` (or any entrypoint) to a Ray cluster with ``JobSubmissionClient``.

The Python counterpart of ``ray job submit``: it uploads the working directory (minus the
excludes below), waits with a bound for a terminal status, prints the job's logs, and exits 0 only
when the job SUCCEEDED. A caller-chosen ``--submission-id`` makes a retried submission safe: if a
job with that id already exists, the script follows it instead of starting a second run.

    python deploy/ray/submit_job.py --address http://127.0.0.1:8265 -- \\
        forgetful run --env pendulum --features g --estimator mlp-narrow --deletion random \\
        --alpha 0.8 --rounds 6 --samples-per-round 20000 --seed 0 --out /results/demo

The entrypoint runs on the cluster with the cluster's Python: the ``forgetful`` package must be
installed there (the deploy/Dockerfile image), or shipped with ``--pip``/``py_modules``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

#: Never upload these: virtual environments, VCS data, caches and run outputs are large, machine
#: specific, or both. Patterns are gitignore-style, relative to the working directory.
DEFAULT_EXCLUDES = [
    ".venv", "venv", ".git", "**/__pycache__", "*.pyc", ".pytest_cache", ".hypothesis",
    "*.egg-info", "build", "runs", "out", "results", "MUJOCO_LOG.TXT",
]

TERMINAL = {"SUCCEEDED", "FAILED", "STOPPED"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--address", default=os.environ.get("RAY_ADDRESS", "http://127.0.0.1:8265"),
                   help="Ray dashboard / job API address (default: $RAY_ADDRESS or %(default)s)")
    p.add_argument("--working-dir", default=".",
                   help="directory uploaded as the job's working directory (default: .)")
    p.add_argument("--exclude", action="append", default=[],
                   help="extra gitignore-style pattern not to upload (repeatable)")
    p.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                   help="environment variable for the job (repeatable). Secrets are better set "
                        "on the cluster's nodes: runtime_env values are shown by the dashboard")
    p.add_argument("--pip", action="append", default=[],
                   help="pip requirement installed into the job's environment (repeatable)")
    p.add_argument("--submission-id", default=None,
                   help="job id; resubmitting the same id follows the existing job")
    p.add_argument("--entrypoint-num-cpus", type=float, default=None,
                   help="CPUs reserved for the entrypoint (driver) process")
    p.add_argument("--timeout", type=float, default=3600.0,
                   help="seconds to wait for a terminal status (default: %(default)s)")
    p.add_argument("--no-wait", action="store_true", help="submit and exit")
    p.add_argument("entrypoint", nargs=argparse.REMAINDER,
                   help="command after --, e.g. -- forgetful run ...")
    a = p.parse_args(argv)
    if a.entrypoint and a.entrypoint[0] == "--":
        a.entrypoint = a.entrypoint[1:]
    if not a.entrypoint:
        p.error("give the entrypoint after --, e.g. -- forgetful run --env pendulum ...")
    for kv in a.env:
        if "=" not in kv:
            p.error(f"--env expects NAME=VALUE, got {kv!r}")
    return a


def runtime_env(a: argparse.Namespace) -> dict:
    """The runtime_env dict: working_dir with excludes, optional env vars and pip packages."""
    env: dict = {"working_dir": a.working_dir, "excludes": DEFAULT_EXCLUDES + a.exclude}
    if a.env:
        env["env_vars"] = dict(kv.split("=", 1) for kv in a.env)
    if a.pip:
        env["pip"] = list(a.pip)
    return env


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    from ray.job_submission import JobStatus, JobSubmissionClient

    client = JobSubmissionClient(a.address)
    entrypoint = shlex.join(a.entrypoint)
    job_id = None
    if a.submission_id:
        try:
            client.get_job_info(a.submission_id)
            job_id = a.submission_id
            print(f"job {job_id} already exists; following it", file=sys.stderr)
        except Exception:  # noqa: BLE001 - the client raises RuntimeError for an unknown id
            job_id = None
    if job_id is None:
        kwargs = {}
        if a.entrypoint_num_cpus is not None:
            kwargs["entrypoint_num_cpus"] = a.entrypoint_num_cpus
        job_id = client.submit_job(entrypoint=entrypoint, runtime_env=runtime_env(a),
                                   submission_id=a.submission_id, **kwargs)
        print(f"submitted job {job_id}: {entrypoint}", file=sys.stderr)
    if a.no_wait:
        print(job_id)
        return 0

    deadline = time.monotonic() + a.timeout
    status = client.get_job_status(job_id)
    while str(status.value if isinstance(status, JobStatus) else status) not in TERMINAL:
        if time.monotonic() > deadline:
            print(f"job {job_id} still {status} after {a.timeout:.0f} s; stopping it", file=sys.stderr)
            client.stop_job(job_id)
            return 124
        time.sleep(1.0)
        status = client.get_job_status(job_id)
    status = str(status.value if isinstance(status, JobStatus) else status)
    sys.stdout.write(client.get_job_logs(job_id))
    info = client.get_job_info(job_id)
    print(json.dumps({"submission_id": job_id, "status": status, "message": info.message}),
          file=sys.stderr)
    return 0 if status == "SUCCEEDED" else 1


if __name__ == "__main__":
    sys.exit(main())
