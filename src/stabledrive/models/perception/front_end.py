"""The camera front end as one module: ResNet + FPN, sparse detector, online map head, and the
instances both carry between cycles.

``CameraPerception`` is what the perception stage trains and the base of the camera planner
(``models.camera_planner.CameraPlanner`` subclasses it), so both have the same state-dict names
for these parts -- ``backbone.*``, ``detector.*``, ``map_head.*`` -- and a perception checkpoint
loads into a camera planner tensor for tensor.

``perceive(camera, state) -> PerceptionCycle``: the pyramid of the six images, the detector's
and the map head's per-layer outputs, and the new ``CameraState`` (detached). Each head applies
the planner memory's continuity rule to its own part of the state (same scene, 0 < dt <= the
largest gap, no reset flag).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stabledrive.camera_types import DETECTION_CLASSES, CameraBatch
from stabledrive.config import PerceptionConfig
from stabledrive.models.perception.backbone import CameraBackbone
from stabledrive.models.perception.detector import SparseDetector
from stabledrive.models.perception.heatmap import HeatmapHead
from stabledrive.models.perception.map_head import MapHead, MapHeadOutput, MapState
from stabledrive.models.perception.state import DetectorOutput, PerceptionState
from stabledrive.nuscenes_names import CAMERA_CHANNELS

__all__ = ["CameraPerception", "CameraState", "PerceptionCycle"]


@dataclass(frozen=True)
class CameraState:
    """The perception instances carried between cycles (beside the planner's ``MemoryState``).

    Attributes:
        detection: the detector's carried instances.
        map: the map head's carried instances.
    """

    detection: PerceptionState
    map: MapState

    def detach(self) -> CameraState:
        return CameraState(self.detection.detach(), self.map.detach())

    def to(self, device: torch.device | str) -> CameraState:
        return CameraState(self.detection.to(device), self.map.to(device))

    def select_rows(self, rows: Tensor) -> CameraState:
        return CameraState(self.detection.select_rows(rows), self.map.select_rows(rows))

    def put_rows(self, rows: Tensor, part: CameraState) -> CameraState:
        """A new state with ``rows`` replaced by ``part`` (inputs untouched)."""
        def put(full: object, new: object) -> object:
            changes = {}
            for f in dataclasses.fields(full):  # type: ignore[arg-type]
                value = getattr(full, f.name).clone()
                value[rows] = getattr(new, f.name)
                changes[f.name] = value
            return dataclasses.replace(full, **changes)  # type: ignore[type-var]
        return CameraState(put(self.detection, part.detection),  # type: ignore[arg-type]
                           put(self.map, part.map))  # type: ignore[arg-type]


@dataclass(frozen=True)
class PerceptionCycle:
    """What the front end produced in one cycle.

    Attributes:
        pyramid: 4 FPN levels (B, V, D, H_l, W_l), finest first.
        detections: the detector's per-layer output.
        map: the map head's per-layer output.
        state: the state for the next cycle (detached).
    """

    pyramid: list[Tensor]
    detections: DetectorOutput
    map: MapHeadOutput
    state: CameraState


class CameraPerception(nn.Module):
    """Backbone + detector + map head (module docstring).

    Args:
        perception: the camera front end's config.
        detection_anchors: (N, 10) instance-bank anchors (``kmeans_anchors``).
        map_anchors: (M, N, 2) map anchors [m] (``kmeans_map_anchors`` /
            ``default_map_anchors``).
        max_gap_s: the continuity rule's largest time step [s] (``data.max_continuity_gap_s``).
        load_backbone_weights: load ``perception.backbone_weights`` (False when a checkpoint's
            weights follow anyway).
        with_heatmap: add the training-only centre-heatmap head ``heatmap``
            (`heatmap.HeatmapHead`; the perception stage with ``loss.heatmap_weight > 0``).
    """

    def __init__(self, perception: PerceptionConfig, detection_anchors: Tensor,
                 map_anchors: Tensor, max_gap_s: float = 1.0,
                 load_backbone_weights: bool = True, with_heatmap: bool = False) -> None:
        super().__init__()
        D, V = perception.d_model, len(CAMERA_CHANNELS)
        self.perception_cfg = perception
        self.backbone = CameraBackbone(perception.backbone, D, perception.backbone_weights
                                       if load_backbone_weights else "none",
                                       perception.resolved_backbone_norm)
        self.detector = SparseDetector(perception.detector, D, detection_anchors, V, max_gap_s)
        self.map_head = MapHead(perception.map, D, map_anchors, V, max_gap_s)
        # training-only: the perception stage's auxiliary loss, never part of the front end
        self.heatmap = (HeatmapHead(D, len(DETECTION_CLASSES), perception.loss.heatmap_level)
                        if with_heatmap else None)

    def initial_state(self, batch_size: int, device: torch.device | str | None = None
                      ) -> CameraState:
        """Empty perception state of ``batch_size`` rows (every row invalid)."""
        where = self.map_head.anchors.device if device is None else device
        return CameraState(self.detector.initial_state(batch_size, where),
                           self.map_head.initial_state(batch_size, where))

    def perceive(self, camera: CameraBatch, state: CameraState) -> PerceptionCycle:
        """Run the backbone and both heads on one cycle (module docstring)."""
        pyramid = self.backbone(camera.images)
        detections, detection_state = self.detector(pyramid, camera, state.detection)
        polylines, map_state = self.map_head(pyramid, camera, state.map)
        return PerceptionCycle(pyramid, detections, polylines,
                               CameraState(detection_state, map_state).detach())
