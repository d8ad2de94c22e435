"""Deformable feature aggregation: instance key points projected into every camera and level,
sampled bilinearly and fused with learned, camera-conditioned weights.

The semantics are upstream's pure-PyTorch path (``use_deformable_func=False``): ``grid_sample``
with zero padding and ``align_corners=False``, weights softmaxed jointly over cameras, levels
and points per group. `sample_points_reference` is a per-point loop kept for tests.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from stabledrive.models.sparsedrive.blocks import linear_relu_norm

# Projection matrices are 4 x 4; their first three rows (12 numbers) feed the camera encoder.
CAMERA_EMBED_INPUTS = 12


def project_points(key_points: torch.Tensor, projection_mat: torch.Tensor,
                   image_wh: torch.Tensor | None) -> torch.Tensor:
    """Key points in the lidar frame -> normalised image coordinates per camera.

    Args:
        key_points: (B, A, P, 3) points [m].
        projection_mat: (B, Ncam, 4, 4) lidar -> image pixel homogeneous projection.
        image_wh: (B, Ncam, 2) image width and height [px], or None (pixels are returned).

    Returns:
        (B, Ncam, A, P, 2) (u, v) / (W, H); depth is clamped at 1e-5 before the division, so
        points behind a camera land somewhere and are not masked (as upstream).
    """
    homogeneous = torch.cat([key_points, torch.ones_like(key_points[..., :1])], dim=-1)
    points = torch.matmul(projection_mat[:, :, None, None],
                          homogeneous[:, None, ..., None]).squeeze(-1)  # (B, Ncam, A, P, 4)
    points = points[..., :2] / torch.clamp(points[..., 2:3], min=1e-5)
    if image_wh is not None:
        points = points / image_wh[:, :, None, None]
    return points


def sample_points(feature_maps: list[torch.Tensor], points_2d: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of every level at normalised points.

    Args:
        feature_maps: per level (B, Ncam, D, H_l, W_l).
        points_2d: (B, Ncam, A, P, 2) normalised (u, v) in [0, 1] (outside: zeros).

    Returns:
        (B, A, Ncam, L, P, D).
    """
    batch, num_cams, num_anchor, num_pts = points_2d.shape[:4]
    grid = (points_2d * 2 - 1).flatten(end_dim=1)  # (B * Ncam, A, P, 2) in [-1, 1]
    samples = [F.grid_sample(level.flatten(end_dim=1), grid, mode="bilinear",
                             padding_mode="zeros", align_corners=False)
               for level in feature_maps]  # each (B * Ncam, D, A, P)
    stacked = torch.stack(samples, dim=1)  # (B * Ncam, L, D, A, P)
    stacked = stacked.reshape(batch, num_cams, len(feature_maps), -1, num_anchor, num_pts)
    return stacked.permute(0, 4, 1, 2, 5, 3)


def sample_points_reference(feature_maps: list[torch.Tensor],
                            points_2d: torch.Tensor) -> torch.Tensor:
    """`sample_points` by an explicit loop over points (tests only; slow).

    Pixel centres sit at (i + 0.5) / size in normalised coordinates; a neighbour outside the
    map contributes zero.
    """
    batch, num_cams, num_anchor, num_pts = points_2d.shape[:4]
    channels = feature_maps[0].shape[2]
    out = points_2d.new_zeros(batch, num_anchor, num_cams, len(feature_maps), num_pts, channels)
    for level, feature in enumerate(feature_maps):
        height, width = feature.shape[-2:]
        for b in range(batch):
            for cam in range(num_cams):
                for a in range(num_anchor):
                    for p in range(num_pts):
                        x = float(points_2d[b, cam, a, p, 0]) * width - 0.5
                        y = float(points_2d[b, cam, a, p, 1]) * height - 0.5
                        x0, y0 = math.floor(x), math.floor(y)
                        for dy in (0, 1):
                            for dx in (0, 1):
                                xi, yi = x0 + dx, y0 + dy
                                if 0 <= xi < width and 0 <= yi < height:
                                    weight = ((1 - abs(x - xi)) * (1 - abs(y - yi)))
                                    out[b, a, cam, level, p] += weight * feature[b, cam, :, yi,
                                                                                 xi]
    return out


