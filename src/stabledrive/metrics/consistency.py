"""Trajectory prediction consistency (TPC) between consecutive planning cycles (SPEC §5).

Two variants, reported side by side and named apart:

- :func:`tpc_momad` reproduces the released MomAD evaluator: the same step index of the previous
  evaluated sample's plan in global timestamp order, no pose transform, no reset at scene
  boundaries.
- :func:`tpc_aligned` compares plans at the same future time in the same frame: the previous
  plan is moved into the current lidar frame and shifted by one step.
"""

from __future__ import annotations

import numpy as np

from stabledrive.metrics.l2 import as_positions


def tpc_momad(plans: np.ndarray, timestamps_us: np.ndarray) -> np.ndarray:
    """MomAD-compatible TPC: ||plan_i,h - plan_prev,h|| with prev the previous sample in time.

    Upstream (SparseDrive/MomAD ``NuScenes3DDataset.load_annotations``) sorts the split's infos
    by timestamp and its evaluator compares each evaluated sample with the previous *evaluated*
    one of that order, whatever its scene. So the predecessor here is the previous row in
    global timestamp order of the given samples (ties keep the given order), not the previous
    row of the array: a scene's first sample meets the last sample of the scene before it *in
    time*. The earliest sample is compared with an all-zero plan; both plans stay in their own
    lidar frames.

    Args:
        plans: (N, T, 2) float plan positions, each in its sample's current lidar frame [m].
        timestamps_us: (N,) int sample timestamps [µs].

    Returns:
        (N, T) float64 per-step distances [m] in the order of ``plans``; every entry is a value.
    """
    plans = as_positions(plans, "plans")
    if plans.ndim != 3:
        raise ValueError(f"tpc_momad: plans must have shape (N, T, 2), got {plans.shape}")
    timestamps_us = np.asarray(timestamps_us)
    if timestamps_us.shape != (len(plans),) or timestamps_us.dtype.kind not in "iu":
        raise ValueError(f"tpc_momad: timestamps_us must be an integer array of shape "
                         f"({len(plans)},), got {timestamps_us.dtype} {timestamps_us.shape}")
    order = np.argsort(timestamps_us, kind="stable")  # (N,) rows in time order
    in_time = plans[order]
    previous = np.concatenate([np.zeros_like(in_time[:1]), in_time[:-1]], axis=0)  # (N, T, 2)
    difference = in_time - previous
    values = np.empty(plans.shape[:2])
    values[order] = np.sqrt(difference[..., 0] ** 2 + difference[..., 1] ** 2)
    return values


def current_from_previous(lidar2global: np.ndarray) -> np.ndarray:
    """Transforms from each sample's predecessor's lidar frame into its own.

    current_from_previous[i] = inv(lidar2global[i]) @ lidar2global[i-1], so that
    p_current = current_from_previous[i] @ p_previous for homogeneous points.

    Args:
        lidar2global: (N, 4, 4) float lidar-to-global poses, in sample order.

    Returns:
        (N, 4, 4) float64; row 0, which has no predecessor, is the identity.
    """
    lidar2global = np.asarray(lidar2global, dtype=np.float64)
    if lidar2global.ndim != 3 or lidar2global.shape[1:] != (4, 4):
        raise ValueError(f"lidar2global must have shape (N, 4, 4), got {lidar2global.shape}")
    if not np.isfinite(lidar2global).all():
        raise ValueError("lidar2global contains non-finite values")
    transforms = np.broadcast_to(np.eye(4), lidar2global.shape).copy()
    # solve(A, B) = inv(A) @ B without forming the inverse.
    transforms[1:] = np.linalg.solve(lidar2global[1:], lidar2global[:-1])
    return transforms


def tpc_aligned(
    plans: np.ndarray,
    lidar2global: np.ndarray,
    continuous: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Aligned TPC: our step h against the previous plan's step h+1, in our frame.

    The previous plan's points, taken as (x, y, 0, 1), are moved by
    :func:`current_from_previous` (x, y kept). Keyframes are 0.5 s apart, so its step h+1 and our
    step h name the same future time: value[i, h-1] = ||plan_i,h - moved_{i-1},h+1|| for
    h = 1 .. T-1. A sample has values only if it continues the previous row (``continuous``).

    Args:
        plans: (N, T, 2) float plan positions, each in its sample's current lidar frame [m].
        lidar2global: (N, 4, 4) float lidar-to-global pose of each sample.
        continuous: (N,) bool, True iff row i continues row i-1 in the same scene with
            0 < dt <= 1.0 s (SPEC §2); must be False for row 0.

    Returns:
        values: (N, T-1) float64 distances [m]; 0 where the mask is False.
        mask: (N, T-1) bool, True on rows with a continuous predecessor.
    """
    plans = as_positions(plans, "plans")
    if plans.ndim != 3 or plans.shape[1] < 2:
        raise ValueError(
            f"tpc_aligned: plans must have shape (N, T, 2) with T >= 2, got {plans.shape}"
        )
    num_samples, num_steps = plans.shape[:2]
    lidar2global = np.asarray(lidar2global, dtype=np.float64)
    if lidar2global.shape != (num_samples, 4, 4):
        raise ValueError(
            f"lidar2global must have shape ({num_samples}, 4, 4), got {lidar2global.shape}"
        )
    continuous = np.asarray(continuous)
    if continuous.shape != (num_samples,) or continuous.dtype != bool:
        raise ValueError(
            f"continuous must be a bool array of shape ({num_samples},), got {continuous.dtype} "
            f"{continuous.shape}"
        )
    if num_samples > 0 and continuous[0]:
        raise ValueError(
            "continuous[0] is True, but the first sample has no predecessor in the array"
        )

    transforms = current_from_previous(lidar2global)  # (N, 4, 4)
    previous = np.concatenate([np.zeros_like(plans[:1]), plans[:-1]], axis=0)  # (N, T, 2)
    # Points (x, y, 0, 1): only the first two and the translation column contribute.
    moved = (
        previous @ transforms[:, :2, :2].transpose(0, 2, 1) + transforms[:, None, :2, 3]
    )  # (N, T, 2)
    difference = plans[:, :-1] - moved[:, 1:]  # (N, T-1, 2)
    values = np.sqrt(difference[..., 0] ** 2 + difference[..., 1] ** 2)
    mask = np.broadcast_to(continuous[:, None], (num_samples, num_steps - 1)).copy()
    return np.where(mask, values, 0.0), mask
