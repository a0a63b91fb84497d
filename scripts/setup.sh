#!/usr/bin/env bash
# Set up (or refresh) the project's virtual environment in .venv. Idempotent: when pyproject.toml
# has not changed since the last successful run, it only checks the stamp and returns.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${FORGETFUL_VENV:-.venv}
stamp="$VENV/.forgetful-setup-stamp"
want=$(sha256sum pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$VENV/bin/forgetful" ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
# torch first and exactly: on these machines only this version resolves to the CPU wheel; any
# looser request lets another package pull a multi-GB CUDA build.
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[dev,brax]"
echo "$want" > "$stamp"