class DeformableFeatureAggregation(nn.Module):
    """Image features of each instance: sample its key points in all cameras and levels.

    ``output = cat([output_proj(sum_points fuse(samples, weights)), instance_feature])`` (the
    "cat" residual, 2 D wide). Weights come from ``instance_feature + anchor_embed`` plus a
    per-camera embedding of the projection matrix, softmaxed over (camera, level, point) per
    group; while training, whole (camera, point) weights drop with probability ``attn_drop``.
    """

    def __init__(self, embed_dims: int, num_groups: int, num_levels: int, num_cams: int,
                 kps_generator: nn.Module, attn_drop: float = 0.0) -> None:
        super().__init__()
        self.embed_dims = embed_dims
        self.num_groups = num_groups
        self.group_dims = embed_dims // num_groups
        self.num_levels = num_levels
        self.num_cams = num_cams
        self.attn_drop = attn_drop
        self.kps_generator = kps_generator
        self.num_pts: int = kps_generator.num_pts  # type: ignore[assignment]
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.camera_encoder = nn.Sequential(
            *linear_relu_norm(embed_dims, 1, 2, CAMERA_EMBED_INPUTS))
        self.weights_fc = nn.Linear(embed_dims, num_groups * num_levels * self.num_pts)

    def forward(self, instance_feature: torch.Tensor, anchor: torch.Tensor,
                anchor_embed: torch.Tensor, feature_maps: list[torch.Tensor],
                projection_mat: torch.Tensor, image_wh: torch.Tensor | None) -> torch.Tensor:
        """(B, A, D) instances -> (B, A, 2 D); feature maps per level (B, Ncam, D, H, W)."""
        batch, num_anchor = instance_feature.shape[:2]
        key_points = self.kps_generator(anchor, instance_feature)  # (B, A, P, 3)
        weights = self.fusion_weights(instance_feature, anchor_embed, projection_mat)
        samples = sample_points(feature_maps,
                                project_points(key_points, projection_mat, image_wh))
        grouped = samples.reshape(samples.shape[:-1] + (self.num_groups, self.group_dims))
        fused = (weights[..., None] * grouped).sum(dim=2).sum(dim=2)  # (B, A, P, G, D / G)
        features = fused.reshape(batch, num_anchor, self.num_pts, self.embed_dims).sum(dim=2)
        return torch.cat([self.output_proj(features), instance_feature], dim=-1)

    def fusion_weights(self, instance_feature: torch.Tensor, anchor_embed: torch.Tensor,
                       projection_mat: torch.Tensor) -> torch.Tensor:
        """(B, A, Ncam, L, P, G) weights, summing to one over (Ncam, L, P) per group."""
        batch, num_anchor = instance_feature.shape[:2]
        camera_embed = self.camera_encoder(
            projection_mat[:, :, :3].reshape(batch, self.num_cams, -1))  # (B, Ncam, D)
        feature = (instance_feature + anchor_embed)[:, :, None] + camera_embed[:, None]
        weights = (self.weights_fc(feature)  # (B, A, Ncam, L * P * G)
                   .reshape(batch, num_anchor, -1, self.num_groups).softmax(dim=-2)
                   .reshape(batch, num_anchor, self.num_cams, self.num_levels, self.num_pts,
                            self.num_groups))
        if self.training and self.attn_drop > 0:
            keep = torch.rand(batch, num_anchor, self.num_cams, 1, self.num_pts, 1,
                              device=weights.device, dtype=weights.dtype) > self.attn_drop
            weights = keep * weights / (1 - self.attn_drop)
        return weights
