#!/usr/bin/env bash
# Create (or reuse) a virtualenv and install pdmssd into it, compiling the C++ ops.
#   PDMSSD_VENV   virtualenv folder (default: .venv in the repository)
#   PDMSSD_TORCH  torch version installed when the venv has no torch yet (default 2.13.0, CPU wheel here);
#                 a venv that already has a torch (e.g. your CUDA build) keeps it.
#   PYTHON        interpreter used to create the venv (default python3)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${PDMSSD_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  "${PYTHON:-python3}" -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -m pip install -q --upgrade pip setuptools wheel
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install -q "torch==${PDMSSD_TORCH:-2.13.0}"
fi
# --no-build-isolation: build against the torch of this venv instead of downloading another one.
"$PY" -m pip install -q --no-build-isolation -e ".[test]"
"$PY" -c "import pdmssd.ops as o; print('pdmssd installed in $VENV; ops backend:', o.BACKEND)"
