"""Collision of a plan's ego box with future GT boxes, MomAD 6 s protocol (SPEC §5).

All positions are in each sample's current lidar frame (x right, y forward, metres); yaw is
counter-clockwise from +x, so straight ahead is pi/2. Boxes are rows [x, y, length, width, yaw]
with the length along the yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stabledrive.metrics.boxes import TOUCH_TOLERANCE_M, box_corners, boxes_overlap
from stabledrive.metrics.l2 import as_positions, step_mask

EGO_LENGTH_M = 4.084
EGO_WIDTH_M = 1.85
# The box centre sits this far ahead of the planned (lidar origin) point, along the yaw.
FORWARD_SHIFT_M = 0.5
# A plan whose last point is closer than this to its first gets yaw pi/2 at every step.
STATIONARY_THRESHOLD_M = 0.5
MIN_LIDAR_POINTS = 1

# Column layout of box rows.
BOX_COLUMNS = ("x", "y", "length", "width", "yaw")


def plan_yaw(
    positions: np.ndarray,
    stationary_threshold_m: float = STATIONARY_THRESHOLD_M,
) -> np.ndarray:
    """Heading along a trajectory, the MomAD/SparseDrive rule.

    With p_0 = (0, 0) prepended, step h (1-based) gets atan2(dy, dx) of p_{h+1} - p_{h-1}
    (central difference); the last step uses p_T - p_{T-1}. If ||p_T - p_1|| < the threshold,
    every step gets pi/2 (straight ahead). atan2(0, 0) = 0, as upstream.

    Args:
        positions: (..., T, 2) float positions in the current lidar frame [m].
        stationary_threshold_m: travel below which the plan counts as stationary [m].

    Returns:
        (..., T) float64 yaw [rad].
    """
    positions = as_positions(positions, "positions")
    origin = np.zeros(positions.shape[:-2] + (1, 2))
    padded = np.concatenate([origin, positions], axis=-2)  # (..., T+1, 2): p_0 .. p_T
    central = padded[..., 2:, :] - padded[..., :-2, :]  # (..., T-1, 2)
    backward = padded[..., -1, :] - padded[..., -2, :]  # (..., 2)
    differences = np.concatenate([central, backward[..., None, :]], axis=-2)  # (..., T, 2)
    yaw = np.arctan2(differences[..., 1], differences[..., 0])
    travel = positions[..., -1, :] - positions[..., 0, :]
    stationary = np.sqrt(travel[..., 0] ** 2 + travel[..., 1] ** 2) < stationary_threshold_m
    return np.where(stationary[..., None], np.pi / 2, yaw)


def ego_boxes_from_plan(
    plans: np.ndarray,
    ego_length_m: float = EGO_LENGTH_M,
    ego_width_m: float = EGO_WIDTH_M,
    forward_shift_m: float = FORWARD_SHIFT_M,
    stationary_threshold_m: float = STATIONARY_THRESHOLD_M,
) -> np.ndarray:
    """Ego boxes along plans: yaw by :func:`plan_yaw`, centre shifted forward along the yaw.

    Args:
        plans: (..., T, 2) float positions of the lidar origin in the current lidar frame [m].
        ego_length_m: ego extent along the yaw [m].
        ego_width_m: ego extent across the yaw [m].
        forward_shift_m: distance from the planned point to the box centre, along the yaw [m].
        stationary_threshold_m: see :func:`plan_yaw` [m].

    Returns:
        (..., T, 5) float64 rows [x, y, length, width, yaw] ([m], [m], [m], [m], [rad]).
    """
    plans = as_positions(plans, "plans")
    yaw = plan_yaw(plans, stationary_threshold_m)
    center_x = plans[..., 0] + forward_shift_m * np.cos(yaw)
    center_y = plans[..., 1] + forward_shift_m * np.sin(yaw)
    return np.stack(
        [
            center_x,
            center_y,
            np.full_like(yaw, ego_length_m),
            np.full_like(yaw, ego_width_m),
            yaw,
        ],
        axis=-1,
    )


def collision_per_step(
    plans: np.ndarray,
    gt: np.ndarray,
    box_offsets: np.ndarray,
    boxes: np.ndarray,
    box_num_lidar_pts: np.ndarray,
    min_lidar_points: int = MIN_LIDAR_POINTS,
    gt_mask: np.ndarray | None = None,
    ego_length_m: float = EGO_LENGTH_M,
    ego_width_m: float = EGO_WIDTH_M,
    forward_shift_m: float = FORWARD_SHIFT_M,
    stationary_threshold_m: float = STATIONARY_THRESHOLD_M,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step collision of each plan, with steps where the GT trajectory collides excluded.

    At step h the ego box of the plan (:func:`ego_boxes_from_plan`) collides if it overlaps,
    touching included, any box of that step with at least ``min_lidar_points`` lidar points.
    The GT trajectory's ego box is tested the same way; where it collides, the plan's
    collision is not counted (upstream ``obj_box_col``). The yaw always uses the whole
    trajectory, whatever the mask.

    Args:
        plans: (N, T, 2) float plan positions in each sample's current lidar frame [m].
        gt: (N, T, 2) float GT ego future positions, same frame [m].
        box_offsets: (N*T + 1,) int, non-decreasing from 0 to M; the boxes of sample i at step
            h (h = 0 .. T-1, i.e. 0.5 s * (h+1)) are rows box_offsets[i*T+h] : box_offsets[i*T+h+1].
        boxes: (M, 5) float rows [x, y, length, width, yaw] in sample i's current lidar frame.
        box_num_lidar_pts: (M,) int lidar points inside each box.
        min_lidar_points: boxes with fewer points are ignored.
        gt_mask: (N, T) bool steps to evaluate (default: all). Masked steps are False in every
            output.
        ego_length_m, ego_width_m, forward_shift_m, stationary_threshold_m: ego box geometry,
            see :func:`ego_boxes_from_plan`.

    Returns:
        collides: (N, T) bool, plan collides and the GT trajectory does not.
        gt_collides: (N, T) bool, the GT trajectory's box collides (upstream ``obj_col``).
        mask: (N, T) bool, the evaluated steps (a copy of gt_mask).
    """
    plans = as_positions(plans, "plans")
    gt = as_positions(gt, "gt")
    if plans.ndim != 3 or gt.shape != plans.shape:
        raise ValueError(
            f"collision_per_step: plans and gt must both have shape (N, T, 2), got {plans.shape} "
            f"and {gt.shape}"
        )
    num_samples, num_steps = plans.shape[:2]
    mask = step_mask(gt_mask, (num_samples, num_steps), "gt_mask")
    box_offsets, boxes, box_num_lidar_pts = _validate_boxes(
        box_offsets, boxes, box_num_lidar_pts, num_samples * num_steps
    )

    # Each box row belongs to one flattened (sample, step) slot i*T + h.
    slot = np.repeat(np.arange(num_samples * num_steps), np.diff(box_offsets))  # (M,)
    usable = (box_num_lidar_pts >= min_lidar_points) & mask.reshape(-1)[slot]  # (M,)
    # Bounding circles discard far pairs cheaply before the exact test; the bound never drops
    # an overlap. Box-side quantities are shared by the plan and the GT passes.
    obstacles = _Obstacles(
        boxes=boxes,
        slot=slot,
        usable=usable,
        x=np.ascontiguousarray(boxes[:, 0]),
        y=np.ascontiguousarray(boxes[:, 1]),
        reach=0.5 * np.hypot(boxes[:, 2], boxes[:, 3]) + 2.0 * TOUCH_TOLERANCE_M,
    )
    geometry = dict(
        ego_length_m=ego_length_m,
        ego_width_m=ego_width_m,
        forward_shift_m=forward_shift_m,
        stationary_threshold_m=stationary_threshold_m,
    )
    plan_boxes = ego_boxes_from_plan(plans, **geometry).reshape(-1, 5)  # (N*T, 5)
    gt_boxes = ego_boxes_from_plan(gt, **geometry).reshape(-1, 5)  # (N*T, 5)
    plan_hits = _any_overlap_per_slot(plan_boxes, obstacles)
    gt_hits = _any_overlap_per_slot(gt_boxes, obstacles)
    gt_collides = gt_hits.reshape(num_samples, num_steps)
    collides = plan_hits.reshape(num_samples, num_steps) & ~gt_collides
    return collides, gt_collides, mask


