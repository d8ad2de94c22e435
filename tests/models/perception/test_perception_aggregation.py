"""Deformable aggregation: the dense (grid_sample) and the sparse (visible samples only) paths
equal a naive per-point, per-camera loop and each other."""

from __future__ import annotations

import math

import pytest
import torch

from stabledrive.models.perception import aggregation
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


GRADIENT_INPUTS = ("instance", "keypoints", "level0", "level1", "weight_head.weight",
                   "weight_head.bias", "output_proj.weight")


def _run_paths(module, instance, keypoints, features, lidar2img, camera_mask
               ) -> dict[str, list[torch.Tensor]]:
    """Output and input gradients (GRADIENT_INPUTS order) of the sparse path, the dense path
    and the naive loop, under one random upstream gradient."""
    inputs = [instance, keypoints, *features, module.weight_head.weight,
              module.weight_head.bias, module.output_proj.weight]
    if module.camera_encoder is not None:
        inputs.append(module.camera_encoder[0].weight)
    upstream = None
    results = {}
    for path in ("sparse", "dense", "loop"):
        if path == "loop":
            out = deformable_aggregation_reference(module, instance, keypoints, features,
                                                   lidar2img, (H, W), camera_mask)
        else:
            module.sparse = path == "sparse"
            out = module(instance, keypoints, features, lidar2img, (H, W), camera_mask)
        if upstream is None:
            upstream = torch.randn(out.shape, generator=torch.Generator().manual_seed(1),
                                   dtype=out.dtype)
        results[path] = [out, *torch.autograd.grad((out * upstream).sum(), inputs)]
    return results


def _assert_paths_agree(results: dict[str, list[torch.Tensor]], tolerance: float) -> None:
    for path, other in (("sparse", "loop"), ("dense", "loop"), ("sparse", "dense")):
        names = ("output", *GRADIENT_INPUTS, "camera_encoder.0.weight")
        assert len(results[path]) in (len(names), len(names) - 1)
        for name, got, want in zip(names, results[path], results[other]):
            assert float(want.detach().abs().max()) > 0, name  # every input gets a gradient
            torch.testing.assert_close(got, want, atol=tolerance, rtol=0,
                                       msg=lambda m, n=name, a=path, b=other: f"{n}, {a} vs "
                                                                              f"{b}: {m}")


