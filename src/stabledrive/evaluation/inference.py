"""Run a stabledrive checkpoint over cache samples: one path for oracle and camera planners.

The planner is built by ``models.loading.load_planner`` (from the checkpoint's saved config,
``strict=True``) and played by ``models.runner.run_sequential``; the camera planner runs on the
samples with all six images (``camera_run_indices``) and its run keeps the perception outputs.
Only the T1-on variant (``scaffold_on``) imports the training-only scaffold.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from numpy.typing import NDArray

from stabledrive.checkpoint import CheckpointError
from stabledrive.config import StableDriveConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.models.loading import checkpoint_label, load_planner
from stabledrive.models.runner import RunResult, run_sequential, samples_with_images
from stabledrive.types import PlanOutput, SceneBatch

__all__ = ["camera_run_indices", "plans_from_checkpoint", "plans_of_run", "run_checkpoint",
           "scaffold_refiner"]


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
                   device: str = "cpu", progress: bool = True, camera_items: Any = None,
                   ckpt: dict | None = None) -> RunResult:
    """Sequential inference of a checkpoint over ``run_indices`` (time-ordered), an oracle or a
    camera planner (the camera one needs images for every sample: ``camera_run_indices``; its
    result carries the perception outputs; ``camera_items`` as in ``run_sequential``; ``ckpt``:
    ``checkpoint`` already loaded, as in ``load_planner``)."""
    planner, cfg, ckpt = load_planner(checkpoint, ckpt=ckpt)
    refine = scaffold_refiner(ckpt, cfg)[1] if scaffold_on else None
    return run_sequential(planner, cache, run_indices, scaffold_refine=refine, device=device,
                          progress=progress, camera_items=camera_items)


def camera_run_indices(cache: PlanningCache, frames: NDArray[np.int64],
                       checkpoint: str | Path | dict) -> NDArray[np.int64]:
    """The frames (time-ordered) a camera checkpoint runs on: those with all six images.

    Raises:
        CheckpointError: the cache has no camera fields, or none of the frames has images
            (one line naming the checkpoint and what is missing).
    """
    label = checkpoint_label(checkpoint)
    if "camera_present" not in cache.arrays:
        raise CheckpointError(f"{label} is a camera planner, but cache {cache.root} has no "
                              "camera fields (built without images); rebuild it with "
                              "`stabledrive data build`")
    have = samples_with_images(cache, frames)
    if not have.any():
        raise CheckpointError(f"{label} is a camera planner, but none of the {len(frames)} "
                              f"samples to evaluate has all six camera images (cache "
                              f"{cache.root} has "
                              f"{int(cache.arrays['camera_present'].all(axis=1).sum())} such "
                              "samples)")
    return frames[have]


def plans_of_run(result: RunResult, eval_indices: NDArray[np.int64]) -> NDArray[np.float64]:
    """Selected plans (N, T, 2) of ``eval_indices`` from a run over (a superset of) them."""
    position = {int(i): k for k, i in enumerate(result.indices)}
    missing = [int(i) for i in eval_indices if int(i) not in position]
    if missing:
        raise ValueError(f"{len(missing)} evaluated samples were not run, e.g. {missing[:5]}")
    return result.plans[[position[int(i)] for i in eval_indices]]


def plans_from_checkpoint(cache: PlanningCache, run_indices: NDArray[np.int64],
                          eval_indices: NDArray[np.int64], checkpoint: str | Path,
                          scaffold_on: bool = False, progress: bool = True
                          ) -> NDArray[np.float64]:
    """Selected plans (N, T, 2) of ``eval_indices`` after running over all ``run_indices``."""
    result = run_checkpoint(cache, run_indices, checkpoint, scaffold_on, progress=progress)
    return plans_of_run(result, eval_indices)
