"""Per-step L2 error between plans and GT, MomAD 6 s protocol (SPEC §5)."""

from __future__ import annotations

import numpy as np


def as_positions(array: np.ndarray, name: str) -> np.ndarray:
    """Check and convert trajectory positions.

    Args:
        array: (..., T, 2) positions [m], T >= 1, all finite.
        name: the argument's name, for the error message.

    Returns:
        The positions as float64 (the input itself when it already is float64; never written to).
    """
    array = np.asarray(array, dtype=np.float64)
    if array.ndim < 2 or array.shape[-1] != 2 or array.shape[-2] < 1:
        raise ValueError(f"{name} must have shape (..., T, 2) with T >= 1, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains non-finite values")
    return array


def step_mask(mask: np.ndarray | None, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A validated copy of a bool step mask, or all True when ``mask`` is None."""
    if mask is None:
        return np.ones(shape, dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != shape or mask.dtype != bool:
        raise ValueError(
            f"{name} must be a bool array of shape {shape}, got {mask.dtype} {mask.shape}"
        )
    return mask.copy()


def l2_per_step(
    plans: np.ndarray,
    gt: np.ndarray,
    gt_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean distance between plan and GT positions at each step.

    Args:
        plans: (N, T, 2) float plan positions in the current lidar frame [m].
        gt: (N, T, 2) float GT ego future positions, same frame [m].
        gt_mask: (N, T) bool valid GT steps (default: all).

    Returns:
        values: (N, T) float64 ||plan_h - gt_h|| [m]; 0 where the mask is False.
        mask: (N, T) bool, a copy of gt_mask.
    """
    plans = as_positions(plans, "plans")
    gt = as_positions(gt, "gt")
    if plans.ndim != 3 or gt.shape != plans.shape:
        raise ValueError(
            f"l2_per_step: plans and gt must both have shape (N, T, 2), got {plans.shape} and "
            f"{gt.shape}"
        )
    mask = step_mask(gt_mask, plans.shape[:2], "gt_mask")
    difference = plans - gt
    values = np.sqrt(difference[..., 0] ** 2 + difference[..., 1] ** 2)
    return np.where(mask, values, 0.0), mask
