"""SparseDrive's motion-planning head: agent motion and ego plans from the perception instances.

Queries: every detection instance and one ego instance (``InstanceQueue``). Each passes, in the
config's ``operation_order``, through attention over its own queued past (``temp_gnn``), over
the top detections and the ego (``gnn``), over the top map instances (``cross_gnn``), norms and
an FFN; the ``refine`` op then adds mode queries - sine embeddings of the k-means anchors' end
points - and predicts per mode: agent motion (Km modes, Ta steps), ego plans (C commands x K
modes, T steps) and the ego status. The state-dict keys equal upstream's under
``head.motion_plan_head.``; ``motion_anchor`` and ``plan_anchor`` are frozen Parameters as there.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stabledrive.config.sparsedrive_motion import MotionOperation, MotionPlanningConfig
from stabledrive.models.sparsedrive.instance_queue import (InstanceQueue, MotionQueueState,
                                                           QueueReadout)
from stabledrive.models.sparsedrive.blocks import (AsymmetricFFN, MultiheadFlashAttention,
                                                   linear_relu_norm)
from stabledrive.models.sparsedrive.motion_blocks import MotionPlanningRefinementModule
from stabledrive.models.sparsedrive.motion_boxes import COS_YAW, SIN_YAW

__all__ = ["HeadInstances", "MotionPlanningHead", "MotionPlanningOutput", "sine_embedding",
           "top_instances"]


@dataclass(frozen=True)
class HeadInstances:
    """One perception head's output as the motion head reads it (last decoder layer).

    Attributes:
        features: (B, N, D) instance features.
        anchor_embed: (B, N, D) the head's embedding of its anchors.
        logits: (B, N, classes) classification logits.
        anchors: (B, N, A) anchors in the current lidar frame (detection: A = 11, see
            ``motion_boxes``; map: A = 2 x points [m]).
        instance_id: (B, N) int64 tracking ids (-1: none); detections only.
        quality: (B, N, 2) centerness and yawness logits; detections only, the motion decoder
            reads them.
    """

    features: Tensor
    anchor_embed: Tensor
    logits: Tensor
    anchors: Tensor
    instance_id: Tensor | None = None
    quality: Tensor | None = None

    @property
    def confidence(self) -> Tensor:
        """(B, N) the best class's sigmoid score."""
        return self.logits.sigmoid().max(dim=-1).values


@dataclass(frozen=True)
class MotionPlanningOutput:
    """The head's raw predictions, one entry per ``refine`` op (upstream supervises each).

    Increments are per-step displacements [m] in the current lidar frame (x right, y forward).

    Attributes:
        motion_logits: each (B, N, Km).
        motion_increments: each (B, N, Km, Ta, 2).
        plan_logits: each (B, 1, C*K), command-major (index c*K + k).
        plan_increments: each (B, 1, C*K, T, 2).
        plan_status: each (B, 1, S) the predicted ego status.
        plan_queries: each (B, 1, C*K, D) the plan queries the refinement read (after the
            ``plan_memory`` hook of `MotionPlanningHead.forward`, when one was given).
    """

    motion_logits: tuple[Tensor, ...]
    motion_increments: tuple[Tensor, ...]
    plan_logits: tuple[Tensor, ...]
    plan_increments: tuple[Tensor, ...]
    plan_status: tuple[Tensor, ...]
    plan_queries: tuple[Tensor, ...]


AnchorEncoder = Callable[[Tensor], Tensor]
#: (B, 1, C*K, D) plan queries -> the same shape (StableDrive's planning memory, ours).
PlanQueryHook = Callable[[Tensor], Tensor]


