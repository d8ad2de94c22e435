"""Perception metrics of a camera planner's sequential run: detection mAP / NDS and map AP.

Both are computed on the samples the camera run played (the split's samples with all six
camera images), from what the run recorded per sample (``RunResult.perception``), so they describe
the same cycles the plans came from, with the perception state carried as at deployment:

* detection: the run's ``max_boxes`` most confident final-layer boxes per sample, in the
  official results format (``detection_results.json``), scored by the devkit's
  ``DetectionEval`` (``evaluation.detection.evaluate_results``) -> ``detection.md``/``.json``;
* map: the final layer's polylines decoded as SparseDrive does (``map_ap.map_predictions``)
  against the map GT of the cache's ``MapSource`` (``data.map_expansion.map_source_for_cache``:
  the map expansion where present, else the bundled lane polylines), i.e. every polyline of a
  head class clipped to the head's ROI in the sample's lidar frame
  (``data.map_targets.clipped_pieces``), then per the head's ``evaluation_protocol``
  (``evaluation.map_protocol``): ``bundled`` drops pieces shorter than 1 m (as the training
  targets), ``upstream`` keeps them and simplifies each by 0.2 m and evaluates upstream's
  classes where the head has them; kept at full resolution (resampled to the AP's 200 points,
  not to the head's N) -> Chamfer AP at 0.5 / 1.0 / 1.5 m (``evaluation.map_ap``) ->
  ``map.md`` / ``map.json``.

``evaluate_camera_perception`` writes those files (each through a temporary file and a rename)
and returns the summary block that ``metrics.json`` carries under ``perception`` (and
``metrics.md`` shows, ``reports.perception_markdown``).
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabledrive.config import MapHeadConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.map_targets import (ScenePolylines, clipped_pieces, resample_polyline,
                                          scene_polylines)
from stabledrive.data.maps import MapSource
from stabledrive.evaluation.detection import (DetectionReport, detections_to_results,
                                              evaluate_results, results_file,
                                              write_detection_report)
from stabledrive.evaluation.map_ap import (INTERP_POINTS, MapAPResult, MapPolylines,
                                           map_average_precision, map_predictions)
from stabledrive.evaluation.map_protocol import MapEvaluation, map_evaluation, simplify_pieces
from stabledrive.models.perception_record import PerceptionRecord
from stabledrive.models.runner import RunResult
from stabledrive.outputs import make_folder, write_text

__all__ = ["evaluate_camera_perception", "map_block", "map_ground_truth", "map_markdown",
           "score_map", "write_map_report"]


def map_ground_truth(cache: PlanningCache, indices: Sequence[int] | NDArray[np.int64],
                     source: MapSource, head: MapHeadConfig) -> list[MapPolylines]:
    """The map GT of the cache samples ``indices`` for the AP, under ``head``'s
    ``evaluation_protocol`` (module docstring), labelled by the evaluated classes
    (``map_evaluation(head).class_names``)."""
    evaluation = map_evaluation(head)
    scenes: dict[str, ScenePolylines] = {}
    out = []
    for index in np.asarray(indices, dtype=np.int64):
        scene = str(cache.arrays["scene_name"][index])
        if scene not in scenes:
            scenes[scene] = scene_polylines(source, scene)
        pieces, labels = ([], []) if not scenes[scene].lines else clipped_pieces(
            scenes[scene], cache.arrays["lidar2global"][index], head.classes, head.roi_m,
            evaluation.min_length_m)
        if evaluation.simplify_m is not None:
            pieces = simplify_pieces(pieces, evaluation.simplify_m)
        points = (np.stack([resample_polyline(p, INTERP_POINTS) for p in pieces]) if pieces
                  else np.zeros((0, INTERP_POINTS, 2)))
        out.append(evaluation.relabel(
            MapPolylines.ground_truth(points, np.asarray(labels, dtype=np.int64))))
    return out


def _detection(cache: PlanningCache, run: RunResult, out: Path, name: str,
               nusc: Any = None) -> DetectionReport:
    from stabledrive.data.nuscenes import load_nuscenes

    idx = run.indices
    tokens = [str(t) for t in run.sample_tokens]
    boxes = _perceived(run)
    Q = boxes.box_score.shape[1]
    results = detections_to_results(tokens, cache.arrays["lidar2global"][idx], boxes.box_center,
                                    boxes.box_size, boxes.box_yaw, boxes.box_velocity,
                                    boxes.box_label, boxes.box_score,
                                    np.ones((len(idx), Q), dtype=bool))
    path = results_file(results, out / "detection_results.json")
    if nusc is None:
        nusc = load_nuscenes(cache.manifest["dataroot"], cache.manifest["version"])
    with tempfile.TemporaryDirectory() as work:
        report = evaluate_results(nusc, path, tokens, work)
    write_detection_report(out, report, name, {"results": str(path)})
    return report


def map_markdown(result: MapAPResult, name: str, num_samples: int,
                 evaluation: MapEvaluation | None = None) -> str:
    """Per-class AP at each threshold and the mAP as Markdown (with ``evaluation``: which GT
    protocol and classes)."""
    taus = [f"{t:g}" for t in result.thresholds_m]
    gt = ""
    if evaluation is not None:
        simplified = (f"simplified by {evaluation.simplify_m:g} m" if evaluation.simplify_m
                      else "not simplified")
        length = (f"pieces shorter than {evaluation.min_length_m:g} m dropped"
                  if evaluation.min_length_m > 0 else "no length filter")
        gt = (f" GT protocol `{evaluation.protocol}`: {length}, {simplified}; "
              f"{evaluation.classes_label}.")
    lines = [f"# Online map: {name}", "",
             f"Map AP by Chamfer distance (MapTR / SparseDrive protocol: thresholds "
             f"{', '.join(taus)} m, 200-point resampling) on the {num_samples} samples with all "
             f"six camera images. A class without GT polylines has no AP (n/a) and is left out "
             f"of the mean.{gt}", "", f"**mAP {result.mean_ap:.4f}**", "",
             "| class | " + " | ".join(f"AP@{t}" for t in taus) + " | AP | GT | predictions |",
             "|---|" + "---|" * (len(taus) + 3)]
    for c, cls in enumerate(result.class_names):
        cells = [("n/a" if np.isnan(v) else f"{v:.4f}") for v in result.ap[c]]
        mean = result.class_ap[c]
        lines.append(f"| {cls} | " + " | ".join(cells) + f" | "
                     f"{'n/a' if np.isnan(mean) else f'{mean:.4f}'} | {result.num_gt[c]} | "
                     f"{result.num_predictions[c]} |")
    return "\n".join(lines) + "\n"


def score_map(cache: PlanningCache, indices: Sequence[int] | NDArray[np.int64],
              predictions: Sequence[MapPolylines], head: MapHeadConfig,
              source: MapSource | None = None) -> MapAPResult:
    """Chamfer AP of map ``predictions`` (one per sample of ``indices``, `map_predictions`)
    against the map GT of those samples (``source``: default the cache's,
    ``map_source_for_cache``)."""
    if source is None:
        from stabledrive.data.map_expansion import map_source_for_cache

        source = map_source_for_cache(cache)
    evaluation = map_evaluation(head)
    ground_truth = map_ground_truth(cache, indices, source, head)
    return map_average_precision([evaluation.relabel(p) for p in predictions], ground_truth,
                                 evaluation.class_names)


def map_block(result: MapAPResult, num_samples: int,
              evaluation: MapEvaluation | None = None) -> dict[str, Any]:
    """The JSON block of a map AP result: protocol (with ``evaluation``: the GT protocol and
    the evaluated classes), mAP, per-class AP at every threshold with GT and prediction counts,
    and the number of samples."""
    gt = ({} if evaluation is None else
          {"gt_protocol": evaluation.protocol, "classes": evaluation.classes_label})
    return {"protocol": "Chamfer-distance AP (MapTR / SparseDrive), thresholds "
                        + "/".join(f"{t:g}" for t in result.thresholds_m) + " m",
            **gt,
            "mean_ap": result.mean_ap,
            "per_class": {cls: {**{f"AP@{t:g}": float(result.ap[c, k])
                                   for k, t in enumerate(result.thresholds_m)},
                                "AP": float(result.class_ap[c]),
                                "num_gt": int(result.num_gt[c]),
                                "num_predictions": int(result.num_predictions[c])}
                          for c, cls in enumerate(result.class_names)},
            "num_samples": num_samples}


def write_map_report(out_dir: str | Path, result: MapAPResult, name: str,
                     sample_tokens: Sequence[str], meta: dict[str, Any] | None = None,
                     evaluation: MapEvaluation | None = None) -> dict[str, Any]:
    """Write ``map.md`` and ``map.json`` (`map_block`, ``meta`` and the sample tokens) into
    ``out_dir``; returns the `map_block`. ``evaluation``: the GT protocol the AP was scored
    under (`map_protocol.map_evaluation`), named in both files."""
    out = Path(out_dir)
    block = map_block(result, len(sample_tokens), evaluation)
    write_text(out / "map.md", map_markdown(result, name, len(sample_tokens), evaluation))
    write_text(out / "map.json", json.dumps(
        {"name": name, **(meta or {}), **block, "sample_tokens": list(sample_tokens)},
        indent=2))
    return block


def _perceived(run: RunResult) -> PerceptionRecord:
    if run.perception is None:
        raise ValueError("evaluate_camera_perception: the run has no perception outputs (an "
                         "oracle planner's run, or one rebuilt from its saved plans)")
    return run.perception


def evaluate_camera_perception(cache: PlanningCache, run: RunResult, head: MapHeadConfig,
                               out_dir: str | Path, name: str,
                               source: MapSource | None = None, nusc: Any = None
                               ) -> dict[str, Any]:
    """Detection and map metrics of a camera run; writes ``detection_results.json``,
    ``detection.md`` / ``.json`` and ``map.md`` / ``.json`` into ``out_dir``.

    Args:
        cache: the cache the run played.
        run: the camera run (its samples all have images).
        head: the map head's config (classes, ROI).
        out_dir: the evaluation run's directory.
        name: the run's name in the reports.
        source: the map GT source (default: the cache's, ``map_source_for_cache``).
        nusc: the devkit's ``NuScenes`` of the cache's dataroot (default: loaded here); a
            caller scoring several runs passes one.

    Returns:
        The ``perception`` block of ``metrics.json``.
    """
    out = make_folder(out_dir)
    idx = run.indices
    perceived = _perceived(run)
    map_ap = score_map(cache, idx, map_predictions(perceived.map_points,
                                                   perceived.map_class_logits), head, source)
    detection = _detection(cache, run, out, name, nusc)
    map_summary = write_map_report(out, map_ap, name, [str(t) for t in run.sample_tokens],
                                   evaluation=map_evaluation(head))
    return {
        "num_samples": len(idx),
        "samples": "the split's samples with all six camera images (the frames the camera "
                   "planner ran on)",
        "detection": {"protocol": detection.to_json()["protocol"],
                      "mean_ap": detection.mean_ap, "nd_score": detection.nds,
                      "num_gt_boxes": detection.num_gt_boxes,
                      "classes_in_gt": list(detection.classes_in_gt),
                      "report": "detection.json"},
        "map": {**{k: v for k, v in map_summary.items() if k != "num_samples"},
                "report": "map.json"},
        "temporal": {"detection_carried": int(perceived.detection_valid.sum()),
                     "map_carried": int(perceived.map_valid.sum()),
                     "memory_valid": int(run.history_valid.sum())},
    }
