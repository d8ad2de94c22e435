"""Load a stabledrive checkpoint as a deployable planner and run it over cache samples.

The deployed planner is rebuilt from the checkpoint's saved config and loaded ``strict=True``.
Only the T1-on variant (``scaffold_on``) imports the training-only scaffold.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch
from numpy.typing import NDArray

from stabledrive.checkpoint import load_checkpoint
from stabledrive.config import StableDriveConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.models.planner import Planner
from stabledrive.models.runner import RunResult, run_sequential
from stabledrive.types import PlanOutput, SceneBatch


def load_planner(checkpoint: str | Path | dict, map_location: str = "cpu"
                 ) -> tuple[Planner, StableDriveConfig, dict]:
    """The planner of a checkpoint (path or loaded dict), its config and the checkpoint."""
    ckpt = load_checkpoint(checkpoint, map_location) if not isinstance(checkpoint, dict) \
        else checkpoint
    if "config" not in ckpt or "planner" not in ckpt:
        raise ValueError(f"{checkpoint}: not a stabledrive checkpoint with a config and planner "
                         "weights")
    cfg = StableDriveConfig.from_dict(ckpt["config"])
    planner = Planner.from_state_dict(cfg.model, ckpt["planner"])
    planner.eval()
    return planner, cfg, ckpt


def scaffold_refiner(ckpt: dict, cfg: StableDriveConfig
                     ) -> tuple[torch.nn.Module, Callable[[PlanOutput, SceneBatch], torch.Tensor]]:
    """The MSTS scaffold of a T1 checkpoint and the refine callable of the T1-on variant."""
    if not ckpt.get("scaffold"):
        raise ValueError("this checkpoint has no scaffold tensors (T1-on needs an msts "
                         "checkpoint before retirement)")
    from stabledrive.training.scaffold import MotionStageScaffold

    scaffold = MotionStageScaffold(cfg.scaffold, cfg.model.horizon_steps)
    scaffold.load_state_dict(ckpt["scaffold"], strict=True)
    scaffold.eval()

    def refine(output: PlanOutput, batch: SceneBatch) -> torch.Tensor:
        return scaffold(output.queries, output.increments, output.previous_queries,
                        output.history_valid).increments

    return scaffold, refine


def run_checkpoint(cache: PlanningCache, run_indices: NDArray[np.int64],
                   checkpoint: str | Path | dict, scaffold_on: bool = False,
                   device: str = "cpu", progress: bool = True) -> RunResult:
    """Sequential inference of a checkpoint over ``run_indices`` (time-ordered)."""
    planner, cfg, ckpt = load_planner(checkpoint)
    refine = scaffold_refiner(ckpt, cfg)[1] if scaffold_on else None
    return run_sequential(planner, cache, run_indices, scaffold_refine=refine, device=device,
                          progress=progress)


def plans_from_checkpoint(cache: PlanningCache, run_indices: NDArray[np.int64],
                          eval_indices: NDArray[np.int64], checkpoint: str | Path,
                          scaffold_on: bool = False, progress: bool = True
                          ) -> NDArray[np.float64]:
    """Selected plans (N, T, 2) of ``eval_indices`` after running over all ``run_indices``."""
    result = run_checkpoint(cache, run_indices, checkpoint, scaffold_on, progress=progress)
    position = {int(i): k for k, i in enumerate(result.indices)}
    missing = [int(i) for i in eval_indices if int(i) not in position]
    if missing:
        raise ValueError(f"{len(missing)} evaluated samples were not run, e.g. {missing[:5]}")
    return result.plans[[position[int(i)] for i in eval_indices]]