@pytest.mark.parametrize("camera_embedding", [False, True], ids=["per_camera", "embedding"])
@pytest.mark.parametrize("dtype,tolerance", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_aggregation_equals_naive_loop_forward_and_gradient(dtype: torch.dtype,
                                                            tolerance: float,
                                                            camera_embedding: bool) -> None:
    # both paths (sparse, dense) against the loop and each other
    results = _run_paths(*_case(dtype, camera_embedding=camera_embedding))
    assert results["loop"][0].shape == (2, 4, 8)
    assert float(results["loop"][0].detach().abs().max()) > 0.01  # real features sampled
    _assert_paths_agree(results, tolerance)


@pytest.mark.parametrize("sparse", [True, False], ids=["sparse", "dense"])
def test_invisible_samples_and_missing_cameras_contribute_nothing(sparse: bool) -> None:
    module, instance, keypoints, features, lidar2img, camera_mask = _case(torch.float64)
    module.sparse = sparse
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


FOCAL, CX, CY, DEPTH = 8.0, W / 2, H / 2, 2.0  # every product below is exact in binary


def _camera(shift_x: float = 0.0, backward: bool = False) -> torch.Tensor:
    """lidar2img of a pinhole camera at (shift_x, 0, 0) looking along +z (or -z)."""
    rotation = torch.diag(torch.tensor([-1.0, 1.0, -1.0] if backward else [1.0, 1.0, 1.0],
                                       dtype=torch.float64))
    intrinsics = torch.tensor([[FOCAL, 0, CX], [0, FOCAL, CY], [0, 0, 1]], dtype=torch.float64)
    matrix = torch.eye(4, dtype=torch.float64)
    matrix[:3, :3] = intrinsics @ rotation
    matrix[:3, 3] = intrinsics @ rotation @ torch.tensor([-shift_x, 0.0, 0.0],
                                                         dtype=torch.float64)
    return matrix


def _point_at(u: float, v: float) -> list[float]:
    """The lidar point at depth DEPTH that camera 0 sees at pixel (u, v)."""
    return [(u - CX) * DEPTH / FOCAL, (v - CY) * DEPTH / FOCAL, DEPTH]


def _edge_case():
    """Points on the four image edges and corners, one just outside, queries seen by two
    cameras (camera 1 is camera 0 moved 1/8 m right: its pixels are 0.5 px left), a camera looking
    backward (every point behind it) and a masked copy of camera 0."""
    generator = torch.Generator().manual_seed(3)
    P, V, D, G = 4, 4, 8, 2
    pixels = [(0.0, 8.0), (float(W), 5.0), (11.0, 0.0), (7.5, float(H)),  # edges
              (0.0, 0.0), (float(W), float(H)), (12.3, 9.7), (3.1, 14.2),  # corners, inside
              (-0.25, 6.0), (13.0, 16.5), (20.6, 2.2), (5.0, 1.0)]  # outside, inside
    keypoints = torch.tensor([_point_at(u, v) for u, v in pixels],
                             dtype=torch.float64).reshape(1, -1, P, 3).requires_grad_()
    lidar2img = torch.stack([_camera(), _camera(0.125), _camera(backward=True),
                             _camera()])[None]
    camera_mask = torch.tensor([[True, True, True, False]])
    module = DeformableAggregation(D, V, len(STRIDES), P, num_groups=G,
                                   camera_embedding=False).double()
    with torch.no_grad():
        module.weight_head.weight.normal_(0, 0.5, generator=generator)
        module.weight_head.bias.normal_(0, 1.0, generator=generator)
    features = [torch.randn(1, V, D, H // s, W // s, generator=generator, dtype=torch.float64,
                            requires_grad=True) for s in STRIDES]
    instance = torch.randn(1, keypoints.shape[1], D, generator=generator, dtype=torch.float64,
                           requires_grad=True)
    return module, instance, keypoints, features, lidar2img, camera_mask


def test_edge_case_covers_edges_two_cameras_behind_and_masked() -> None:
    _, _, keypoints, _, lidar2img, _ = _edge_case()
    pixels, visible = project_points(keypoints.detach(), lidar2img, (H, W))
    assert pixels[0, 0].reshape(-1, 2)[:6].tolist() == [[0, 8], [W, 5], [11, 0], [7.5, H],
                                                        [0, 0], [W, H]]
    assert visible[0, 0].flatten().tolist() == [True] * 8 + [False, False, True, True]
    assert bool((visible[0, 0] & visible[0, 1]).any())  # seen by two cameras
    assert not bool(visible[0, 2].any()) and bool(visible[0, 3].any())  # behind | masked


def test_paths_agree_on_image_edges_two_cameras_behind_and_masked() -> None:
    _assert_paths_agree(_run_paths(*_edge_case()), 1e-10)


def test_the_default_path_on_cpu_is_sparse(monkeypatch: pytest.MonkeyPatch) -> None:
    module, instance, keypoints, features, lidar2img, camera_mask = _case(torch.float32)
    assert module.sparse is None
    expected = module(instance, keypoints, features, lidar2img, (H, W), camera_mask)

    def refuse(*args, **kwargs):
        raise AssertionError("the dense path ran")

    monkeypatch.setattr(aggregation.F, "grid_sample", refuse)
    torch.testing.assert_close(module(instance, keypoints, features, lidar2img, (H, W),
                                      camera_mask), expected, atol=0, rtol=0)
    module.sparse = False
    with pytest.raises(AssertionError, match="dense path ran"):
        module(instance, keypoints, features, lidar2img, (H, W), camera_mask)


@pytest.mark.parametrize("sparse", [True, False], ids=["sparse", "dense"])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_autocast_on_cpu_is_close_to_float32(sparse: bool, dtype: torch.dtype) -> None:
    module, instance, keypoints, features, lidar2img, camera_mask = _case(torch.float32)
    module.sparse = sparse
    full = module(instance, keypoints, features, lidar2img, (H, W), camera_mask)
    low = [f.detach().to(dtype).requires_grad_() for f in features]
    with torch.autocast("cpu", dtype=dtype):
        half = module(instance, keypoints, low, lidar2img, (H, W), camera_mask)
    assert half.dtype == dtype
    torch.testing.assert_close(half.float(), full, atol=0.05, rtol=0.05)
    half.float().sum().backward()
    assert all(f.grad is not None and f.grad.dtype == dtype and bool(f.grad.isfinite().all())
               for f in low)
    # a module cast to the low dtype as a whole (no autocast): the projection still runs in
    # float32 and the paths cast its pixels themselves
    module.to(dtype)
    whole = module(instance.detach().to(dtype), keypoints.detach().to(dtype), low, lidar2img,
                   (H, W), camera_mask)
    assert whole.dtype == dtype
    torch.testing.assert_close(whole.float(), full, atol=0.1, rtol=0.05)
