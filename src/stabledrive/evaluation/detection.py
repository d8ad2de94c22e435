"""nuScenes detection mAP / NDS through the devkit, on the samples that have camera images.

The official ``DetectionEval`` scores one whole split: it loads the GT of every sample of the split
and asserts that the predictions cover exactly those samples. On a dataroot where only some
samples have images (the bundled data: 42 of 404, 41 of them in mini_val's scene-0916) a
camera detector can only be scored on those. ``SampleSetDetectionEval`` is ``DetectionEval`` with
one change: its sample set is an explicit list of tokens. It loads GT and predictions through the
devkit's own per-token loaders (``load_gt_of_sample_tokens``, ``load_prediction_of_sample_tokens``)
and then runs the devkit's unmodified filtering (``add_center_dist``, ``filter_eval_boxes``) and
``DetectionEval.evaluate`` (``accumulate``, ``calc_ap``, ``calc_tp``) with the official
``detection_cvpr_2019`` config. On a full split it gives exactly ``DetectionEval``'s numbers (a
test checks it).

Predictions arrive in the current LIDAR_TOP frame of each sample (``detections_to_results``
writes them in the official results format, global frame); the detector predicts no attributes,
so each box gets the attribute its class and predicted speed imply (``default_attribute``).

`sparsedrive_results` writes a SparseDrive-exact model's kept detections
(`models.perception.sparsedrive_outputs.top_detections`: top 300 instances, score = class x
centerness) as upstream's ``results_nusc.json`` rows: upstream's decoded box slots (its ``w`` slot
is the nuScenes length), upstream's attribute rule (``upstream_attribute``), the same frame
conversion as ``detections_to_results``. Two differences from upstream's writer, neither seen by
the devkit's metrics: the rotation is the yaw-only quaternion of the global heading (upstream
composes the lidar and ego rotations, keeping their ~0.05 deg tilt; the devkit reads yaw only),
and boxes beyond their class range are written (upstream drops them before writing; the devkit's
``filter_eval_boxes`` drops the same boxes, by the same ego distance, when it scores).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from stabledrive.camera_types import DETECTION_CLASSES
from stabledrive.data.nuscenes import DataError
from stabledrive.nuscenes_names import CAMERA_CHANNELS
from stabledrive.outputs import write_text

if TYPE_CHECKING:
    from stabledrive.models.perception.sparsedrive_outputs import TopDetections

#: The official detection config of the nuScenes benchmark.
DETECTION_CONFIG = "detection_cvpr_2019"

#: Above this predicted speed [m/s] a box counts as moving for its default attribute.
MOVING_SPEED_MPS = 0.2

_VEHICLES = {"car", "truck", "bus", "trailer", "construction_vehicle"}
_CYCLES = {"bicycle", "motorcycle"}


def default_attribute(detection_name: str, speed_mps: float) -> str:
    """The attribute of a predicted box, from its class and speed (the detector has no
    attribute head): vehicles moving/parked, cycles with/without rider, pedestrians
    moving/standing, barriers and cones none."""
    moving = speed_mps > MOVING_SPEED_MPS
    if detection_name in _VEHICLES:
        return "vehicle.moving" if moving else "vehicle.parked"
    if detection_name in _CYCLES:
        return "cycle.with_rider" if moving else "cycle.without_rider"
    if detection_name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return ""


def upstream_attribute(detection_name: str, speed_mps: float) -> str:
    """SparseDrive's attribute rule (its nuScenes writer): ``default_attribute`` except that a
    standing bus is ``vehicle.stopped`` there (ours: ``vehicle.parked``); every other class
    and speed gets the same attribute."""
    if detection_name == "bus" and speed_mps <= MOVING_SPEED_MPS:
        return "vehicle.stopped"
    return default_attribute(detection_name, speed_mps)


def image_sample_tokens(nusc: Any, sample_tokens: Sequence[str]) -> list[str]:
    """The tokens among ``sample_tokens`` whose sample has all six camera keyframes."""
    return [t for t in sample_tokens
            if all(nusc.get("sample", t)["data"].get(c) for c in CAMERA_CHANNELS)]


def detections_to_results(sample_tokens: Sequence[str], lidar2global: NDArray[np.float64],
                          centre: NDArray[np.floating], size: NDArray[np.floating],
                          yaw: NDArray[np.floating], velocity: NDArray[np.floating],
                          label: NDArray[np.integer], score: NDArray[np.floating],
                          mask: NDArray[np.bool_],
                          attribute: Callable[[str, float], str] = default_attribute
                          ) -> dict[str, list[dict[str, Any]]]:
    """Lidar-frame boxes -> the official results format (``{"sample_token": [box, ...]}``).

    Args (B samples, Q boxes each, padded):
        sample_tokens: B tokens. lidar2global: (B, 4, 4) pose of each sample's LIDAR_TOP frame.
        centre: (B, Q, 3) [m]; size: (B, Q, 3) width, length, height [m]; yaw: (B, Q) [rad];
        velocity: (B, Q, 2) [m/s], all in the lidar frame; label: (B, Q) index into
        ``DETECTION_CLASSES``; score: (B, Q) in [0, 1]; mask: (B, Q) real box;
        attribute: (class name, global speed [m/s]) -> attribute name.

    Boxes become global: the centre by the full pose, the heading and velocity by its rotation
    (rotation = the yaw-only quaternion of the global heading, like the GT's).
    """
    pose = np.asarray(lidar2global, dtype=np.float64)
    centre = np.asarray(centre, dtype=np.float64)
    B = len(sample_tokens)
    if pose.shape != (B, 4, 4) or centre.shape[:1] != (B,):
        raise ValueError(f"detections_to_results: {B} tokens, lidar2global {pose.shape}, "
                         f"centre {centre.shape}")
    results: dict[str, list[dict[str, Any]]] = {}
    for b, token in enumerate(sample_tokens):
        keep = np.nonzero(np.asarray(mask[b], dtype=bool))[0]
        rotation = pose[b, :3, :3]
        xyz = centre[b, keep] @ rotation.T + pose[b, :3, 3]
        heading = np.stack([np.cos(yaw[b, keep]), np.sin(yaw[b, keep]),
                            np.zeros(len(keep))], axis=-1) @ rotation.T
        global_yaw = np.arctan2(heading[:, 1], heading[:, 0])
        v = np.concatenate([np.asarray(velocity[b, keep], dtype=np.float64),
                            np.zeros((len(keep), 1))], axis=-1) @ rotation.T
        boxes = []
        for k, q in enumerate(keep):
            name = DETECTION_CLASSES[int(label[b, q])]
            boxes.append({
                "sample_token": token,
                "translation": [float(x) for x in xyz[k]],
                "size": [float(x) for x in size[b, q]],
                "rotation": [math.cos(global_yaw[k] / 2), 0.0, 0.0, math.sin(global_yaw[k] / 2)],
                "velocity": [float(v[k, 0]), float(v[k, 1])],
                "detection_name": name,
                "detection_score": float(score[b, q]),
                "attribute_name": attribute(name, float(np.hypot(v[k, 0], v[k, 1]))),
            })
        results[token] = boxes
    return results


def sparsedrive_results(sample_tokens: Sequence[str], lidar2global: NDArray[np.float64],
                        detections: TopDetections) -> dict[str, list[dict[str, Any]]]:
    """A SparseDrive-exact model's kept detections -> the official results format, as
    upstream's ``results_nusc.json`` (module docstring).

    Args:
        sample_tokens: B tokens. lidar2global: (B, 4, 4) pose of each sample's LIDAR_TOP frame.
        detections: ``top_detections`` of the B samples (K boxes each, lidar frame).
    """
    boxes = detections.boxes.detach().double().cpu().numpy()
    scores = detections.scores.detach().cpu().numpy()
    return detections_to_results(sample_tokens, lidar2global, boxes[..., :3],
                                 boxes[..., [4, 3, 5]], boxes[..., 6], boxes[..., 7:9],
                                 detections.labels.cpu().numpy(), scores,
                                 np.ones(scores.shape, dtype=bool), upstream_attribute)


def _sample_set_eval_class() -> type:
    """``SampleSetDetectionEval``, built on first use so that importing this module does not
    import the devkit."""
    from nuscenes.eval.common.loaders import (add_center_dist, filter_eval_boxes,
                                              load_gt_of_sample_tokens,
                                              load_prediction_of_sample_tokens)
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.evaluate import DetectionEval

    class SampleSetDetectionEval(DetectionEval):
        """``DetectionEval`` over an explicit list of sample tokens instead of a split.

        Only the loading differs from the devkit's ``__init__``; ``evaluate`` is inherited.
        """

        def __init__(self, nusc: Any, config: Any, result_path: str,
                     sample_tokens: Sequence[str], output_dir: str, verbose: bool = False
                     ) -> None:
            self.nusc = nusc
            self.result_path = result_path
            self.eval_set = "samples"
            self.output_dir = output_dir
            self.plot_dir = str(Path(output_dir) / "plots")
            self.verbose = verbose
            self.cfg = config
            tokens = list(sample_tokens)
            self.pred_boxes, self.meta = load_prediction_of_sample_tokens(
                result_path, config.max_boxes_per_sample, DetectionBox, sample_tokens=tokens,
                verbose=verbose)
            self.gt_boxes = load_gt_of_sample_tokens(nusc, tokens, DetectionBox, verbose=verbose)
            self.pred_boxes = add_center_dist(nusc, self.pred_boxes)
            self.gt_boxes = add_center_dist(nusc, self.gt_boxes)
            # The devkit's filter cannot take a box set without a single box (it looks for one
            # to learn the box type); an empty set stays empty anyway.
            if self.pred_boxes.all:
                self.pred_boxes = filter_eval_boxes(nusc, self.pred_boxes, config.class_range,
                                                    verbose=verbose)
            if self.gt_boxes.all:
                self.gt_boxes = filter_eval_boxes(nusc, self.gt_boxes, config.class_range,
                                                  verbose=verbose)
            self.sample_tokens = self.gt_boxes.sample_tokens

    return SampleSetDetectionEval


@dataclass(frozen=True)
class DetectionReport:
    """Devkit detection metrics of one run.

    Attributes:
        metrics: ``DetectionMetrics.serialize()`` of the devkit (mAP, NDS, per-class APs and
            TP errors, the config), with ``eval_time`` dropped (it is a wall-clock value).
        sample_tokens: the evaluated samples.
        num_gt_boxes: GT boxes after the devkit's range / points / bike-rack filter.
        classes_in_gt: detection classes with at least one GT box there (a class without
            GT scores AP 0 in the official mean, so mAP <= len(classes_in_gt) / 10).
    """

    metrics: dict[str, Any]
    sample_tokens: tuple[str, ...]
    num_gt_boxes: int
    classes_in_gt: tuple[str, ...]

    @property
    def mean_ap(self) -> float:
        return float(self.metrics["mean_ap"])

    @property
    def nds(self) -> float:
        return float(self.metrics["nd_score"])

    def to_json(self) -> dict[str, Any]:
        return {"protocol": f"nuScenes detection, devkit DetectionEval, {DETECTION_CONFIG}, "
                            f"on the samples with all six camera images",
                "mean_ap": self.mean_ap, "nd_score": self.nds,
                "num_samples": len(self.sample_tokens), "num_gt_boxes": self.num_gt_boxes,
                "classes_in_gt": list(self.classes_in_gt), "metrics": self.metrics,
                "sample_tokens": list(self.sample_tokens)}


def _read_results(path: str | Path) -> dict[str, Any]:
    try:
        results = json.loads(Path(path).read_text())["results"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise DataError(f"{path}: not a nuScenes detection results file ({error!r})") from None
    if not isinstance(results, dict):
        raise DataError(f"{path}: 'results' must map sample tokens to lists of boxes")
    return results


def evaluate_results(nusc: Any, result_path: str | Path, sample_tokens: Sequence[str],
                     work_dir: str | Path) -> DetectionReport:
    """Score an official results JSON on exactly ``sample_tokens`` with the devkit.

    Raises:
        DataError: the results miss a sample, or a box is malformed (the devkit's message).
    """
    from nuscenes.eval.common.config import config_factory

    tokens = list(dict.fromkeys(sample_tokens))
    if not tokens:
        raise DataError("detection evaluation: no samples to evaluate")
    results = _read_results(result_path)
    missing = [t for t in tokens if t not in results]
    if missing:
        raise DataError(f"{result_path}: no entry for {len(missing)} of the {len(tokens)} "
                        f"evaluated samples (e.g. {missing[0]}); give every sample a list, "
                        f"empty if nothing was detected")
    evaluator_class = _sample_set_eval_class()
    # The devkit loaders draw tqdm bars on stderr whatever `verbose` says; keep them quiet.
    with contextlib.redirect_stderr(io.StringIO()):
        try:
            evaluator = evaluator_class(nusc, config_factory(DETECTION_CONFIG),
                                        str(result_path), tokens, str(work_dir))
        except (AssertionError, KeyError, TypeError, ValueError) as error:
            raise DataError(f"{result_path}: rejected by the devkit: {error!r}") from None
        metrics, _ = evaluator.evaluate()
    serialized = json.loads(json.dumps(metrics.serialize()))
    serialized.pop("eval_time", None)
    classes = tuple(sorted({box.detection_name for box in evaluator.gt_boxes.all}))
    return DetectionReport(serialized, tuple(tokens), len(evaluator.gt_boxes.all), classes)


def results_file(results: Mapping[str, list[dict[str, Any]]], path: str | Path) -> Path:
    """Write results in the official format (camera-only ``meta``), atomically."""
    meta = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
            "use_external": False}
    path = Path(path)
    write_text(path, json.dumps({"meta": meta, "results": dict(results)}))
    return path


def markdown_report(report: DetectionReport, name: str,
                    loss: Mapping[str, float] | None = None) -> str:
    """The headline numbers and the per-class APs / TP errors as Markdown (and the model's mean
    detection loss on the samples, where given)."""
    m = report.metrics
    lines = [f"# Detection: {name}", "",
             f"nuScenes detection (devkit `DetectionEval`, `{DETECTION_CONFIG}`) on the "
             f"{len(report.sample_tokens)} samples with all six camera images; "
             f"{report.num_gt_boxes} GT boxes after the devkit's filters. Classes with GT "
             f"boxes here: {', '.join(report.classes_in_gt) or 'none'} (a class without GT "
             f"scores AP 0 and TP errors 1 in the official means).", "",
             f"**mAP {report.mean_ap:.4f}, NDS {report.nds:.4f}**", ""]
    if loss:
        terms = ", ".join(f"{k} {v:.3f}" for k, v in loss.items() if k != "total")
        lines += [f"Mean detection loss on these samples (the training objective, test-time "
                  f"images, instances carried as at test time): **{loss['total']:.3f}** "
                  f"({terms}; terms unweighted, summed over decoder layers).", ""]
    lines += ["| class | AP | ATE | ASE | AOE | AVE | AAE |", "|---|---|---|---|---|---|---|"]
    for name_ in DETECTION_CLASSES:
        errors = m["label_tp_errors"][name_]
        lines.append(f"| {name_} | {m['mean_dist_aps'][name_]:.4f} | " + " | ".join(
            f"{errors[k]:.4f}" for k in ("trans_err", "scale_err", "orient_err", "vel_err",
                                         "attr_err")) + " |")
    tp = m["tp_errors"]
    lines.append("| **mean** | {:.4f} | ".format(report.mean_ap) + " | ".join(
        f"{tp[k]:.4f}" for k in ("trans_err", "scale_err", "orient_err", "vel_err",
                                 "attr_err")) + " |")
    return "\n".join(lines) + "\n"


def write_detection_report(out_dir: str | Path, report: DetectionReport, name: str,
                           meta: Mapping[str, Any] | None = None) -> None:
    """``detection.md`` and ``detection.json`` in ``out_dir`` (beside a run's metrics.json),
    each written through `stabledrive.outputs` (atomic)."""
    out = Path(out_dir)
    write_text(out / "detection.md",
               markdown_report(report, name, (meta or {}).get("detection_loss")))
    write_text(out / "detection.json",
               json.dumps({"name": name, **(meta or {}), **report.to_json()}, indent=2))


def results_to_lidar(boxes: Sequence[Mapping[str, Any]], lidar2global: NDArray[np.float64]
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                                NDArray[np.float64]]:
    """Official-format boxes of one sample -> (center (M, 3), size (M, 3) w-l-h, yaw (M,),
    score (M,)) in that sample's lidar frame (the inverse of ``detections_to_results``)."""
    from stabledrive.geometry import invert_se3

    lidar_from_global = invert_se3(lidar2global)
    M = len(boxes)
    xyz = np.asarray([b["translation"] for b in boxes], dtype=np.float64).reshape(M, 3)
    q = np.asarray([b["rotation"] for b in boxes], dtype=np.float64).reshape(M, 4)
    w, x, y, z = q.T
    global_yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    heading = np.stack([np.cos(global_yaw), np.sin(global_yaw), np.zeros(M)], axis=-1)
    heading = heading @ lidar_from_global[:3, :3].T
    center = xyz @ lidar_from_global[:3, :3].T + lidar_from_global[:3, 3]
    size = np.asarray([b["size"] for b in boxes], dtype=np.float64).reshape(M, 3)
    score = np.asarray([b.get("detection_score", 1.0) for b in boxes], dtype=np.float64)
    return center, size, np.arctan2(heading[:, 1], heading[:, 0]), score


def evaluate_detection_run(cache: Any, result_path: str | Path, split: str, out_dir: str | Path,
                           name: str, figure_sample: str | None = None) -> DetectionReport:
    """Score a results file on the split's samples that have all six camera images, write
    ``detection.md`` / ``detection.json`` (and with ``figure_sample`` — a sample token or
    ``"first"`` — ``detections_<token>.png``) into ``out_dir``.

    The figure's images are read and the metrics computed before anything is written;
    ``detection.json`` comes last, so a run directory without it is unfinished.
    """
    from stabledrive.data.camera_dataset import detection_targets
    from stabledrive.data.nuscenes import load_nuscenes
    from stabledrive.plots.detections import BoxSet, sample_detections_figure, save_figure

    indices = cache.split_indices(split)
    with_images = indices[cache.arrays["camera_present"][indices].all(axis=1)]
    if len(with_images) == 0:
        raise DataError(f"{cache.root}: no sample of split {split!r} has all six camera images; "
                        f"detection needs them")
    tokens = [str(t) for t in cache.arrays["sample_token"][with_images]]
    results = _read_results(result_path)
    figure = None
    if figure_sample is not None:  # first, so that a bad image fails before any work is done
        token = tokens[0] if figure_sample == "first" else figure_sample
        if token not in tokens:
            raise DataError(f"--detection-figure: sample {token} is not one of the "
                            f"{len(tokens)} evaluated samples with images")
        if token not in results:
            raise DataError(f"{result_path}: no entry for sample {token}")
        index = int(cache.indices_of_tokens([token])[0])
        gt = detection_targets(cache, [index])
        keep = gt.mask[0].numpy()
        gt_boxes = BoxSet(gt.center[0].double().numpy()[keep], gt.size[0].double().numpy()[keep],
                          gt.yaw[0].double().numpy()[keep], np.ones(int(keep.sum())))
        center, size, yaw, score = results_to_lidar(results[token],
                                                    cache.arrays["lidar2global"][index])
        figure = (token, sample_detections_figure(cache, index, gt_boxes,
                                                  BoxSet(center, size, yaw, score)))
    nusc = load_nuscenes(cache.manifest["dataroot"], cache.manifest["version"])
    with tempfile.TemporaryDirectory() as work:
        report = evaluate_results(nusc, result_path, tokens, work)
    out = Path(out_dir)
    figure_path = None
    if figure is not None:
        figure_path = save_figure(figure[1], out / f"detections_{figure[0]}.png")
    write_detection_report(out, report, name, {
        "results": str(result_path), "split": split,
        "figure": str(figure_path) if figure_path else None})
    return report
