"""The numpy stand-ins inside the fast pdm-lite scorer against what they replace: the grid
index against shapely's STRtree, the polyline projections against shapely's
``line_locate_point`` / ``line_interpolate_point`` / ``distance``, and the ego path's
interpolants against scipy's. (The whole scorer against its frozen predecessor:
``test_pdm_lite_reference.py``.)"""

from __future__ import annotations

import numpy as np
import pytest

from stabledrive.data.maps import LanesJsonMapSource
from stabledrive.navsim.evaluate import lane_geometry
from stabledrive.navsim.pdm_lite import scene
from stabledrive.navsim.pdm_lite.map import _BoxIndex
from stabledrive.navsim.pdm_lite.score import PDMLiteConfig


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
    # The pairs: near() finds exactly shapely's dwithin pairs.
    found, _, _ = lines.near(xy, 5.0)
    np.testing.assert_array_equal(np.bincount(found, minlength=len(xy)),
                                  np.bincount(point, minlength=len(xy)))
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
