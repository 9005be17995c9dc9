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
# the compiled tick paths (dynamics_server/tick_codec.pyx, joint_controllers/tick_path.pyx) are built
# here, in place
if ! command -v "${CC:-cc}" >/dev/null || ! .venv/bin/python -c 'import os, sys, sysconfig
sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))'; then
    echo "deploy/setup.sh: building the compiled tick paths (.pyx) needs a C compiler (${CC:-cc}) and" \
        "Python's headers (Python.h): e.g. apt-get install gcc python3-dev" >&2
    exit 1
fi
# (setuptools warns that pyproject's ext-modules are experimental, and that an editable install's
# folders may shadow others: both known here, the second why this is a venv of its own)
PYTHONWARNINGS="ignore::UserWarning:setuptools.config.pyprojecttoml,ignore::UserWarning:setuptools.command.editable_wheel" \
    .venv/bin/python -m pip install -q --no-deps -e .
echo "ddarm installed in $(pwd)/.venv"
