"""The ``forgetful`` command line. Parsing only: every command calls into the library.

Errors of type :class:`~forgetful.errors.ForgetfulError` (bad input, unusable resources) become one
line on stderr and exit code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import json
import sys

import typer

from .errors import ForgetfulError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Train context estimators for adaptive RL with round-wise random data deletion.")


@app.callback()
def _root() -> None:
    """Train context estimators for adaptive RL with round-wise random data deletion."""


@app.command("envs")
def envs_cmd(as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table.")) -> None:
    """List every contextual environment with its features (name, default, lower, upper)."""
    from .envs import list_envs

    data = list_envs()
    if as_json:
        typer.echo(json.dumps(data, indent=1))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table("environment", "feature", "default", "lower", "upper")
    for e in data:
        for i, f in enumerate(e["features"]):
            t.add_row(e["name"] if i == 0 else "", f["name"], str(f["default"]), str(f["lower"]), str(f["upper"]))
    Console().print(t)


# Sub-commands: each package keeps its own commands in its cli.py (parsing only, heavy imports
# inside the commands); they are all attached here.
from .experiments.cli import report_cmd, sweep_cmd  # noqa: E402

app.command("sweep")(sweep_cmd)
app.command("report")(report_cmd)
from .store.cli import app as _store_app  # noqa: E402

app.add_typer(_store_app, name="store")
from .runtime.cli import bench_cmd, estimators_cmd, run_cmd  # noqa: E402

app.command("run")(run_cmd)
app.command("estimators")(estimators_cmd)
app.command("bench")(bench_cmd)
from .theory.cli import app as _theory_app  # noqa: E402
app.add_typer(_theory_app, name="theory")
from .policy.cli import policy_app, train_policy_cmd  # noqa: E402
app.command("train-policy")(train_policy_cmd)
app.add_typer(policy_app, name="policy")


def main() -> None:
    try:
        app()
    except ForgetfulError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("interrupted: stopped cleanly (a run continues with `forgetful run --resume DIR`)", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
