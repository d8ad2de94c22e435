"""The sparse temporal 3D detector (Sparse4D / SparseDrive family, written from the method).

``SparseDetector``: N instances (the instance bank's k-means anchors and learned features) are
refined by ``num_layers`` decoder layers. Each layer:

1. self-attention among the instances (with the anchor embedding as positional term; skipped in
   layer 0, where every row's instances are the same bank entries, so it would be a constant),
2. deformable aggregation: 7 fixed keypoints (the box centre and +-0.45 of each extent) plus
   ``num_learned_points`` predicted from the instance feature, in the box's frame, projected into
   every camera and FPN level (`aggregation.DeformableAggregation`),
3. FFN,
4. box refinement (a residual over all 10 box parameters of the layer's anchors), classification
   (nuScenes detection 10, sigmoid) and quality (centerness, yawness) heads.

Each layer's refined boxes, detached, are the next layer's anchors (iterative refinement with
stopped gradients between layers, as in Deformable DETR; each layer is supervised on its own).

Temporal propagation: after layer 0, in rows that continue the previous cycle, the N slots
become [the K instances carried in ``PerceptionState`` (ego-motion compensated, `temporal`), the
top N - K of layer 0 by confidence], so later layers refine old and new instances together.
Rows without a continuous previous cycle keep the N bank instances. The new state holds the
top K of the last layer.

``CameraDetector`` is the perception stage's model: `backbone.CameraBackbone` + ``SparseDetector``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from stabledrive.camera_types import DETECTION_CLASSES, CameraBatch
from stabledrive.config import DetectorConfig, PerceptionConfig
from stabledrive.models.perception.aggregation import DeformableAggregation
from stabledrive.models.perception.backbone import BACKBONE_LEVEL_STRIDES, CameraBackbone
from stabledrive.models.perception.instance_bank import (COS, LOG_H, LOG_L, LOG_W, SIN, VX, VY,
                                                         X, Z, InstanceBank)
from stabledrive.models.perception.state import DetectorOutput, Detections, PerceptionState
from stabledrive.models.perception.temporal import (carry_instances, propagation_validity,
                                                    write_state)

__all__ = ["AnchorEncoder", "CameraDetector", "DecoderLayer", "KeypointGenerator",
           "SparseDetector"]

#: Fixed keypoints in the box frame, as fractions of (l, w, h): centre and +-0.45 per axis.
FIXED_KEYPOINT_SCALES = ((0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0), (0.0, 0.45, 0.0),
                         (0.0, -0.45, 0.0), (0.0, 0.0, 0.45), (0.0, 0.0, -0.45))
#: Prior probability of the classification bias at initialisation (focal-loss practice).
CLASS_PRIOR = 0.01


def _embedding(in_features: int, channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, channels), nn.ReLU(), nn.LayerNorm(channels),
                         nn.Linear(channels, channels), nn.ReLU(), nn.LayerNorm(channels))


def _head(channels: int, out_features: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(channels, channels), nn.ReLU(), nn.LayerNorm(channels),
                         nn.Linear(channels, out_features))


class AnchorEncoder(nn.Module):
    """(B, Q, 10) box parameters -> (B, Q, D) embedding: a sum of per-part MLPs (centre, log
    size, heading, velocity)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.centre = _embedding(3, channels)
        self.size = _embedding(3, channels)
        self.heading = _embedding(2, channels)
        self.velocity = _embedding(2, channels)

    def forward(self, boxes: Tensor) -> Tensor:
        return (self.centre(boxes[..., X:Z + 1]) + self.size(boxes[..., LOG_W:LOG_H + 1])
                + self.heading(boxes[..., SIN:COS + 1]) + self.velocity(boxes[..., VX:VY + 1]))


