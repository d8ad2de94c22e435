"""Map GT from the bundled MapSource: ROI clipping, frame, resampling, direction; map AP of
GT-as-prediction on the real scene-0916 map is 1.0."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from stabledrive.data.map_targets import (
    clip_polyline,
    clipped_pieces,
    sample_map_targets,
    scene_polylines,
)
from stabledrive.data.maps import LanesJsonMapSource
from stabledrive.evaluation.map_ap import MapPolylines, map_average_precision

CLASSES = ("lane", "lane_connector", "lane_divider", "road_divider", "road_boundary")
ROI = (30.0, 60.0)


def test_clip_equals_shapely_on_random_polylines() -> None:
    rng = np.random.default_rng(0)
    box = shapely.box(-15, -30, 15, 30)
    checked = 0
    for _ in range(600):
        line = rng.uniform(-40, 40, (int(rng.integers(2, 8)), 2))
        if not shapely.LineString(line).is_simple:
            continue  # shapely merges overlapping parts of a self-crossing line
        pieces = clip_polyline(line, ROI)
        want = shapely.LineString(line).intersection(box).length
        assert sum(shapely.LineString(p).length for p in pieces) == pytest.approx(want, abs=1e-9)
        for piece in pieces:
            assert (np.abs(piece) <= np.array([15, 30]) + 1e-9).all()
        checked += 1
    assert checked > 300


def test_clip_keeps_direction_and_splits_a_line_that_leaves_and_returns() -> None:
    line = np.array([[0.0, -40.0], [0.0, 0.0], [20.0, 0.0], [20.0, 10.0], [0.0, 10.0],
                     [0.0, 50.0]])
    pieces = clip_polyline(line, ROI)
    assert len(pieces) == 2
    np.testing.assert_allclose(pieces[0], [[0, -30], [0, 0], [15, 0]])
    np.testing.assert_allclose(pieces[1], [[15, 10], [0, 10], [0, 30]])
    assert clip_polyline(line[::-1], ROI)[0][0].tolist() == [0.0, 30.0]


@pytest.fixture(scope="module")
def scene_0916(mini_cache, dataroot):
    rows = np.nonzero(mini_cache.arrays["scene_name"] == "scene-0916")[0]
    source = LanesJsonMapSource(dataroot / "maps")
    polylines = scene_polylines(source, "scene-0916")
    targets = [sample_map_targets(polylines, mini_cache.arrays["lidar2global"][i], CLASSES, ROI,
                                  20) for i in rows]
    return rows, targets


def test_targets_agree_with_an_independent_clip_of_the_source_file(mini_cache, dataroot,
                                                                  scene_0916) -> None:
    """The clipped pieces of every 10th sample against shapely's clip of the raw file's
    polylines, moved into the lidar frame by a plain matrix product: each covers the other, class
    by class, to within 0.25 m (the source is read at 0.5 m spacing)."""
    rows, targets = scene_0916
    polylines = scene_polylines(LanesJsonMapSource(dataroot / "maps"), "scene-0916")
    record = json.loads((dataroot / "maps" / "lanes_scene-0916.json").read_text())
    lines = [(r["kind"], np.asarray(r["centerline"])[:, :2]) for r in record["lanes"]] + \
        [(r["kind"], np.asarray(r["polyline"])[:, :2]) for r in record["lines"]]
    box = shapely.box(-15, -30, 15, 30)
    for i, target in zip(rows[::10], targets[::10]):
        lidar_from_global = np.linalg.inv(mini_cache.arrays["lidar2global"][i])
        assert len(target.labels) > 0
        assert (np.abs(target.points) <= np.array([15, 30]) + 1e-3).all()
        for c, name in enumerate(CLASSES):
            pieces = []
            for kind, line in lines:
                if kind != name:
                    continue
                xyz1 = np.column_stack([line, np.zeros(len(line)), np.ones(len(line))])
                local = (lidar_from_global @ xyz1.T).T[:, :2]
                clipped = shapely.LineString(local).intersection(box)
                pieces += [part for part in getattr(clipped, "geoms", [clipped])
                           if part.geom_type == "LineString" and part.length >= 1.05]
            dense, labels = clipped_pieces(polylines, mini_cache.arrays["lidar2global"][i],
                                           CLASSES, ROI)
            ours = [shapely.LineString(p) for p, label in zip(dense, labels) if label == c]
            assert len(ours) == (target.labels == c).sum()
            assert len(ours) >= len(pieces) > 0 or not pieces, name
            if not pieces:
                continue
            theirs, mine = shapely.MultiLineString(pieces), shapely.MultiLineString(ours)
            for a, b in ((theirs, mine), (mine, theirs)):
                gaps = [b.distance(part.interpolate(d)) for part in a.geoms
                        for d in np.linspace(0, part.length, 25)]
                assert np.max(gaps) < 0.25, name


def test_targets_lie_on_their_pieces_and_lanes_keep_the_traffic_direction(
        mini_cache, dataroot, scene_0916) -> None:
    rows, targets = scene_0916
    polylines = scene_polylines(LanesJsonMapSource(dataroot / "maps"), "scene-0916")
    record = json.loads((dataroot / "maps" / "lanes_scene-0916.json").read_text())
    for i, target in zip(rows[::8], targets[::8]):
        pose = mini_cache.arrays["lidar2global"][i]
        dense, _ = clipped_pieces(polylines, pose, CLASSES, ROI)
        for piece, points in zip(dense, target.points):
            np.testing.assert_allclose(points[[0, -1]], piece[[0, -1]], atol=1e-4)
            line = shapely.LineString(piece)
            assert max(line.distance(shapely.Point(p)) for p in points) < 1e-4
        # Every lane piece runs along its source centreline's yaw (the traffic direction).
        yaw_of_lidar = np.arctan2(pose[1, 0], pose[0, 0])
        lanes = [(np.asarray(r["centerline"])[:, :2], np.asarray(r["centerline_yaw"]))
                 for r in record["lanes"]]
        for points, label in zip(target.points, target.labels):
            if CLASSES[label] not in ("lane", "lane_connector"):
                continue
            middle = np.append(points[10], [0.0, 1.0])
            middle_global = (pose @ middle)[:2]
            line, yaw = min(lanes, key=lambda lane: np.linalg.norm(
                lane[0] - middle_global, axis=1).min())
            nearest = np.linalg.norm(line - middle_global, axis=1).argmin()
            heading = points[11] - points[9]
            local_yaw = yaw[nearest] - yaw_of_lidar
            assert heading @ np.array([np.cos(local_yaw), np.sin(local_yaw)]) > 0


def test_gt_as_prediction_has_map_ap_one_on_real_data(scene_0916) -> None:
    _, targets = scene_0916
    gts = [MapPolylines.ground_truth(t.points, t.labels) for t in targets]
    preds = [MapPolylines(t.points[::-1], t.labels[::-1], np.linspace(1.0, 0.5, len(t.labels)))
             for t in targets]  # any order, any scores
    result = map_average_precision(preds, gts, CLASSES)
    present = result.num_gt > 0
    assert present.sum() >= 3
    np.testing.assert_allclose(result.ap[present], 1.0)
    assert result.mean_ap == 1.0


def test_unknown_class_is_a_clear_error(scene_0916, mini_cache) -> None:
    with pytest.raises(ValueError, match=r"\['stop_line'\] are not map-source kinds"):
        sample_map_targets(scene_polylines(LanesJsonMapSource("/nonexistent"), "x"),
                           mini_cache.arrays["lidar2global"][0], ("stop_line",), ROI, 20)
