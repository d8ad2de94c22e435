"""Map AP by Chamfer distance (MapTR / SparseDrive protocol): hand-built cases, GT-as-prediction
on the bundled map, the distance against a naive loop."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from stabledrive.evaluation.map_ap import (
    MapPolylines,
    average_precision,
    chamfer_distances,
    map_average_precision,
    map_predictions,
    match_sample,
    resample_polyline,
)


def _line(x0: float, y0: float, x1: float, y1: float, n: int = 20) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=-1)


def _naive_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = cdist(a, b)
    return 0.5 * (np.mean([d[i].min() for i in range(len(a))])
                  + np.mean([d[:, j].min() for j in range(len(b))]))


def test_chamfer_equals_a_naive_loop() -> None:
    rng = np.random.default_rng(0)
    pred = np.cumsum(rng.normal(size=(5, 30, 2)), axis=1)
    gt = np.cumsum(rng.normal(size=(3, 30, 2)), axis=1)
    got = chamfer_distances(pred, gt, block=2)
    want = np.array([[_naive_chamfer(p, g) for g in gt] for p in pred])
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_resample_is_even_in_arc_length_and_keeps_the_ends() -> None:
    line = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # length 7
    out = resample_polyline(line, 8)
    np.testing.assert_allclose(np.linalg.norm(np.diff(out, axis=0), axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(out[[0, -1]], line[[0, -1]])


def test_hand_built_ap() -> None:
    # 2 GT lines; predictions by score: hit, miss (far away), hit (the other line, reversed).
    gt = MapPolylines.ground_truth(np.stack([_line(0, 0, 0, 10), _line(5, 0, 5, 10)]),
                                   np.array([0, 0]))
    pred = MapPolylines(np.stack([_line(0, 0, 0, 10), _line(50, 0, 50, 10), _line(5, 10, 5, 0)]),
                        np.array([0, 0, 0]), np.array([0.9, 0.8, 0.7]))
    result = map_average_precision([pred], [gt], ["divider"])
    # PR points: (r 0.5, p 1), (0.5, 0.5), (1.0, 2/3) -> envelope area 0.5 * 1 + 0.5 * 2/3.
    np.testing.assert_allclose(result.ap, [[0.5 + 0.5 * 2 / 3] * 3])
    assert result.num_gt.tolist() == [2] and result.num_predictions.tolist() == [3]


def test_thresholds_decide_per_distance() -> None:
    gt = MapPolylines.ground_truth(_line(0, 0, 0, 10)[None], np.array([0]))
    pred = MapPolylines(_line(0.7, 0, 0.7, 10)[None], np.array([0]), np.array([0.5]))  # 0.7 m off
    result = map_average_precision([pred], [gt], ["boundary"])
    np.testing.assert_allclose(result.ap, [[0.0, 1.0, 1.0]])
    assert result.mean_ap == pytest.approx(2 / 3)
    assert result.as_dict()["boundary/AP@0.5"] == 0.0


def test_a_prediction_is_compared_with_its_nearest_gt_only() -> None:
    # Both predictions are nearest to GT 0; the lower-scored one is a false positive even though
    # GT 1 lies within 1.5 m of it (the protocol does not offer the second-nearest GT).
    distances = np.array([[0.1, 1.2], [0.2, 1.0]])
    assert match_sample(distances, np.array([0.9, 0.8]), 1.5).tolist() == [True, False]
    assert match_sample(distances, np.array([0.7, 0.8]), 1.5).tolist() == [False, True]


def test_average_precision_of_perfect_and_empty_rankings() -> None:
    assert average_precision(np.array([True, True]), np.array([0.9, 0.1]), 2) == 1.0
    assert average_precision(np.array([True]), np.array([0.9]), 2) == 0.5
    assert average_precision(np.zeros(0, bool), np.zeros(0), 3) == 0.0
    # TP, FP, TP, TP over 3 GT: the precision envelope lifts recall 2/3 to precision 3/4.
    ranked = average_precision(np.array([True, False, True, True]),
                               np.array([0.9, 0.8, 0.7, 0.6]), 3)
    assert ranked == pytest.approx(1 / 3 * 1 + 1 / 3 * 3 / 4 + 1 / 3 * 3 / 4)


def test_class_without_gt_has_no_ap_and_is_left_out_of_the_mean() -> None:
    gt = MapPolylines.ground_truth(_line(0, 0, 0, 10)[None], np.array([0]))
    pred = MapPolylines(np.stack([_line(0, 0, 0, 10), _line(9, 0, 9, 5)]), np.array([0, 1]),
                        np.array([0.9, 0.9]))
    result = map_average_precision([pred], [gt], ["divider", "crossing"])
    assert np.isnan(result.ap[1]).all() and result.mean_ap == 1.0


def test_bad_input_is_one_clear_error() -> None:
    gt = MapPolylines.ground_truth(_line(0, 0, 0, 10)[None], np.array([0]))
    bad_labels = MapPolylines(_line(0, 0, 0, 10)[None], np.array([3]), np.array([0.5]))
    with pytest.raises(ValueError, match=r"predictions\[0\]\.labels"):
        map_average_precision([bad_labels], [gt], ["divider"])
    bad_shape = MapPolylines(np.zeros((1, 20, 3)), np.array([0]), np.array([0.5]))
    with pytest.raises(ValueError, match=r"predictions\[0\]\.points"):
        map_average_precision([bad_shape], [gt], ["divider"])
    with pytest.raises(ValueError, match="1 prediction samples but 2"):
        map_average_precision([gt], [gt, gt], ["divider"])


def test_map_predictions_take_the_best_instance_class_pairs() -> None:
    points = np.stack([_line(0, 0, 0, 10), _line(5, 0, 5, 10)])[None]  # (1, 2, 20, 2)
    logits = np.array([[[2.0, 3.0, -1.0], [0.5, -2.0, 4.0]]])
    pred, = map_predictions(points, logits)
    # Pairs by score: (1, 2) 4.0, (0, 1) 3.0; M = 2 of the 6 pairs are kept.
    assert pred.labels.tolist() == [2, 1]
    np.testing.assert_allclose(pred.scores, 1 / (1 + np.exp(-np.array([4.0, 3.0]))))
    np.testing.assert_allclose(pred.points, points[0, [1, 0]])
    gt = MapPolylines.ground_truth(points[0, [1, 0]], np.array([2, 1]))
    assert map_average_precision([pred], [gt], ["a", "b", "c"]).mean_ap == 1.0
