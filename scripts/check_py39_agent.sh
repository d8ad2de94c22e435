#!/usr/bin/env bash
# One-off check (not CI): the NAVSIM agent path runs on NAVSIM's official environment, Python
# 3.9 with torch 2.0.1, and reads a checkpoint written by this repo's main environment.
#
#   scripts/check_py39_agent.sh            # uses / creates $VENV39 (default /tmp/venv39)
#
# Environment: PYTHON39 (a Python 3.9 interpreter; default python3.9), VENV39 (the 3.9 venv),
# MAIN_PYTHON (the main environment's interpreter with stabledrive's dependencies; default
# python3). Downloads torch 2.0.1 (a CUDA build, ~2 GB) into the 3.9 venv on the first run.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)
PYTHON39=${PYTHON39:-python3.9}
VENV39=${VENV39:-/tmp/venv39}
MAIN_PYTHON=${MAIN_PYTHON:-python3}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

if [ ! -x "$VENV39/bin/python" ]; then
    "$PYTHON39" -m venv "$VENV39"
fi
# torch 2.0.1 as NAVSIM pins it; numpy < 2 (torch 2.0 is built against numpy 1); what the agent
# path imports (the checkpoint reader's numpy allowlist and config only need these); pytest for
# the tests' NAVSIM stand-in. stabledrive itself without its dependencies (torch >= 2.1 is the
# package's floor for everything but this path).
"$VENV39/bin/pip" install -q "torch==2.0.1" "numpy<2" pytest hypothesis
"$VENV39/bin/pip" install -q --no-deps -e "$REPO"

PYTHONPATH="$REPO/src" "$MAIN_PYTHON" "$REPO/scripts/check_py39_agent.py" write "$WORK"
(cd "$WORK" && "$VENV39/bin/python" "$REPO/scripts/check_py39_agent.py" check "$WORK")
