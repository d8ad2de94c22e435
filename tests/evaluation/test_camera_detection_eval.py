"""Detection mAP / NDS on the samples with images, checked against the devkit's own
``DetectionEval`` (not against our code)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stabledrive.evaluation.detection import (DETECTION_CONFIG, default_attribute,
                                              detections_to_results, evaluate_results,
                                              image_sample_tokens, results_file,
                                              results_to_lidar, sparsedrive_results,
                                              upstream_attribute)

pytest.importorskip("torchvision")

from stabledrive.data.camera_dataset import detection_targets  # noqa: E402
from stabledrive.data.nuscenes import DataError  # noqa: E402

TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err")


def gt_results(cache, indices, shift_x_m: float = 0.0, seed: int = 0) -> dict:  # noqa: ANN001
    """Our cached GT targets as predictions (distinct random scores: the devkit interpolates
    its TP errors over the score order, which ties would make arbitrary)."""
    targets = detection_targets(cache, indices)
    center = targets.center.double().numpy().copy()
    center[..., 0] += shift_x_m
    score = np.random.default_rng(seed).uniform(0.2, 1.0, targets.mask.shape)
    return detections_to_results([str(t) for t in cache.arrays["sample_token"][indices]],
                                 cache.arrays["lidar2global"][indices], center,
                                 targets.size.numpy(), targets.yaw.numpy(),
                                 targets.velocity.numpy(), targets.label.numpy(), score,
                                 targets.mask.numpy())


def image_indices(cache, split: str):  # noqa: ANN001, ANN201
    indices = cache.split_indices(split)
    return indices[cache.arrays["camera_present"][indices].all(axis=1)]


@pytest.mark.slow
def test_sample_set_eval_equals_devkit_detection_eval_on_a_whole_split(nusc, mini_cache,
                                                                       tmp_path) -> None:
    """On all of mini_val our per-token evaluator gives the devkit's numbers exactly."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    val = mini_cache.split_indices("mini_val")
    path = results_file(gt_results(mini_cache, val, shift_x_m=0.7), tmp_path / "results.json")
    tokens = [str(t) for t in mini_cache.arrays["sample_token"][val]]
    ours = evaluate_results(nusc, path, tokens, tmp_path / "ours")
    official = DetectionEval(nusc, config_factory(DETECTION_CONFIG), str(path), "mini_val",
                             str(tmp_path / "devkit"), verbose=False)
    metrics, _ = official.evaluate()
    expected = json.loads(json.dumps(metrics.serialize()))
    expected.pop("eval_time")
    assert ours.metrics == expected
    assert 0.3 < ours.mean_ap < 0.9  # a 0.7 m shift fails the 0.5 m threshold only


@pytest.mark.slow
def test_gt_as_prediction_on_the_image_samples(nusc, mini_cache, tmp_path) -> None:
    """GT through our lidar-frame conversion scores AP 1 and ~zero TP errors on every class the
    41 image samples of mini_val hold; a 1 m shift scores less. Numbers are the devkit's."""
    indices = image_indices(mini_cache, "mini_val")
    tokens = [str(t) for t in mini_cache.arrays["sample_token"][indices]]
    assert len(tokens) == 41 and tokens == image_sample_tokens(nusc, tokens)
    exact = evaluate_results(nusc, results_file(gt_results(mini_cache, indices),
                                                tmp_path / "gt.json"), tokens, tmp_path)
    present = exact.classes_in_gt
    assert set(present) == {"car", "truck", "bus", "motorcycle", "bicycle", "pedestrian"}
    for name in present:
        assert exact.metrics["mean_dist_aps"][name] > 0.999, name
        for metric in TP_METRICS:
            assert exact.metrics["label_tp_errors"][name][metric] < 5e-3, (name, metric)
    # The official mean counts the 4 classes without GT as AP 0: mAP = 6 / 10.
    assert exact.mean_ap == pytest.approx(len(present) / 10, abs=1e-3)
    shifted = evaluate_results(nusc, results_file(gt_results(mini_cache, indices, 1.0),
                                                  tmp_path / "shifted.json"), tokens, tmp_path)
    assert shifted.mean_ap < exact.mean_ap - 0.1 and shifted.nds < exact.nds - 0.05
    for name in present:  # ~1 m (some shifted boxes match a nearer neighbour instead)
        assert 0.8 < shifted.metrics["label_tp_errors"][name]["trans_err"] < 1.0 + 1e-3


def upstream_encoded_gt(cache, indices, seed: int = 0):  # noqa: ANN001, ANN201
    """Our cached GT boxes as a SparseDrive head's raw outputs: upstream's 11-number encoding
    (its ``w`` slot holds the length), the GT class at a distinct random score, centerness
    logit +12; padding rows far away (beyond every class range) at a low score."""
    import torch

    targets = detection_targets(cache, indices)
    B, Q = targets.mask.shape
    mask = targets.mask
    size = targets.size.clamp(min=1e-3).log()
    boxes = torch.cat([targets.center, size[..., [1, 0, 2]], targets.yaw.sin()[..., None],
                       targets.yaw.cos()[..., None], targets.velocity, torch.zeros(B, Q, 1)],
                      dim=-1)
    boxes[~mask] = 0.0
    boxes[~mask, 0] = 1000.0
    boxes[..., 7][~mask] = 1.0
    score = torch.from_numpy(np.random.default_rng(seed).uniform(0.2, 1.0, (B, Q))).float()
    logits = torch.full((B, Q, 10), -12.0)
    logits[mask, targets.label[mask]] = torch.logit(score[mask])
    quality = torch.full((B, Q, 2), 12.0)
    return logits, quality, boxes


