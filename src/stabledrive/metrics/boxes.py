"""Oriented boxes in the ground plane: a batched overlap test (corners from ``geometry``).

Frame-agnostic: any right-handed planar frame works (the evaluation uses the current lidar frame,
x right, y forward, metres). Yaw is counter-clockwise from +x and points along the box length.
"""

from __future__ import annotations

import numpy as np

from stabledrive.geometry import box_corners

__all__ = ["TOUCH_TOLERANCE_M", "box_corners", "boxes_overlap"]

# Gap [m] up to which two boxes still count as touching. Touching counts as overlap (shapely's
# `intersects` on closed polygons); the tolerance only absorbs the rounding of the projections
# (~1e-14 m at nuScenes coordinates), far below any physical distance.
TOUCH_TOLERANCE_M = 1e-9

# Overlap tests run on flattened chunks of this many pairs: their temporaries (~100 float64
# values per pair, ~0.8 MB) stay in a core's L2 cache, which makes the test twice as fast as on
# chunks of 10^4 pairs or more.
_CHUNK_PAIRS = 1 << 10
_NEXT_CORNER = [1, 2, 3, 0]


def boxes_overlap(
    corners_a: np.ndarray,
    corners_b: np.ndarray,
    tolerance_m: float = TOUCH_TOLERANCE_M,
) -> np.ndarray:
    """Whether pairs of convex quadrilaterals overlap, touching included.

    Separating-axis test over the edge normals of both polygons: two closed convex polygons are
    disjoint iff their projections onto one of these axes are separated by a positive gap.
    Boxes whose gap on every separating axis is at most ``tolerance_m`` count as overlapping,
    which reproduces shapely's ``Polygon.intersects`` (boundary contact counts) up to rounding.

    Args:
        corners_a: (..., 4, 2) corners of convex quadrilaterals in either winding order [m].
        corners_b: (..., 4, 2) likewise; leading shapes broadcast against corners_a.
        tolerance_m: largest gap [m] still counted as touching.

    Returns:
        (...) bool, True where the pair overlaps or touches.
    """
    corners_a = np.asarray(corners_a, dtype=np.float64)
    corners_b = np.asarray(corners_b, dtype=np.float64)
    for name, corners in (("corners_a", corners_a), ("corners_b", corners_b)):
        if corners.ndim < 2 or corners.shape[-2:] != (4, 2):
            raise ValueError(
                f"boxes_overlap: {name} must have shape (..., 4, 2), got {corners.shape}"
            )
    leading = np.broadcast_shapes(corners_a.shape[:-2], corners_b.shape[:-2])
    flat_a = np.broadcast_to(corners_a, leading + (4, 2)).reshape(-1, 4, 2)
    flat_b = np.broadcast_to(corners_b, leading + (4, 2)).reshape(-1, 4, 2)
    result = np.empty(flat_a.shape[0], dtype=bool)
    for start in range(0, flat_a.shape[0], _CHUNK_PAIRS):
        stop = start + _CHUNK_PAIRS
        result[start:stop] = _overlap_flat(flat_a[start:stop], flat_b[start:stop], tolerance_m)
    return result.reshape(leading)


def _overlap_flat(corners_a: np.ndarray, corners_b: np.ndarray, tolerance_m: float) -> np.ndarray:
    """SAT on (P, 4, 2) corner pairs -> (P,) bool.

    Coordinates go corner-major, (4, P) per axis, so every step is one elementwise operation on
    contiguous (8, P) rows (no small batched matrix products, no reductions over short axes).
    """
    x_a, y_a = (np.ascontiguousarray(corners_a[..., k].T) for k in (0, 1))  # (4, P)
    x_b, y_b = (np.ascontiguousarray(corners_b[..., k].T) for k in (0, 1))
    normals_a, normals_b = _edge_normals(x_a, y_a), _edge_normals(x_b, y_b)
    axis_x = np.concatenate([normals_a[0], normals_b[0]])  # (8, P)
    axis_y = np.concatenate([normals_a[1], normals_b[1]])
    low_a, high_a = _projection_extent(axis_x, axis_y, x_a, y_a)
    low_b, high_b = _projection_extent(axis_x, axis_y, x_b, y_b)
    separated = (high_a < low_b - tolerance_m) | (high_b < low_a - tolerance_m)  # (8, P)
    return ~separated.any(axis=0)


def _projection_extent(axis_x: np.ndarray, axis_y: np.ndarray, x: np.ndarray, y: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) over the 4 corners (x, y (4, P)) of their projections onto the axes
    (8, P) -> each (8, P)."""
    low = axis_x * x[0] + axis_y * y[0]
    high = low.copy()
    for corner in range(1, 4):
        projection = axis_x * x[corner] + axis_y * y[corner]
        np.minimum(low, projection, out=low)
        np.maximum(high, projection, out=high)
    return low, high


def _edge_normals(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (x, y components, each (4, P)) of the 4 edges of polygons given by their
    corner coordinates x, y (4, P); edge k runs from corner k to corner k + 1.

    Unit length makes the tolerance a distance in metres. A zero-length edge gets a zero axis,
    on which nothing is ever separated, so degenerate boxes fall back to their other edges.
    """
    edge_x, edge_y = x[_NEXT_CORNER] - x, y[_NEXT_CORNER] - y
    norm = np.sqrt(edge_x * edge_x + edge_y * edge_y)
    nonzero = norm > 0
    normal_x = np.divide(-edge_y, norm, out=np.zeros_like(norm), where=nonzero)
    normal_y = np.divide(edge_x, norm, out=np.zeros_like(norm), where=nonzero)
    return normal_x, normal_y
