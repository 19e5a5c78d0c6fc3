#!/usr/bin/env bash
# Create .venv at the repo root and install tapkit, its first-party plugins and the dev tools.
# Idempotent: reinstalls only when a pyproject.toml changed since the last run.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-}
if [ -z "$PYTHON" ]; then
  for candidate in python3.11 python3.12 python3.10 python3; do
    if command -v "$candidate" >/dev/null 2>&1; then PYTHON=$candidate; break; fi
  done
fi
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv

stamp=.venv/.tapkit-installed
want=$(cat pyproject.toml plugins/*/pyproject.toml scripts/bootstrap.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  echo "bootstrap: .venv is up to date"
  exit 0
fi

# torch 2.14.1 + torchvision 0.29.1 are the builds that work together (RAFT and SAM need
# torchvision); on this project's machines pip takes both from the local disk.
plugins=()
for plugin in plugins/*/; do plugins+=(-e "$plugin"); done
.venv/bin/python -m pip install --quiet --disable-pip-version-check \
  "torch==2.14.1" "torchvision==0.29.1" -e ".[dev,joblib]" "${plugins[@]}"
echo "$want" > "$stamp"
echo "bootstrap: installed tapkit and plugins into .venv"
