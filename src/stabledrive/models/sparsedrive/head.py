"""The Sparse4D head (SparseDrive's detection and map heads are two instances of it).

A head is a flat list of operations (``layers``, as upstream's ``operation_order``): temporal
and self attention over instances, LayerNorm, deformable aggregation, FFN and refinement. After
the first ``num_single_frame_decoder`` refinements the carried instances join (InstanceBank).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from torch import nn

from stabledrive.models.sparsedrive.aggregation import DeformableFeatureAggregation
from stabledrive.models.sparsedrive.blocks import AsymmetricFFN, MultiheadFlashAttention
from stabledrive.models.sparsedrive.instance_bank import InstanceBank, InstanceBankState

SINGLE_FRAME_BLOCK = ("gnn", "norm", "deformable", "ffn", "norm", "refine")
TEMPORAL_BLOCK = ("temp_gnn", "gnn", "norm", "deformable", "ffn", "norm", "refine")


def operation_order(num_decoder: int, num_single_frame_decoder: int,
                    skip_first: int) -> list[str]:
    """Upstream's op list; ``skip_first``: ops dropped from its start (detection: 2, the first
    gnn + norm; map: 0)."""
    order = (list(SINGLE_FRAME_BLOCK) * num_single_frame_decoder
             + list(TEMPORAL_BLOCK) * (num_decoder - num_single_frame_decoder))
    return order[skip_first:]


@dataclasses.dataclass(frozen=True)
class FrameInputs:
    """One frame's camera inputs and pose for a head (batch B, cameras Ncam).

    Attributes:
        projection_mat: (B, Ncam, 4, 4) current lidar -> image pixels (after resize/crop).
        image_wh: (B, Ncam, 2) network image width, height [px].
        timestamp: (B,) time [s] (float64: differences of seconds since 1970 need it).
        global_from_lidar: (B, 4, 4) float64 current lidar -> global (upstream T_global).
        lidar_from_global: (B, 4, 4) float64 its inverse (upstream T_global_inv).
        command: (B, 3) one-hot driving command [right, left, straight] (upstream
            gt_ego_fut_cmd), read only by the planning decoder; None without planning.
        keep_history: (B,) bool, False where the carried instances must be dropped whatever
            the time gap (a new scene or a reset row; ours: upstream relies on the 2 s gap
            between its scenes); None keeps every row (upstream).
    """

    projection_mat: torch.Tensor
    image_wh: torch.Tensor
    timestamp: torch.Tensor
    global_from_lidar: torch.Tensor
    lidar_from_global: torch.Tensor
    command: torch.Tensor | None = None
    keep_history: torch.Tensor | None = None


@dataclasses.dataclass(frozen=True)
class HeadOutput:
    """Everything one head computes for a frame (A instances, S anchor dims, C classes).

    Attributes:
        classification: per refinement layer (B, A, C) class logits.
        prediction: per refinement layer (B, A, S) refined anchors.
        quality: per refinement layer (B, A, 2) quality logits, or None (map head).
        instance_feature: (B, A, D) final instance features.
        anchor_embed: (B, A, D) embedding of the last layer's input anchors.
        instance_id: (B, A) track ids, or None (map head).
        temporal_mask: (B,) bool, previous instances were merged (None: first frame); what
            upstream's motion head reads as ``instance_bank.mask``.
    """

    classification: list[torch.Tensor]
    prediction: list[torch.Tensor]
    quality: list[torch.Tensor | None]
    instance_feature: torch.Tensor
    anchor_embed: torch.Tensor
    instance_id: torch.Tensor | None
    temporal_mask: torch.Tensor | None


class Sparse4DHead(nn.Module):
    """Sparse instance decoder over multi-camera features.

    Submodules as upstream: ``instance_bank``, ``anchor_encoder``, ``layers`` (one module per
    op), ``fc_before`` / ``fc_after`` (with ``decouple_attn``: the instance width doubles inside
    attention, query and position concatenated; else identities).
    """

    def __init__(self, instance_bank: InstanceBank, anchor_encoder: nn.Module,
                 order: list[str], build_op: dict[str, Callable[[], nn.Module]],
                 embed_dims: int, num_single_frame_decoder: int, decouple_attn: bool,
                 with_instance_id: bool) -> None:
        super().__init__()
        self.operation_order = order
        self.num_single_frame_decoder = num_single_frame_decoder
        self.decouple_attn = decouple_attn
        self.with_instance_id = with_instance_id
        self.instance_bank = instance_bank
        self.anchor_encoder = anchor_encoder
        self.layers = nn.ModuleList(build_op[op]() for op in order)
        if decouple_attn:
            self.fc_before: nn.Module = nn.Linear(embed_dims, embed_dims * 2, bias=False)
            self.fc_after: nn.Module = nn.Linear(embed_dims * 2, embed_dims, bias=False)
        else:
            self.fc_before = nn.Identity()
            self.fc_after = nn.Identity()

    def attend(self, index: int, query: torch.Tensor, query_pos: torch.Tensor,
               key: torch.Tensor | None = None, key_pos: torch.Tensor | None = None,
               value: torch.Tensor | None = None) -> torch.Tensor:
        """Attention op ``index``; with ``decouple_attn`` positions are concatenated, not
        added, and the value goes through ``fc_before``, the result through ``fc_after``."""
        layer = self.layers[index]
        if self.decouple_attn:
            query = torch.cat([query, query_pos], dim=-1)
            if key is not None and key_pos is not None:
                key = torch.cat([key, key_pos], dim=-1)
            query_pos = key_pos = None  # type: ignore[assignment]
        if value is not None:
            value = self.fc_before(value)
        return self.fc_after(layer(query, key, value, query_pos=query_pos, key_pos=key_pos))

    def forward(self, feature_maps: list[torch.Tensor], frame: FrameInputs,
                state: InstanceBankState | None
                ) -> tuple[HeadOutput, InstanceBankState | None]:
        """Decode one frame.

        Args:
            feature_maps: per level (B, Ncam, D, H_l, W_l).
            frame: the frame's camera geometry and pose.
            state: the previous frame's instances of this head, or None (new sequence).

        Returns:
            The head's outputs and the state for the next frame (None if nothing is carried).
        """
        batch = feature_maps[0].shape[0]
        bank = self.instance_bank
        instance_feature, anchor = bank.initial(batch)
        carried, time_interval = bank.carry(state, frame.timestamp, frame.lidar_from_global,
                                            frame.keep_history)
        temp_feature = None if carried is None else carried.feature
        anchor_embed = self.anchor_encoder(anchor)
        temp_anchor_embed = None if carried is None else self.anchor_encoder(carried.anchor)
        classification: list[torch.Tensor] = []
        prediction: list[torch.Tensor] = []
        quality: list[torch.Tensor | None] = []
        cls_logits = None
        for index, op in enumerate(self.operation_order):
            layer = self.layers[index]
            if op == "temp_gnn":
                instance_feature = self.attend(index, instance_feature, anchor_embed,
                                               temp_feature, temp_anchor_embed, temp_feature)
            elif op == "gnn":
                instance_feature = self.attend(index, instance_feature, anchor_embed,
                                               value=instance_feature)
            elif op in ("norm", "ffn"):
                instance_feature = layer(instance_feature)
            elif op == "deformable":
                instance_feature = layer(instance_feature, anchor, anchor_embed, feature_maps,
                                         frame.projection_mat, frame.image_wh)
            elif op == "refine":
                anchor, cls_logits, layer_quality = layer(instance_feature, anchor,
                                                          anchor_embed, time_interval)
                prediction.append(anchor)
                classification.append(cls_logits)
                quality.append(layer_quality)
                if len(prediction) == self.num_single_frame_decoder:
                    instance_feature, anchor = bank.update(instance_feature, anchor,
                                                           cls_logits, carried)
                anchor_embed = self.anchor_encoder(anchor)
                if len(prediction) > self.num_single_frame_decoder and carried is not None:
                    temp_anchor_embed = anchor_embed[:, :bank.num_temp_instances]
            else:
                raise ValueError(f"Sparse4DHead: unknown operation {op!r}")
        assert cls_logits is not None, "the operation order has no refine op"
        instance_id, next_id = None, 0
        if self.with_instance_id:
            instance_id, next_id = bank.assign_instance_id(cls_logits, carried)
        new_state = bank.cache(instance_feature, anchor, cls_logits, carried, frame.timestamp,
                               frame.global_from_lidar, instance_id, next_id)
        output = HeadOutput(classification=classification, prediction=prediction,
                            quality=quality, instance_feature=instance_feature,
                            anchor_embed=anchor_embed, instance_id=instance_id,
                            temporal_mask=None if carried is None else carried.mask)
        return output, new_state


def make_op_builders(embed_dims: int, num_groups: int, num_levels: int, num_cams: int,
                     attn_width: int, dropout: float, attn_drop: float,
                     kps_generator: Callable[[], nn.Module],
                     refine: Callable[[], nn.Module]) -> dict[str, Callable[[], nn.Module]]:
    """Constructors of each op of a head (called once per op; no weights are shared)."""
    return {
        "temp_gnn": lambda: MultiheadFlashAttention(attn_width, num_groups, dropout),
        "gnn": lambda: MultiheadFlashAttention(attn_width, num_groups, dropout),
        "norm": lambda: nn.LayerNorm(embed_dims),
        "ffn": lambda: AsymmetricFFN(embed_dims * 2, embed_dims, embed_dims * 4, dropout),
        "deformable": lambda: DeformableFeatureAggregation(
            embed_dims, num_groups, num_levels, num_cams,
            kps_generator(), attn_drop),
        "refine": refine,
    }


__all__ = ["FrameInputs", "HeadOutput", "Sparse4DHead", "make_op_builders", "operation_order"]
