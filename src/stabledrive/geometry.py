"""Pure SE(3)/SE(2) and box maths in numpy, over any leading batch shape.

Transforms are 4x4 homogeneous matrices named ``a_from_b``: ``a_from_b @ p_b = p_a``. So
``global_from_lidar`` is the lidar pose, and ``current_from_previous = inv(global_from_current)
@ global_from_previous`` moves a point of the previous lidar frame into the current one.
Quaternions are nuScenes order (w, x, y, z). Yaw is counter-clockwise from +x [rad].
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def quaternion_to_matrix(quaternion: ArrayLike) -> Array:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4) in (w, x, y, z) order."""
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> Array:
    """Hamilton products ``a * b`` of quaternions (..., 4) in (w, x, y, z) order."""
    p, q = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    w1, x1, y1, z1 = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    w2, x2, y2, z2 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def quaternion_conjugate(quaternion: ArrayLike) -> Array:
    """The inverse rotation of unit quaternions (..., 4) in (w, x, y, z) order."""
    q = np.asarray(quaternion, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def devkit_yaw(quaternion: ArrayLike) -> Array:
    """Yaw (...,) [rad] as nuscenes-devkit boxes report it: pyquaternion's ``yaw_pitch_roll[0]``.

    ``atan2(2 (w z - x y), 1 - 2 (y^2 + z^2))`` of the normalised quaternion. For yaw-only
    rotations it equals the heading; for a tilted frame (a lidar with small roll/pitch) it differs
    from ``atan2(R10, R00)`` by up to ~1e-3 rad. The MomAD protocol uses this value, so box yaws
    in the cache use it too.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z))


def se3_from_translation_quaternion(translation: ArrayLike, quaternion: ArrayLike) -> Array:
    """Homogeneous transforms (..., 4, 4) from translations (..., 3) and quaternions (..., 4)."""
    t = np.asarray(translation, dtype=np.float64)
    rotation = quaternion_to_matrix(quaternion)
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def invert_se3(a_from_b: ArrayLike) -> Array:
    """``b_from_a`` for rigid transforms (..., 4, 4), exact for orthonormal rotations."""
    m = np.asarray(a_from_b, dtype=np.float64)
    rotation_t = np.swapaxes(m[..., :3, :3], -1, -2)
    out = np.zeros_like(m)
    out[..., :3, :3] = rotation_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation_t, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_transform(global_from_a: ArrayLike, global_from_b: ArrayLike) -> Array:
    """``a_from_b = inv(global_from_a) @ global_from_b`` (..., 4, 4)."""
    return invert_se3(global_from_a) @ np.asarray(global_from_b, dtype=np.float64)


def transform_points(a_from_b: ArrayLike, points_b: ArrayLike) -> Array:
    """Move points (..., M, 3) or (..., M, 2) (z = 0) from frame b to frame a.

    ``a_from_b`` is (..., 4, 4), broadcast against the points' leading shape. The output has the
    points' last dimension (a 2-D input returns x, y of the moved (x, y, 0) points).
    """
    m = np.asarray(a_from_b, dtype=np.float64)
    p = np.asarray(points_b, dtype=np.float64)
    dim = p.shape[-1]
    if dim not in (2, 3):
        raise ValueError(f"transform_points: points must end in 2 or 3, got shape {p.shape}")
    if dim == 2:
        p = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], axis=-1)
    moved = np.einsum("...ij,...mj->...mi", m[..., :3, :3], p) + m[..., None, :3, 3]
    return moved[..., :dim]


def yaw_from_matrix(rotation: ArrayLike) -> Array:
    """Yaw (...,) [rad] of rotation matrices (..., 3, 3) or (..., 2, 2): atan2(R10, R00)."""
    r = np.asarray(rotation, dtype=np.float64)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def rotate_yaw(a_from_b: ArrayLike, yaw_b: ArrayLike) -> Array:
    """Yaw in frame a of a heading ``yaw_b`` in frame b.

    Rotates the unit vector (cos yaw, sin yaw) by the top-left 2x2 block of ``a_from_b`` (the
    MomAD convention for future boxes), which is exact for yaw-only rotations and the usual
    projection otherwise.
    """
    m = np.asarray(a_from_b, dtype=np.float64)
    y = np.asarray(yaw_b, dtype=np.float64)
    cos_b, sin_b = np.cos(y), np.sin(y)
    x_a = m[..., 0, 0] * cos_b + m[..., 0, 1] * sin_b
    y_a = m[..., 1, 0] * cos_b + m[..., 1, 1] * sin_b
    return np.arctan2(y_a, x_a)


def wrap_angle(angle: ArrayLike) -> Array:
    """Angles wrapped to [-pi, pi)."""
    a = np.asarray(angle, dtype=np.float64)
    return (a + np.pi) % (2 * np.pi) - np.pi


# Unit-box corner signs (along length, along width), counter-clockwise:
# front-left, rear-left, rear-right, front-right.
_LENGTH_SIGNS = np.array([1.0, -1.0, -1.0, 1.0])
_WIDTH_SIGNS = np.array([1.0, 1.0, -1.0, -1.0])


def box_corners(
    xy: ArrayLike,
    length: ArrayLike,
    width: ArrayLike,
    yaw: ArrayLike,
) -> Array:
    """Corners of oriented rectangles.

    Args:
        xy: (..., 2) box centres [m].
        length: (...) extent along the yaw direction [m]; broadcast against xy[..., 0].
        width: (...) extent across the yaw direction [m]; broadcast likewise.
        yaw: (...) heading [rad], counter-clockwise from +x; broadcast likewise.

    Returns:
        (..., 4, 2) float64 corners in counter-clockwise order: front-left, rear-left,
        rear-right, front-right (front = +yaw direction).
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim < 1 or xy.shape[-1] != 2:
        raise ValueError(f"box_corners: xy must have shape (..., 2), got {xy.shape}")
    center_x, center_y, length, width, yaw = np.broadcast_arrays(
        xy[..., 0],
        xy[..., 1],
        np.asarray(length, dtype=np.float64),
        np.asarray(width, dtype=np.float64),
        np.asarray(yaw, dtype=np.float64),
    )
    cos_yaw = np.cos(yaw)[..., None]
    sin_yaw = np.sin(yaw)[..., None]
    along = 0.5 * length[..., None] * _LENGTH_SIGNS  # (..., 4)
    across = 0.5 * width[..., None] * _WIDTH_SIGNS  # (..., 4)
    corner_x = center_x[..., None] + (cos_yaw * along - sin_yaw * across)
    corner_y = center_y[..., None] + (sin_yaw * along + cos_yaw * across)
    return np.stack([corner_x, corner_y], axis=-1)
