"""The MSTS stage's first losses pinned: a faster scaffold step must keep them.

``GOLDEN`` holds the logged values of the first 3 steps of a tiny ``msts`` run (the base 4 steps,
then the SMM initialisation with 0 steps, then 3 MSTS steps; ``TINY`` sizes, batch 4, seed 0,
one thread) as computed by the code *before* the scaffold's training step was made cheaper:
main at commit c5a79e1, by this file's ``first_msts_steps`` run as a script there::

    cd /work/baseline && PYTHONPATH=src OMP_NUM_THREADS=1 \\
        python /path/to/tests/training/test_training_msts_golden.py

The optimised step refines only the GT-command branch, which is all the loss reads; its GEMMs
then have other shapes, so equality is to rounding (relative 1e-6), not bit for bit (see
tests/conftest.py). Values stay equal across machines of one kind only to that tolerance too.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from stabledrive.config import MINI_CPU
from stabledrive.training.run import config_for_stage, train
from stabledrive.training.step_log import read_log

TINY = ["model.d_model=32", "scaffold.d_model=32", "model.num_heads=2", "model.num_blocks=1",
        "model.max_agents=16", "model.mamba.d_state=8", "scaffold.mamba.d_state=8",
        "train.batch_size=4", "train.segments_per_scene=2", "optim.warmup_steps=2"]
#: Logged columns pinned: the objective, every unweighted term and the gradient norm.
COLUMNS = ("loss", "base", "plan_cls", "plan_reg", "agent_reg", "agent_cls", "phase", "far",
           "long", "long_y", "long_vy", "long_ay", "grad_norm")
STEPS = 3

#: Column -> values of steps 1..3, from main c5a79e1 (module docstring).
GOLDEN: dict[str, list[float]] = {
    "loss": [3.250647783279419, 2.0070650577545166, 1.6895254850387573],
    "base": [1.9024007320404053, 1.281601905822754, 1.0219027996063232],
    "plan_cls": [0.28300440311431885, 0.28353098034858704, 0.27204304933547974],
    "plan_reg": [1.0420434474945068, 0.6843960881233215, 0.6029950976371765],
    "agent_reg": [3.15268611907959, 1.8116618394851685, 0.9757871627807617],
    "agent_cls": [0.44158935546875, 0.4655397832393646, 0.4386439919471741],
    "phase": [1.4188913106918335, 1.495232105255127, 1.4176292419433594],
    "far": [8.763741493225098, 5.0715651512146, 4.362560272216797],
    "long": [4.009282112121582, 1.4354499578475952, 1.6048518419265747],
    "long_y": [6.085487365722656, 1.6740258932113647, 1.8853129148483276],
    "long_vy": [2.2201597690582275, 1.0385819673538208, 1.1855720281600952],
    "long_ay": [1.5024527311325073, 1.4343119859695435, 1.5326189994812012],
    "grad_norm": [1.7243754863739014, 1.5794813632965088, 1.399781584739685],
}


def first_msts_steps(cache, root: Path) -> dict[str, list[float]]:
    """Train base (4 steps) -> smm-init (0) -> msts (``STEPS``) under ``root``; the msts log."""
    torch.set_num_threads(1)

    def stage(name: str, steps: int, init: Path | None) -> Path:
        cfg = config_for_stage(MINI_CPU, name, [*TINY, f"train.steps={steps}"])
        train(cfg, name, cache, root / name, init=init, show_progress=False)
        return root / name / "checkpoint.pt"

    smm_init = stage("smm-init", 0, stage("base", 4, None))
    stage("msts", STEPS, smm_init)
    log = read_log(root / "msts" / "train_log.csv")
    return {name: [float(v) for v in log[name]] for name in COLUMNS}


def test_first_msts_losses_equal_the_pinned_values(mini_cache, tmp_path) -> None:
    values = first_msts_steps(mini_cache, tmp_path)
    for name in COLUMNS:
        np.testing.assert_allclose(values[name], GOLDEN[name], rtol=1e-6, atol=0,
                                   err_msg=f"MSTS column {name!r} of steps 1..{STEPS} moved "
                                           "away from the values of main c5a79e1")


if __name__ == "__main__":  # print GOLDEN from the code on PYTHONPATH (module docstring)
    from stabledrive.data.cache import PlanningCache, build_cache
    from stabledrive.data.nuscenes import dataroot_from_env

    with tempfile.TemporaryDirectory() as folder:
        cache_root = build_cache(dataroot_from_env(sys.argv[1] if len(sys.argv) > 1 else None),
                                 "v1.0-mini", Path(folder) / "cache", show_progress=False)
        print(json.dumps(first_msts_steps(PlanningCache.open(cache_root), Path(folder)),
                         indent=1))
