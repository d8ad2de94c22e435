"""Online map head (SparseDrive / MapTR style): polyline queries refined from the cameras.

M polyline queries live in BEV (the current lidar frame: x right, y forward, metres), each N
points, with C class scores (``MapHeadConfig.classes``). The head is built like the detector
(`detector.SparseDetector`), with polylines where the detector has boxes. Each decoder layer:

1. self-attention among the queries, their point embedding as positional term (skipped in layer
   0, where every row's queries are the same bank entries),
2. deformable aggregation (`aggregation.DeformableAggregation`) at the query's keypoints
   (`MapKeypoints`: every point at fixed heights above the ground, plus learned BEV offsets),
3. FFN,
4. refinement: every point moves by a residual [m]; the classes are scored (sigmoid).

Each layer's refined points, detached, are the next layer's anchors; every layer is supervised
(``training/perception/map_losses.py``).

Temporal propagation follows the detector's rule and state pattern: after layer 0, in rows that
continue the previous cycle (same scene, 0 < dt <= max gap, no reset: `temporal.
propagation_validity`), the M slots become [the K instances carried in ``MapState``, their points
moved into the current frame by ``current_from_previous``, the top M - K of layer 0]; a carried
instance keeps max(decay * its confidence, its new score). Rows without a continuous previous
cycle decode the M bank queries only. Map elements are static, so a carried polyline moves by the
ego motion alone.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from stabledrive.camera_types import CameraBatch
from stabledrive.config import MapHeadConfig
from stabledrive.models.anchors import kmeans
from stabledrive.models.perception.aggregation import DeformableAggregation
from stabledrive.models.perception.backbone import BACKBONE_LEVEL_STRIDES
from stabledrive.models.perception.temporal import (
    current_from_previous,
    propagation_validity,
)
from stabledrive.types import TensorContainer

__all__ = ["MapHead", "MapHeadOutput", "MapInstances", "MapKeypoints", "MapState",
           "compensate_polylines", "default_map_anchors", "kmeans_map_anchors"]

#: Prior probability of the classification bias at initialisation (focal-loss practice).
CLASS_PRIOR = 0.01


@dataclass(frozen=True)
class MapInstances(TensorContainer):
    """The polyline instances of one decoder layer, in the current lidar frame.

    Attributes:
        points: (B, M, N, 2) float32 polyline points [m].
        class_logits: (B, M, C) float32 per-class scores before sigmoid.
        features: (B, M, D) float32 instance features (the planner's map tokens).
    """

    points: Tensor
    class_logits: Tensor
    features: Tensor

    _shapes = {"points": ("B", "M", "N", 2), "class_logits": ("B", "M", "C"),
               "features": ("B", "M", "D")}
    _dtypes = {"points": torch.float32, "class_logits": torch.float32,
               "features": torch.float32}

    @property
    def scores(self) -> Tensor:
        """(B, M) confidence: sigmoid of the best class logit."""
        return self.class_logits.max(dim=-1).values.sigmoid()

    @property
    def labels(self) -> Tensor:
        """(B, M) int64 the best class."""
        return self.class_logits.argmax(dim=-1)


@dataclass(frozen=True)
class MapHeadOutput:
    """What the map head returns for one cycle.

    Attributes:
        layers: the ``MapInstances`` after every decoder layer (the last is final).
        temporal_valid: (B,) bool the row continued the previous cycle.
    """

    layers: tuple[MapInstances, ...]
    temporal_valid: Tensor

    @property
    def final(self) -> MapInstances:
        return self.layers[-1]


@dataclass(frozen=True)
class MapState(TensorContainer):
    """Map instances carried from one cycle to the next; explicit, detached state.

    Same lifecycle as ``state.PerceptionState`` (and the planner's ``MemoryState``): the caller
    owns it, ``map_head(pyramid, batch, state) -> (output, new_state)``.

    Attributes:
        features: (B, K, D) float32 features of the top-K instances.
        points: (B, K, N, 2) float32 their polylines in the lidar frame of the cycle that
            wrote them [m].
        confidence: (B, K) float32 their (decayed) confidence in [0, 1].
        valid: (B,) bool the row holds instances of a real cycle.
        scene_ids: (B,) int64 scene of that cycle.
        timestamps_us: (B,) int64 its timestamp [µs].
        lidar2global: (B, 4, 4) float64 its lidar pose.
    """

    features: Tensor
    points: Tensor
    confidence: Tensor
    valid: Tensor
    scene_ids: Tensor
    timestamps_us: Tensor
    lidar2global: Tensor

    _shapes = {"features": ("B", "K", "D"), "points": ("B", "K", "N", 2),
               "confidence": ("B", "K"), "valid": ("B",), "scene_ids": ("B",),
               "timestamps_us": ("B",), "lidar2global": ("B", 4, 4)}
    _dtypes = {"features": torch.float32, "points": torch.float32, "confidence": torch.float32,
               "valid": torch.bool, "scene_ids": torch.int64, "timestamps_us": torch.int64,
               "lidar2global": torch.float64}

    @classmethod
    def initial(cls, batch_size: int, num_instances: int, num_points: int, channels: int,
                device: torch.device | str = "cpu") -> MapState:
        """An empty state: every row invalid."""
        B, K, N, D = batch_size, num_instances, num_points, channels
        return cls(
            features=torch.zeros(B, K, D, device=device),
            points=torch.zeros(B, K, N, 2, device=device),
            confidence=torch.zeros(B, K, device=device),
            valid=torch.zeros(B, dtype=torch.bool, device=device),
            scene_ids=torch.full((B,), -1, dtype=torch.int64, device=device),
            timestamps_us=torch.zeros(B, dtype=torch.int64, device=device),
            lidar2global=torch.eye(4, dtype=torch.float64, device=device).expand(B, 4, 4).clone(),
        )

    def detach(self) -> MapState:
        return dataclasses.replace(self, features=self.features.detach(),
                                   points=self.points.detach(),
                                   confidence=self.confidence.detach())

    def select_rows(self, rows: Tensor) -> MapState:
        """The state of the given rows (an index tensor)."""
        return dataclasses.replace(self, **{f.name: getattr(self, f.name)[rows]
                                            for f in fields(self)})


def compensate_polylines(points: Tensor, current_from_previous: Tensor) -> Tensor:
    """Ground-plane polylines of the previous lidar frame, in the current lidar frame.

    Args:
        points: (B, K, N, 2) [m], previous frame (taken at z = 0, as the planning cache takes
            its map points).
        current_from_previous: (B, 4, 4) float64 (`temporal.current_from_previous`).

    Returns:
        (B, K, N, 2) x, y of the moved (x, y, 0) points, dtype of ``points``.
    """
    transform = current_from_previous.double()
    moved = torch.einsum("bij,bknj->bkni", transform[:, :2, :2], points.double()) \
        + transform[:, None, None, :2, 3]
    return moved.to(points.dtype)


def default_map_anchors(num_instances: int, num_points: int, roi_m: tuple[float, float]
                        ) -> Tensor:
    """Deterministic anchors without training data: straight 10 m segments on a BEV grid,
    alternately along y (forward) and along x, covering the ROI. (M, N, 2) float32 [m]."""
    columns = max(1, math.ceil(math.sqrt(num_instances * roi_m[0] / roi_m[1])))
    rows = math.ceil(num_instances / columns)
    xs = (np.arange(columns) + 0.5) / columns * roi_m[0] - 0.5 * roi_m[0]
    ys = (np.arange(rows) + 0.5) / rows * roi_m[1] - 0.5 * roi_m[1]
    t = np.linspace(-5.0, 5.0, num_points)
    anchors = []
    for index in range(num_instances):
        x, y = xs[index % columns], ys[index // columns]
        along_y = index % 2 == 0
        anchors.append(np.stack([np.full_like(t, x), y + t] if along_y
                                else [x + t, np.full_like(t, y)], axis=-1))
    return torch.from_numpy(np.stack(anchors)).float()


def kmeans_map_anchors(polylines: NDArray[np.floating], num_instances: int, seed: int) -> Tensor:
    """Anchors from training map GT: k-means of the flattened (N * 2) polylines.

    Args:
        polylines: (G, N, 2) training GT polylines in their lidar frames [m].
        num_instances: M (at most the number of distinct polylines).
        seed: seed of the k-means++ draw.

    Returns:
        (M, N, 2) float32 anchors, sorted by the distance of their middle point from the origin.
    """
    data = np.asarray(polylines, dtype=np.float64)
    G, N, _ = data.shape
    try:
        centres = kmeans(data.reshape(G, N * 2), num_instances, seed).reshape(-1, N, 2)
    except ValueError as error:
        raise ValueError(f"kmeans_map_anchors: {error}; lower perception.map.num_instances"
                         ) from None
    order = np.argsort(np.linalg.norm(centres[:, N // 2], axis=1), kind="stable")
    return torch.from_numpy(centres[order]).float()


def _embedding(in_features: int, channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_features, channels), nn.ReLU(), nn.LayerNorm(channels),
                         nn.Linear(channels, channels), nn.ReLU(), nn.LayerNorm(channels))


def _head(channels: int, out_features: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(channels, channels), nn.ReLU(), nn.LayerNorm(channels),
                         nn.Linear(channels, out_features))


class PolylineEncoder(nn.Module):
    """(B, M, N, 2) polylines [m] -> (B, M, D): an MLP of the points scaled by the ROI half-extent
    (so the ROI maps to [-1, 1]^2)."""

    def __init__(self, num_points: int, channels: int, roi_m: tuple[float, float]) -> None:
        super().__init__()
        self.half_extent: Tensor
        self.register_buffer("half_extent", 0.5 * torch.tensor(roi_m), persistent=False)
        self.mlp = _embedding(2 * num_points, channels)

    def forward(self, points: Tensor) -> Tensor:
        return self.mlp((points / self.half_extent).flatten(-2))


class MapKeypoints(nn.Module):
    """3-D keypoints of each polyline query, in the lidar frame [m].

    For point n, height h and learned offset l: (x_n + dx_nhl, y_n + dy_nhl, ground + h), the
    offsets a linear function of the query feature. Output (B, M, N * H * L, 3).
    """

    def __init__(self, channels: int, num_points: int, heights_m: Sequence[float],
                 num_learned: int, ground_height_m: float) -> None:
        super().__init__()
        self.num_points, self.num_learned = num_points, num_learned
        self.heights: Tensor
        self.register_buffer("heights", torch.tensor(list(heights_m)) + ground_height_m,
                             persistent=False)
        self.offsets = nn.Linear(channels, num_points * len(heights_m) * num_learned * 2)
        nn.init.xavier_uniform_(self.offsets.weight)
        nn.init.zeros_(self.offsets.bias)

    @property
    def num_keypoints(self) -> int:
        return self.num_points * len(self.heights) * self.num_learned

    def forward(self, points: Tensor, features: Tensor) -> Tensor:
        B, M, N, _ = points.shape
        H, L = len(self.heights), self.num_learned
        offsets = self.offsets(features).view(B, M, N, H, L, 2)
        xy = points[:, :, :, None, None, :] + offsets  # (B, M, N, H, L, 2)
        z = self.heights.to(points.dtype)[:, None, None].expand(H, L, 1)
        z = z.expand(B, M, N, H, L, 1)
        return torch.cat([xy, z], dim=-1).reshape(B, M, N * H * L, 3)


class MapDecoderLayer(nn.Module):
    """One refinement layer (module docstring, steps 1-4)."""

    def __init__(self, cfg: MapHeadConfig, channels: int, num_cameras: int,
                 self_attention: bool) -> None:
        super().__init__()
        D = channels
        self.num_points = cfg.num_points
        self.attention = (nn.MultiheadAttention(D, cfg.num_heads, dropout=cfg.dropout,
                                                batch_first=True) if self_attention else None)
        self.attention_norm = nn.LayerNorm(D) if self_attention else None
        self.keypoints = MapKeypoints(D, cfg.num_points, cfg.keypoint_heights_m,
                                      cfg.num_learned_offsets, cfg.ground_height_m)
        self.aggregation = DeformableAggregation(D, num_cameras, len(BACKBONE_LEVEL_STRIDES),
                                                 self.keypoints.num_keypoints, cfg.num_groups,
                                                 cfg.min_depth_m, camera_embedding=True)
        self.aggregation_norm = nn.LayerNorm(D)
        self.ffn = nn.Sequential(nn.Linear(D, D * cfg.ffn_ratio), nn.ReLU(),
                                 nn.Dropout(cfg.dropout), nn.Linear(D * cfg.ffn_ratio, D),
                                 nn.Dropout(cfg.dropout))
        self.ffn_norm = nn.LayerNorm(D)
        self.dropout = nn.Dropout(cfg.dropout)
        self.refine = _head(D, 2 * cfg.num_points)
        self.classify = _head(D, len(cfg.classes))
        last = self.classify[-1]
        assert isinstance(last, nn.Linear)
        nn.init.constant_(last.bias, -math.log((1 - CLASS_PRIOR) / CLASS_PRIOR))

    def forward(self, features: Tensor, anchors: Tensor, anchor_embed: Tensor,
                pyramid: Sequence[Tensor], batch: CameraBatch) -> MapInstances:
        """``features`` (B, M, D), ``anchors`` (B, M, N, 2) [m], ``anchor_embed`` (B, M, D) ->
        the refined ``MapInstances`` (features after the layer)."""
        x = features
        if self.attention is not None and self.attention_norm is not None:
            query = x + anchor_embed
            attended, _ = self.attention(query, query, x, need_weights=False)
            x = self.attention_norm(x + self.dropout(attended))
        keypoints = self.keypoints(anchors, x)  # (B, M, P, 3)
        sampled = self.aggregation(x + anchor_embed, keypoints, pyramid, batch.lidar2img,
                                   batch.image_size, batch.camera_mask)
        x = self.aggregation_norm(x + self.dropout(sampled))
        x = self.ffn_norm(x + self.ffn(x))
        B, M = x.shape[:2]
        residual = self.refine(x + anchor_embed).view(B, M, self.num_points, 2)
        return MapInstances(points=anchors + residual, class_logits=self.classify(x),
                            features=x)


def _gather(values: Tensor, index: Tensor) -> Tensor:
    """values (B, M, ...), index (B, S) -> (B, S, ...)."""
    shape = index.shape + values.shape[2:]
    expanded = index.reshape(index.shape + (1,) * (values.dim() - 2)).expand(shape)
    return values.gather(1, expanded)


class MapHead(nn.Module):
    """Polyline queries + decoder layers + temporal propagation (module docstring).

    Parameters: ``anchors`` (M, N, 2) and ``features`` (M, D) of the query bank, the point
    encoder and the layers.

    Args:
        cfg: the map head config.
        channels: D (the FPN width).
        anchors: (M, N, 2) initial polylines [m] (``kmeans_map_anchors`` or
            ``default_map_anchors``).
        num_cameras: V.
        max_gap_s: the continuity rule's largest time step [s] (``data.max_continuity_gap_s``).
    """

    def __init__(self, cfg: MapHeadConfig, channels: int, anchors: Tensor,
                 num_cameras: int = 6, max_gap_s: float = 1.0) -> None:
        super().__init__()
        expected = (cfg.num_instances, cfg.num_points, 2)
        if tuple(anchors.shape) != expected:
            raise ValueError(f"MapHead: anchors must be (M, N, 2) = {expected}, got "
                             f"{tuple(anchors.shape)}")
        self.cfg = cfg
        self.channels = channels
        self.max_gap_s = max_gap_s
        self.anchors = nn.Parameter(anchors.detach().clone().float())
        self.features = nn.Parameter(torch.empty(cfg.num_instances, channels))
        nn.init.xavier_uniform_(self.features)
        self.anchor_encoder = PolylineEncoder(cfg.num_points, channels, cfg.roi_m)
        self.layers = nn.ModuleList([
            MapDecoderLayer(cfg, channels, num_cameras, self_attention=index > 0)
            for index in range(cfg.num_layers)])

    def initial_state(self, batch_size: int, device: torch.device | str = "cpu") -> MapState:
        return MapState.initial(batch_size, self.cfg.num_temporal_instances,
                                self.cfg.num_points, self.channels, device)

    def forward(self, pyramid: Sequence[Tensor], batch: CameraBatch, state: MapState
                ) -> tuple[MapHeadOutput, MapState]:
        """Map one cycle.

        Args:
            pyramid: 4 tensors (B, V, D, H_l, W_l) from `backbone.CameraBackbone`.
            batch: this cycle's camera inputs.
            state: the previous cycle's state (``initial_state`` at the start).

        Returns:
            The per-layer instances and the state for the next cycle (detached).
        """
        cfg = self.cfg
        B, K, M = batch.batch_size, cfg.num_temporal_instances, cfg.num_instances
        # MapState shares the fields the continuity rule reads (valid, scene_ids,
        # timestamps_us) with PerceptionState.
        valid = propagation_validity(state, batch.scene_ids,  # type: ignore[arg-type]
                                     batch.timestamps_us, batch.reset, self.max_gap_s)
        features = self.features[None].expand(B, -1, -1)
        anchors = self.anchors[None].expand(B, -1, -1, -1)
        carried_confidence = torch.zeros(B, K, device=features.device)
        layers: list[MapInstances] = []
        for index, layer in enumerate(self.layers):
            instances = layer(features, anchors, self.anchor_encoder(anchors), pyramid, batch)
            layers.append(instances)
            features, anchors = instances.features, instances.points.detach()
            if index == 0 and K > 0 and bool(valid.any()):
                transform = current_from_previous(batch.lidar2global, state.lidar2global)
                eye = torch.eye(4, dtype=transform.dtype, device=transform.device)
                transform = torch.where(valid[:, None, None], transform, eye)
                carried_points = compensate_polylines(state.points.detach(), transform)
                keep = instances.class_logits.detach().max(dim=-1).values.topk(
                    M - K, dim=1).indices  # (B, M - K)
                row = valid[:, None, None]
                features = torch.where(row, torch.cat([state.features.detach(),
                                                       _gather(features, keep)], 1), features)
                anchors = torch.where(row[..., None], torch.cat([carried_points,
                                                                 _gather(anchors, keep)], 1),
                                      anchors)
                carried_confidence = torch.where(valid[:, None], state.confidence.detach(), 0.0)
        output = MapHeadOutput(layers=tuple(layers), temporal_valid=valid)
        if K == 0:
            return output, state
        return output, self._write_state(output.final, carried_confidence, valid, batch)

    def _write_state(self, final: MapInstances, carried_confidence: Tensor, valid: Tensor,
                     batch: CameraBatch) -> MapState:
        """The top-K instances of this cycle by confidence, detached (carried slots first)."""
        K = self.cfg.num_temporal_instances
        confidence = final.scores.detach().float()  # (B, M)
        decayed = torch.maximum(confidence[:, :K], self.cfg.confidence_decay * carried_confidence)
        confidence[:, :K] = torch.where(valid[:, None], decayed, confidence[:, :K])
        top, index = confidence.topk(K, dim=1)  # (B, K)
        return MapState(features=_gather(final.features.detach().float(), index),
                        points=_gather(final.points.detach().float(), index),
                        confidence=top, valid=torch.ones_like(valid),
                        scene_ids=batch.scene_ids.clone(),
                        timestamps_us=batch.timestamps_us.clone(),
                        lidar2global=batch.lidar2global.double().clone())
