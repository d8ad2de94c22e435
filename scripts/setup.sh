#!/usr/bin/env bash
# Create .venv and install stabledrive with its test extras (pytest, hypothesis, ruff, mypy).
#
# PyTorch: a torch already in the venv (e.g. the CUDA build of a GPU machine) is kept, and
# torchvision (the camera front end's backbone) is added for exactly that torch version if it is
# missing. Otherwise TORCH_SPEC is installed first (default "torch==2.14.1 torchvision==0.29.1":
# on the project machines both lie on local disk; elsewhere pip picks the platform's build).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  # shellcheck disable=SC2086  # TORCH_SPEC is a list of requirements
  .venv/bin/pip install --quiet ${TORCH_SPEC:-torch==2.14.1 torchvision==0.29.1}
elif ! .venv/bin/python -c "import torchvision" 2>/dev/null; then
  TORCH_VERSION="$(.venv/bin/python -c 'import torch; print(torch.__version__.split("+")[0])')"
  .venv/bin/pip install --quiet torchvision "torch==${TORCH_VERSION}"
fi
.venv/bin/pip install --quiet -e ".[test,camera]"
.venv/bin/python -c "import stabledrive, torch, torchvision; print('stabledrive ready, torch', torch.__version__, 'torchvision', torchvision.__version__)"
