"""Targets and loss of the training-only centre-heatmap head (`models.perception.heatmap`).

Targets (CenterNet, Zhou et al. 2019, written from the paper): every GT box whose centre lies in
front of a camera (depth > ``min_depth_m``) and projects inside its image marks the map of its
class at that pixel. On the level's grid of stride s (cell (i, j) covers pixels
[j s, (j + 1) s) x [i s, (i + 1) s)) the mark is a Gaussian around the projected centre with
per-axis sigma = max(0.5, extent / (6 s)) cells, extent the width / height of the box's 2-D
outline (its 8 corners in front of the camera, clipped to the image); the cell holding the centre
is exactly 1, and overlapping marks of one class take their maximum.

Loss: CenterNet's penalty-reduced focal loss (alpha = 2, beta = 4) over every cell of every
camera the sample has, divided by the number of centre cells (at least 1); in float32.
"""

from __future__ import annotations

import torch
from torch import Tensor

from stabledrive.camera_types import DetectionTargets
from stabledrive.training.distributed import DistributedContext, global_mean_count

__all__ = ["box_corners_3d", "heatmap_loss", "heatmap_targets"]

#: Focal exponents of CenterNet's loss: alpha on the prediction, beta on the target's distance.
FOCAL_ALPHA, FOCAL_BETA = 2.0, 4.0


def box_corners_3d(center: Tensor, size: Tensor, yaw: Tensor) -> Tensor:
    """(..., 8, 3) corners of boxes (centre (..., 3), size w l h (..., 3), yaw (...)) [m]."""
    signs = center.new_tensor([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5)
                               for sz in (-0.5, 0.5)])  # (8, 3) along (l, w, h)
    extent = torch.stack([size[..., 1], size[..., 0], size[..., 2]], dim=-1)  # l, w, h
    local = signs * extent[..., None, :]  # (..., 8, 3)
    cos, sin = yaw.cos()[..., None], yaw.sin()[..., None]
    x = cos * local[..., 0] - sin * local[..., 1]
    y = sin * local[..., 0] + cos * local[..., 1]
    return torch.stack([x, y, local[..., 2]], dim=-1) + center[..., None, :]


def _project(points: Tensor, lidar2img: Tensor) -> tuple[Tensor, Tensor]:
    """points (B, G, P, 3), lidar2img (B, V, 4, 4) -> pixels (B, V, G, P, 2), depth (B, V, G, P)."""
    homogeneous = torch.cat([points, torch.ones_like(points[..., :1])], dim=-1)
    camera = torch.einsum("bvij,bgpj->bvgpi", lidar2img, homogeneous)
    depth = camera[..., 2]
    return camera[..., :2] / depth.clamp(min=1e-6)[..., None], depth


def heatmap_targets(targets: DetectionTargets, lidar2img: Tensor, image_size: tuple[int, int],
                    map_size: tuple[int, int], stride: int, num_classes: int,
                    camera_mask: Tensor | None = None, min_depth_m: float = 0.1) -> Tensor:
    """(B, V, NC, h, w) float32 centre heatmaps of the GT boxes (module docstring).

    Args:
        targets: the rows' GT boxes in the current lidar frame.
        lidar2img: (B, V, 4, 4) lidar frame -> pixels of the network input.
        image_size: (H, W) of the network input [px]. map_size: (h, w) of the level.
        stride: s, pixels per cell. num_classes: NC.
        camera_mask: (B, V) bool the camera exists (None: all); missing cameras stay empty.
        min_depth_m: a centre at or below this depth is behind the camera.
    """
    height, width = image_size
    h, w = map_size
    B, V = lidar2img.shape[:2]
    heat = lidar2img.new_zeros(B, V, num_classes, h, w, dtype=torch.float32)
    if targets.mask.shape[1] == 0:
        return heat
    l2i = lidar2img.float()
    corners = box_corners_3d(targets.center, targets.size, targets.yaw)  # (B, G, 8, 3)
    points = torch.cat([targets.center[:, :, None], corners], dim=2)  # (B, G, 9, 3)
    pixels, depth = _project(points, l2i)  # (B, V, G, 9, 2), (B, V, G, 9)
    centre, centre_depth = pixels[..., 0, :], depth[..., 0]  # (B, V, G, 2), (B, V, G)
    u, v = centre.unbind(-1)
    valid = (targets.mask[:, None] & (centre_depth > min_depth_m)
             & (u >= 0) & (u < width) & (v >= 0) & (v < height))
    if camera_mask is not None:
        valid &= camera_mask[:, :, None]
    # 2-D outline from the corners in front of the camera, clipped to the image
    front = depth[..., 1:] > min_depth_m  # (B, V, G, 8)
    limits = pixels.new_tensor([width, height])
    outline = pixels[..., 1:, :].clamp(min=torch.zeros_like(limits), max=limits)
    low = torch.where(front[..., None], outline, limits).amin(dim=-2)
    high = torch.where(front[..., None], outline, torch.zeros_like(limits)).amax(dim=-2)
    sigma = ((high - low).clamp(min=0) / (6.0 * stride)).clamp(min=0.5)  # (B, V, G, 2) cells
    cell = centre / stride  # (B, V, G, 2) in cells
    xs = torch.arange(w, dtype=cell.dtype, device=cell.device) + 0.5
    ys = torch.arange(h, dtype=cell.dtype, device=cell.device) + 0.5
    gx = ((xs - cell[..., 0:1]) / sigma[..., 0:1]) ** 2  # (B, V, G, w)
    gy = ((ys - cell[..., 1:2]) / sigma[..., 1:2]) ** 2  # (B, V, G, h)
    gaussian = torch.exp(-0.5 * (gy[..., :, None] + gx[..., None, :]))  # (B, V, G, h, w)
    gaussian = gaussian * valid[..., None, None]
    label = targets.label[:, None].expand(-1, V, -1)  # (B, V, G)
    for c in range(num_classes):
        of_class = (label == c)[..., None, None]
        heat[:, :, c] = torch.where(of_class, gaussian, 0.0).amax(dim=2)
    b, view, g = valid.nonzero(as_tuple=True)
    ix = cell[b, view, g, 0].floor().long().clamp(0, w - 1)
    iy = cell[b, view, g, 1].floor().long().clamp(0, h - 1)
    heat[b, view, label[b, view, g], iy, ix] = 1.0
    return heat


def heatmap_loss(logits: Tensor, heat: Tensor, camera_mask: Tensor | None = None,
                 context: DistributedContext | None = None) -> Tensor:
    """CenterNet focal loss of (B, V, NC, h, w) logits against ``heatmap_targets`` (scalar),
    normalised by the number of positive cells (under several ranks ``context``: the global
    batch's over the world size, `distributed.global_mean_count`)."""
    logits, heat = logits.float(), heat.float()
    probability = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    positive = heat >= 1.0
    weight = torch.ones_like(heat)
    if camera_mask is not None:
        weight = weight * camera_mask[:, :, None, None, None].to(weight.dtype)
    positive_loss = -(probability.log() * (1 - probability) ** FOCAL_ALPHA)
    negative_loss = -((1 - probability).log() * probability ** FOCAL_ALPHA
                      * (1 - heat) ** FOCAL_BETA)
    total = torch.where(positive, positive_loss, negative_loss) * weight
    return total.sum() / global_mean_count((positive & (weight > 0)).sum().float(), context)