def sine_embedding(position: Tensor, width: int) -> Tensor:
    """Sine embedding of BEV points (..., 2) [m] -> (..., width): y's half, then x's half.

    Each half holds sin/cos pairs of ``2 pi * coordinate / 10000 ** (2 i / (width / 2))``
    (DAB-DETR's encoding on raw metres).
    """
    half = width // 2
    exponent = 2 * (torch.arange(half, dtype=torch.float32, device=position.device) // 2) / half
    frequency = 10000.0 ** exponent  # (half,) paired: entries 2i and 2i + 1 are equal

    def encode(coordinate: Tensor) -> Tensor:
        phase = coordinate[..., None] * (2 * math.pi) / frequency  # (..., half)
        return torch.stack([phase[..., 0::2].sin(), phase[..., 1::2].cos()], dim=-1).flatten(-2)

    return torch.cat([encode(position[..., 1]), encode(position[..., 0])], dim=-1)


def top_instances(confidence: Tensor, k: int, *values: Tensor) -> list[Tensor]:
    """The ``k`` most confident instances of each (B, N, F) value -> (B, k, F), best first."""
    index = confidence.topk(k, dim=1).indices  # (B, k)
    return [torch.gather(v, 1, index[..., None].expand(-1, -1, v.shape[-1])) for v in values]


class MotionPlanningHead(nn.Module):
    """SparseDrive's ``MotionPlanningHead`` (eval and training forward; losses elsewhere).

    Args:
        config: sizes and switches.
    """

    def __init__(self, config: MotionPlanningConfig) -> None:
        super().__init__()
        self.config = config
        width = config.embed_dims
        attention_width = width * (2 if config.decouple_attention else 1)
        self.instance_queue = InstanceQueue(config)
        self.layers = nn.ModuleList([self._build(op, attention_width)
                                     for op in config.operation_order])
        self.fc_before: nn.Module = nn.Identity()
        self.fc_after: nn.Module = nn.Identity()
        if config.decouple_attention:
            self.fc_before = nn.Linear(width, attention_width, bias=False)
            self.fc_after = nn.Linear(attention_width, width, bias=False)
        # Placeholders until a checkpoint (or ``set_anchors``) provides the k-means anchors.
        self.motion_anchor = nn.Parameter(torch.zeros(
            config.num_agent_classes, config.agent_modes, config.agent_steps, 2),
            requires_grad=False)
        self.motion_anchor_encoder = nn.Sequential(
            *linear_relu_norm(width, 1, 1, input_dims=config.sine_embed_dims),
            nn.Linear(width, width))
        self.plan_anchor = nn.Parameter(torch.zeros(
            config.num_commands, config.ego_modes, config.plan_anchor_steps, 2),
            requires_grad=False)
        self.plan_anchor_encoder = nn.Sequential(
            *linear_relu_norm(width, 1, 1, input_dims=config.sine_embed_dims),
            nn.Linear(width, width))
        self.reset_parameters()

    def _build(self, op: MotionOperation, attention_width: int) -> nn.Module:
        c = self.config
        if op in (MotionOperation.TEMPORAL_ATTENTION, MotionOperation.AGENT_ATTENTION):
            return MultiheadFlashAttention(attention_width, c.num_heads, c.dropout)
        if op is MotionOperation.MAP_ATTENTION:
            return MultiheadFlashAttention(c.embed_dims, c.num_heads, c.dropout)
        if op is MotionOperation.NORM:
            return nn.LayerNorm(c.embed_dims)
        if op is MotionOperation.FFN:
            return AsymmetricFFN(c.embed_dims, c.embed_dims, c.ffn_hidden_dims, c.dropout)
        return MotionPlanningRefinementModule(c.embed_dims, c.agent_steps, c.agent_modes,
                                              c.ego_steps, c.ego_modes, c.num_commands,
                                              c.status_dims)

    def reset_parameters(self) -> None:
        """Upstream's ``init_weights``: Xavier-uniform for every matrix of the non-refine ops,
        classification biases at prior 0.01; everything else keeps PyTorch's default."""
        for op, layer in zip(self.config.operation_order, self.layers):
            if op is MotionOperation.REFINE:
                assert isinstance(layer, MotionPlanningRefinementModule)
                layer.reset_classification_bias()
                continue
            for parameter in layer.parameters():
                if parameter.dim() > 1:
                    nn.init.xavier_uniform_(parameter)

    def set_anchors(self, motion_anchor: Tensor, plan_anchor: Tensor) -> None:
        """Install the k-means anchors: motion (classes, Km, Ta, 2) in each agent's own frame
        (heading +x) and plans (C, K, steps, 2) in the ego's lidar frame, positions [m]."""
        for name, value in (("motion_anchor", motion_anchor), ("plan_anchor", plan_anchor)):
            target = getattr(self, name)
            if tuple(value.shape) != tuple(target.shape):
                raise ValueError(f"MotionPlanningHead.{name}: expected shape "
                                 f"{tuple(target.shape)}, got {tuple(value.shape)}")
            with torch.no_grad():
                target.copy_(value)

    def agent_motion_anchors(self, detections: HeadInstances) -> Tensor:
        """Each detection's class anchors rotated by its yaw: (B, N, Km, Ta, 2) lidar frame."""
        anchors = self.motion_anchor[detections.logits.sigmoid().argmax(dim=-1)]
        boxes = detections.anchors.detach()
        yaw = torch.atan2(boxes[..., SIN_YAW], boxes[..., COS_YAW])
        cos, sin = yaw.cos()[..., None, None], yaw.sin()[..., None, None]  # (B, N, 1, 1)
        x, y = anchors[..., 0], anchors[..., 1]
        return torch.stack([x * cos - y * sin, x * sin + y * cos], dim=-1)

    def _attend(self, index: int, query: Tensor, key: Tensor, value: Tensor, query_pos: Tensor,
                key_pos: Tensor, key_padding_mask: Tensor | None = None) -> Tensor:
        """The decoupled attention ops: feature ⊕ position queries and keys (2D wide),
        ``fc_before`` on the values and ``fc_after`` back to D (upstream ``graph_model``)."""
        layer = self.layers[index]
        if self.config.decouple_attention:
            out = layer(torch.cat([query, query_pos], dim=-1), torch.cat([key, key_pos], dim=-1),
                        self.fc_before(value), key_padding_mask=key_padding_mask)
        else:
            out = layer(query, key, value, query_pos=query_pos, key_pos=key_pos,
                        key_padding_mask=key_padding_mask)
        return self.fc_after(out)

    def forward(self, detections: HeadInstances, map_instances: HeadInstances,
                front_feature: Tensor, global_from_lidar: Tensor, continuous: Tensor | None,
                anchor_encoder: AnchorEncoder, state: MotionQueueState | None,
                plan_memory: PlanQueryHook | None = None,
                ) -> tuple[MotionPlanningOutput, MotionQueueState]:
        """One frame.

        Args:
            detections: the detection head's output (``instance_id`` required; anchors 11-d).
            map_instances: the map head's output (``anchors`` unused).
            front_feature: (B, D, h, w) the front camera's stride-32 FPN map.
            global_from_lidar: (B, 4, 4) float64 this frame's lidar -> global pose.
            continuous: (B,) bool, the detection instance bank's continuity mask (None on a
                first frame).
            anchor_encoder: the detection head's anchor encoder, (..., 11) -> (..., D).
            state: the previous frame's queue, or None.
            plan_memory: applied to the plan queries right before each ``refine`` op (ours:
                StableDrive's SMM / momentum memory, `sparsedrive.planner`); None = upstream.

        Returns:
            The predictions and the queue state for the next frame.
        """
        c = self.config
        if detections.instance_id is None:
            raise ValueError("MotionPlanningHead: detections.instance_id (B, N) is required")
        batch, num_agents, width = detections.features.shape
        selected, selected_pos = top_instances(detections.confidence, c.num_detections,
                                               detections.features, detections.anchor_embed)
        map_selected, map_selected_pos = top_instances(
            map_instances.confidence, c.num_map_instances, map_instances.features,
            map_instances.anchor_embed)

        readout: QueueReadout = self.instance_queue.read(
            state, detections.features, detections.anchors, detections.instance_id,
            front_feature, global_from_lidar, continuous)
        ego_pos = anchor_encoder(readout.ego_anchor)  # (B, 1, D)
        temporal_pos = anchor_encoder(readout.temporal_anchors).flatten(0, 1)  # (B(N+1), L, D)
        temporal_features = readout.temporal_features.flatten(0, 1)  # (B(N+1), L, D)
        temporal_ignore = readout.temporal_ignore.flatten(0, 1)  # (B(N+1), L)

        motion_mode_query = self.motion_anchor_encoder(sine_embedding(
            self.agent_motion_anchors(detections)[..., -1, :], c.sine_embed_dims))  # (B,N,Km,D)
        plan_mode_query = self.plan_anchor_encoder(sine_embedding(
            self.plan_anchor[..., -1, :], c.sine_embed_dims))  # (C, K, D)
        plan_mode_query = plan_mode_query.flatten(0, 1)[None, None].expand(batch, 1, -1, -1)

        keys = torch.cat([selected, readout.ego_feature], dim=1)  # (B, k + 1, D)
        keys_pos = torch.cat([selected_pos, ego_pos], dim=1)
        feature = torch.cat([detections.features, readout.ego_feature], dim=1)  # (B, N + 1, D)
        pos = torch.cat([detections.anchor_embed, ego_pos], dim=1)

        outputs: list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor]] = []
        plan_queries: list[Tensor] = []
        for index, op in enumerate(c.operation_order):
            layer = self.layers[index]
            if op is MotionOperation.TEMPORAL_ATTENTION:
                feature = self._attend(index, feature.flatten(0, 1)[:, None], temporal_features,
                                       temporal_features, pos.flatten(0, 1)[:, None],
                                       temporal_pos, temporal_ignore)
                feature = feature.reshape(batch, num_agents + 1, width)
            elif op is MotionOperation.AGENT_ATTENTION:
                feature = self._attend(index, feature, keys, keys, pos, keys_pos)
            elif op is MotionOperation.MAP_ATTENTION:
                feature = layer(feature, map_selected, query_pos=pos, key_pos=map_selected_pos)
            elif op in (MotionOperation.NORM, MotionOperation.FFN):
                feature = layer(feature)
            else:
                embedded = feature + pos
                motion_query = motion_mode_query + embedded[:, :num_agents, None]
                plan_query = plan_mode_query + embedded[:, num_agents:, None]
                if plan_memory is not None:
                    plan_query = plan_memory(plan_query)
                plan_queries.append(plan_query)
                outputs.append(layer(motion_query, plan_query, feature[:, num_agents:],
                                     pos[:, num_agents:]))

        next_state = self.instance_queue.close(readout, feature[:, num_agents:], outputs[-1][4],
                                               detections.logits)
        motion_logits, motion_increments, plan_logits, plan_increments, status = zip(*outputs)
        return MotionPlanningOutput(motion_logits=motion_logits,
                                    motion_increments=motion_increments,
                                    plan_logits=plan_logits, plan_increments=plan_increments,
                                    plan_status=status,
                                    plan_queries=tuple(plan_queries)), next_state
