"""The online map head of the camera front end (SPEC §9) and its losses."""

from __future__ import annotations

from dataclasses import dataclass

from stabledrive.config.base import check_positive


@dataclass(frozen=True)
class MapHeadConfig:
    """The online map head (SPEC §9; SparseDrive's sizes by default, its 30 x 60 m BEV region).

    Attributes:
        classes: map element classes, names of ``MapSource`` kinds
            (``stabledrive.data.maps.POLYLINE_KINDS``); the label of a class is its position.
            The default is the bundled lane kinds; with a map-expansion source use e.g.
            ``lane_divider,road_boundary,ped_crossing``.
        directed_classes: classes whose point order means something (a lane centreline runs in
            the traffic direction); every other class matches a polyline and its reverse alike.
        num_instances: M polyline queries per cycle.
        num_temporal_instances: K of them carried into the next cycle (0 = single frame).
        num_points: N points per polyline.
        num_layers: decoder layers (the carried instances join after the first).
        num_heads: self-attention heads. num_groups: aggregation weight groups.
        ffn_ratio: FFN hidden width / D. dropout: attention/FFN dropout.
        keypoint_heights_m: each point is sampled at these heights above the ground [m].
        num_learned_offsets: learned BEV offsets per point and height (keypoints per query =
            N * heights * offsets).
        ground_height_m: the ground's z in the lidar frame [m] (the lidar is ~1.84 m up).
        roi_m: (x, y) extent of the BEV region, centred on the lidar origin [m].
        confidence_decay: a carried instance's confidence is max(decay * previous, current).
        min_depth_m: keypoints at or below this camera depth are invisible [m].
        evaluation_protocol: how the map AP's GT is built (``evaluation.map_protocol``):
            ``"bundled"`` (pieces shorter than 1 m dropped, not simplified, the head's classes:
            the training targets at full resolution) or ``"upstream"`` (SparseDrive's: no
            length filter, ``simplify(0.2)`` on the evaluation GT, its classes ped_crossing /
            divider / boundary where the head's classes provide them, else the head's classes
            as the labelled fallback).
    """

    classes: tuple[str, ...] = ("lane", "lane_connector", "lane_divider", "road_divider",
                                "road_boundary")
    directed_classes: tuple[str, ...] = ("lane", "lane_connector")
    num_instances: int = 100
    num_temporal_instances: int = 33
    num_points: int = 20
    num_layers: int = 6
    num_heads: int = 8
    num_groups: int = 8
    ffn_ratio: int = 4
    dropout: float = 0.1
    keypoint_heights_m: tuple[float, ...] = (0.0, 0.5, -0.5, 1.0, -1.0)
    num_learned_offsets: int = 3
    ground_height_m: float = -1.84
    roi_m: tuple[float, float] = (30.0, 60.0)
    confidence_decay: float = 0.6
    min_depth_m: float = 0.1
    evaluation_protocol: str = "bundled"

    def __post_init__(self) -> None:
        check_positive(self, "num_instances", "num_layers", "num_heads", "num_groups",
                        "ffn_ratio", "num_learned_offsets")
        if not self.classes or len(set(self.classes)) != len(self.classes):
            raise ValueError(f"MapHeadConfig.classes must be distinct and non-empty "
                             f"(got {self.classes})")
        unknown = sorted(set(self.directed_classes) - set(self.classes))
        if unknown:
            raise ValueError(f"MapHeadConfig.directed_classes {unknown} are not in "
                             f"MapHeadConfig.classes {self.classes}")
        if not 0 <= self.num_temporal_instances < self.num_instances:
            raise ValueError(f"MapHeadConfig.num_temporal_instances "
                             f"({self.num_temporal_instances}) must be in [0, "
                             f"MapHeadConfig.num_instances ({self.num_instances}))")
        if self.num_points < 2 or not self.keypoint_heights_m:
            raise ValueError("MapHeadConfig.num_points must be >= 2 and keypoint_heights_m "
                             "non-empty")
        if self.evaluation_protocol not in ("upstream", "bundled"):
            raise ValueError(f"MapHeadConfig.evaluation_protocol must be 'upstream' or "
                             f"'bundled' (got {self.evaluation_protocol!r})")
        if len(self.roi_m) != 2 or min(self.roi_m) <= 0:
            raise ValueError(f"MapHeadConfig.roi_m must be two positive extents (got "
                             f"{self.roi_m})")

    @property
    def num_keypoints(self) -> int:
        """Keypoints per query: N points x heights x learned offsets."""
        return self.num_points * len(self.keypoint_heights_m) * self.num_learned_offsets


@dataclass(frozen=True)
class MapLossConfig:
    """Matching costs and loss weights of the map head (SparseDrive's values by default).

    Attributes:
        match_class_weight, match_points_weight: Hungarian cost = class * focal cost + points *
            mean per-point L1 of ROI-normalised coordinates (minimised over equivalent orders).
        class_weight: weight of the focal classification loss.
        points_weight: weight of the L1 points loss (same normalisation).
        focal_alpha, focal_gamma: the focal loss (and focal matching cost).
    """

    match_class_weight: float = 1.0
    match_points_weight: float = 10.0
    class_weight: float = 1.0
    points_weight: float = 10.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0

