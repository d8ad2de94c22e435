"""Oriented box corners and the batched separating-axis overlap test."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from stabledrive.metrics.boxes import TOUCH_TOLERANCE_M, box_corners, boxes_overlap

shapely_geometry = pytest.importorskip("shapely.geometry")


def _square(center_x: float, center_y: float, side: float = 2.0) -> np.ndarray:
    return box_corners(np.array([center_x, center_y]), side, side, 0.0)


def test_corners_of_axis_aligned_box_are_counter_clockwise_front_first():
    corners = box_corners(np.array([1.0, 2.0]), 4.0, 2.0, 0.0)
    expected = np.array([[3.0, 3.0], [-1.0, 3.0], [-1.0, 1.0], [3.0, 1.0]])
    np.testing.assert_array_equal(corners, expected)


def test_corners_follow_yaw_so_length_points_along_heading():
    # yaw pi/2: the length runs along +y (straight ahead in the lidar frame).
    corners = box_corners(np.array([0.0, 0.0]), 4.0, 2.0, math.pi / 2)
    expected = np.array([[-1.0, 2.0], [-1.0, -2.0], [1.0, -2.0], [1.0, 2.0]])
    np.testing.assert_allclose(corners, expected, atol=1e-15)


@pytest.mark.parametrize("leading", [(), (3,), (2, 5)])
def test_corners_broadcast_over_leading_shapes(leading):
    rng = np.random.default_rng(0)
    xy = rng.normal(size=leading + (2,))
    yaw = rng.uniform(-math.pi, math.pi, size=leading)
    corners = box_corners(xy, 3.0, 1.0, yaw)
    assert corners.shape == leading + (4, 2)
    np.testing.assert_allclose(corners.mean(axis=-2), xy, atol=1e-12)
    edge_lengths = np.linalg.norm(np.roll(corners, -1, axis=-2) - corners, axis=-1)
    expected = np.broadcast_to([3.0, 1.0, 3.0, 1.0], edge_lengths.shape)
    np.testing.assert_allclose(edge_lengths, expected)


def test_edge_contact_counts_as_overlap():
    assert boxes_overlap(_square(0.0, 0.0), _square(2.0, 0.0))
    assert boxes_overlap(_square(0.0, 0.0), _square(2.0, 1.5))


def test_corner_contact_counts_as_overlap():
    assert boxes_overlap(_square(0.0, 0.0), _square(2.0, 2.0))


def test_small_gap_is_not_overlap():
    assert not boxes_overlap(_square(0.0, 0.0), _square(2.0 + 1e-6, 0.0))
    assert not boxes_overlap(_square(0.0, 0.0), _square(2.0 + 1e-6, 2.0 + 1e-6))


def test_gap_within_tolerance_counts_as_touching():
    assert boxes_overlap(_square(0.0, 0.0), _square(2.0 + 0.5 * TOUCH_TOLERANCE_M, 0.0))


def test_containment_is_overlap():
    assert boxes_overlap(_square(0.0, 0.0, side=10.0), _square(1.0, 1.0, side=1.0))
    assert boxes_overlap(_square(1.0, 1.0, side=1.0), _square(0.0, 0.0, side=10.0))


def test_rotated_box_corner_touching_an_edge():
    # A square rotated 45 degrees whose lowest vertex lies exactly on the top edge y = 1.
    half_diagonal = math.sqrt(2.0)
    diamond = box_corners(np.array([0.0, 1.0 + half_diagonal]), 2.0, 2.0, math.pi / 4)
    assert boxes_overlap(_square(0.0, 0.0), diamond)
    lifted = diamond + np.array([0.0, 1e-6])
    assert not boxes_overlap(_square(0.0, 0.0), lifted)


def test_rotated_boxes_whose_bounding_boxes_overlap_but_shapes_do_not():
    # Two long thin bars at 45 degrees side by side: their axis-aligned extents overlap.
    bar_a = box_corners(np.array([0.0, 0.0]), 10.0, 0.5, math.pi / 4)
    bar_b = box_corners(np.array([1.0, -1.0]), 10.0, 0.5, math.pi / 4)
    assert not boxes_overlap(bar_a, bar_b)
    assert boxes_overlap(bar_a, box_corners(np.array([0.2, -0.2]), 10.0, 0.5, math.pi / 4))


def test_overlap_broadcasts_leading_shapes():
    ego = _square(0.0, 0.0)  # (4, 2)
    others = np.stack([_square(1.0, 0.0), _square(5.0, 0.0), _square(0.0, -2.0)])  # (3, 4, 2)
    np.testing.assert_array_equal(boxes_overlap(ego, others), [True, False, True])
    grid = np.broadcast_to(others, (2, 3, 4, 2))
    assert boxes_overlap(grid, ego).shape == (2, 3)


def test_overlap_handles_many_pairs_across_chunks():
    rng = np.random.default_rng(1)
    count = 70_000  # more than one chunk
    centers = rng.uniform(-3.0, 3.0, size=(count, 2))
    result = boxes_overlap(_square(0.0, 0.0), box_corners(centers, 2.0, 2.0, 0.0))
    expected = (np.abs(centers) <= 2.0).all(axis=1)
    np.testing.assert_array_equal(result, expected)


def test_overlap_rejects_bad_shapes():
    with pytest.raises(ValueError, match="corners_a"):
        boxes_overlap(np.zeros((3, 2)), _square(0.0, 0.0))
    with pytest.raises(ValueError, match="corners_b"):
        boxes_overlap(_square(0.0, 0.0), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="xy"):
        box_corners(np.zeros(3), 1.0, 1.0, 0.0)


def _shapely_polygon(corners: np.ndarray):
    return shapely_geometry.Polygon([(float(x), float(y)) for x, y in corners])


box_strategy = st.tuples(
    st.floats(-8.0, 8.0),  # x
    st.floats(-8.0, 8.0),  # y
    st.floats(0.2, 8.0),  # length
    st.floats(0.2, 4.0),  # width
    st.floats(-math.pi, math.pi),  # yaw
)


@settings(derandomize=True, max_examples=400, deadline=None)
@given(box_strategy, box_strategy)
def test_overlap_matches_shapely_intersects(box_a, box_b):
    corners_a = box_corners(np.array(box_a[:2]), *box_a[2:])
    corners_b = box_corners(np.array(box_b[:2]), *box_b[2:])
    polygon_a, polygon_b = _shapely_polygon(corners_a), _shapely_polygon(corners_b)
    # Near-contact pairs are decided by rounding; the explicit tests above cover contact.
    assume(not 0.0 < polygon_a.distance(polygon_b) < 1e-6)
    assert bool(boxes_overlap(corners_a, corners_b)) == polygon_a.intersects(polygon_b)


@settings(derandomize=True, max_examples=200, deadline=None)
@given(
    box_strategy,
    box_strategy,
    st.floats(-math.pi, math.pi),
    st.floats(-100.0, 100.0),
    st.floats(-100.0, 100.0),
)
def test_overlap_is_invariant_under_rigid_motion(box_a, box_b, angle, shift_x, shift_y):
    corners_a = box_corners(np.array(box_a[:2]), *box_a[2:])
    corners_b = box_corners(np.array(box_b[:2]), *box_b[2:])
    assume(not 0.0 < _shapely_polygon(corners_a).distance(_shapely_polygon(corners_b)) < 1e-6)
    rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    shift = np.array([shift_x, shift_y])
    moved_a = corners_a @ rotation.T + shift
    moved_b = corners_b @ rotation.T + shift
    assert boxes_overlap(corners_a, corners_b) == boxes_overlap(moved_a, moved_b)


def test_overlap_does_not_mutate_inputs():
    corners_a = _square(0.0, 0.0)
    corners_b = _square(1.0, 0.5)
    corners_a.setflags(write=False)
    corners_b.setflags(write=False)
    boxes_overlap(corners_a, corners_b)
    np.testing.assert_array_equal(corners_a, _square(0.0, 0.0))
