"""Camera scene encoder: detections, online map and ego instance -> the planner's ``SceneTokens``.

The camera counterpart of the oracle ``scene_encoder.SceneEncoder``: same output (one ego token,
A agent tokens, P map tokens, with masks), same context step ([ego; agents] self-attention,
cross-attention to the map, FFN; the oracle's layers, reused), so the planning head, memory,
selection, runner, scaffold, retire and merge run on it unchanged. As in SparseDrive the keys are
the top ``max_agents`` detections and top ``max_polylines`` map instances by score.

Token features (all in the current lidar frame):
    agent: Linear(instance feature) + MLP[centre / 50 m, z / 5 m, cos yaw, sin yaw, l w h / 5 m,
        velocity / 10 m/s, score, class probabilities];
    map: Linear(instance feature) + MLP[points / 50 m, score, class probabilities];
    ego: Linear(ego instance feature): the image only, as SparseDrive's ego instance; with the
        ``model.ego_history_input`` ablation + MLP[past positions / 10 m and their masks] (the
        ego history of ``SceneBatch``, as the oracle reads it). No ego status either way.
The decoded geometry and scores are detached: the perception losses own them; planning
gradients reach perception through the features.

``CameraScene.batch`` is the input ``SceneBatch`` with its agents and map replaced by the
perceived ones (detected boxes: no history, velocity always known; predicted polylines
resampled to the planner's N points), so code that reads agent geometry from the batch (the
motion head's velocity prior, collision-aware rescoring) reads the detections.
``CameraScene.agent_confidence`` (B, A) is each agent's detection confidence, for the rescoring
(obstacles: confidence >= ``rescoring_confidence``; the oracle's agents count as confidence 1).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stabledrive.camera_types import DETECTION_CLASS_OF_CATEGORY, DETECTION_CLASSES
from stabledrive.config import ModelConfig
from stabledrive.data.maps import POLYLINE_KINDS
from stabledrive.models.perception.instance_bank import decode_boxes
from stabledrive.models.perception.map_head import MapInstances
from stabledrive.models.perception.state import Detections
from stabledrive.models.scene_encoder import (
    HISTORY_SCALE_M,
    POSITION_SCALE_M,
    SIZE_SCALE_M,
    SPEED_SCALE_MPS,
    FeedForward,
    MaskedAttention,
    ResidualSublayer,
    SceneTokens,
    mlp,
)
from stabledrive.nuscenes_names import CATEGORIES
from stabledrive.types import SceneBatch

__all__ = ["CameraScene", "CameraSceneEncoder", "resample_polylines", "top_instances"]

#: Vertical positions are scaled by this before the first layer [m].
HEIGHT_SCALE_M = 5.0


def resample_polylines(points: Tensor, num_points: int) -> Tensor:
    """(..., N_in, 2) polylines -> (..., num_points, 2) evenly spaced in arc length, ends kept
    (a polyline of zero length gives copies of its first point)."""
    segment = (points[..., 1:, :] - points[..., :-1, :]).norm(dim=-1)  # (..., N_in - 1)
    arc = torch.cat([torch.zeros_like(segment[..., :1]), segment.cumsum(-1)], dim=-1)
    target = torch.linspace(0.0, 1.0, num_points, device=points.device, dtype=points.dtype)
    target = target * arc[..., -1:]  # (..., num_points)
    upper = torch.searchsorted(arc.contiguous(), target.contiguous(), right=True)
    upper = upper.clamp(1, points.shape[-2] - 1)
    low_arc, high_arc = arc.gather(-1, upper - 1), arc.gather(-1, upper)
    fraction = ((target - low_arc) / (high_arc - low_arc).clamp(min=1e-9)).clamp(0.0, 1.0)
    index = upper[..., None].expand(*upper.shape, 2)
    start = points.gather(-2, index - 1)
    end = points.gather(-2, index)
    return start + fraction[..., None] * (end - start)


def top_instances(scores: Tensor, count: int) -> tuple[Tensor, Tensor]:
    """Indices (B, S) of the ``count`` best instances per row (S = min(count, Q)), best first,
    and a mask (B, count) of the filled slots."""
    S = min(count, scores.shape[1])
    index = scores.topk(S, dim=1).indices
    mask = torch.zeros(scores.shape[0], count, dtype=torch.bool, device=scores.device)
    mask[:, :S] = True
    return index, mask


def _gather(values: Tensor, index: Tensor) -> Tensor:
    """values (B, Q, ...), index (B, S) -> (B, S, ...)."""
    shape = index.shape + values.shape[2:]
    return values.gather(1, index.reshape(index.shape + (1,) * (values.dim() - 2)).expand(shape))


def _pad(values: Tensor, count: int) -> Tensor:
    """(B, S, ...) -> (B, count, ...) with zeros after S."""
    missing = count - values.shape[1]
    if missing == 0:
        return values
    return torch.cat([values, values.new_zeros((values.shape[0], missing) + values.shape[2:])], 1)


#: A representative nuScenes category of each detection class (``SceneBatch.agent_category``).
_CATEGORY_OF_CLASS = torch.tensor([
    CATEGORIES.index(next(category for category, name in DETECTION_CLASS_OF_CATEGORY.items()
                          if name == detection_class))
    for detection_class in DETECTION_CLASSES])


@dataclass(frozen=True)
class CameraScene:
    """The camera encoder's output for one cycle.

    Attributes:
        tokens: the planner's ``SceneTokens`` (ego (B, D), agents (B, A, D), map (B, P, D)).
        batch: the input ``SceneBatch`` with agents = the top A detections and map = the top
            P map instances (see the module docstring).
        agent_confidence: (B, A) float32 detection confidence of each agent (0 on padding).
        agent_index: (B, A) int64 the detection instance each agent came from (for training
            targets; 0 on padding).
        map_index: (B, P) int64 the map instance each polyline came from (0 on padding).
    """

    tokens: SceneTokens
    batch: SceneBatch
    agent_confidence: Tensor
    agent_index: Tensor
    map_index: Tensor


class CameraSceneEncoder(nn.Module):
    """Detections + map instances + ego feature -> ``CameraScene``; with
    ``model.ego_history_input`` (an ablation) the ego token also reads the ego's past poses.

    Args:
        cfg: the planner config (D, heads, norm, Hh, A = max_agents, P = max_polylines, the
            planner's points per polyline).
        perception_channels: D of the perception instances (``perception.d_model``).
        map_classes: the map head's classes (``perception.map.classes``).
        map_points: N of the map head's polylines (``perception.map.num_points``).
    """

    def __init__(self, cfg: ModelConfig, perception_channels: int,
                 map_classes: Sequence[str], map_points: int) -> None:
        super().__init__()
        D, Hh = cfg.d_model, cfg.history_steps
        unknown = [name for name in map_classes if name not in POLYLINE_KINDS]
        if unknown:
            raise ValueError(f"CameraSceneEncoder: map classes {unknown} are not "
                             f"POLYLINE_KINDS {list(POLYLINE_KINDS)}")
        self.history_steps = Hh
        self.max_agents, self.max_polylines = cfg.max_agents, cfg.max_polylines
        self.points_per_polyline = cfg.map_points_per_polyline
        self.kind_of_class: Tensor
        self.register_buffer("kind_of_class", torch.tensor(
            [POLYLINE_KINDS.index(name) for name in map_classes]), persistent=False)
        self.category_of_class: Tensor
        self.register_buffer("category_of_class", _CATEGORY_OF_CLASS.clone(), persistent=False)
        num_det, num_map = len(DETECTION_CLASSES), len(map_classes)
        self.ego_feature = nn.Linear(perception_channels, D)
        # The ego's recorded past poses: the ``model.ego_history_input`` ablation only.
        self.ego_history = mlp(3 * Hh, D, D) if cfg.ego_history_input else None
        self.ego_norm = nn.LayerNorm(D)
        self.agent_feature = nn.Linear(perception_channels, D)
        self.agent_geometry = mlp(11 + num_det, D, D)
        self.agent_norm = nn.LayerNorm(D)
        self.map_feature = nn.Linear(perception_channels, D)
        self.map_geometry = mlp(2 * map_points + 1 + num_map, D, D)
        self.map_norm = nn.LayerNorm(D)
        self.self_attention = ResidualSublayer(
            MaskedAttention(D, cfg.num_heads, cfg.dropout), D, cfg.norm, cfg.dropout)
        self.map_attention = ResidualSublayer(
            MaskedAttention(D, cfg.num_heads, cfg.dropout), D, cfg.norm, cfg.dropout)
        self.feed_forward = ResidualSublayer(
            FeedForward(D, cfg.ffn_ratio, cfg.dropout), D, cfg.norm, cfg.dropout)

    def forward(self, batch: SceneBatch, detections: Detections, map_instances: MapInstances,
                ego_feature: Tensor) -> CameraScene:
        """Encode one cycle.

        Args:
            batch: this cycle's planner inputs (the ego history is read only with
                ``model.ego_history_input``; its agents and map are
                replaced by the perceived ones in ``CameraScene.batch``).
            detections: the detector's final layer (B, Q, ...).
            map_instances: the map head's final layer (B, M, ...).
            ego_feature: (B, Dp) from ``ego_instance.EgoInstance``.

        Returns:
            ``CameraScene``.
        """
        Hh, A, P = self.history_steps, self.max_agents, self.max_polylines
        if batch.ego_history_xy.shape[1] < Hh:
            raise ValueError(f"SceneBatch.ego_history_xy: the encoder reads Hh={Hh} history "
                             f"steps, the batch has {batch.ego_history_xy.shape[1]}")
        agents, agent_mask, agent_index, agent_scene = self._agents(detections, A)
        polylines, map_mask, map_index, map_scene = self._map(map_instances, P)
        ego = self._ego(batch, ego_feature)
        tokens = torch.cat([ego[:, None], agents], dim=1)  # (B, 1 + A, D)
        token_mask = torch.cat([torch.ones_like(agent_mask[:, :1]), agent_mask], dim=1)
        tokens = self.self_attention(tokens, tokens, token_mask)
        tokens = self.map_attention(tokens, polylines, map_mask)
        tokens = self.feed_forward(tokens)
        scene = SceneTokens(ego=tokens[:, 0], agents=tokens[:, 1:], agent_mask=agent_mask,
                            map=polylines, map_mask=map_mask)
        changes = {**agent_scene, **map_scene}
        perceived = dataclasses.replace(batch, **changes)  # type: ignore[arg-type]
        confidence = _pad(_gather(detections.scores.detach(), agent_index), A)
        return CameraScene(tokens=scene, batch=perceived, agent_confidence=confidence,
                           agent_index=_pad(agent_index, A), map_index=_pad(map_index, P))

    def _ego(self, batch: SceneBatch, ego_feature: Tensor) -> Tensor:
        if self.ego_history is None:
            return self.ego_norm(self.ego_feature(ego_feature))
        Hh = self.history_steps
        mask = batch.ego_history_mask[:, :Hh, None].to(ego_feature.dtype)  # (B, Hh, 1)
        xy = batch.ego_history_xy[:, :Hh] / HISTORY_SCALE_M * mask
        history = self.ego_history(torch.cat([xy, mask], dim=-1).flatten(1))  # (B, D)
        return self.ego_norm(self.ego_feature(ego_feature) + history)

    def _agents(self, detections: Detections, count: int
                ) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        scores = detections.scores.detach()  # (B, Q)
        index, mask = top_instances(scores, count)  # (B, S), (B, A)
        boxes = _gather(detections.boxes.detach(), index)  # (B, S, 10)
        centre, size_wlh, yaw, velocity = decode_boxes(boxes)
        size = size_wlh[..., [1, 0, 2]]  # (B, S, 3) length, width, height
        probabilities = _gather(detections.class_logits.detach(), index).sigmoid()
        geometry = torch.cat([
            centre[..., :2] / POSITION_SCALE_M, centre[..., 2:] / HEIGHT_SCALE_M,
            torch.cos(yaw)[..., None], torch.sin(yaw)[..., None], size / SIZE_SCALE_M,
            velocity / SPEED_SCALE_MPS, _gather(scores, index)[..., None], probabilities,
        ], dim=-1)  # (B, S, 11 + NC)
        tokens = self.agent_norm(self.agent_feature(_gather(detections.features, index))
                                 + self.agent_geometry(geometry))
        tokens = _pad(tokens, count) * mask[..., None].to(tokens.dtype)  # padding is zero
        B = index.shape[0]
        Hh_batch = self.history_steps
        labels = probabilities.argmax(dim=-1)  # (B, S)
        scene = {
            "agent_xy": _pad(centre[..., :2], count), "agent_yaw": _pad(yaw, count),
            "agent_size": _pad(size, count), "agent_velocity": _pad(velocity, count),
            "agent_velocity_mask": mask.clone(),
            "agent_category": _pad(self.category_of_class[labels], count),
            "agent_history_xy": centre.new_zeros(B, count, Hh_batch, 2),
            "agent_history_mask": mask.new_zeros(B, count, Hh_batch),
            "agent_mask": mask,
        }
        return tokens, mask, index, scene

    def _map(self, instances: MapInstances, count: int
             ) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        scores = instances.scores.detach()  # (B, M)
        index, mask = top_instances(scores, count)
        points = _gather(instances.points.detach(), index)  # (B, S, N, 2)
        probabilities = _gather(instances.class_logits.detach(), index).sigmoid()
        geometry = torch.cat([points.flatten(-2) / POSITION_SCALE_M,
                              _gather(scores, index)[..., None], probabilities], dim=-1)
        tokens = self.map_norm(self.map_feature(_gather(instances.features, index))
                               + self.map_geometry(geometry))
        tokens = _pad(tokens, count) * mask[..., None].to(tokens.dtype)
        scene = {
            "map_points": _pad(resample_polylines(points, self.points_per_polyline), count),
            "map_kind": _pad(self.kind_of_class[probabilities.argmax(dim=-1)], count),
            "map_mask": mask,
        }
        return tokens, mask, index, scene
