"""One config: ``forgetful run``'s flags are generated from RunConfig and DeployConfig, and the
split leaves the run ids of existing experiments unchanged."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys

import pytest

from forgetful.runtime.config import DeployConfig, RunConfig, public_config, split_saved
from forgetful.runtime.options import cli_fields, field_docs, flag, shown_default

#: The options of ``forgetful run`` that are no config field.
NOT_FIELDS = {"--resume", "--out", "--quiet", "--help"}


def _help_rows() -> dict[str, str]:
    """``{--flag: its row of forgetful run --help}`` (a row spans the lines up to the next flag)."""
    env = {**os.environ, "COLUMNS": "400", "TERM": "dumb"}
    p = subprocess.run([sys.executable, "-m", "forgetful.cli", "run", "--help"], capture_output=True, text=True,
                       env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    rows: dict[str, str] = {}
    current = None
    for line in p.stdout.splitlines():
        m = re.match(r"^\W*(--[a-z0-9-]+)\b", line)
        if m:
            current = m.group(1)
            rows[current] = line
        elif current is not None:
            rows[current] += " " + line
    return {k: " ".join(v.replace("│", " ").split()) for k, v in rows.items()}


def test_run_help_lists_every_config_field_with_its_default() -> None:
    rows = _help_rows()
    fields = [f for cls in (RunConfig, DeployConfig) for f in cli_fields(cls)]
    assert {flag(f) for f in fields} | NOT_FIELDS == set(rows), "flags that are no field, or fields without a flag"
    for cls in (RunConfig, DeployConfig):
        docs = field_docs(cls)
        for f in cli_fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            row = rows[flag(f)]
            assert f"[default: ({shown_default(default)})]" in row, (f.name, row)
            assert docs[f.name] and " ".join(docs[f.name].split()[:4]) in row, (f.name, docs.get(f.name), row)
    # the only field of a config the CLI leaves out: filled in from the policy artifact
    assert [f.name for cls in (RunConfig, DeployConfig) for f in dataclasses.fields(cls)
            if f not in cli_fields(cls)] == ["policy_digest"]


def test_command_line_parses_and_checks_flags_without_torch() -> None:
    """`forgetful run --help`, the default RunConfig, a refused flag and `bench`'s part names
    import neither torch nor JAX (they cost seconds per process; docs/benchmarks.md)."""
    code = ("import contextlib, io, sys\n"
            "import forgetful.cli as cli\n"
            "from forgetful.errors import ForgetfulError\n"
            "from forgetful.runtime.bench import parts_of\n"
            "from forgetful.runtime.config import RunConfig\n"
            "sys.argv = ['forgetful', 'run', '--help']\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "    cli.main()\n"
            "RunConfig().validated()\n"
            "try:\n"
            "    RunConfig(alpha=7.0).validated()\n"
            "except ForgetfulError:\n"
            "    pass\n"
            "else:\n"
            "    raise SystemExit('alpha=7 was accepted')\n"
            "parts_of(['all'])\n"
            "print(sorted(m for m in ('torch', 'jax') if m in sys.modules))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]", p.stdout


def test_user_set_environment_variables_are_documented_in_the_help() -> None:
    rows = _help_rows()
    assert "env var: FORGETFUL_REDIS_APPENDFSYNC" in rows["--appendfsync"]
    assert "env var: FORGETFUL_REDIS_WAIT_S" in rows["--redis-wait-s"]


def test_run_ids_are_those_of_before_the_split() -> None:
    """Values computed with the code before RunConfig lost its deployment fields (the committed
    results carry such ids): where a run runs never was part of its id, and still is not."""
    assert RunConfig(policy_digest="0123456789abcdef").derived_run_id() == \
        "pendulum-g-mlp-narrow-random-a0.8-s0-c662dcb393"
    cfg = RunConfig(env="pendulum", features=("g", "l"), estimator="lstm", deletion="adaptive", alpha_set=(0.5, 1.0),
                    rounds=4, seed=3, train_protocol="early-stopping", policy_digest="fedcba9876543210")
    assert cfg.derived_run_id() == "pendulum-g.l-lstm-adaptive-a0.8-s3-7339168501"


def test_saved_config_keeps_its_keys_and_splits_back() -> None:
    cfg = RunConfig(policy_digest="0123456789abcdef", run_id="r1")
    deploy = DeployConfig(redis="redis://user:secret@127.0.0.1:6390/0", metrics_port=9400, appendfsync="always")
    saved = public_config(cfg, deploy)
    assert list(saved)[-4:] == ["redis", "ray_address", "metrics_port", "run_id"]
    assert saved["redis"] == "redis://user:***@127.0.0.1:6390/0" and "appendfsync" not in saved
    back, where = split_saved(saved)
    assert back == cfg and where == {"redis": saved["redis"], "ray_address": "", "metrics_port": 9400}
    # a resume's own settings win over the saved ones, the defaults do not
    assert DeployConfig(ray_address="ray://h:1").over(where) == DeployConfig(
        redis=saved["redis"], ray_address="ray://h:1", metrics_port=9400)


@pytest.mark.parametrize("kw, needle", [
    ({"appendfsync": "sometimes"}, "'sometimes'"),
    ({"metrics_port": 70000}, "metrics-port=70000"),
    ({"redis_wait_s": -1.0}, "redis-wait-s=-1.0"),
])
def test_bad_deploy_settings_are_refused(kw, needle) -> None:
    from forgetful.errors import ForgetfulError

    with pytest.raises(ForgetfulError, match=re.escape(needle)):
        DeployConfig(**kw).validated()
