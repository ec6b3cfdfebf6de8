#!/usr/bin/env bash
# Creates a virtual environment with the project and its test tools.
# torch==2.13.0 first: where a CPU build lies on disk this avoids pulling a multi-GB CUDA build.
set -euo pipefail
venv="${1:-.venv}"
python3 -m venv "$venv"
if ! "$venv/bin/pip" install "torch==2.13.0"; then
    echo "torch 2.13.0 not available here; installing from the supported range instead" >&2
    "$venv/bin/pip" install "torch>=2.3,<2.15"
fi
"$venv/bin/pip" install -e ".[test]"
