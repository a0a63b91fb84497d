"""``forgetful sweep`` and ``forgetful report``: flag parsing only."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer

from ..errors import ForgetfulError


def sweep_cmd(
    config: Path = typer.Argument(..., help="Sweep YAML file (settings + grid; see docs/results.md)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Sweep folder: runs/<run_id>/result.json, tables.md, "
                                       "plots (required unless --estimate)."),
    redis: str = typer.Option("", help="Redis URL shared by every run (default: an embedded server, AOF in DIR/redis)."),
    ray_address: str = typer.Option("", help="Ray cluster the runs join (default: a local cluster for the sweep)."),
    parallel: int = typer.Option(0, help="Runs at once (default: the file's 'parallel', else half the cores)."),
    keep_data: bool = typer.Option(False, help="Keep finished runs' trajectories in Redis."),
    report: bool = typer.Option(True, help="Write DIR/tables.md and plots at the end."),
    dry_run: bool = typer.Option(False, help="Validate and list the runs, run nothing."),
    estimate: bool = typer.Option(False, help="Print the predicted wall time (per phase and environment) from a "
                                  "cost model measured now on this machine, run nothing."),
    as_json: bool = typer.Option(False, "--json", help="With --estimate: print one JSON object."),
) -> None:
    """Run a grid of runs in parallel on one Ray cluster and one Redis; resumable (run it again)."""
    from rich.console import Console

    from .sweep import Sweep, SweepOptions, load_sweep

    if parallel < 0:
        raise ForgetfulError(f"--parallel {parallel} must be positive")
    spec = load_sweep(config)
    console = Console(stderr=True)
    if estimate:
        from .estimate import estimate as predict

        pending = [c for c in spec.runs if out is None or not (out / "runs" / c.run_id / "result.json").exists()]
        est = predict(pending, parallel or spec.parallel or max(1, (os.cpu_count() or 2) // 2))
        if as_json:
            typer.echo(json.dumps(est, indent=1))
            return
        typer.echo(f"{est['runs']} runs to do, {est['runs_at_once']} at once on {est['cores']} cores:")
        for phase, sec in est["seconds_by_phase"].items():
            typer.echo(f"  {phase:<9} {sec / 60:8.1f} min")
        for env, sec in est["seconds_by_env"].items():
            typer.echo(f"  [{env}] {sec / 60:8.1f} min")
        typer.echo(f"  total     {est['total_seconds'] / 60:8.1f} min ({est['total_seconds'] / 3600:.2f} h; longest run "
                   f"{est['longest_run_seconds'] / 60:.1f} min); not modelled: {est['not_modelled']}")
        return
    if out is None:
        raise ForgetfulError("--out DIR is required (or --estimate)")
    if dry_run:
        for cfg in spec.runs:
            state = "finished" if (out / "runs" / cfg.run_id / "result.json").exists() else "to run"
            typer.echo(f"{cfg.run_id}\t{state}")
        typer.echo(f"{len(spec.runs)} runs")
        return
    summary = Sweep(spec, SweepOptions(out=out, redis=redis, ray_address=ray_address, parallel=parallel,
                                       keep_data=keep_data, report=report), console).execute()
    typer.echo(f"{summary.done + summary.skipped}/{summary.total} runs finished ({summary.skipped} from before), "
               f"{len(summary.failed)} failed{', interrupted' if summary.interrupted else ''}; {out}")
    for rid in summary.failed:
        typer.echo(f"failed: {rid} (log: {out / 'runs' / rid / 'run.log'})", err=True)
    if summary.interrupted:
        raise typer.Exit(130)
    if summary.failed:
        raise typer.Exit(1)


def report_cmd(
    folders: list[Path] = typer.Argument(..., help="Folder(s) searched (recursively) for result.json files; "
                                                  "several are read as one study (then --out is required)."),
    estimator: str = typer.Option("lstm", help="Estimator of the alpha table and the store-composition plot."),
    out: Path = typer.Option(None, help="Where tables.md and the plots go (default: FOLDER; required with several folders)."),
    select_seeds: str = typer.Option(None, "--select-seeds",
                                     help="Seeds the best alpha < 1 is chosen on, e.g. 0,1,2 (default: 0-2 where present)."),
    score_seeds: str = typer.Option(None, "--score-seeds",
                                    help="Seeds the choice is scored on (default: every other seed in the results)."),
) -> None:
    """Paper-style tables (tables.md) and PNG plots from every result.json under FOLDERS; deletion's
    effect is chosen on the selection seeds and scored, with paired bootstrap intervals, on the others.
    Environments run with several policies also get their effects across policies."""
    from .report import build_report, parse_seeds

    sel = parse_seeds(select_seeds, "--select-seeds") if select_seeds is not None else None
    sco = parse_seeds(score_seeds, "--score-seeds") if score_seeds is not None else None
    written = build_report(list(folders), estimator=estimator, out=out, select_seeds=sel, score_seeds=sco)
    for p in written:
        typer.echo(str(p))
