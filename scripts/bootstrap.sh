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

# A fresh install unpacks about 6 GiB (torch 2.14.1 is a CUDA build); pip would otherwise fail
# minutes in with "No space left on device" and a half-filled .venv. Check first and say why.
need_gib=7
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  free_gib=$(df -Pk .venv | awk 'NR==2 {print int($4 / 1048576)}')
  if [ "${free_gib:-0}" -lt "$need_gib" ]; then
    echo "bootstrap: only ${free_gib} GiB free on the disk holding $(pwd)/.venv; installing torch and" >&2
    echo "bootstrap: torchvision needs about ${need_gib} GiB. Free some space (old clones and their .venv" >&2
    echo "bootstrap: folders, ~/.cache/pip) and rerun: nothing was installed yet." >&2
    exit 1
  fi
fi

# slurm (hydra-submitit-launcher, two small wheels) is installed so that CI runs the
# submitit_local sweep test; ray is left out (~80 MB, and it pins cloudpickle<3).
# torch 2.14.1 + torchvision 0.29.1 are the builds that work together (RAFT and SAM need
# torchvision); on this project's machines pip takes both from the local disk.
plugins=()
for plugin in plugins/*/; do plugins+=(-e "$plugin"); done
.venv/bin/python -m pip install --quiet --disable-pip-version-check \
  "torch==2.14.1" "torchvision==0.29.1" -e ".[dev,joblib,slurm]" "${plugins[@]}"
echo "$want" > "$stamp"
echo "bootstrap: installed tapkit and plugins into .venv"