@pytest.mark.slow
def test_gt_through_the_sparsedrive_post_processing_scores_as_gt(nusc, mini_cache,
                                                                  tmp_path) -> None:
    """GT encoded as a SparseDrive head's outputs, through ``top_detections`` (top 300, class x
    centerness) and ``sparsedrive_results``, scores like GT on the 41 image samples: mAP
    0.6000 (6 classes with GT of 10), ~zero translation / scale / orientation errors."""
    from stabledrive.models.perception.sparsedrive_outputs import top_detections

    indices = image_indices(mini_cache, "mini_val")
    tokens = [str(t) for t in mini_cache.arrays["sample_token"][indices]]
    kept = top_detections(*upstream_encoded_gt(mini_cache, indices))
    results = sparsedrive_results(tokens, mini_cache.arrays["lidar2global"][indices], kept)
    report = evaluate_results(nusc, results_file(results, tmp_path / "results_nusc.json"),
                              tokens, tmp_path)
    assert report.mean_ap == pytest.approx(0.6, abs=1e-3)
    for name in report.classes_in_gt:
        assert report.metrics["mean_dist_aps"][name] > 0.999, name
        for metric in ("trans_err", "scale_err", "orient_err"):
            assert report.metrics["label_tp_errors"][name][metric] < 5e-3, (name, metric)


def test_results_round_trip_and_attributes(mini_cache) -> None:
    indices = image_indices(mini_cache, "mini_val")[:3]
    results = gt_results(mini_cache, indices)
    targets = detection_targets(mini_cache, indices)
    for b, i in enumerate(indices):
        token = str(mini_cache.arrays["sample_token"][i])
        keep = targets.mask[b].numpy()
        center, size, yaw, _ = results_to_lidar(results[token],
                                                mini_cache.arrays["lidar2global"][i])
        np.testing.assert_allclose(center, targets.center[b, keep].double(), atol=1e-6)
        np.testing.assert_allclose(size, targets.size[b, keep].double(), atol=1e-6)
        # Global boxes are yaw-only (like the GT): the lidar frame's ~0.05 deg tilt is dropped.
        difference = np.angle(np.exp(1j * (yaw - targets.yaw[b, keep].double().numpy())))
        assert np.abs(difference).max() < 1e-3
    assert default_attribute("car", 0.1) == "vehicle.parked"
    assert default_attribute("bicycle", 3.0) == "cycle.with_rider"
    assert default_attribute("traffic_cone", 1.0) == ""
    assert upstream_attribute("bus", 0.1) == "vehicle.stopped"
    assert upstream_attribute("bus", 1.0) == "vehicle.moving"
    assert upstream_attribute("car", 0.1) == "vehicle.parked"


def test_results_missing_a_sample_is_one_clear_error(nusc, mini_cache, tmp_path) -> None:
    indices = image_indices(mini_cache, "mini_val")
    results = gt_results(mini_cache, indices)
    dropped = next(iter(results))
    results.pop(dropped)
    path = results_file(results, tmp_path / "results.json")
    tokens = [str(t) for t in mini_cache.arrays["sample_token"][indices]]
    with pytest.raises(DataError, match=f"no entry for 1 of the 41 evaluated samples "
                                        f"\\(e.g. {dropped}\\)"):
        evaluate_results(nusc, path, tokens, tmp_path)
    (tmp_path / "bad.json").write_text("{\"results\": ")
    with pytest.raises(DataError, match="not a nuScenes detection results file"):
        evaluate_results(nusc, tmp_path / "bad.json", tokens, tmp_path)


@pytest.mark.slow
def test_eval_cli_writes_detection_beside_the_planning_metrics(mini_cache, mini_cache_dir,
                                                              tmp_path) -> None:
    from stabledrive.cli import main

    indices = mini_cache.split_indices("mini_val")
    path = results_file(gt_results(mini_cache, indices), tmp_path / "gt.json")
    out = tmp_path / "run"
    assert main(["eval", "--cache", str(mini_cache_dir), "--planner", "gt", "--detections",
                 str(path), "--detection-figure", "--out", str(out)]) == 0
    report = json.loads((out / "detection.json").read_text())
    assert (out / "metrics.json").is_file() and (out / "detection.md").is_file()
    assert report["num_samples"] == 41 and report["mean_ap"] == pytest.approx(0.6, abs=1e-3)
    figure = Path(report["figure"])
    assert figure.parent == out and figure.stat().st_size > 10_000


def test_figure_shows_every_camera_image_whole(mini_cache) -> None:
    """Each camera panel spans its full image (1600 x 900) and shows its pixels; the boxes'
    line widths once overwrote the image width, squeezing every panel to a sliver."""
    from stabledrive.plots.detections import BoxSet, sample_detections_figure

    index = int(image_indices(mini_cache, "mini_val")[0])
    targets = detection_targets(mini_cache, [index])
    keep = targets.mask[0].numpy()
    gt = BoxSet(targets.center[0].double().numpy()[keep], targets.size[0].double().numpy()[keep],
                targets.yaw[0].double().numpy()[keep], np.ones(int(keep.sum())))
    figure = sample_detections_figure(mini_cache, index, gt, gt)
    cameras = figure.axes[1:]
    assert len(cameras) == 6
    for ax in cameras:
        assert ax.get_xlim() == (0, 1600) and ax.get_ylim() == (900, 0)
        assert ax.get_images()[0].get_array().shape[:2] == (900, 1600)
    # some GT box is drawn over some camera image
    assert sum(len(ax.get_lines()) for ax in cameras) > 12
