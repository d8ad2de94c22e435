#!/usr/bin/env bash
# Create .venv and install stabledrive with its test extras.
#
# PyTorch: if the venv already has a torch (e.g. a CUDA build you installed), it is kept. Else
# TORCH_SPEC is installed first (default torch==2.13.0: on the project machines that is a local
# CPU wheel that installs in seconds; elsewhere pip picks the platform's default build).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  .venv/bin/pip install --quiet "${TORCH_SPEC:-torch==2.13.0}"
fi
.venv/bin/pip install --quiet -e ".[test,camera]"
.venv/bin/python -c "import stabledrive, torch; print('stabledrive ready, torch', torch.__version__)"
