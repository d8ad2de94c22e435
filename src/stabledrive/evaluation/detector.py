"""Detections of a trained camera detector (a perception checkpoint) on a split, scored with the
devkit.

`predict_results` plays every scene of the split's image-bearing samples in time order, one
row, with the detector's `PerceptionState` carried from frame to frame (reset at each scene
start, as at training time), through the deterministic test-time image pipeline; it keeps the
``max_boxes`` most confident instances of the last decoder layer of each sample and writes them
in the official results format (`evaluation.detection.detections_to_results`).
`evaluate_checkpoint` does that for a perception checkpoint and scores the results with the
devkit's ``DetectionEval`` on exactly those samples (`evaluation.detection.evaluate_results`).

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

from stabledrive.checkpoint import load_checkpoint
from stabledrive.config import CameraInputConfig, DetectionLossConfig, StableDriveConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items
from stabledrive.data.nuscenes import load_nuscenes
from stabledrive.evaluation.detection import (DetectionReport, detections_to_results,
                                              evaluate_results, results_file,
                                              write_detection_report)
from stabledrive.models.loading import detector_from_checkpoint
from stabledrive.models.perception.detector import CameraDetector
from stabledrive.models.perception.instance_bank import decode_boxes
from stabledrive.outputs import make_folder
from stabledrive.training.perception.losses import DETECTION_TERMS, detection_loss
from stabledrive.training.perception.loop import camera_indices
from stabledrive.training.perception.matcher import HungarianMatcher

__all__ = ["DEFAULT_MAX_BOXES", "Predictions", "evaluate_checkpoint", "predict_results"]

#: Boxes kept per sample (SparseDrive's decoder keeps 300; the devkit allows 500).
DEFAULT_MAX_BOXES = 300


@dataclasses.dataclass(frozen=True)
class Predictions:
    """A detector played over a split.

    Attributes:
        results: official-format detections per sample token.
        loss: the mean over the samples of the detection loss: ``"total"`` (the weighted
            training objective) and every unweighted term of ``DETECTION_TERMS`` (each summed
            over decoder layers, as in training).
    """

    results: dict[str, list[dict[str, Any]]]
    loss: dict[str, float]


@torch.no_grad()
def predict_results(model: CameraDetector, cache: PlanningCache, indices: np.ndarray,
                    images: CameraInputConfig, loss_cfg: DetectionLossConfig,
                    device: str | torch.device = "cpu",
                    max_boxes: int = DEFAULT_MAX_BOXES) -> Predictions:
    """Official-format results of ``model`` on the samples ``indices`` (time-ordered) and its
    mean detection loss there (``loss_cfg``: the checkpoint's matching and loss weights)."""
    model.eval()
    dataset = CameraDataset(cache, images, train=False)
    matcher = HungarianMatcher(loss_cfg)
    scene_names = cache.arrays["scene_name"]
    state = model.initial_state(1, device)
    results: dict[str, list[dict[str, Any]]] = {}
    sums = dict.fromkeys(("total", *DETECTION_TERMS), 0.0)
    previous_scene = None
    for index in indices:
        cameras, targets = collate_camera_items([dataset[int(index)]])
        scene = str(scene_names[index])
        reset = torch.tensor([scene != previous_scene])
        previous_scene = scene
        cameras = cameras.to(device)
        output, state = model(dataclasses.replace(cameras, reset=reset.to(device)), state)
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
                                 for name, value in sums.items()})


def evaluate_checkpoint(checkpoint_path: str | Path, cache: PlanningCache | str | Path,
                        split: str, out_dir: str | Path, device: str = "cpu",
                        max_boxes: int = DEFAULT_MAX_BOXES
                        ) -> tuple[DetectionReport, dict[str, float]]:
    """Predict the split's image-bearing samples with a perception checkpoint, write
    ``DIR/detection_results.json`` and score it (``DIR/detection.md``, ``detection.json``,
    which also hold the mean detection loss there, ``"detection_loss"``). Returns the devkit
    report and that loss (`Predictions.loss`)."""
    checkpoint = load_checkpoint(checkpoint_path)
    if not isinstance(cache, PlanningCache):
        cache = PlanningCache.open(cache)
    model = detector_from_checkpoint(checkpoint).to(device)
    cfg = StableDriveConfig.from_dict(checkpoint["config"])
    indices = camera_indices(cache, split)
    predictions = predict_results(model, cache, indices, cfg.perception.images,
                                  cfg.perception.loss, device, max_boxes)
    out = make_folder(out_dir)
    path = results_file(predictions.results, out / "detection_results.json")
    tokens = [str(t) for t in cache.arrays["sample_token"][indices]]
    nusc = load_nuscenes(cache.manifest["dataroot"], cache.manifest["version"])
    with tempfile.TemporaryDirectory() as work:
        report = evaluate_results(nusc, path, tokens, work)
    write_detection_report(out, report, f"perception {split}",
                           {"results": str(path), "split": split,
                            "checkpoint": str(checkpoint_path),
                            "detection_loss": predictions.loss})
    return report, predictions.loss
