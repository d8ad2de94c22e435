"""The numpy stand-ins inside the fast pdm-lite scorer against what they replace: the grid
index against shapely's STRtree, the polyline projections against shapely's
``line_locate_point`` / ``line_interpolate_point`` / ``distance``, the ego path's
interpolants against scipy's, the agents' keyframe segments against np.interp and a per-agent
loop, and the row gathers against fancy indexing. (The whole scorer against its frozen
predecessor: ``test_pdm_lite_reference.py``.)"""

from __future__ import annotations

import numpy as np
import pytest

from stabledrive.data.maps import LanesJsonMapSource
from stabledrive.navsim.evaluate import lane_geometry
from stabledrive.navsim.pdm_lite import scene
from stabledrive.navsim.pdm_lite.map import _PROJECT_CHUNK, _BoxIndex
from stabledrive.navsim.pdm_lite.score import PDMLiteConfig, _take


@pytest.fixture(scope="module")
def geometry(dataroot):
    return lane_geometry(LanesJsonMapSource(dataroot / "maps"), "scene-0061", PDMLiteConfig())


def _points_near(geometry, count: int, seed: int = 0) -> np.ndarray:
    """Points scattered (6 m) around the scene's lane-polygon vertices."""
    import shapely

    rng = np.random.default_rng(seed)
    vertices = shapely.get_coordinates(geometry.lane_parts)
    return vertices[rng.integers(0, len(vertices), count)] + rng.normal(scale=6.0,
                                                                        size=(count, 2))


def test_grid_index_finds_what_the_strtree_finds(geometry):
    import shapely

    xy = _points_near(geometry, 4000)
    tree = shapely.STRtree(geometry.areas)
    expected = set(zip(*tree.query(shapely.points(xy))))
    found = set(zip(*_BoxIndex(shapely.bounds(geometry.areas)).candidates(xy)))
    assert len(expected) > 1000 and found == expected


def test_polyline_projections_equal_shapely(geometry):
    import shapely

    xy = _points_near(geometry, 3000, seed=1)
    lines = geometry.centerlines
    points = shapely.points(xy)
    point, line = shapely.STRtree(lines.geometries).query(points, predicate="dwithin",
                                                          distance=5.0)
    assert len(point) > 1000
    # The pairs: near() finds exactly shapely's dwithin pairs (projected in several chunks),
    # each point at the same distances.
    found, _, distance = lines.near(xy, 5.0)
    assert len(found) > 2 * _PROJECT_CHUNK
    np.testing.assert_array_equal(np.bincount(found, minlength=len(xy)),
                                  np.bincount(point, minlength=len(xy)))
    expected = shapely.distance(lines.geometries[line], points[point])
    np.testing.assert_allclose(distance[np.lexsort((distance, found))],
                               expected[np.lexsort((expected, point))], rtol=0, atol=1e-9)
    # Per pair: the distance, the arc length of the projection and the points 0.5 m either
    # side (clamped to the line), which give the tangent.
    distance, along = lines._project(xy[point], line)
    geometries = lines.geometries[line]
    np.testing.assert_allclose(distance, shapely.distance(geometries, points[point]),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(along, shapely.line_locate_point(geometries, points[point]),
                               rtol=0, atol=1e-9)
    for offset in (-0.5, 0.5, 1e3):
        at = np.maximum(along + offset, 0.0)
        np.testing.assert_allclose(
            lines._position(line, at),
            shapely.get_coordinates(shapely.line_interpolate_point(geometries, at)),
            rtol=0, atol=1e-9)


def test_path_interpolants_equal_scipy():
    from scipy.interpolate import CubicSpline, PchipInterpolator

    rng = np.random.default_rng(0)
    for trial in range(300):
        size = int(rng.integers(2, 16))
        x = np.cumsum(rng.uniform(0.05, 1.0, size)) - 2.0
        y = np.cumsum(np.abs(rng.normal(size=size)) * (rng.random(size) > 0.3)) if trial % 2 \
            else rng.normal(size=size) * 10
        at = np.linspace(x[0] - 0.5, x[-1] + 0.5, 57)  # extrapolation at both ends too
        np.testing.assert_array_equal(  # PCHIP: the same formulas, the same bits
            scene._hermite(x, y[:, None], scene._pchip_slopes(x, y[:, None]), at)[:, 0],
            PchipInterpolator(x, y, extrapolate=True)(at))
        if size >= 3:
            knots = rng.normal(size=(size, 2)) * 20
            np.testing.assert_allclose(
                scene._hermite(x, knots, scene._natural_spline_slopes(x, knots), at),
                CubicSpline(x, knots, axis=0, bc_type="natural")(at), rtol=0, atol=1e-9)


def test_agent_keyframe_segments_equal_interp_and_a_per_agent_loop():
    rng = np.random.default_rng(0)
    A, T, S, step = 60, 10, 28, 0.1  # 28 samples: within the shortest future (3 s)
    # Per-agent keyframe times, half of them on the 0.5 s grid (knots that fall on samples).
    times = np.cumsum(rng.uniform(0.3, 0.7, (A, T)), axis=1)
    times[::2] = 0.5 * np.arange(1, T + 1)
    xy = rng.normal(size=(A, 2)) * 10
    future = xy[:, None] + np.cumsum(rng.normal(size=(A, T, 2)) * 2, axis=1)
    mask = rng.random((A, T)) > 0.2
    agents = scene.agents_at_steps(xy, rng.uniform(-3, 3, A), np.full((A, 2), 2.0), future,
                                   mask, np.ones(A, bool), times, step, S)
    samples = step * np.arange(S)
    for a in range(A):
        knot_times = np.concatenate([[0.0], times[a]])
        knots = np.concatenate([xy[a, None], future[a]])
        known = np.concatenate([[True], mask[a]])
        for k in range(2):
            np.testing.assert_allclose(agents.xy[a, :, k],
                                       np.interp(samples, knot_times, knots[:, k]), atol=1e-9)
        segment = np.clip(np.searchsorted(knot_times, samples, side="right") - 1, 0, T - 1)
        both_known = known[segment] & known[segment + 1]
        speed = np.linalg.norm(knots[segment + 1] - knots[segment], axis=1) \
            / (knot_times[segment + 1] - knot_times[segment])
        np.testing.assert_allclose(agents.speed[a], np.where(both_known, speed, 0.0),
                                   rtol=0, atol=1e-12)
        on_known_knot = np.array([any(abs(t - knot_times[j]) < 1e-6 and known[j]
                                      for j in range(T + 1)) for t in samples])
        np.testing.assert_array_equal(agents.valid[a], both_known | on_known_knot)


def test_row_gathers_equal_fancy_indexing():
    rng = np.random.default_rng(0)
    array = rng.normal(size=(7, 5, 4, 2))
    i, j = rng.integers(0, 7, (30, 1)), rng.integers(0, 5, (1, 3))  # broadcast to (30, 3)
    np.testing.assert_array_equal(_take(array, i, j), array[i, j])
    np.testing.assert_array_equal(_take(array, i[:, 0]), array[i[:, 0]])
