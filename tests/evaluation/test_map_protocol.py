"""The map AP's GT protocols (``evaluation.map_protocol``): SparseDrive's ``upstream`` GT (no
length filter, simplify(0.2)) scored against itself is mAP 1.0 on the real scene-0916 map; the
training targets are not a perfect predictor of it; upstream's classes where the head has them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stabledrive.config import MapHeadConfig
from stabledrive.data.maps import LanesJsonMapSource
from stabledrive.data.map_targets import MapTargetBuilder, resample_polyline
from stabledrive.evaluation.map_ap import MapPolylines, map_average_precision
from stabledrive.data.maps import UPSTREAM_MAP_CLASSES
from stabledrive.evaluation.map_protocol import map_evaluation, simplify_pieces
from stabledrive.evaluation.perception import map_ground_truth

UPSTREAM = MapHeadConfig(evaluation_protocol="upstream")


@pytest.fixture(scope="module")
def scene_0916(mini_cache, dataroot):  # noqa: ANN001, ANN201
    rows = np.nonzero(mini_cache.arrays["scene_name"] == "scene-0916")[0]
    rows = rows[mini_cache.arrays["camera_present"][rows].all(axis=1)]
    assert len(rows) == 41
    source = LanesJsonMapSource(dataroot / "maps")
    return rows, source, map_ground_truth(mini_cache, rows, source, UPSTREAM)


def as_head_output(polylines: MapPolylines, num_points: int, seed: int) -> MapPolylines:
    """Polylines as a map head outputs them: ``num_points`` points, shuffled, random scores."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(polylines.labels))
    points = np.stack([resample_polyline(line, num_points) for line in polylines.points[order]]
                      ) if len(order) else np.zeros((0, num_points, 2))
    return MapPolylines(points, polylines.labels[order], rng.uniform(0.1, 1.0, len(order)))


def test_upstream_gt_as_prediction_scores_map_ap_one(scene_0916) -> None:
    _, _, ground_truth = scene_0916
    predictions = [as_head_output(gt, UPSTREAM.num_points, seed)
                   for seed, gt in enumerate(ground_truth)]
    result = map_average_precision(predictions, ground_truth, map_evaluation(UPSTREAM).class_names)
    present = result.num_gt > 0
    assert present.sum() == 5  # without the 1 m filter road_divider has GT here too
    np.testing.assert_allclose(result.ap[present], 1.0)
    assert result.mean_ap == 1.0


def test_training_targets_are_no_perfect_predictor_of_the_upstream_gt(mini_cache, scene_0916
                                                                       ) -> None:
    """The 1 m filter loses every road_divider piece and some others (AP 0 / < 1), and even
    unfiltered, unsimplified pieces lose near-duplicate lane connectors to nearest-GT-only
    matching against the simplified GT."""
    rows, source, ground_truth = scene_0916
    builder = MapTargetBuilder(mini_cache, source, UPSTREAM.classes, UPSTREAM.roi_m,
                               UPSTREAM.num_points)
    targets = [builder.sample(int(i)) for i in rows]
    predictions = [MapPolylines(t.points, t.labels, np.ones(len(t.labels))) for t in targets]
    result = map_average_precision(predictions, ground_truth, UPSTREAM.classes)
    assert result.mean_ap == pytest.approx(0.7734, abs=1e-4)
    assert result.class_ap[UPSTREAM.classes.index("road_divider")] == 0.0
    unsimplified = map_ground_truth(mini_cache, rows, source, dataclasses.replace(
        UPSTREAM, evaluation_protocol="bundled"))
    assert sum(len(p.labels) for p in unsimplified) < sum(len(g.labels) for g in ground_truth)


def test_upstream_classes_where_the_head_has_them() -> None:
    head = MapHeadConfig(classes=("lane", "ped_crossing", "lane_divider", "road_divider",
                                  "road_boundary"), directed_classes=("lane",),
                         evaluation_protocol="upstream")
    evaluation = map_evaluation(head)
    assert evaluation.class_names == tuple(UPSTREAM_MAP_CLASSES) == ("ped_crossing", "divider",
                                                                     "boundary")
    assert evaluation.classes_label == "upstream classes"
    assert evaluation.class_of_head_class.tolist() == [-1, 0, 1, 1, 2]
    lines = MapPolylines(np.zeros((5, 2, 2)), np.arange(5), np.linspace(1, 0.5, 5))
    relabelled = evaluation.relabel(lines)
    assert relabelled.labels.tolist() == [0, 1, 1, 2]
    np.testing.assert_array_equal(relabelled.scores, lines.scores[1:])
    fallback = map_evaluation(UPSTREAM)
    assert fallback.class_names == UPSTREAM.classes
    assert fallback.classes_label == "bundled-lanes fallback classes"
    assert (fallback.min_length_m, fallback.simplify_m) == (0.0, 0.2)
    bundled = map_evaluation(MapHeadConfig())
    assert (bundled.protocol, bundled.min_length_m, bundled.simplify_m) == ("bundled", 1.0, None)
    with pytest.raises(ValueError, match="evaluation_protocol must be 'upstream' or 'bundled'"):
        MapHeadConfig(evaluation_protocol="maptr")


def test_simplify_keeps_endpoints_within_tolerance() -> None:
    x = np.linspace(0.0, 10.0, 101)
    wiggle = np.stack([x, 0.05 * np.sin(3 * x)], axis=-1)
    simplified, = simplify_pieces([wiggle], 0.2)
    np.testing.assert_array_equal(simplified[[0, -1]], wiggle[[0, -1]])
    assert len(simplified) == 2
