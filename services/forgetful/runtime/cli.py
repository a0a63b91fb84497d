"""``forgetful run``, ``forgetful estimators`` and ``forgetful bench``: flag parsing only.

The flags of ``run`` are generated from :class:`~forgetful.runtime.config.RunConfig` and
:class:`~forgetful.runtime.config.DeployConfig` (``options.py``): defaults and help live there.
"""

from __future__ import annotations

import inspect
import json
import os
from pathlib import Path
from typing import Optional

import typer

from ..errors import ForgetfulError
from .config import DeployConfig, RunConfig
from .options import command
from .state import RunState


def _run_extra() -> list[inspect.Parameter]:
    kw = inspect.Parameter.KEYWORD_ONLY
    return [
        inspect.Parameter("resume", kw, annotation=Optional[Path], default=typer.Option(
            None, help="Continue the interrupted run in this folder (its settings are in its state.json; "
            "only where-it-runs options apply).")),
        inspect.Parameter("out", kw, annotation=Optional[Path], default=typer.Option(
            None, help="Output folder for state.json and result.json.")),
        inspect.Parameter("quiet", kw, annotation=bool, default=typer.Option(False, help="No progress display.")),
    ]


@command(RunConfig, DeployConfig, extra=_run_extra())
def run_cmd(configs: dict, resume: Optional[Path], out: Optional[Path], quiet: bool) -> None:
    """Train a context estimator over rounds with data deletion, evaluate it, write DIR/result.json.

    Every option but --resume, --out and --quiet is a field of RunConfig (what the run is) or
    DeployConfig (where it runs), in runtime/config.py.
    """
    from rich.console import Console

    from .coordinator import Run

    console = Console(stderr=True)
    deploy = configs["DeployConfig"].validated()

    def progress(msg: str) -> None:
        if not quiet:
            console.log(msg)

    if resume is not None:
        job = Run.resume(resume, deploy, progress)
    else:
        if out is None:
            raise ForgetfulError("--out DIR is required (or --resume DIR)")
        job = Run(configs["RunConfig"].validated(), out, progress, deploy)
    # SIGTERM or SIGHUP (docker stop, kill, a scheduler) stops the run like Ctrl-C (runtime/services.py):
    # the current phase is abandoned, actors and the local cluster are shut down, state.json keeps
    # the completed rounds.
    try:
        res = job.execute()
    except KeyboardInterrupt:
        done = len(RunState.load(job.out).completed_rounds) if RunState.exists(job.out) else 0
        typer.echo(f"interrupted after {done} completed round(s); continue with: forgetful run --resume "
                   f"{job.out}" + ("" if job.deploy.redis or os.environ.get("FORGETFUL_REDIS_URL") else
                                   " --redis URL (this run's embedded Redis is gone: rerun it)"), err=True)
        raise typer.Exit(130) from None
    gap, base = res["robustness_gap"], res["baseline"]["robustness_gap"]
    mg, bmg = res["mean_gap"], res["baseline"]["mean_gap"]
    typer.echo(f"robustness gap {gap['mean']:.3f} ± {gap['std']:.3f} (default-context baseline "
               f"{base['mean']:.3f} ± {base['std']:.3f}); mean gap {mg['mean']:.3f} (baseline {bmg['mean']:.3f}); "
               f"{res['seconds']:.0f} s; {job.out / 'result.json'}")


def estimators_cmd(
    input_dim: int = typer.Option(23, help="Estimator input size."),
    output_dim: int = typer.Option(2, help="Context dimension."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Each estimator architecture with its parameter count and multiply-accumulates per step."""
    from ..estimator.models import describe

    if input_dim <= 0 or output_dim <= 0:
        raise ForgetfulError(f"--input-dim {input_dim} and --output-dim {output_dim} must be positive")
    rows = describe(input_dim, output_dim)
    if as_json:
        typer.echo(json.dumps(rows))
        return
    for r in rows:
        typer.echo(f"{r['name']:<11} params {r['params']:>7,}  macs {r['macs']:>7,}")


def bench_cmd(
    which: list[str] = typer.Argument(None, help="One or more of rollout, learner, store, run, or all "
                                                 "(the default)."),
    quick: bool = typer.Option(False, "--quick", help="Small budgets (seconds, for CI)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Measure rollout, learner, store and run speed against baselines measured in the same call."""
    from .bench import parts_of, run_bench

    res = run_bench(parts_of(which or ["all"]), quick)
    if as_json:
        typer.echo(json.dumps(res, indent=1, default=float))
        return
    for part, figs in res.items():
        typer.echo(f"[{part}]")
        for k, v in figs.items():
            if isinstance(v, dict):
                for k2, v2 in v.items():
                    typer.echo(f"  {k}.{k2}: {v2}")
            else:
                typer.echo(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
