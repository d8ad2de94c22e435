"""What a camera run keeps of each cycle's perception: ``PerceptionRecord``.

A camera cycle planner (``protocol.PerceptionCyclePlanner``) makes an empty record for a run and
fills its rows cycle by cycle; ``evaluation.perception`` scores it (detection mAP / NDS, map
AP). Both camera planners write the same layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["PerceptionRecord"]


@dataclass(frozen=True)
class PerceptionRecord:
    """Per-sample perception outputs of a camera run (N samples, the run's order).

    Attributes:
        detection_valid: (N,) bool the detector used its carried instances.
        map_valid: (N,) bool the map head used its carried instances.
        box_center: (N, Q, 3) float64 [m] the Q most confident final-layer boxes, by
            descending score, in each sample's lidar frame (Q = min(max_boxes, anchors)).
        box_size: (N, Q, 3) float64 width, length, height [m].
        box_yaw: (N, Q) float64 [rad]; box_velocity: (N, Q, 2) float64 [m/s].
        box_label: (N, Q) int64 index into ``DETECTION_CLASSES``; box_score: (N, Q) float32.
        map_points: (N, M, Np, 2) float32 final-layer polylines [m], lidar frame.
        map_class_logits: (N, M, C) float32 their class logits (the map head's classes).
    """

    detection_valid: NDArray[np.bool_]
    map_valid: NDArray[np.bool_]
    box_center: NDArray[np.float64]
    box_size: NDArray[np.float64]
    box_yaw: NDArray[np.float64]
    box_velocity: NDArray[np.float64]
    box_label: NDArray[np.int64]
    box_score: NDArray[np.float32]
    map_points: NDArray[np.float32]
    map_class_logits: NDArray[np.float32]

    @classmethod
    def zeros(cls, count: int, boxes: int, map_instances: int, map_points: int,
              map_classes: int) -> PerceptionRecord:
        """A record of zeros: ``count`` samples, Q = ``boxes`` boxes each, M =
        ``map_instances`` polylines of Np = ``map_points`` points, C = ``map_classes``."""
        N, Q, M = count, boxes, map_instances
        return cls(
            detection_valid=np.zeros(N, bool), map_valid=np.zeros(N, bool),
            box_center=np.zeros((N, Q, 3)), box_size=np.zeros((N, Q, 3)),
            box_yaw=np.zeros((N, Q)), box_velocity=np.zeros((N, Q, 2)),
            box_label=np.zeros((N, Q), np.int64), box_score=np.zeros((N, Q), np.float32),
            map_points=np.zeros((N, M, map_points, 2), np.float32),
            map_class_logits=np.zeros((N, M, map_classes), np.float32))
