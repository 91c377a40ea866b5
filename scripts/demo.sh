#!/usr/bin/env bash
# The README's run command: set up (idempotent), then the dashboard on the synthetic demo data.
# The first run generates data/demo.mcap (a room the shipped model never saw) and evaluates the
# shipped model on it (runs/demo); later runs reuse both.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/ledpretext serve --demo --data data --runs runs "$@"
