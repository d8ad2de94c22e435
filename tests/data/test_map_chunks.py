"""``chunks_of`` (all polylines at once) against ``chunk_polyline`` one polyline at a time:
the same chunks bit for bit, on every bundled lanes file and on awkward random polylines; and
``LanesJsonMapSource`` (the files parsed into arrays once) against the raw JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stabledrive.data.maps import (POLYLINE_KINDS, LanesJsonMapSource, chunk_polyline,
                                   chunks_of)


def _one_by_one(polylines, length_m: float, points: int) -> tuple[np.ndarray, np.ndarray]:
    chunks = [(kind, chunk) for kind, line in polylines
              for chunk in chunk_polyline(line, length_m, points)]
    return np.stack([c for _, c in chunks]), np.asarray([k for k, _ in chunks])


def _bundled_polylines(path) -> list[tuple[int, np.ndarray]]:
    record = json.loads(path.read_text())
    return ([(POLYLINE_KINDS.index(lane["kind"]), np.asarray(lane["centerline"])[:, :2])
             for lane in record["lanes"]]
            + [(POLYLINE_KINDS.index(line["kind"]), np.asarray(line["polyline"])[:, :2])
               for line in record["lines"]])


@pytest.mark.parametrize(("length_m", "points"), [(10.0, 11), (7.0, 20), (25.0, 3)])
def test_chunks_equal_the_per_polyline_cut_on_the_bundled_maps(dataroot, length_m, points):
    files = sorted((dataroot / "maps").glob("lanes_*.json"))
    assert len(files) == 10
    for path in files:
        polylines = _bundled_polylines(path)
        expected_points, expected_kinds = _one_by_one(polylines, length_m, points)
        chunks = chunks_of(polylines, length_m, points)
        assert np.array_equal(chunks.points, expected_points), path.name
        assert np.array_equal(chunks.kind, expected_kinds), path.name


def test_chunks_equal_the_per_polyline_cut_on_random_polylines():
    rng = np.random.default_rng(0)
    polylines = []
    for k in range(1500):
        size = int(rng.integers(1, 40))
        # Steps of 0 (repeated points), millimetres, metres and tens of metres; some
        # polylines never move (no chunks), one point has none either.
        scale = rng.choice([0.0, 1e-3, 1.0, 30.0], size=(size, 1))
        polylines.append((k % 3, 500.0 + np.cumsum(rng.normal(size=(size, 2)) * scale, axis=0)))
    expected_points, expected_kinds = _one_by_one(polylines, 10.0, 11)
    chunks = chunks_of(polylines, 10.0, 11)
    assert np.array_equal(chunks.points, expected_points)
    assert np.array_equal(chunks.kind, expected_kinds)
    assert chunks_of([(0, np.zeros((3, 2)))], 10.0, 11).points.shape == (0, 11, 2)


def test_lanes_source_gives_the_files_chunks_and_polygons(dataroot):
    source = LanesJsonMapSource(dataroot / "maps")
    for path in sorted((dataroot / "maps").glob("lanes_*.json"))[:3]:
        scene_name = path.stem.removeprefix("lanes_")
        expected_points, expected_kinds = _one_by_one(_bundled_polylines(path), 10.0, 11)
        for _ in range(2):  # parsed on the first call, the same arrays on the second
            chunks = source.chunks(scene_name, 10.0, 11)
            assert np.array_equal(chunks.points, expected_points), path.name
            assert np.array_equal(chunks.kind, expected_kinds), path.name
        polygons = [np.asarray(lane["boundary_polygon"], np.float64)
                    for lane in json.loads(path.read_text())["lanes"]
                    if lane.get("boundary_polygon")]
        found = source.lane_polygons(scene_name)
        assert len(found) == len(polygons) > 10
        assert all(np.array_equal(a, b) for a, b in zip(found, polygons))
        assert not found[0].flags.writeable  # shared between calls: read-only