class KeypointGenerator(nn.Module):
    """Keypoints of each box: fixed fractions of its extent plus learned offsets.

    Learned offsets are ``sigmoid(Linear(feature)) - 0.5`` times the extent (so they stay within
    the box); all points are rotated by the box heading and moved to its centre. Output
    (B, Q, 7 + num_learned, 3) in the lidar frame [m].
    """

    def __init__(self, channels: int, num_learned: int) -> None:
        super().__init__()
        self.fixed: Tensor
        self.register_buffer("fixed", torch.tensor(FIXED_KEYPOINT_SCALES), persistent=False)
        self.num_learned = num_learned
        self.learned = nn.Linear(channels, num_learned * 3) if num_learned else None

    @property
    def num_points(self) -> int:
        return len(FIXED_KEYPOINT_SCALES) + self.num_learned

    def forward(self, boxes: Tensor, features: Tensor) -> Tensor:
        B, Q, _ = boxes.shape
        # extent along the heading (l), across it (w), vertical (h): (B, Q, 1, 3)
        extent = boxes[..., [LOG_L, LOG_W, LOG_H]].exp()[:, :, None]
        scales = self.fixed.expand(B, Q, -1, -1)  # (B, Q, 7, 3)
        if self.learned is not None:
            learned = self.learned(features).reshape(B, Q, self.num_learned, 3).sigmoid() - 0.5
            scales = torch.cat([scales, learned], dim=2)
        local = scales * extent  # (B, Q, P, 3)
        heading = torch.nn.functional.normalize(boxes[..., [COS, SIN]], dim=-1, eps=1e-6)
        cos, sin = heading[..., 0:1, None], heading[..., 1:2, None]  # (B, Q, 1, 1)
        x = cos * local[..., 0:1] - sin * local[..., 1:2]
        y = sin * local[..., 0:1] + cos * local[..., 1:2]
        rotated = torch.cat([x, y, local[..., 2:3]], dim=-1)
        return rotated + boxes[:, :, None, X:Z + 1]


class DecoderLayer(nn.Module):
    """One refinement layer (module docstring, steps 1-4).

    Args:
        cfg: the detector config. channels: D. num_cameras: V. num_classes: NC.
        self_attention: whether the layer starts with self-attention (not in layer 0).
    """

    def __init__(self, cfg: DetectorConfig, channels: int, num_cameras: int, num_classes: int,
                 self_attention: bool) -> None:
        super().__init__()
        D = channels
        self.attention = (nn.MultiheadAttention(D, cfg.num_heads, dropout=cfg.dropout,
                                                batch_first=True) if self_attention else None)
        self.attention_norm = nn.LayerNorm(D) if self_attention else None
        self.keypoints = KeypointGenerator(D, cfg.num_learned_points)
        self.aggregation = DeformableAggregation(D, num_cameras, len(BACKBONE_LEVEL_STRIDES),
                                                 self.keypoints.num_points, cfg.num_groups,
                                                 cfg.min_depth_m,
                                                 camera_embedding=cfg.camera_embedding)
        self.aggregation_norm = nn.LayerNorm(D)
        self.ffn = nn.Sequential(nn.Linear(D, D * cfg.ffn_ratio), nn.ReLU(),
                                 nn.Dropout(cfg.dropout), nn.Linear(D * cfg.ffn_ratio, D),
                                 nn.Dropout(cfg.dropout))
        self.ffn_norm = nn.LayerNorm(D)
        self.dropout = nn.Dropout(cfg.dropout)
        self.refine = _head(D, 10)
        self.classify = _head(D, num_classes)
        self.quality = _head(D, 2)
        last = self.classify[-1]
        assert isinstance(last, nn.Linear)
        nn.init.constant_(last.bias, float(-torch.log(torch.tensor((1 - CLASS_PRIOR)
                                                                   / CLASS_PRIOR))))
        # The refinement starts as the identity (its output layer at zero, as Deformable DETR's
        # box head): the first matches and box losses are those of the k-means anchors, not of
        # anchors moved by a random residual (about +-0.5 on every parameter, log sizes included).
        step = self.refine[-1]
        assert isinstance(step, nn.Linear)
        nn.init.zeros_(step.weight)
        nn.init.zeros_(step.bias)

    def forward(self, features: Tensor, anchors: Tensor, anchor_embed: Tensor,
                pyramid: Sequence[Tensor], batch: CameraBatch) -> Detections:
        """``features`` (B, Q, D) instances, ``anchors`` (B, Q, 10) their boxes, ``anchor_embed``
        (B, Q, D); returns the refined `Detections` (features after the layer)."""
        x = features
        if self.attention is not None and self.attention_norm is not None:
            query = x + anchor_embed
            attended, _ = self.attention(query, query, x, need_weights=False)
            x = self.attention_norm(x + self.dropout(attended))
        keypoints = self.keypoints(anchors, x)
        sampled = self.aggregation(x + anchor_embed, keypoints, pyramid, batch.lidar2img,
                                   batch.image_size, batch.camera_mask)
        x = self.aggregation_norm(x + self.dropout(sampled))
        x = self.ffn_norm(x + self.ffn(x))
        positioned = x + anchor_embed
        return Detections(boxes=anchors + self.refine(positioned),
                          class_logits=self.classify(x),
                          quality_logits=self.quality(positioned), features=x)


def _gather(values: Tensor, index: Tensor) -> Tensor:
    """values (B, Q, F), index (B, S) -> (B, S, F)."""
    return values.gather(1, index[..., None].expand(-1, -1, values.shape[-1]))


