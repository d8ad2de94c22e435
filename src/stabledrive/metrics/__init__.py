"""Pure metric functions of the MomAD 6 s evaluation protocol (SPEC §5), numpy float64."""

from stabledrive.metrics.aggregate import (
    MetricAccumulator,
    cumulative_mean,
    momad_cumulative,
    paper_horizons,
)
from stabledrive.metrics.bootstrap import PairedDifference, horizon_mean, paired_scene_bootstrap
from stabledrive.metrics.boxes import TOUCH_TOLERANCE_M, box_corners, boxes_overlap
from stabledrive.metrics.collision import (
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    FORWARD_SHIFT_M,
    MIN_LIDAR_POINTS,
    STATIONARY_THRESHOLD_M,
    collision_per_step,
    ego_boxes_from_plan,
    plan_yaw,
)
from stabledrive.metrics.consistency import current_from_previous, tpc_aligned, tpc_momad
from stabledrive.metrics.l2 import l2_per_step

__all__ = [
    "EGO_LENGTH_M",
    "EGO_WIDTH_M",
    "FORWARD_SHIFT_M",
    "MIN_LIDAR_POINTS",
    "STATIONARY_THRESHOLD_M",
    "TOUCH_TOLERANCE_M",
    "MetricAccumulator",
    "PairedDifference",
    "box_corners",
    "boxes_overlap",
    "collision_per_step",
    "cumulative_mean",
    "current_from_previous",
    "ego_boxes_from_plan",
    "horizon_mean",
    "l2_per_step",
    "momad_cumulative",
    "paired_scene_bootstrap",
    "paper_horizons",
    "plan_yaw",
    "tpc_aligned",
    "tpc_momad",
]
