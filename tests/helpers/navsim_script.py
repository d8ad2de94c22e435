"""Run one of NAVSIM's own Hydra scripts where nuplan-devkit is not installed.

Usage (a separate process: Hydra owns its process' logging and working folder)::

    STABLEDRIVE_NAVSIM_SRC=<navsim source tree> PYTHONPATH=src:<lightning, hydra> \\
        python tests/helpers/navsim_script.py <tree>/navsim/planning/script/run_training.py \\
        agent=... experiment_name=... (Hydra overrides)
    ... python tests/helpers/navsim_script.py -m stabledrive.navsim.train [options] overrides

The script (or, after ``-m``, the module) runs unchanged as ``__main__`` (``runpy``) with NAVSIM's
code from
``STABLEDRIVE_NAVSIM_SRC`` (or an installed ``navsim``). Where nuplan-devkit cannot be imported,
its names come from `nuplan_stand_in`, and NAVSIM's ``Scene`` builds no map API
(`nuplan_stand_in.replace_map_api`: the mini log has no nuPlan map). Nothing else is replaced.
"""

from __future__ import annotations

import importlib
import os
import runpy
import sys
from pathlib import Path
from typing import List


def main(argv: List[str]) -> None:
    if not argv or (argv[0] == "-m" and len(argv) < 2):
        raise SystemExit("usage: navsim_script.py SCRIPT|-m MODULE [ARGUMENT ...]")
    module = argv[1] if argv[0] == "-m" else None
    script, overrides = (argv[1], argv[2:]) if module is not None else (argv[0], argv[1:])
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: `helpers`
    source = os.environ.get("STABLEDRIVE_NAVSIM_SRC")
    if source is not None:
        sys.path.insert(0, source)
    try:
        importlib.import_module("nuplan.common.actor_state.state_representation")
    except ImportError:
        from helpers import nuplan_stand_in

        sys.modules.update(nuplan_stand_in.stand_in_modules())
        dataclasses = importlib.import_module("navsim.common.dataclasses")
        nuplan_stand_in.replace_map_api(dataclasses.Scene)
    sys.argv = [script, *overrides]
    if module is not None:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    else:
        runpy.run_path(script, run_name="__main__")


if __name__ == "__main__":
    main(sys.argv[1:])
