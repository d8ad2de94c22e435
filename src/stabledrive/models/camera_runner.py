"""The camera planner played online over cache samples with images, state carried per row.

``run_camera_sequential`` is ``runner.run_sequential`` for a ``CameraPlanner``: the same stream
schedule (``runner.stream_schedule``: each row plays one scene stream, a row starting a stream
gets the reset flag), and each row carries two states, the planner's ``MemoryState`` and the
perception's ``CameraState``. The reset decision is the same for both: the flag, or the
continuity rule (another scene, or a time step outside (0, ``data.max_continuity_gap_s``]),
which the memory (``history_validity``), the detector and the map head each apply to their own
state. The images come from the cache's dataroot through the deterministic test-time pipeline
(``data.camera_dataset.CameraDataset``); every sample must have all six cameras.

Besides the plans (``RunResult``) the run keeps, per sample, what the perception evaluation
needs: the ``max_boxes`` most confident boxes of the detector's final layer and the map head's
final-layer polylines, plus whether each head used its carried instances.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from stabledrive.config import CameraInputConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items
from stabledrive.data.nuscenes import DataError
from stabledrive.models.camera_planner import CameraPlanner, CameraPlanOutput
from stabledrive.models.perception.instance_bank import decode_boxes
from stabledrive.models.runner import (RunResult, ScaffoldRefine, _progress_bar,
                                       checked_indices, empty_result, put_rows, record_cycle,
                                       refined_positions, stream_schedule)

__all__ = ["CameraRunResult", "DEFAULT_MAX_BOXES", "run_camera_sequential",
           "samples_with_images"]

#: Boxes kept per sample (SparseDrive's decoder keeps 300; the devkit allows 500).
DEFAULT_MAX_BOXES = 300


@dataclass(frozen=True)
class CameraRunResult:
    """Per-sample outputs of a camera run, in the order of the given indices (N samples).

    Attributes:
        run: the planner's outputs (``RunResult``; ``history_valid`` is the memory's r_t).
        detection_valid: (N,) bool the detector used its carried instances.
        map_valid: (N,) bool the map head used its carried instances.
        box_center: (N, Q, 3) float64 [m] the Q most confident final-layer boxes, by
            descending score, in each sample's lidar frame (Q = min(max_boxes, anchors)).
        box_size: (N, Q, 3) float64 width, length, height [m].
        box_yaw: (N, Q) float64 [rad]; box_velocity: (N, Q, 2) float64 [m/s].
        box_label: (N, Q) int64 index into ``DETECTION_CLASSES``; box_score: (N, Q) float32.
        map_points: (N, M, Np, 2) float32 final-layer polylines [m], lidar frame.
        map_class_logits: (N, M, C) float32 their class logits (``perception.map.classes``).
    """

    run: RunResult
    detection_valid: NDArray[np.bool_]
    map_valid: NDArray[np.bool_]
    box_center: NDArray[np.float64]
    box_size: NDArray[np.float64]
    box_yaw: NDArray[np.float64]
    box_velocity: NDArray[np.float64]
    box_label: NDArray[np.int64]
    box_score: NDArray[np.float32]
    map_points: NDArray[np.float32]
    map_class_logits: NDArray[np.float32]


def samples_with_images(cache: PlanningCache, indices: NDArray[np.int64]) -> NDArray[np.bool_]:
    """(N,) whether each of the cache samples ``indices`` has all six camera images
    (all False for a cache built without camera fields)."""
    if "camera_present" not in cache.arrays:
        return np.zeros(len(indices), dtype=bool)
    return np.asarray(cache.arrays["camera_present"][indices]).all(axis=1)


def run_camera_sequential(planner: CameraPlanner, cache: PlanningCache,
                          indices: Sequence[int] | NDArray[np.int64], batch_rows: int = 8,
                          scaffold_refine: ScaffoldRefine | None = None,
                          device: torch.device | str = "cpu", progress: bool = True,
                          images: CameraInputConfig | None = None,
                          max_boxes: int = DEFAULT_MAX_BOXES,
                          dataset: Any = None) -> CameraRunResult:
    """Run the camera planner online over time-ordered samples with images.

    Args:
        planner: the camera planner (eval mode, ``torch.no_grad``; its mode restored after).
        cache: the planning cache (with camera fields) the indices refer to.
        indices: (N,) sample indices, time-ordered within each scene; all with six images.
        batch_rows, scaffold_refine, device, progress: as in ``run_sequential``.
        images: the image pipeline (default: the planner's ``perception.images``).
        max_boxes: boxes kept per sample for the detection evaluation.
        dataset: where the camera items come from (``dataset[index]`` -> ``CameraItem``);
            default ``CameraDataset(cache, images)``. A caller running several planners on
            the same frames passes one that keeps its decoded items.

    Returns:
        ``CameraRunResult`` in the order of ``indices``.

    Raises:
        DataError: the cache has no camera fields or a sample lacks an image.
    """
    cfg = planner.model_cfg
    idx = checked_indices(cache, indices, cfg, batch_rows)
    have = samples_with_images(cache, idx)
    if not have.all():
        missing = cache.arrays["sample_token"][idx[~have]]
        raise DataError(f"{cache.root}: {len(missing)} of the {len(idx)} samples to run have "
                        f"no complete set of six camera images (e.g. {missing[0]}); the camera "
                        f"planner needs them")
    if dataset is None:
        dataset = CameraDataset(cache, images or planner.perception_cfg.images, train=False)
    N = len(idx)
    Q = min(max_boxes, int(planner.detector.bank.anchors.shape[0]))
    M, Np = planner.map_head.anchors.shape[:2]
    C = len(planner.perception_cfg.map.classes)
    result = CameraRunResult(
        run=empty_result(cache, idx, cfg), detection_valid=np.zeros(N, bool),
        map_valid=np.zeros(N, bool), box_center=np.zeros((N, Q, 3)),
        box_size=np.zeros((N, Q, 3)), box_yaw=np.zeros((N, Q)), box_velocity=np.zeros((N, Q, 2)),
        box_label=np.zeros((N, Q), np.int64), box_score=np.zeros((N, Q), np.float32),
        map_points=np.zeros((N, M, Np, 2), np.float32),
        map_class_logits=np.zeros((N, M, C), np.float32))
    was_training = planner.training
    planner.to(device).eval()
    memory = planner.initial_memory(batch_rows, device=device)
    state = planner.initial_state(batch_rows, device=device)
    bar = _progress_bar(N, progress)
    try:
        with torch.no_grad():
            for rows, where, starting in stream_schedule(cache.arrays["scene_id"][idx],
                                                         batch_rows):
                batch, targets = cache.batch(idx[where], cfg.max_agents, cfg.max_polylines,
                                             reset=starting)
                cameras, _ = collate_camera_items([dataset[int(i)] for i in idx[where]])
                batch, command = batch.to(device), targets.command.to(device)
                row_index = torch.as_tensor(rows, device=device)
                output, new_memory, new_state = planner(
                    batch, cameras.to(device), state.select_rows(row_index),
                    memory.select_rows(row_index), command)
                memory = put_rows(memory, row_index, new_memory)
                state = state.put_rows(row_index, new_state)
                plan = output.plan
                positions, selected, mode = plan.positions, plan.selected, plan.selected_mode
                if scaffold_refine is not None:
                    # The perceived batch and the detection confidence, as the planner used.
                    scene = output.scene
                    positions = refined_positions(scaffold_refine, plan, scene.batch)
                    selected, mode = planner.planner.select(
                        positions, plan.logits, command, scene.batch, plan.agent_increments,
                        plan.agent_logits, scene.agent_confidence)
                record_cycle(result.run, where, plan, positions, selected, mode)
                _record_perception(result, where, output, Q)
                if bar is not None:
                    bar.update(len(rows))
    finally:
        if bar is not None:
            bar.close()
        planner.train(was_training)
    return result


def _record_perception(result: CameraRunResult, where: NDArray[np.int64],
                       output: CameraPlanOutput, count: int) -> None:
    """The perception part of one cycle into the rows ``where`` of ``result`` (in place)."""
    final = output.detections.final
    scores = final.scores  # (B, Q)
    keep = scores.topk(count, dim=1).indices  # (B, count), descending
    centre, size, yaw, velocity = (x.double() for x in decode_boxes(final.boxes))

    def take(values: torch.Tensor) -> NDArray:
        index = keep.reshape(keep.shape + (1,) * (values.dim() - 2))
        return values.gather(1, index.expand(keep.shape + values.shape[2:])).cpu().numpy()

    result.detection_valid[where] = output.detections.temporal_valid.cpu().numpy()
    result.map_valid[where] = output.map.temporal_valid.cpu().numpy()
    result.box_center[where] = take(centre)
    result.box_size[where] = take(size)
    result.box_yaw[where] = take(yaw)
    result.box_velocity[where] = take(velocity)
    result.box_label[where] = take(final.labels)
    result.box_score[where] = take(scores)
    result.map_points[where] = output.map.final.points.cpu().numpy()
    result.map_class_logits[where] = output.map.final.class_logits.cpu().numpy()
