"""Box-anchor pieces of the detection head: anchor encoder, key points, refinement.

A box anchor is (..., 11) in the current lidar frame: x, y, z [m], log w, log l, log h,
sin yaw, cos yaw, vx, vy, vz [m/s]. The quality head predicts (centerness, yawness) logits.
Decoding (boxes, scores) is upstream's post-processing in ``perception.sparsedrive_outputs``.
"""

from __future__ import annotations

import torch
from torch import nn

from stabledrive.models.sparsedrive.blocks import Scale, linear_relu_norm

X, Y, Z, W, L, H, SIN_YAW, COS_YAW, VX = 0, 1, 2, 3, 4, 5, 6, 7, 8
BOX_DIMS = 11


class SparseBox3DEncoder(nn.Module):
    """Anchor embedding: position, size, yaw and velocity MLPs, concatenated (the "cat" mode).

    (..., 11) anchors -> (..., sum(embed_dims)); each part is one Linear-ReLU-LN then three
    more (``out_loops=4``).
    """

    def __init__(self, embed_dims: tuple[int, ...], out_loops: int = 4) -> None:
        super().__init__()
        self.pos_fc = nn.Sequential(*linear_relu_norm(embed_dims[0], 1, out_loops, 3))
        self.size_fc = nn.Sequential(*linear_relu_norm(embed_dims[1], 1, out_loops, 3))
        self.yaw_fc = nn.Sequential(*linear_relu_norm(embed_dims[2], 1, out_loops, 2))
        self.vel_fc = nn.Sequential(*linear_relu_norm(embed_dims[3], 1, out_loops, 3))

    def forward(self, box: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.pos_fc(box[..., [X, Y, Z]]), self.size_fc(box[..., [W, L, H]]),
                          self.yaw_fc(box[..., [SIN_YAW, COS_YAW]]),
                          self.vel_fc(box[..., VX:VX + 3])], dim=-1)


class SparseBox3DKeyPointsGenerator(nn.Module):
    """Key points of a box: fixed ones (in units of its size) and learned ones in the box.

    ``fix_scale`` is a non-trainable parameter (it is in upstream's state dict). Learned points
    are (sigmoid(fc(feature)) - 0.5) x size. All are rotated by yaw and moved to the centre.
    """

    def __init__(self, embed_dims: int, num_learnable_pts: int = 0,
                 fix_scale: tuple[tuple[float, ...], ...] = ((0.0, 0.0, 0.0),)) -> None:
        super().__init__()
        self.num_learnable_pts = num_learnable_pts
        self.fix_scale = nn.Parameter(torch.tensor(fix_scale), requires_grad=False)
        self.num_pts = len(fix_scale) + num_learnable_pts
        if num_learnable_pts > 0:
            self.learnable_fc = nn.Linear(embed_dims, num_learnable_pts * 3)

    def forward(self, anchor: torch.Tensor,
                instance_feature: torch.Tensor | None = None) -> torch.Tensor:
        """(B, A, 11) anchors [+ (B, A, D) features] -> (B, A, P, 3) points [m], lidar frame."""
        batch, num_anchor = anchor.shape[:2]
        size = anchor[..., None, [W, L, H]].exp()  # (B, A, 1, 3)
        key_points = self.fix_scale * size
        if self.num_learnable_pts > 0 and instance_feature is not None:
            learned = (self.learnable_fc(instance_feature)
                       .reshape(batch, num_anchor, self.num_learnable_pts, 3).sigmoid() - 0.5)
            key_points = torch.cat([key_points, learned * size], dim=-2)
        cos, sin = anchor[..., COS_YAW], anchor[..., SIN_YAW]
        zeros, ones = torch.zeros_like(cos), torch.ones_like(cos)
        rotation = torch.stack([cos, -sin, zeros, sin, cos, zeros, zeros, zeros, ones],
                               dim=-1).reshape(batch, num_anchor, 3, 3)
        key_points = torch.matmul(rotation[:, :, None], key_points[..., None]).squeeze(-1)
        return key_points + anchor[..., None, [X, Y, Z]]

    @staticmethod
    def anchor_projection(anchor: torch.Tensor, current_from_previous: torch.Tensor,
                          time_interval: torch.Tensor) -> torch.Tensor:
        """Previous-frame anchors (B, A, 11) into the current frame.

        The centre moves back by velocity x ``time_interval`` (B,) [s] (given as previous -
        current time, so negative: upstream's sign), then the rigid transform (B, 4, 4) rotates
        centre, yaw and velocity.
        """
        transform = current_from_previous.to(anchor.dtype)[:, None]  # (B, 1, 4, 4)
        velocity = anchor[..., VX:]
        center = anchor[..., [X, Y, Z]] - velocity * time_interval[:, None, None]
        center = (torch.matmul(transform[..., :3, :3], center[..., None]).squeeze(-1)
                  + transform[..., :3, 3])
        yaw = torch.matmul(transform[..., :2, :2],
                           anchor[..., [COS_YAW, SIN_YAW], None]).squeeze(-1)  # (cos, sin)
        vel_dims = velocity.shape[-1]
        velocity = torch.matmul(transform[..., :vel_dims, :vel_dims],
                                velocity[..., None]).squeeze(-1)
        return torch.cat([center, anchor[..., [W, L, H]], yaw[..., [1, 0]], velocity], dim=-1)


class SparseBox3DRefinementModule(nn.Module):
    """Box refinement, classification and quality heads of one decoder layer.

    Box: anchor + residual for position/size/yaw; velocity = anchor velocity + predicted
    displacement / dt. Classes from the instance feature; quality from feature + anchor
    embedding.
    """

    def __init__(self, embed_dims: int, num_cls: int, output_dim: int = BOX_DIMS) -> None:
        super().__init__()
        self.layers = nn.Sequential(*linear_relu_norm(embed_dims, 2, 2),
                                    nn.Linear(embed_dims, output_dim), Scale(output_dim))
        self.cls_layers = nn.Sequential(*linear_relu_norm(embed_dims, 1, 2),
                                        nn.Linear(embed_dims, num_cls))
        self.quality_layers = nn.Sequential(*linear_relu_norm(embed_dims, 1, 2),
                                            nn.Linear(embed_dims, 2))

    def forward(self, instance_feature: torch.Tensor, anchor: torch.Tensor,
                anchor_embed: torch.Tensor, time_interval: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> box (B, A, 11), class logits (B, A, C), quality logits (B, A, 2).

        ``time_interval``: (B,) seconds since the previous frame.
        """
        feature = instance_feature + anchor_embed
        delta = self.layers(feature)
        refined = delta[..., :VX] + anchor[..., :VX]
        velocity = delta[..., VX:] / time_interval[:, None, None] + anchor[..., VX:]
        box = torch.cat([refined, velocity], dim=-1)
        return box, self.cls_layers(instance_feature), self.quality_layers(feature)

