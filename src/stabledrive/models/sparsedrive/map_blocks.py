"""Polyline-anchor pieces of the map head: anchor encoder, key points, refinement.

A map anchor is (..., N * 2): N (x, y) BEV points [m] of one polyline in the current lidar
frame, flattened.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from stabledrive.models.sparsedrive.blocks import Scale, linear_relu_norm


class SparsePoint3DEncoder(nn.Module):
    """Anchor embedding: (..., N * 2) -> (..., D) through two Linear-ReLU-LN."""

    def __init__(self, embed_dims: int, num_sample: int) -> None:
        super().__init__()
        self.pos_fc = nn.Sequential(*linear_relu_norm(embed_dims, 1, 2, num_sample * 2))

    def forward(self, anchor: torch.Tensor) -> torch.Tensor:
        return self.pos_fc(anchor)


class SparsePoint3DKeyPointsGenerator(nn.Module):
    """Key points of a polyline: each point plus learned BEV offsets, at fixed heights.

    Per point, ``num_learnable_pts`` offsets are learned for each of the ``fix_height``
    heights; z is ``ground_height + height``. (B, A, N * 2) -> (B, A, N * heights * offsets, 3).
    With ``num_learnable_pts == 0`` it has no parameters and serves only `anchor_projection`.
    """

    def __init__(self, embed_dims: int, num_sample: int, num_learnable_pts: int = 0,
                 fix_height: tuple[float, ...] = (0.0,), ground_height: float = 0.0) -> None:
        super().__init__()
        self.num_sample = num_sample
        self.num_learnable_pts = num_learnable_pts
        self.fix_height = np.array(fix_height)
        self.ground_height = ground_height
        self.num_pts = num_sample * len(fix_height) * num_learnable_pts
        if num_learnable_pts > 0:
            self.learnable_fc = nn.Linear(embed_dims, self.num_pts * 2)

    def forward(self, anchor: torch.Tensor, instance_feature: torch.Tensor) -> torch.Tensor:
        batch, num_anchor = anchor.shape[:2]
        num_heights = len(self.fix_height)
        points = anchor.reshape(batch, num_anchor, self.num_sample, 1, 1, 2)
        offsets = self.learnable_fc(instance_feature).reshape(
            batch, num_anchor, self.num_sample, num_heights, self.num_learnable_pts, 2)
        bev = offsets + points  # (B, A, N, heights, offsets, 2)
        heights = bev.new_tensor(self.fix_height) + self.ground_height
        z = heights[:, None, None].expand(num_heights, self.num_learnable_pts, 1)
        z = z.expand(batch, num_anchor, self.num_sample, *z.shape)
        return torch.cat([bev, z], dim=-1).flatten(2, 4)

    def anchor_projection(self, anchor: torch.Tensor, current_from_previous: torch.Tensor,
                          time_interval: torch.Tensor | None = None) -> torch.Tensor:
        """Previous-frame polylines (B, A, N * 2) into the current frame (2D rigid transform of
        (B, 4, 4); ``time_interval`` is unused: map elements do not move)."""
        batch, num_anchor = anchor.shape[:2]
        transform = current_from_previous.to(anchor.dtype)[:, None]  # (B, 1, 4, 4)
        points = anchor.reshape(batch, num_anchor * self.num_sample, 2)
        points = (torch.matmul(transform[..., :2, :2], points[..., None]).squeeze(-1)
                  + transform[..., :2, 3])
        return points.reshape(batch, num_anchor, -1)


class SparsePoint3DRefinementModule(nn.Module):
    """Polyline refinement (anchor + residual) and classification of one decoder layer."""

    def __init__(self, embed_dims: int, num_sample: int, num_cls: int) -> None:
        super().__init__()
        output_dim = num_sample * 2
        self.layers = nn.Sequential(*linear_relu_norm(embed_dims, 2, 2),
                                    nn.Linear(embed_dims, output_dim), Scale(output_dim))
        self.cls_layers = nn.Sequential(*linear_relu_norm(embed_dims, 1, 2),
                                        nn.Linear(embed_dims, num_cls))

    def forward(self, instance_feature: torch.Tensor, anchor: torch.Tensor,
                anchor_embed: torch.Tensor, time_interval: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, None]:
        """-> polylines (B, A, N * 2), class logits (B, A, C), no quality."""
        points = self.layers(instance_feature + anchor_embed) + anchor
        return points, self.cls_layers(instance_feature), None