@dataclass(frozen=True)
class _Obstacles:
    """Box rows with what the circle pre-filter needs, as contiguous (M,) arrays.

    Attributes:
        boxes: (M, 5) rows [x, y, length, width, yaw].
        slot: (M,) int64 flattened (sample, step) slot of each row.
        usable: (M,) bool rows with enough lidar points at an evaluated step.
        x, y: (M,) float64 centres [m].
        reach: (M,) float64 bounding-circle radius plus the touch tolerance [m].
    """

    boxes: np.ndarray
    slot: np.ndarray
    usable: np.ndarray
    x: np.ndarray
    y: np.ndarray
    reach: np.ndarray


def _any_overlap_per_slot(ego_boxes: np.ndarray, obstacles: _Obstacles) -> np.ndarray:
    """Whether each slot's ego box (S, 5) overlaps any usable box of its slot -> (S,) bool."""
    ego_reach = 0.5 * np.hypot(ego_boxes[:, 2], ego_boxes[:, 3])  # (S,)
    reach = obstacles.reach + ego_reach[obstacles.slot]  # (M,)
    dx = obstacles.x - np.ascontiguousarray(ego_boxes[:, 0])[obstacles.slot]
    dy = obstacles.y - np.ascontiguousarray(ego_boxes[:, 1])[obstacles.slot]
    near = np.flatnonzero(obstacles.usable & (dx * dx + dy * dy <= reach * reach))
    ego = ego_boxes[obstacles.slot[near]]  # (P, 5)
    boxes = obstacles.boxes[near]  # (P, 5)
    overlap = boxes_overlap(
        box_corners(ego[:, :2], ego[:, 2], ego[:, 3], ego[:, 4]),
        box_corners(boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4]),
    )
    hits = np.zeros(ego_boxes.shape[0], dtype=bool)
    hits[obstacles.slot[near[overlap]]] = True
    return hits


