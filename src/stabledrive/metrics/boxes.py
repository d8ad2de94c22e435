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

# Overlap tests run on flattened chunks of this many pairs to bound the temporaries
# (~30 float64 values of 8 projections per pair).
_CHUNK_PAIRS = 1 << 16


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
    """SAT on (P, 4, 2) corner pairs -> (P,) bool."""
    axes = np.concatenate([_edge_normals(corners_a), _edge_normals(corners_b)], axis=1)  # (P, 8, 2)
    projection_a = axes @ corners_a.transpose(0, 2, 1)  # (P, 8, 4)
    projection_b = axes @ corners_b.transpose(0, 2, 1)  # (P, 8, 4)
    separated = (projection_a.max(axis=2) < projection_b.min(axis=2) - tolerance_m) | (
        projection_b.max(axis=2) < projection_a.min(axis=2) - tolerance_m
    )  # (P, 8)
    return ~separated.any(axis=1)


def _edge_normals(corners: np.ndarray) -> np.ndarray:
    """Unit normals of the 4 edges of (P, 4, 2) polygons -> (P, 4, 2).

    Unit length makes the tolerance a distance in metres. A zero-length edge gets a zero axis,
    on which nothing is ever separated, so degenerate boxes fall back to their other edges.
    """
    edges = np.roll(corners, -1, axis=1) - corners  # (P, 4, 2)
    normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)
    norms = np.sqrt((normals**2).sum(axis=-1, keepdims=True))
    return np.divide(normals, norms, out=np.zeros_like(normals), where=norms > 0)
