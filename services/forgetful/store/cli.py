"""``forgetful store ...``: inspect what a trajectory store holds."""

from __future__ import annotations

import json

import typer

from ..errors import ForgetfulError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Inspect the Redis trajectory store.")


@app.command("stats")
def stats_cmd(
    redis_url: str = typer.Option(None, "--redis", envvar="FORGETFUL_REDIS_URL", show_envvar=True,
                                  help="Redis URL (redis://, rediss://, unix://, redis+cluster://host:port,...); none: a new, empty "
                                  "embedded server."),
    run: str = typer.Option(None, "--run", help="Only this run id."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
) -> None:
    """Runs on the server: trajectories and steps by origin round, deletions so far, memory used."""
    from .redis_store import TrajectoryStore, list_runs, server_memory
    from .server import connect, redact_url

    client, embedded = connect(redis_url)
    try:
        runs = list_runs(client)
        if run is not None:
            if run not in runs:
                raise ForgetfulError(f"run {run!r} has nothing on this server; runs there: {', '.join(runs) or 'none'}")
            runs = [run]
        info = client.info("server")
        out = {
            "server": redact_url(redis_url) if redis_url else f"embedded ({embedded.url})",
            "redis_version": _s(info.get("redis_version")),
            "used_memory_bytes": server_memory(client),
            "runs": [TrajectoryStore(client, r).stats() for r in runs],
        }
    finally:
        if embedded is not None:
            embedded.stop()
    if as_json:
        typer.echo(json.dumps(out, indent=1))
        return
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print(f"{out['server']}: redis {out['redis_version']}, used memory {out['used_memory_bytes']} bytes, "
              f"{len(out['runs'])} run(s)")
    for s in out["runs"]:
        t = Table("origin round", "trajectories", "steps", title=f"run {s['run_id']}")
        for r, d in s["by_origin_round"].items():
            t.add_row(r, str(d["trajectories"]), str(d["steps"]))
        t.add_row("total", str(s["trajectories"]), str(s["steps"]))
        con.print(t)
        con.print(f"memory: about {s['memory']['trajectories_bytes_estimate']} bytes of trajectories, "
                  f"{s['memory']['index_bytes_estimate']} bytes of index")
        ends = ", ".join(f"r{e['round']} {e['strategy']}({e['alpha']:g}) -{e['deleted']}" for e in s["rounds_ended"])
        con.print(f"deleted so far: {s['deleted_total']}" + (f" ({ends})" if ends else "")
                  + (f"; corrupt entries seen: {s['corrupt_entries_seen']}" if s["corrupt_entries_seen"] else ""))


def _s(v: object) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)
