"""Deformable aggregation: the grid_sample path equals a naive per-point, per-camera loop."""

from __future__ import annotations

import math

import pytest
import torch

from stabledrive.models.perception.aggregation import (DeformableAggregation,
                                                       deformable_aggregation_reference,
                                                       project_points)

H, W = 16, 24  # network input [px]
STRIDES = (4, 8)


def _lidar2img(generator: torch.Generator, dtype: torch.dtype) -> torch.Tensor:
    """A camera looking along a random horizontal direction from near the origin."""
    yaw = float(torch.rand(1, generator=generator)) * 2 * math.pi
    # camera axes in the lidar frame: x right, y down (= -z lidar), z forward (horizontal)
    forward = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=dtype)
    right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=dtype)
    down = torch.tensor([0.0, 0.0, -1.0], dtype=dtype)
    rotation = torch.stack([right, down, forward])
    intrinsics = torch.tensor([[12.0, 0, W / 2], [0, 12.0, H / 2], [0, 0, 1]], dtype=dtype)
    matrix = torch.eye(4, dtype=dtype)
    matrix[:3, :3] = intrinsics @ rotation
    matrix[:3, 3] = intrinsics @ (torch.randn(3, generator=generator, dtype=dtype) * 0.3)
    return matrix


def _case(dtype: torch.dtype, seed: int = 0, camera_embedding: bool = False):
    generator = torch.Generator().manual_seed(seed)
    B, Q, P, V, D, G = 2, 4, 5, 3, 8, 2
    module = DeformableAggregation(D, V, len(STRIDES), P, num_groups=G,
                                   camera_embedding=camera_embedding).to(dtype)
    with torch.no_grad():  # non-trivial weights (the module starts uniform)
        module.weight_head.weight.normal_(0, 0.5, generator=generator)
        module.weight_head.bias.normal_(0, 1.0, generator=generator)
    features = [torch.randn(B, V, D, H // s, W // s, generator=generator, dtype=dtype,
                            requires_grad=True) for s in STRIDES]
    instance = torch.randn(B, Q, D, generator=generator, dtype=dtype, requires_grad=True)
    keypoints = (torch.randn(B, Q, P, 3, generator=generator, dtype=dtype) * 3).requires_grad_()
    lidar2img = torch.stack([torch.stack([_lidar2img(generator, dtype) for _ in range(V)])
                             for _ in range(B)])
    _, visible = project_points(keypoints.detach(), lidar2img, (H, W))
    camera_mask = torch.ones(B, V, dtype=torch.bool)
    # the camera sample 1 sees most keypoints through goes missing from sample 1
    camera_mask[1, int(visible[1].sum(dim=(1, 2)).argmax())] = False
    return module, instance, keypoints, features, lidar2img, camera_mask


def test_case_covers_behind_outside_and_visible_points() -> None:
    _, _, keypoints, _, lidar2img, _ = _case(torch.float64)
    pixels, visible = project_points(keypoints.detach(), lidar2img, (H, W))
    homogeneous = torch.cat([keypoints.detach(), torch.ones_like(keypoints[..., :1])], -1)
    depth = torch.einsum("bvij,bqpj->bvqpi", lidar2img, homogeneous)[..., 2]
    behind = depth <= 0
    outside = (depth > 0.1) & ~visible
    assert int(behind.sum()) > 10 and int(outside.sum()) > 10 and int(visible.sum()) > 10


@pytest.mark.parametrize("camera_embedding", [False, True])
@pytest.mark.parametrize("dtype,tolerance", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_aggregation_equals_naive_loop_forward_and_gradient(dtype: torch.dtype,
                                                            tolerance: float,
                                                            camera_embedding: bool) -> None:
    module, instance, keypoints, features, lidar2img, camera_mask = _case(
        dtype, camera_embedding=camera_embedding)
    fast = module(instance, keypoints, features, lidar2img, (H, W), camera_mask)
    slow = deformable_aggregation_reference(module, instance, keypoints, features, lidar2img,
                                            (H, W), camera_mask)
    assert fast.shape == (2, 4, 8)
    assert float(slow.detach().abs().max()) > 0.01  # the case samples real features
    torch.testing.assert_close(fast, slow, atol=tolerance, rtol=0)

    upstream = torch.randn(fast.shape, generator=torch.Generator().manual_seed(1), dtype=dtype)
    inputs = [instance, keypoints, *features, module.weight_head.weight,
              module.output_proj.weight]
    names = ["instance", "keypoints", "level0", "level1", "weight_head", "output_proj"]
    if module.camera_encoder is not None:
        inputs.append(module.camera_encoder[0].weight)
        names.append("camera_encoder")
    fast_grads = torch.autograd.grad((fast * upstream).sum(), inputs)
    slow_grads = torch.autograd.grad((slow * upstream).sum(), inputs)
    for name, a, b in zip(names, fast_grads, slow_grads):
        assert float(b.abs().max()) > 0, name  # every input really receives a gradient
        torch.testing.assert_close(a, b, atol=tolerance, rtol=0, msg=name)


def test_invisible_samples_and_missing_cameras_contribute_nothing() -> None:
    module, instance, keypoints, features, lidar2img, camera_mask = _case(torch.float64)
    base = module(instance, keypoints, features, lidar2img, (H, W), camera_mask)
    # Changing the features of the camera that sample 1 lacks changes nothing in sample 1.
    missing = int((~camera_mask[1]).nonzero())
    _, visible = project_points(keypoints.detach(), lidar2img, (H, W))
    assert int(visible[0, missing].sum()) > 0 and int(visible[1, missing].sum()) > 0
    changed = [f.detach().clone() for f in features]
    for level in changed:
        level[:, missing] += 100.0
    out = module(instance, keypoints, changed, lidar2img, (H, W), camera_mask)
    torch.testing.assert_close(out[1], base[1], atol=1e-12, rtol=0)
    assert float((out[0] - base[0]).detach().abs().max()) > 0  # sample 0 sees that camera


def test_projection_of_a_hand_placed_point() -> None:
    lidar2img = torch.eye(4, dtype=torch.float64)
    lidar2img[:3, :3] = torch.tensor([[10.0, 0, 12], [0, 10.0, 8], [0, 0, 1]])
    # in view | behind | right of the image | behind, but its clamped-depth pixel is in the
    # image (only the depth test rejects it)
    points = torch.tensor([[0.5, -0.2, 2.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0],
                           [1.32, 0.88, -1.0]], dtype=torch.float64)
    pixels, visible = project_points(points[None, None], lidar2img[None, None], (H, W))
    torch.testing.assert_close(pixels[0, 0, 0, 0], torch.tensor([14.5, 7.0],
                                                                dtype=torch.float64))
    assert 0 <= float(pixels[0, 0, 0, 3, 0]) <= W and 0 <= float(pixels[0, 0, 0, 3, 1]) <= H
    assert visible[0, 0, 0].tolist() == [True, False, False, False]
