#!/usr/bin/env bash
# The learner on a GPU (learner.device, issue 13 part 4): `sguide bench learner` on cuda at
# batch 32, 256 and 1024, each against the CPU default (fused engine, one core) in the same
# run, then the CUDA tests of tests/test_device.py. Prints one JSON line per batch size
# (device, gpu and cpu_updates_per_s say which figure came from which processor).
# Usage: scripts/gpu-check.sh [extra bench args, e.g. --repeats 3 --seconds 2]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" - <<'PY'
import sys

import torch

if not torch.cuda.is_available():
    sys.exit(f"gpu-check: torch {torch.__version__} sees no CUDA device")
print(f"gpu-check: torch {torch.__version__}, CUDA {torch.version.cuda}, "
      f"{torch.cuda.get_device_name(0)}")
PY
for batch in 32 256 1024; do
    "$PY" -m sguide.cli bench learner --device cuda --batch "$batch" --repeats 3 "$@" | tail -n 1
done
"$PY" -m pytest -q tests/test_device.py
