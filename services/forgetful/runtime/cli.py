"""``forgetful run`` and ``forgetful estimators``: flag parsing only."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer

from ..errors import ForgetfulError


def run_cmd(
    env: str = typer.Option("pendulum", help="Contextual environment (see `forgetful envs`)."),
    features: str = typer.Option("g", help="Varied context features, comma-separated."),
    estimator: str = typer.Option("mlp-narrow", help="mlp-wide, mlp-narrow, lstm or gru."),
    deletion: str = typer.Option("random", help="random, stale, uniform, none, age-weighted or adaptive."),
    alpha: float = typer.Option(0.8, help="Retention fraction in (0, 1] (age-weighted: weight decay per round "
                                "of age)."),
    alpha_set: str = typer.Option("", help="adaptive only: the alphas it chooses from at each boundary, "
                                  "comma-separated (default 0.5,0.8,0.9,1)."),
    rounds: int = typer.Option(6, help="Rounds R."),
    samples_per_round: int = typer.Option(20000, help="Environment steps collected per round (exact)."),
    seed: int = typer.Option(0, help="Run seed."),
    policy: str = typer.Option("", help="Universal policy folder (default: the shipped one)."),
    actors: int = typer.Option(2, help="Rollout actors."),
    envs_per_actor: int = typer.Option(32, help="Environment copies per actor, stepped as one batch."),
    history: int = typer.Option(4, help="k: past state-action pairs the estimator reads."),
    eval_episodes: int = typer.Option(10, help="Deterministic episodes per evaluation context."),
    eval_contexts: int = typer.Option(0, help="Evaluation contexts per set (0 = all)."),
    train_protocol: str = typer.Option("fixed-steps", help="How each round trains the estimator: fixed-steps (the "
                                       "same gradient steps every round, whatever alpha or strategy), authors (the "
                                       "reference implementation's protocol) or early-stopping."),
    train_steps: Optional[int] = typer.Option(None, help="Gradient steps per round under fixed-steps (default "
                                              "200 for MLPs, 1000 for LSTM/GRU)."),
    max_epochs: int = typer.Option(0, help="Cap on training epochs per round under early-stopping (0 = "
                                   "architecture default)."),
    deployment_steps: int = typer.Option(2000, help="Steps of the fresh collection with the final estimator that "
                                         "scores its deployment loss (never stored or trained on)."),
    redis: str = typer.Option("", help="Redis URL (default: $FORGETFUL_REDIS_URL or an embedded server)."),
    ray_address: str = typer.Option("", help="Ray cluster address (default: $RAY_ADDRESS or a local cluster)."),
    metrics_port: int = typer.Option(-1, help="Serve Prometheus metrics on this port (0: any free port)."),
    run_id: str = typer.Option("", help="Store namespace (default: derived from the settings)."),
    resume: Path = typer.Option(None, help="Continue the interrupted run in this folder."),
    out: Path = typer.Option(None, help="Output folder for result.json."),
    appendfsync: str = typer.Option("", help="AOF fsync of the embedded Redis: always (no acknowledged write "
                                    "lost on a crash), everysec (default; up to ~1 s) or no; with --redis, "
                                    "the server must already use it. Also $FORGETFUL_REDIS_APPENDFSYNC."),
    quiet: bool = typer.Option(False, help="No progress display."),
) -> None:
    """Train a context estimator over rounds with data deletion, evaluate it, write DIR/result.json."""
    from rich.console import Console

    from .config import RunConfig
    from .coordinator import Run

    console = Console(stderr=True)
    if appendfsync:
        from ..store.server import APPENDFSYNC_CHOICES
        from .coordinator import APPENDFSYNC_ENV

        if appendfsync not in APPENDFSYNC_CHOICES:
            raise ForgetfulError(f"--appendfsync {appendfsync!r} is not one of {', '.join(APPENDFSYNC_CHOICES)}")
        os.environ[APPENDFSYNC_ENV] = appendfsync

    def progress(msg: str) -> None:
        if not quiet:
            console.log(msg)

    if resume is not None:
        overrides = {"redis": redis, "ray_address": ray_address}
        if metrics_port >= 0:
            overrides["metrics_port"] = metrics_port
        job = Run.resume(resume, overrides, progress)
    else:
        if out is None:
            raise ForgetfulError("--out DIR is required (or --resume DIR)")
        cfg = RunConfig(env=env, features=tuple(f.strip() for f in features.split(",") if f.strip()),
                        estimator=estimator, deletion=deletion, alpha=alpha,
                        alpha_set=_alpha_set(alpha_set), rounds=rounds,
                        samples_per_round=samples_per_round, seed=seed, policy=policy, actors=actors,
                        envs_per_actor=envs_per_actor, history=history, eval_episodes=eval_episodes,
                        eval_contexts_per_set=eval_contexts, train_protocol=train_protocol,
                        train_steps=train_steps, max_epochs=max_epochs, deployment_steps=deployment_steps,
                        redis=redis,
                        ray_address=ray_address, metrics_port=metrics_port, run_id=run_id)
        job = Run(cfg.validated(), out, progress)
    # SIGTERM or SIGHUP (docker stop, kill, a scheduler) stops the run like Ctrl-C (runtime/services.py):
    # the current phase is abandoned, actors and the local cluster are shut down, state.json keeps
    # the completed rounds.
    try:
        res = job.execute()
    except KeyboardInterrupt:
        done = _completed_rounds(job.out)
        typer.echo(f"interrupted after {done} completed round(s); continue with: forgetful run --resume "
                   f"{job.out}" + ("" if job.cfg.redis or os.environ.get("FORGETFUL_REDIS_URL") else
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
    which: str = typer.Argument("all", help="rollout, learner, store, run or all."),
    quick: bool = typer.Option(False, "--quick", help="Small budgets (seconds, for CI)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Measure rollout, learner, store and run speed against baselines measured in the same call."""
    from .bench import PARTS, run_bench

    if which not in (*PARTS, "all"):
        raise ForgetfulError(f"unknown benchmark {which!r}; valid: {', '.join(PARTS)}, all")
    res = run_bench(which, quick)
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


def _alpha_set(text: str) -> tuple[float, ...] | None:
    if not text.strip():
        return None
    out = []
    for part in text.split(","):
        try:
            out.append(float(part))
        except ValueError:
            raise ForgetfulError(f"--alpha-set {text!r}: {part.strip()!r} is not a number") from None
    return tuple(out)


def _completed_rounds(out: Path) -> int:
    try:
        return len(json.loads((Path(out) / "state.json").read_text()).get("completed_rounds", []))
    except (OSError, ValueError):
        return 0
