"""Typed containers of the detector: its per-cycle output and the instances it carries over.

Dimension names of ``stabledrive.types`` plus: Q detector instances (``num_anchors``), K carried
instances (``num_temporal_instances``), NC detection classes (the nuScenes detection 10), Ld
decoder layers. Boxes use the 10-parameter layout of `instance_bank` in the current lidar frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from stabledrive.types import TensorContainer

__all__ = ["DetectorOutput", "Detections", "PerceptionState"]


@dataclass(frozen=True)
class Detections(TensorContainer):
    """The instances of one decoder layer in the current lidar frame.

    Attributes:
        boxes: (B, Q, 10) float32 box parameters (x, y, z [m], log w, log l, log h [log m],
            sin yaw, cos yaw, vx, vy [m/s]); sin/cos are regressed, not normalised.
        class_logits: (B, Q, NC) float32 per-class scores before sigmoid.
        quality_logits: (B, Q, 2) float32 centerness and yawness before sigmoid.
        features: (B, Q, D) float32 the instance features (the planner's detection tokens).
    """

    boxes: Tensor
    class_logits: Tensor
    quality_logits: Tensor
    features: Tensor

    _shapes = {"boxes": ("B", "Q", 10), "class_logits": ("B", "Q", "NC"),
               "quality_logits": ("B", "Q", 2), "features": ("B", "Q", "D")}
    _dtypes = {"boxes": torch.float32, "class_logits": torch.float32,
               "quality_logits": torch.float32, "features": torch.float32}

    @property
    def scores(self) -> Tensor:
        """(B, Q) confidence: sigmoid of the best class logit."""
        return self.class_logits.max(dim=-1).values.sigmoid()

    @property
    def labels(self) -> Tensor:
        """(B, Q) int64 the best class."""
        return self.class_logits.argmax(dim=-1)


@dataclass(frozen=True)
class DetectorOutput:
    """What the detector returns for one cycle.

    Attributes:
        layers: the `Detections` after every decoder layer (Ld of them, the last is final);
            losses supervise each.
        temporal_valid: (B,) bool the row continued the previous cycle (its carried instances
            took part).
    """

    layers: tuple[Detections, ...]
    temporal_valid: Tensor

    @property
    def final(self) -> Detections:
        return self.layers[-1]


@dataclass(frozen=True)
class PerceptionState(TensorContainer):
    """Detection instances carried from one cycle to the next; explicit, detached state.

    The caller owns it: ``detector(features, batch, state) -> (output, new_state)``. A row's
    instances are used only when the row continues the cycle that wrote them: same scene,
    0 < dt <= the continuity gap, no reset flag (`temporal.propagation_validity`).

    Attributes:
        features: (B, K, D) float32 instance features of the top-K instances.
        boxes: (B, K, 10) float32 their boxes in the lidar frame of the cycle that wrote them.
        confidence: (B, K) float32 their (decayed) confidence in [0, 1].
        valid: (B,) bool the row holds instances of a real cycle.
        scene_ids: (B,) int64 scene of that cycle.
        timestamps_us: (B,) int64 its timestamp [µs].
        lidar2global: (B, 4, 4) float64 its lidar pose.
    """

    features: Tensor
    boxes: Tensor
    confidence: Tensor
    valid: Tensor
    scene_ids: Tensor
    timestamps_us: Tensor
    lidar2global: Tensor

    _shapes = {"features": ("B", "K", "D"), "boxes": ("B", "K", 10), "confidence": ("B", "K"),
               "valid": ("B",), "scene_ids": ("B",), "timestamps_us": ("B",),
               "lidar2global": ("B", 4, 4)}
    _dtypes = {"features": torch.float32, "boxes": torch.float32, "confidence": torch.float32,
               "valid": torch.bool, "scene_ids": torch.int64, "timestamps_us": torch.int64,
               "lidar2global": torch.float64}

    @classmethod
    def initial(cls, batch_size: int, num_instances: int, channels: int,
                device: torch.device | str = "cpu") -> "PerceptionState":
        """An empty state: every row invalid."""
        B, K, D = batch_size, num_instances, channels
        return cls(
            features=torch.zeros(B, K, D, device=device),
            boxes=torch.zeros(B, K, 10, device=device),
            confidence=torch.zeros(B, K, device=device),
            valid=torch.zeros(B, dtype=torch.bool, device=device),
            scene_ids=torch.full((B,), -1, dtype=torch.int64, device=device),
            timestamps_us=torch.zeros(B, dtype=torch.int64, device=device),
            lidar2global=torch.eye(4, dtype=torch.float64, device=device).expand(B, 4, 4).clone(),
        )

    def detach(self) -> "PerceptionState":
        return dataclasses.replace(self, features=self.features.detach(),
                                   boxes=self.boxes.detach(),
                                   confidence=self.confidence.detach())

    def select_rows(self, rows: Tensor) -> "PerceptionState":
        """The state of the given rows (an index tensor)."""
        return dataclasses.replace(self, **{f.name: getattr(self, f.name)[rows]
                                            for f in fields(self)})
