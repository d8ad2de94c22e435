"""Deformable multi-view feature aggregation in pure PyTorch (two paths), and its reference.

Every query (a detection anchor, a map polyline, ...) brings P 3D keypoints in the current lidar
frame. Each keypoint is projected with ``lidar2img`` into each of the V cameras, bilinearly sampled
from each of the L feature-pyramid levels, and the V * L * P samples are summed with learned
weights (one softmax per channel group over cameras, levels and points). Samples that cannot be
seen -- behind the camera, outside the image or in a camera the sample lacks -- get weight zero.

The weights come from the query feature in one of two ways (``camera_embedding``):

* per camera (off): one Linear D -> G * V * L * P predicts every camera's weights;
* from a camera embedding (on; SparseDrive's configuration, ``use_camera_embed``): the query
  feature plus an embedding of each camera's projection goes through one Linear D -> G * L * P
  shared by the cameras. The weight head is V times smaller, which matters where P is large
  (the map head samples 20 points x 5 heights x 3 offsets = 300 keypoints: 14.8 M parameters a
  layer per camera, 2.5 M shared). The embedding reads the first three rows of ``lidar2img`` with
  the pixel rows divided by the input width and height (so its scale does not depend on the
  input resolution; upstream feeds the pixel matrix as it is).

Shapes (dimension names of ``stabledrive.types`` plus): Q queries, P keypoints per query, V cameras,
L feature levels, G channel groups (D = G * D/G), H x W the input image in pixels.

Pixel convention: ``lidar2img`` maps a lidar point to (u * z, v * z, z) with u to the right and v
down in pixels of the (augmented) network input; u = 0 is the left edge of the image and u = W its
right edge, so a feature map of stride s covers it exactly (``grid_sample`` with
``align_corners=False``). A keypoint is visible iff its depth z exceeds ``min_depth_m`` and
0 <= u <= W, 0 <= v <= H.

Two implementations of the weighted sum (`aggregate_samples`), equal to rounding (their
keypoint gradients may differ where a coordinate falls exactly on a feature-pixel centre, a
kink of bilinear interpolation, since each rounds the coordinate its own way):

* dense: ``grid_sample`` of every keypoint in every camera and level, then one einsum with the
  visibility-masked weights. Its shapes do not depend on the data, so it needs no host
  synchronisation and suits ``torch.compile`` and CUDA graphs; it is the default on CUDA, where
  ``index_add`` would also make the sum nondeterministic.
* sparse: only the visible (sample, camera, query, point) tuples -- a keypoint lands in about one
  of the six cameras, so about 80 % of the dense samples carry weight zero -- are gathered
  (``nonzero``), interpolated by hand from each level flattened to rows of D channels (four
  corner row gathers, zero outside, ``grid_sample``'s ``align_corners=False`` convention),
  weighted and summed into their query with ``index_add`` (deterministic on CPU). It is the
  default on CPU, where the cost is per sample: a profile of a training step at learning-check
  sizes showed the dense path's ``grid_sample`` backward and its einsum's copies as half of the
  step (``benchmarks/bench_perception.py --parts aggregation`` times both paths). It syncs
  with the host (``nonzero``) and its shapes change with the data.

``deformable_aggregation_reference`` is the same computation written as a plain loop over every
query, point, camera and level with hand-written bilinear interpolation; only tests use it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DeformableAggregation", "aggregate_samples", "deformable_aggregation_reference",
           "project_points"]

#: Keypoints at or below this depth in a camera are behind it (or on its plane) [m].
DEFAULT_MIN_DEPTH_M = 0.1


def project_points(points: Tensor, lidar2img: Tensor, image_size: tuple[int, int],
                   min_depth_m: float = DEFAULT_MIN_DEPTH_M) -> tuple[Tensor, Tensor]:
    """Project lidar-frame points into every camera.

    Args:
        points: (B, Q, P, 3) keypoints in the current lidar frame [m].
        lidar2img: (B, V, 4, 4) current lidar frame -> pixels of the network input.
        image_size: (H, W) of the network input [px].
        min_depth_m: smallest depth that counts as in front of the camera [m].

    Returns:
        pixels: (B, V, Q, P, 2) (u, v) [px]; meaningless where not visible.
        visible: (B, V, Q, P) bool in front of the camera and inside the image.
    """
    height, width = image_size
    homogeneous = torch.cat([points, torch.ones_like(points[..., :1])], dim=-1)  # (B, Q, P, 4)
    # (B, V, 1, 1, 4, 4) @ (B, 1, Q, P, 4, 1) -> (B, V, Q, P, 4)
    camera = (lidar2img[:, :, None, None] @ homogeneous[:, None, ..., None]).squeeze(-1)
    depth = camera[..., 2]
    pixels = camera[..., :2] / depth.clamp(min=min_depth_m)[..., None]
    u, v = pixels.unbind(-1)
    visible = (depth > min_depth_m) & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
    return pixels, visible


def aggregate_samples(features: Sequence[Tensor], pixels: Tensor, visible: Tensor,
                      weights: Tensor, image_size: tuple[int, int],
                      sparse: bool | None = None) -> Tensor:
    """Weighted sum of bilinear samples over cameras, levels and points.

    Args:
        features: L tensors (B, V, D, H_l, W_l), one per pyramid level.
        pixels: (B, V, Q, P, 2) keypoint pixels (u, v) of the network input [px].
        visible: (B, V, Q, P) bool; invisible samples are left out.
        weights: (B, Q, G, V, L, P) combination weights, D divisible by G.
        image_size: (H, W) of the network input [px].
        sparse: the sparse (True) or the dense ``grid_sample`` (False) path; None: sparse on
            CPU, dense elsewhere (see the module docstring).

    Returns:
        (B, Q, D) aggregated features in the dtype of ``features``; channel block g uses
        weights[:, :, g].
    """
    if not features:
        raise ValueError("aggregate_samples needs at least one feature level")
    if sparse is None:
        sparse = features[0].device.type == "cpu"
    if sparse:
        return _aggregate_visible(features, pixels, visible, weights, image_size)
    return _aggregate_dense(features, pixels, visible, weights, image_size)


def _aggregate_dense(features: Sequence[Tensor], pixels: Tensor, visible: Tensor,
                     weights: Tensor, image_size: tuple[int, int]) -> Tensor:
    """`aggregate_samples` with ``grid_sample`` over every camera, level and point."""
    B, V, Q, P, _ = pixels.shape
    G = weights.shape[2]
    height, width = image_size
    scale = pixels.new_tensor([2.0 / width, 2.0 / height])
    grid = pixels * scale - 1.0  # (B, V, Q, P, 2) in [-1, 1] over the image
    # Invisible points go to a fixed spot outside the image: no huge coordinates reach
    # grid_sample and no gradient flows through them (their weight is zero anyway).
    grid = torch.where(visible[..., None], grid, grid.new_full((), -2.0))
    grid = grid.flatten(0, 1).to(features[0].dtype)  # (B*V, Q, P, 2)
    masked = weights * visible.permute(0, 2, 1, 3)[:, :, None, :, None, :].to(weights.dtype)
    output = None
    for level, feature in enumerate(features):
        D = feature.shape[2]
        sampled = F.grid_sample(feature.flatten(0, 1), grid, mode="bilinear",
                                padding_mode="zeros", align_corners=False)  # (B*V, D, Q, P)
        sampled = sampled.reshape(B, V, G, D // G, Q, P)
        # sum over cameras v and points p: (B, Q, G, D/G)
        part = torch.einsum("bvgcqp,bqgvp->bqgc", sampled, masked[:, :, :, :, level])
        output = part if output is None else output + part
    assert output is not None
    return output.flatten(2)  # (B, Q, D)


def _aggregate_visible(features: Sequence[Tensor], pixels: Tensor, visible: Tensor,
                       weights: Tensor, image_size: tuple[int, int]) -> Tensor:
    """`aggregate_samples` over the visible samples only (row gathers and ``index_add``)."""
    B, V, Q, P, _ = pixels.shape
    G = weights.shape[2]
    D = features[0].shape[2]
    height, width = image_size
    # S visible samples, listed by nonzero in (b, v, q, p) order: the sums below always add in
    # the same order, so the result is deterministic.
    b, v, q, p = visible.nonzero().unbind(1)  # (S,) each
    # corner positions and bilinear factors in (at least) float32 whatever the feature dtype
    precision = torch.promote_types(pixels.dtype, torch.float32)
    u_px, v_px = pixels[b, v, q, p].to(precision).unbind(-1)  # (S,) [px of the network input]
    sample_weights = weights[b, q, :, v, :, p]  # (S, G, L)
    camera = b * V + v  # (S,) which of the B*V images
    total = None  # (S, G, D/G) weighted sum over levels and corners
    for level, feature in enumerate(features):
        h, w = feature.shape[-2:]
        # (B*V*h*w, D): one row of channels per feature pixel, so a corner is one row gather
        rows = feature.permute(0, 1, 3, 4, 2).reshape(-1, D)
        # feature pixel-centre coordinates: the input image's edges 0 and W are -0.5, w - 0.5
        x = u_px * (w / width) - 0.5
        y = v_px * (h / height) - 0.5
        x0, y0 = x.detach().floor(), y.detach().floor()
        fx, fy = x - x0, y - y0  # (S,) offset from the top-left corner, in [0, 1)
        x0i, y0i = x0.long(), y0.long()
        level_weights = sample_weights[:, :, level, None]  # (S, G, 1)
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            xi, yi = x0i + dx, y0i + dy
            inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)  # zero padding outside
            index = (camera * h + yi.clamp(0, h - 1)) * w + xi.clamp(0, w - 1)
            factor = (fx if dx else 1 - fx) * (fy if dy else 1 - fy) * inside
            coefficient = level_weights * factor.to(level_weights.dtype)[:, None, None]
            corner = rows.index_select(0, index).reshape(-1, G, D // G)
            # one fused multiply-add per corner: a single (S, 4L, D) gather with a broadcast
            # multiply and sum, or a bmm of S*G tiny matrices, measured slower on CPU
            total = (corner * coefficient if total is None
                     else torch.addcmul(total, corner, coefficient))
    assert total is not None
    output = total.new_zeros(B * Q, G, D // G).index_add(0, b * Q + q, total)
    return output.reshape(B, Q, D)


class DeformableAggregation(nn.Module):
    """Learned-weight aggregation of multi-camera, multi-level features at 3D keypoints.

    Parameters: ``weight_head`` (Linear D -> G * V * L * P, or D -> G * L * P with the camera
    embedding; it starts at zero so every visible sample starts equally weighted),
    ``camera_encoder`` (with the camera embedding: 12 -> D -> D, each Linear followed by ReLU
    and LayerNorm) and ``output_proj`` (Linear D -> D).

    Args:
        channels: D, the width of the queries and of every feature level.
        num_cameras: V.
        num_levels: L.
        num_points: P keypoints per query.
        num_groups: G channel groups with their own weights (D divisible by G).
        min_depth_m: see `project_points`.
        sparse: the `aggregate_samples` path (None: sparse on CPU, dense on CUDA); a plain
            attribute, so a benchmark or test may switch it on a built model.
        camera_embedding: predict the weights from the query plus a camera embedding, with one
            head shared by the cameras (module docstring); False: one head output per camera.
    """

    def __init__(self, channels: int, num_cameras: int, num_levels: int, num_points: int,
                 num_groups: int = 8, min_depth_m: float = DEFAULT_MIN_DEPTH_M,
                 sparse: bool | None = None, *, camera_embedding: bool) -> None:
        super().__init__()
        if channels % num_groups:
            raise ValueError(f"DeformableAggregation: channels ({channels}) must be divisible "
                             f"by num_groups ({num_groups})")
        self.channels = channels
        self.num_cameras = num_cameras
        self.num_levels = num_levels
        self.num_points = num_points
        self.num_groups = num_groups
        self.min_depth_m = min_depth_m
        self.sparse = sparse
        per_camera = num_groups * num_levels * num_points
        self.camera_encoder = (nn.Sequential(
            nn.Linear(12, channels), nn.ReLU(), nn.LayerNorm(channels),
            nn.Linear(channels, channels), nn.ReLU(), nn.LayerNorm(channels))
            if camera_embedding else None)
        self.weight_head = nn.Linear(channels, per_camera if camera_embedding
                                     else num_cameras * per_camera)
        self.output_proj = nn.Linear(channels, channels)
        nn.init.zeros_(self.weight_head.weight)
        nn.init.zeros_(self.weight_head.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def camera_inputs(self, lidar2img: Tensor, image_size: tuple[int, int]) -> Tensor:
        """(B, V, 4, 4) -> (B, V, 12): the camera encoder's input, the first three rows of
        ``lidar2img`` with the pixel rows divided by the input width and height."""
        height, width = image_size
        scale = lidar2img.new_tensor([1.0 / width, 1.0 / height, 1.0])
        return (lidar2img[:, :, :3] * scale[:, None]).flatten(2)

    def sample_weights(self, instance_feature: Tensor, lidar2img: Tensor,
                       image_size: tuple[int, int]) -> Tensor:
        """(B, Q, D) -> (B, Q, G, V, L, P) softmax over (V, L, P) per group."""
        B, Q, _ = instance_feature.shape
        G, V, L, P = self.num_groups, self.num_cameras, self.num_levels, self.num_points
        if self.camera_encoder is None:
            logits = self.weight_head(instance_feature).reshape(B, Q, G, V * L * P)
        else:
            camera = self.camera_encoder(
                self.camera_inputs(lidar2img, image_size).to(instance_feature.dtype))
            per_camera = self.weight_head(instance_feature[:, :, None] + camera[:, None])
            logits = per_camera.reshape(B, Q, V, G, L * P).transpose(2, 3).reshape(
                B, Q, G, V * L * P)
        return logits.softmax(dim=-1).reshape(B, Q, G, V, L, P)

    def forward(self, instance_feature: Tensor, keypoints: Tensor, features: Sequence[Tensor],
                lidar2img: Tensor, image_size: tuple[int, int],
                camera_mask: Tensor | None = None) -> Tensor:
        """Aggregate the features seen at each query's keypoints.

        Args:
            instance_feature: (B, Q, D) query features (add any positional embedding before:
                the weights are predicted from this tensor).
            keypoints: (B, Q, P, 3) keypoints in the current lidar frame [m].
            features: L tensors (B, V, D, H_l, W_l), the pyramid of the V camera images.
            lidar2img: (B, V, 4, 4) current lidar frame -> network-input pixels.
            image_size: (H, W) of the network input [px].
            camera_mask: (B, V) bool the camera exists in the sample (None: all do).

        Returns:
            (B, Q, D) ``output_proj`` of the weighted samples (no residual added).
        """
        B, _, P, _ = keypoints.shape
        if P != self.num_points or len(features) != self.num_levels:
            raise ValueError(f"DeformableAggregation: expected {self.num_points} keypoints and "
                             f"{self.num_levels} feature levels, got {P} and {len(features)}")
        if lidar2img.shape != (B, self.num_cameras, 4, 4):
            raise ValueError(f"DeformableAggregation: lidar2img must be ({B}, "
                             f"{self.num_cameras}, 4, 4), got {tuple(lidar2img.shape)}")
        # Projection in (at least) float32 even under autocast: in float16 a pixel coordinate of
        # a few hundred carries an error of a pixel or more.
        precision = torch.promote_types(keypoints.dtype, torch.float32)
        with torch.autocast(device_type=keypoints.device.type, enabled=False):
            pixels, visible = project_points(keypoints.to(precision), lidar2img.to(precision),
                                             image_size, self.min_depth_m)
        if camera_mask is not None:
            visible = visible & camera_mask[:, :, None, None]
        weights = self.sample_weights(instance_feature, lidar2img, image_size)
        # pixels stay in float32: each path casts what it needs to the feature dtype
        sampled = aggregate_samples(features, pixels, visible, weights.to(features[0].dtype),
                                    image_size, self.sparse)
        return self.output_proj(sampled)


def _bilinear_zero_padded(feature: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """(D, h, w) feature at continuous pixel-centre coordinates (x, y) (0-dim tensors, kept in
    the graph); zero outside."""
    _, h, w = feature.shape
    x0, y0 = math.floor(float(x.detach())), math.floor(float(y.detach()))
    result = feature.new_zeros(feature.shape[0])
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            if 0 <= xi < w and 0 <= yi < h:
                wx = (x - x0) if dx else (1 - (x - x0))
                wy = (y - y0) if dy else (1 - (y - y0))
                result = result + wx * wy * feature[:, yi, xi]
    return result


def deformable_aggregation_reference(module: DeformableAggregation, instance_feature: Tensor,
                                     keypoints: Tensor, features: Sequence[Tensor],
                                     lidar2img: Tensor, image_size: tuple[int, int],
                                     camera_mask: Tensor | None = None) -> Tensor:
    """`DeformableAggregation.forward` as a naive loop (tests only; slow, differentiable).

    Every keypoint of every query is projected into every camera on its own, checked for
    visibility, interpolated at every level by hand and weighted with a softmax computed from
    the module's ``weight_head`` logits (with the camera embedding: of the query plus each
    camera's embedding, one camera at a time).
    """
    B, Q, P, _ = keypoints.shape
    V, L, G = module.num_cameras, module.num_levels, module.num_groups
    height, width = image_size
    D = instance_feature.shape[-1]
    group = D // G
    rows = []
    for b in range(B):
        queries = []
        for q in range(Q):
            if module.camera_encoder is None:
                logits = F.linear(instance_feature[b, q], module.weight_head.weight,
                                  module.weight_head.bias).reshape(G, V * L * P)
            else:
                per_camera = []
                for v in range(V):
                    rows_uv = lidar2img[b, v, :3].clone()
                    rows_uv[0] = rows_uv[0] / width
                    rows_uv[1] = rows_uv[1] / height
                    embedded = module.camera_encoder(rows_uv.flatten().to(instance_feature.dtype))
                    per_camera.append(F.linear(instance_feature[b, q] + embedded,
                                               module.weight_head.weight,
                                               module.weight_head.bias).reshape(G, L * P))
                logits = torch.stack(per_camera, dim=1).reshape(G, V * L * P)
            total = instance_feature.new_zeros(D)
            for g in range(G):
                exp = torch.exp(logits[g] - logits[g].max())
                softmax = (exp / exp.sum()).reshape(V, L, P)
                acc = instance_feature.new_zeros(group)
                for p in range(P):
                    point = torch.cat([keypoints[b, q, p], keypoints.new_ones(1)])
                    for v in range(V):
                        if camera_mask is not None and not bool(camera_mask[b, v]):
                            continue
                        cam = lidar2img[b, v].to(point.dtype) @ point
                        depth = cam[2]
                        if not float(depth.detach()) > module.min_depth_m:
                            continue
                        u, vv = cam[0] / depth, cam[1] / depth
                        inside = (0 <= float(u.detach()) <= width
                                  and 0 <= float(vv.detach()) <= height)
                        if not inside:
                            continue
                        for level in range(L):
                            feature = features[level][b, v, g * group:(g + 1) * group]
                            h, w = feature.shape[-2:]
                            # input pixel u (edges at 0 and W) -> feature pixel-centre index
                            x = u * (w / width) - 0.5
                            y = vv * (h / height) - 0.5
                            acc = acc + softmax[v, level, p] * _bilinear_zero_padded(
                                feature, x, y)
                total = torch.cat([total[:g * group], acc, total[(g + 1) * group:]])
            queries.append(F.linear(total, module.output_proj.weight, module.output_proj.bias))
        rows.append(torch.stack(queries))
    return torch.stack(rows)
