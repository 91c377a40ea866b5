#!/usr/bin/env bash
# Creates .venv and installs ledpretext with its test extras and the fast inference backend. Idempotent: pip runs again only
# when pyproject.toml (or this script) changed since the last successful set-up.
# torch 2.13.0 goes first: it is the CPU wheel; a bare `torch` would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.ledpretext-setup
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && .venv/bin/python -c "import ledpretext, torch" 2>/dev/null; then
  exit 0
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet "torch==2.13.0"
.venv/bin/python -m pip install --quiet -e ".[test,fast]"
echo "$want" > "$stamp"
