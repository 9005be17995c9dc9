#!/usr/bin/env bash
# Make the project its own virtual environment in .venv and install it there, pinned.
# Why a venv of its own: the import packages are the top-level folders (bus, supervisor, ...),
# and names like `supervisor` collide with other distributions (supervisord ships one) in a
# shared environment. Idempotent: a second run only checks the pins.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -r requirements.lock
.venv/bin/python -m pip install -q --no-deps -e .
echo "ddarm installed in $(pwd)/.venv"