class SparseDetector(nn.Module):
    """Instance bank + decoder layers + temporal propagation (module docstring).

    Args:
        cfg: the detector config.
        channels: D (the FPN width).
        anchors: (N, 10) initial anchors (`instance_bank.kmeans_anchors`).
        num_cameras: V.
        max_gap_s: the continuity rule's largest time step [s] (``data.max_continuity_gap_s``).
    """

    def __init__(self, cfg: DetectorConfig, channels: int, anchors: Tensor,
                 num_cameras: int = 6, max_gap_s: float = 1.0) -> None:
        super().__init__()
        if anchors.shape[0] != cfg.num_anchors:
            raise ValueError(f"SparseDetector: {anchors.shape[0]} anchors given, "
                             f"perception.detector.num_anchors is {cfg.num_anchors}")
        self.cfg = cfg
        self.channels = channels
        self.max_gap_s = max_gap_s
        self.bank = InstanceBank(anchors, channels)
        self.anchor_encoder = AnchorEncoder(channels)
        self.layers = nn.ModuleList([
            DecoderLayer(cfg, channels, num_cameras, len(DETECTION_CLASSES),
                         self_attention=index > 0) for index in range(cfg.num_layers)])

    def initial_state(self, batch_size: int, device: torch.device | str = "cpu"
                      ) -> PerceptionState:
        return PerceptionState.initial(batch_size, self.cfg.num_temporal_instances,
                                       self.channels, device)

    def forward(self, pyramid: Sequence[Tensor], batch: CameraBatch, state: PerceptionState
                ) -> tuple[DetectorOutput, PerceptionState]:
        """Detect in one cycle.

        Args:
            pyramid: 4 tensors (B, V, D, H_l, W_l) from `CameraBackbone`.
            batch: this cycle's camera inputs (``lidar2img``, ``camera_mask``, image size, scene,
                timestamp, pose and reset flag of each row).
            state: the previous cycle's state (`PerceptionState.initial` at the start).

        Returns:
            The per-layer detections and the state for the next cycle (detached).
        """
        B = batch.images.shape[0]
        K, N = self.cfg.num_temporal_instances, self.cfg.num_anchors
        valid = propagation_validity(state, batch.scene_ids, batch.timestamps_us, batch.reset,
                                     self.max_gap_s)
        features, anchors = self.bank(B)
        carried = None
        layers: list[Detections] = []
        for index, layer in enumerate(self.layers):
            detections = layer(features, anchors, self.anchor_encoder(anchors), pyramid, batch)
            layers.append(detections)
            features, anchors = detections.features, detections.boxes.detach()
            if index == 0 and K > 0:
                carried = carry_instances(state, batch.lidar2global, batch.timestamps_us, valid)
                if bool(valid.any()):
                    keep = detections.class_logits.detach().max(dim=-1).values.topk(
                        N - K, dim=1).indices  # (B, N - K)
                    row = valid[:, None, None]
                    features = torch.where(row, torch.cat([carried.features,
                                                           _gather(features, keep)], 1),
                                           features)
                    anchors = torch.where(row, torch.cat([carried.boxes,
                                                          _gather(anchors, keep)], 1), anchors)
        output = DetectorOutput(layers=tuple(layers), temporal_valid=valid)
        if K == 0 or carried is None:
            return output, state
        new_state = write_state(output.final, carried.confidence, valid, K,
                                self.cfg.confidence_decay, batch.scene_ids, batch.timestamps_us,
                                batch.lidar2global)
        return output, new_state


class CameraDetector(nn.Module):
    """The perception model: camera images -> 3D detections, with temporal state.

    Args:
        cfg: the perception config.
        anchors: (N, 10) initial instance-bank anchors.
        num_cameras: V.
        max_gap_s: the continuity rule's largest time step [s].
        load_backbone_weights: load ``cfg.backbone_weights`` (False when a checkpoint's weights
            follow anyway).
    """

    def __init__(self, cfg: PerceptionConfig, anchors: Tensor, num_cameras: int = 6,
                 max_gap_s: float = 1.0, load_backbone_weights: bool = True) -> None:
        super().__init__()
        self.backbone = CameraBackbone(cfg.backbone, cfg.d_model,
                                       cfg.backbone_weights if load_backbone_weights else "none",
                                       cfg.resolved_backbone_norm)
        self.detector = SparseDetector(cfg.detector, cfg.d_model, anchors, num_cameras,
                                       max_gap_s)

    def initial_state(self, batch_size: int, device: torch.device | str = "cpu"
                      ) -> PerceptionState:
        return self.detector.initial_state(batch_size, device)

    def forward(self, batch: CameraBatch, state: PerceptionState
                ) -> tuple[DetectorOutput, PerceptionState]:
        return self.detector(self.backbone(batch.images), batch, state)
