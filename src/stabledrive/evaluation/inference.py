"""Load a stabledrive checkpoint as a deployable planner and run it over cache samples.

The deployed planner is rebuilt from the checkpoint's saved config and loaded ``strict=True``.
Only the T1-on variant (``scaffold_on``) imports the training-only scaffold.

A checkpoint is an oracle planner's (``model.perception=oracle``: ``Planner`` tensors,
``anchors``, ``encoder.*``, ...) or a camera planner's (``camera``: the ``CameraPlanner``
state dict, ``backbone.*``, ``detector.*``, ``map_head.*``, ``ego_instance.*``, ``planner.*``).
``checkpoint_perception`` reads which, and refuses a checkpoint whose config and weights
disagree; ``load_planner`` / ``load_camera_planner`` refuse the other kind with one line naming
the checkpoint. ``run_checkpoint`` runs either (the camera planner on samples with images).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import torch
from numpy.typing import NDArray

from stabledrive.checkpoint import CheckpointError, check_state_dict_fits, load_checkpoint
from stabledrive.config import Perception, StableDriveConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.models.planner import Planner
from stabledrive.models.runner import RunResult, run_sequential
from stabledrive.types import PlanOutput, SceneBatch

if TYPE_CHECKING:  # the camera front end needs torchvision, an optional extra
    from stabledrive.models.camera_planner import CameraPlanner
    from stabledrive.models.camera_runner import CameraRunResult

#: State-dict names that only a camera planner has (its perception parts).
CAMERA_PREFIXES = ("backbone.", "detector.", "map_head.", "ego_instance.")


def _opened(checkpoint: str | Path | dict, map_location: str = "cpu") -> dict:
    ckpt = load_checkpoint(checkpoint, map_location) if not isinstance(checkpoint, dict) \
        else checkpoint
    if "config" not in ckpt or "planner" not in ckpt:
        raise ValueError(f"{_name(checkpoint)}: not a stabledrive checkpoint with a config and "
                         "planner weights")
    return ckpt


def _name(checkpoint: str | Path | dict) -> str:
    return "checkpoint" if isinstance(checkpoint, dict) else f"checkpoint {checkpoint}"


def checkpoint_perception(checkpoint: str | Path | dict, ckpt: dict | None = None
                          ) -> Perception:
    """``oracle`` or ``camera``: which planner a checkpoint holds (``ckpt``: it, loaded).

    Raises:
        CheckpointError: its config's ``model.perception`` and its weights disagree.
    """
    ckpt = _opened(checkpoint) if ckpt is None else ckpt
    cfg = StableDriveConfig.from_dict(ckpt["config"])
    camera_weights = any(name.startswith(CAMERA_PREFIXES) for name in ckpt["planner"])
    said = cfg.model.perception
    if said == Perception.CAMERA and not camera_weights:
        raise CheckpointError(f"{_name(checkpoint)}: its config says model.perception=camera "
                              "but its weights are an oracle planner's (no backbone.* / "
                              "detector.* / map_head.* tensors)")
    if said == Perception.ORACLE and camera_weights:
        raise CheckpointError(f"{_name(checkpoint)}: its config says model.perception=oracle "
                              "but its weights are a camera planner's (backbone.* / "
                              "detector.* / map_head.* tensors); a camera checkpoint is "
                              "evaluated with its own config, model.perception=camera")
    return said


def load_planner(checkpoint: str | Path | dict, map_location: str = "cpu"
                 ) -> tuple[Planner, StableDriveConfig, dict]:
    """The oracle planner of a checkpoint (path or loaded dict), its config and the checkpoint.

    Raises:
        CheckpointError: it is a camera checkpoint (``load_camera_planner``), or inconsistent.
    """
    ckpt = _opened(checkpoint, map_location)
    if checkpoint_perception(checkpoint, ckpt) == Perception.CAMERA:
        raise CheckpointError(f"{_name(checkpoint)} is a camera planner (model.perception="
                              "camera); this path runs oracle planners only")
    cfg = StableDriveConfig.from_dict(ckpt["config"])
    planner = Planner.from_state_dict(cfg.model, ckpt["planner"])
    planner.eval()
    return planner, cfg, ckpt


def camera_planner_from_state_dict(cfg: StableDriveConfig, state_dict: dict,
                                   source: str = "camera planner state dict") -> CameraPlanner:
    """A ``CameraPlanner`` of ``cfg`` with the anchors and weights of ``state_dict``
    (``strict=True``; no backbone weights are fetched).

    Raises:
        CheckpointError: the tensors do not fit the planner of ``cfg`` (one line naming
            ``source``: `check_state_dict_fits`).
    """
    from stabledrive.models.camera_planner import CameraPlanner

    anchors = {}
    for key in ("planner.anchors", "detector.bank.anchors", "map_head.anchors"):
        if key not in state_dict:
            raise CheckpointError(f"{source}: no {key!r} entry")
        anchors[key] = state_dict[key]
    planner = CameraPlanner(cfg.model, cfg.perception, anchors["planner.anchors"],
                            anchors["detector.bank.anchors"], anchors["map_head.anchors"],
                            max_gap_s=cfg.data.max_continuity_gap_s,
                            load_backbone_weights=False)
    check_state_dict_fits(planner.state_dict(), state_dict, source)
    planner.load_state_dict(state_dict, strict=True)
    return planner


def load_camera_planner(checkpoint: str | Path | dict, map_location: str = "cpu"
                        ) -> tuple[CameraPlanner, StableDriveConfig, dict]:
    """The camera planner of a checkpoint, its config and the checkpoint.

    Raises:
        CheckpointError: it is an oracle checkpoint, or inconsistent.
    """
    ckpt = _opened(checkpoint, map_location)
    if checkpoint_perception(checkpoint, ckpt) != Perception.CAMERA:
        raise CheckpointError(f"{_name(checkpoint)} is an oracle planner (model.perception="
                              "oracle, no camera front end); the camera path needs a camera "
                              "checkpoint (train with --set model.perception=camera)")
    cfg = StableDriveConfig.from_dict(ckpt["config"])
    planner = camera_planner_from_state_dict(cfg, ckpt["planner"], _name(checkpoint))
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
    """Sequential inference of a checkpoint over ``run_indices`` (time-ordered), an oracle or a
    camera planner (the camera one needs images for every sample: ``camera_run_indices``)."""
    ckpt = _opened(checkpoint)
    if checkpoint_perception(checkpoint, ckpt) == Perception.CAMERA:
        return run_camera_checkpoint(cache, run_indices, ckpt, scaffold_on, device,
                                     progress).run
    planner, cfg, _ = load_planner(ckpt)
    refine = scaffold_refiner(ckpt, cfg)[1] if scaffold_on else None
    return run_sequential(planner, cache, run_indices, scaffold_refine=refine, device=device,
                          progress=progress)


def camera_run_indices(cache: PlanningCache, frames: NDArray[np.int64],
                       checkpoint: str | Path | dict) -> NDArray[np.int64]:
    """The frames (time-ordered) a camera checkpoint runs on: those with all six images.

    Raises:
        CheckpointError: the cache has no camera fields, or none of the frames has images
            (one line naming the checkpoint and what is missing).
    """
    from stabledrive.models.camera_runner import samples_with_images

    if "camera_present" not in cache.arrays:
        raise CheckpointError(f"{_name(checkpoint)} is a camera planner, but cache "
                              f"{cache.root} has no camera fields (built without images); "
                              "rebuild it with `stabledrive data build`")
    have = samples_with_images(cache, frames)
    if not have.any():
        raise CheckpointError(f"{_name(checkpoint)} is a camera planner, but none of the "
                              f"{len(frames)} samples to evaluate has all six camera images "
                              f"(cache {cache.root} has "
                              f"{int(cache.arrays['camera_present'].all(axis=1).sum())} such "
                              "samples)")
    return frames[have]


def run_camera_checkpoint(cache: PlanningCache, run_indices: NDArray[np.int64],
                          checkpoint: str | Path | dict, scaffold_on: bool = False,
                          device: str = "cpu", progress: bool = True, dataset: Any = None
                          ) -> CameraRunResult:
    """Sequential inference of a camera checkpoint over ``run_indices`` (all with images);
    ``dataset``: the camera items, as in ``run_camera_sequential``."""
    from stabledrive.models.camera_runner import run_camera_sequential

    planner, cfg, ckpt = load_camera_planner(checkpoint)
    refine = scaffold_refiner(ckpt, cfg)[1] if scaffold_on else None
    return run_camera_sequential(planner, cache, run_indices, scaffold_refine=refine,
                                 device=device, progress=progress, dataset=dataset)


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
