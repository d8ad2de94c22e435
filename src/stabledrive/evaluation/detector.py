"""Detections of a trained camera detector (a perception checkpoint) on a split, scored with the
devkit.

`predict_results` plays every scene of the split's image-bearing samples in time order, one
row, with the detector's `PerceptionState` carried from frame to frame (reset at each scene
start, as at training time), through the deterministic test-time image pipeline; it keeps the
``max_boxes`` most confident instances of the last decoder layer of each sample and writes them
in the official results format (`evaluation.detection.detections_to_results`).
`evaluate_checkpoint` does that for a perception checkpoint and scores the results with the
devkit's ``DetectionEval`` on exactly those samples (`evaluation.detection.evaluate_results`).

A checkpoint with a map head (``map_head.*``: every perception-stage checkpoint since the map
head, and camera planners) is played as the whole front end (`CameraPerception`), so the same
cycles also give its online map, scored by Chamfer AP (`evaluation.perception.score_map`); one
without is played as the detector alone and its map is reported as not scored.

Beside the devkit metrics it reports the model's detection loss (`losses.detection_loss`, the
training objective with its weights) averaged over the same samples, played the same way: one
number that an untrained and a trained checkpoint can be compared on, free of the per-step
noise of a training log (which mixes frames, augmentations and learning-rate phases).
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stabledrive.checkpoint import CheckpointError, load_checkpoint
from stabledrive.config import CameraInputConfig, DetectionLossConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items
from stabledrive.data.nuscenes import load_nuscenes
from stabledrive.evaluation.detection import (DetectionReport, detections_to_results,
                                              evaluate_results, results_file,
                                              write_detection_report)
from stabledrive.evaluation.map_ap import MapAPResult, MapPolylines, map_predictions
from stabledrive.evaluation.map_protocol import map_evaluation
from stabledrive.evaluation.perception import map_block, score_map, write_map_report
from stabledrive.models.loading import (checkpoint_config, detector_from_checkpoint,
                                        front_end_tensors, perception_from_checkpoint)
from stabledrive.models.perception.detector import CameraDetector
from stabledrive.models.perception.front_end import CameraPerception
from stabledrive.models.perception.instance_bank import decode_boxes
from stabledrive.outputs import make_folder
from stabledrive.training.perception.losses import DETECTION_TERMS, detection_loss
from stabledrive.training.perception.loop import camera_indices
from stabledrive.training.perception.matcher import HungarianMatcher

__all__ = ["DEFAULT_MAX_BOXES", "NO_MAP_HEAD", "PerceptionScores", "Predictions",
           "evaluate_checkpoint", "has_map_head", "predict_results"]

#: Boxes kept per sample (SparseDrive's decoder keeps 300; the devkit allows 500).
DEFAULT_MAX_BOXES = 300
#: What the reports say of the map of a checkpoint without a map head.
NO_MAP_HEAD = ("not scored: the checkpoint has no map head (no map_head.* tensors; written "
               "before the map head existed)")


@dataclasses.dataclass(frozen=True)
class Predictions:
    """A detector played over a split.

    Attributes:
        results: official-format detections per sample token.
        loss: the mean over the samples of the detection loss: ``"total"`` (the weighted
            training objective) and every unweighted term of ``DETECTION_TERMS`` (each summed
            over decoder layers, as in training).
        map: the map head's final-layer polylines per sample (`map_predictions`, the samples'
            order), or None for a model without a map head (a `CameraDetector`).
    """

    results: dict[str, list[dict[str, Any]]]
    loss: dict[str, float]
    map: list[MapPolylines] | None = None


@dataclasses.dataclass(frozen=True)
class PerceptionScores:
    """A checkpoint's front end scored on a split (`evaluate_checkpoint`).

    Attributes:
        detection: the devkit's detection report.
        loss: the mean detection loss (`Predictions.loss`).
        map: the map AP, or None when the checkpoint has no map head (`NO_MAP_HEAD`).
    """

    detection: DetectionReport
    loss: dict[str, float]
    map: MapAPResult | None


@torch.no_grad()
def predict_results(model: CameraDetector | CameraPerception, cache: PlanningCache,
                    indices: np.ndarray, images: CameraInputConfig,
                    loss_cfg: DetectionLossConfig, device: str | torch.device = "cpu",
                    max_boxes: int = DEFAULT_MAX_BOXES) -> Predictions:
    """Official-format results of ``model`` on the samples ``indices`` (time-ordered) and its
    mean detection loss there (``loss_cfg``: the checkpoint's matching and loss weights); a
    `CameraPerception` also gives its map polylines (`Predictions.map`)."""
    model.eval()
    dataset = CameraDataset(cache, images, train=False)
    matcher = HungarianMatcher(loss_cfg)
    scene_names = cache.arrays["scene_name"]
    state: Any = model.initial_state(1, device)
    results: dict[str, list[dict[str, Any]]] = {}
    polylines: list[MapPolylines] | None = [] if isinstance(model, CameraPerception) else None
    sums = dict.fromkeys(("total", *DETECTION_TERMS), 0.0)
    previous_scene = None
    for index in indices:
        cameras, targets = collate_camera_items([dataset[int(index)]])
        scene = str(scene_names[index])
        reset = torch.tensor([scene != previous_scene])
        previous_scene = scene
        cameras = dataclasses.replace(cameras.to(device), reset=reset.to(device))
        if isinstance(model, CameraPerception):
            cycle = model.perceive(cameras, state)
            output, state = cycle.detections, cycle.state
            assert polylines is not None
            polylines.extend(map_predictions(cycle.map.final.points.cpu().numpy(),
                                             cycle.map.final.class_logits.cpu().numpy()))
        else:
            output, state = model(cameras, state)
        losses = detection_loss(output, targets.to(device), matcher, loss_cfg)
        sums["total"] += float(losses.total)
        for name in DETECTION_TERMS:
            sums[name] += float(losses.terms[name])
        final = output.final
        scores = final.scores[0]
        keep = scores.topk(min(max_boxes, scores.numel())).indices
        centre, size, yaw, velocity = (x[0, keep].double().cpu().numpy()
                                       for x in decode_boxes(final.boxes))
        results.update(detections_to_results(
            list(cameras.sample_tokens), cameras.lidar2global.cpu().numpy(), centre[None],
            size[None], yaw[None], velocity[None], final.labels[0, keep].cpu().numpy()[None],
            scores[keep].cpu().numpy()[None], np.ones((1, len(keep)), dtype=bool)))
    return Predictions(results, {name: value / max(1, len(indices))
                                 for name, value in sums.items()}, polylines)


def has_map_head(checkpoint: dict[str, Any]) -> bool:
    """Whether a loaded camera checkpoint holds map head tensors (``map_head.*``)."""
    return any(name.startswith("map_head.") for name in front_end_tensors(checkpoint))


def evaluate_checkpoint(checkpoint_path: str | Path, cache: PlanningCache | str | Path,
                        split: str, out_dir: str | Path, device: str = "cpu",
                        max_boxes: int = DEFAULT_MAX_BOXES, name: str | None = None,
                        ckpt: dict[str, Any] | None = None) -> PerceptionScores:
    """Play a camera checkpoint's front end over the split's image-bearing samples and score
    it: detections -> ``DIR/detection_results.json``, ``detection.md`` / ``detection.json``
    (with the mean detection loss, ``"detection_loss"``, and the map's summary, ``"map"``);
    with a map head also its map -> ``DIR/map.md`` / ``map.json`` (module docstring).

    Args:
        checkpoint_path: the checkpoint file (reports and messages name it).
        cache: an open planning cache or its root.
        split: a cache split, ``all`` or scene names.
        out_dir: where the reports go.
        device: where the model runs.
        max_boxes: detections kept per sample.
        name: the run's name in the reports (default ``perception SPLIT``).
        ckpt: the checkpoint already loaded (its file is then not read again).
    """
    checkpoint = load_checkpoint(checkpoint_path) if ckpt is None else ckpt
    if not isinstance(cache, PlanningCache):
        cache = PlanningCache.open(cache)
    cfg = checkpoint_config(checkpoint_path, checkpoint)  # a bad config: named by its file
    with_map = has_map_head(checkpoint)
    try:
        model = (perception_from_checkpoint(checkpoint, with_heatmap=False) if with_map
                 else detector_from_checkpoint(checkpoint)).to(device)
    except CheckpointError as error:
        raise CheckpointError(f"{checkpoint_path}: {error}") from None
    indices = camera_indices(cache, split)
    predictions = predict_results(model, cache, indices, cfg.perception.images,
                                  cfg.perception.loss, device, max_boxes)
    out = make_folder(out_dir)
    name = name or f"perception {split}"
    path = results_file(predictions.results, out / "detection_results.json")
    tokens = [str(t) for t in cache.arrays["sample_token"][indices]]
    meta: dict[str, Any] = {"split": split, "checkpoint": str(checkpoint_path)}
    map_ap = None
    map_summary: Any = NO_MAP_HEAD
    if predictions.map is not None:
        map_ap = score_map(cache, indices, predictions.map, cfg.perception.map)
        evaluation = map_evaluation(cfg.perception.map)
        write_map_report(out, map_ap, name, tokens, meta, evaluation)
        map_summary = {**{k: v for k, v in map_block(map_ap, len(tokens), evaluation).items()
                          if k != "num_samples"}, "report": "map.json"}
    nusc = load_nuscenes(cache.manifest["dataroot"], cache.manifest["version"])
    with tempfile.TemporaryDirectory() as work:
        report = evaluate_results(nusc, path, tokens, work)
    write_detection_report(out, report, name,
                           {"results": str(path), **meta,
                            "detection_loss": predictions.loss, "map": map_summary})
    return PerceptionScores(report, predictions.loss, map_ap)