def _validate_boxes(
    box_offsets: np.ndarray,
    boxes: np.ndarray,
    box_num_lidar_pts: np.ndarray,
    num_slots: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    box_offsets = np.asarray(box_offsets)
    boxes = np.asarray(boxes, dtype=np.float64)
    box_num_lidar_pts = np.asarray(box_num_lidar_pts)
    if boxes.ndim != 2 or boxes.shape[1] != len(BOX_COLUMNS):
        raise ValueError(f"boxes must have shape (M, 5) = {BOX_COLUMNS}, got {boxes.shape}")
    if not np.isfinite(boxes).all():
        raise ValueError("boxes contains non-finite values")
    num_boxes = boxes.shape[0]
    if box_offsets.shape != (num_slots + 1,) or not np.issubdtype(box_offsets.dtype, np.integer):
        raise ValueError(
            f"box_offsets must be an int array of shape (N*T + 1,) = ({num_slots + 1},), "
            f"got {box_offsets.dtype} {box_offsets.shape}"
        )
    if box_offsets[0] != 0 or box_offsets[-1] != num_boxes or (np.diff(box_offsets) < 0).any():
        raise ValueError(
            f"box_offsets must be non-decreasing from 0 to the number of boxes ({num_boxes}), "
            f"got first {box_offsets[0]}, last {box_offsets[-1]}"
        )
    points_are_integers = np.issubdtype(box_num_lidar_pts.dtype, np.integer)
    if box_num_lidar_pts.shape != (num_boxes,) or not points_are_integers:
        raise ValueError(
            f"box_num_lidar_pts must be an int array of shape ({num_boxes},), "
            f"got {box_num_lidar_pts.dtype} {box_num_lidar_pts.shape}"
        )
    return box_offsets, boxes, box_num_lidar_pts
