"""The training losses of SparseDrive's detection and map heads (their targets and weights).

Field defaults are the numbers of SparseDrive's ``projects/configs/sparsedrive_small_stage2.py``
(``det_head`` / ``map_head``: ``sampler``, ``loss_cls``, ``loss_reg``, ``reg_weights``,
``cls_threshold_to_reg``); each docstring names the upstream setting it stands for. Stage 1 uses
the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from stabledrive.config.sparsedrive_motion import MotionPlanningLossConfig

#: Box state slots (x, y, z, log w, log l, log h, sin, cos, vx, vy).
BOX_STATE_DIMS = 10

#: Box layout weights of the matching cost: x, y, z, log w, l, h, sin, cos, vx, vy.
UPSTREAM_BOX_COST_WEIGHTS: tuple[float, ...] = (2.0,) * 3 + (0.5,) * 3 + (0.0,) * 4
#: The loss's weights of the same slots.
UPSTREAM_BOX_LOSS_WEIGHTS: tuple[float, ...] = (2.0,) * 3 + (1.0,) * 7
#: traffic_cone (class 9): no yaw, and no size preference beyond the others'.
UPSTREAM_CLASS_BOX_WEIGHTS: tuple[tuple[int, tuple[float, ...]], ...] = (
    (9, (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0)),
)


@dataclass(frozen=True)
class DetectionLossConfig:
    """Target assignment and losses of the box head.

    Attributes:
        cost_classification: weight of the focal matching cost [sampler.cls_weight].
        cost_box: weight of the L1 matching cost [sampler.box_weight].
        cost_box_weights: per box slot weights of the L1 cost [sampler.reg_weights].
        class_box_weights: (class, per-slot weights) replacing a target's weights of the cost
            and of the loss for that class [sampler.cls_wise_reg_weights: traffic_cone].
        focal_alpha, focal_gamma: focal cost and focal loss [alpha, gamma].
        cost_eps: added inside the cost's logarithms [sampler.eps].
        classification: focal loss weight [loss_cls.loss_weight].
        box: L1 box loss weight [loss_reg.loss_box.loss_weight].
        box_loss_weights: per box slot weights of the loss [det_head.reg_weights].
        centerness, yawness: weights of the quality losses (sigmoid BCE, Gaussian focal)
            [loss_centerness / loss_yawness, default 1.0].
        regression_score_threshold: only matches whose best class probability exceeds this are
            regressed [cls_threshold_to_reg].
        reversible_classes: classes whose yaw may be regressed as yaw + pi
            [loss_reg.cls_allow_reverse: barrier].
    """

    cost_classification: float = 2.0
    cost_box: float = 0.25
    cost_box_weights: tuple[float, ...] = UPSTREAM_BOX_COST_WEIGHTS
    class_box_weights: tuple[tuple[int, tuple[float, ...]], ...] = UPSTREAM_CLASS_BOX_WEIGHTS
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    cost_eps: float = 1e-12
    classification: float = 2.0
    box: float = 0.25
    box_loss_weights: tuple[float, ...] = UPSTREAM_BOX_LOSS_WEIGHTS
    centerness: float = 1.0
    yawness: float = 1.0
    regression_score_threshold: float = 0.05
    reversible_classes: tuple[int, ...] = (5,)

    def __post_init__(self) -> None:
        rows = {"cost_box_weights": self.cost_box_weights,
                "box_loss_weights": self.box_loss_weights}
        rows |= {f"class_box_weights[{label}]": row for label, row in self.class_box_weights}
        for name, row in rows.items():
            if len(row) != BOX_STATE_DIMS:
                raise ValueError(f"DetectionLossConfig.{name} has {len(row)} weights; expected "
                                 f"{BOX_STATE_DIMS} (one per box state slot)")
        _check_probability("DetectionLossConfig", self.regression_score_threshold)


@dataclass(frozen=True)
class MapLossConfig:
    """Target assignment and losses of the polyline head.

    Attributes:
        cost_classification: focal matching cost weight [FocalLossCost.weight].
        cost_points: smooth-L1 matching cost weight [LinesL1Cost.weight].
        cost_beta: the matching cost's smooth-L1 beta, in normalised units [LinesL1Cost.beta].
        focal_alpha, focal_gamma, cost_eps: the focal cost's and loss's constants.
        classification: focal loss weight [loss_cls.loss_weight].
        points: smooth-L1 point loss weight [loss_line.loss_weight].
        points_beta: its beta, in normalised units [loss_line.beta].
        roi_size: (x, y) extent of the map region [m]; points are normalised by it [roi_size].
        regression_score_threshold: as the box head's [cls_threshold_to_reg].
    """

    cost_classification: float = 1.0
    cost_points: float = 10.0
    cost_beta: float = 0.01
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    cost_eps: float = 1e-12
    classification: float = 1.0
    points: float = 10.0
    points_beta: float = 0.01
    roi_size: tuple[float, float] = field(default=(30.0, 60.0))
    regression_score_threshold: float = 0.05

    def __post_init__(self) -> None:
        if len(self.roi_size) != 2 or min(self.roi_size) <= 0:
            raise ValueError(f"MapLossConfig.roi_size {self.roi_size} must be two positive "
                             "extents (x, y) [m]")
        _check_probability("MapLossConfig", self.regression_score_threshold)


@dataclass(frozen=True)
class SparseDriveLossConfig:
    """Every loss of SparseDrive's training: box head, map head, motion-planning head."""

    det: DetectionLossConfig = field(default_factory=DetectionLossConfig)
    map: MapLossConfig = field(default_factory=MapLossConfig)
    motion: MotionPlanningLossConfig = field(default_factory=MotionPlanningLossConfig)


def _check_probability(owner: str, threshold: float) -> None:
    if not 0.0 <= threshold < 1.0:
        raise ValueError(f"{owner}.regression_score_threshold ({threshold}) must be a "
                         "probability in [0, 1)")
