"""Backbone, instance bank, keypoints and the sparse detector with its temporal state."""

from __future__ import annotations

import dataclasses
import math
import urllib.error
from pathlib import Path

import numpy as np
import pytest
import torch
import torchvision
from torchvision.ops import FrozenBatchNorm2d

from stabledrive.camera_types import CameraBatch
from stabledrive.config import BackboneKind, BackboneNorm, DetectorConfig, PerceptionConfig
from stabledrive.models.perception.backbone import (CameraBackbone, WeightsError,
                                                    backbone_parameters)
from stabledrive.models.perception.detector import (CLASS_PRIOR, CameraDetector,
                                                    KeypointGenerator)
from stabledrive.models.perception.instance_bank import (KMEANS_ITERATIONS, decode_boxes,
                                                         encode_boxes, kmeans_anchors)

H, W, V = 64, 96, 6
TINY = PerceptionConfig(
    backbone=BackboneKind.RESNET18, backbone_weights="none", d_model=32,
    detector=DetectorConfig(num_anchors=24, num_temporal_instances=8, num_layers=2,
                            num_heads=4, num_groups=4, num_learned_points=2, ffn_ratio=2,
                            dropout=0.0))


def _training_boxes(count: int = 300, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return encode_boxes(torch.randn(count, 3, generator=g) * torch.tensor([15.0, 15.0, 1.0]),
                        torch.rand(count, 3, generator=g) * 3 + 0.5,
                        torch.rand(count, generator=g) * 6, torch.zeros(count, 2))


def _batch(scene: int = 0, time_us: int = 0, reset: bool = False, seed: int = 0
           ) -> CameraBatch:
    """One row, six cameras around the origin looking outwards."""
    g = torch.Generator().manual_seed(seed)
    lidar2img = torch.eye(4).repeat(1, V, 1, 1)
    intrinsics = torch.tensor([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    for v in range(V):
        a = v * math.pi / 3
        rotation = torch.tensor([[math.sin(a), -math.cos(a), 0], [0, 0, -1],
                                 [math.cos(a), math.sin(a), 0]])
        lidar2img[0, v, :3, :3] = intrinsics @ rotation
    return CameraBatch(sample_tokens=("s",), images=torch.randn(1, V, 3, H, W, generator=g),
                       lidar2img=lidar2img, camera_mask=torch.ones(1, V, dtype=torch.bool),
                       scene_ids=torch.tensor([scene]), timestamps_us=torch.tensor([time_us]),
                       lidar2global=torch.eye(4, dtype=torch.float64)[None],
                       reset=torch.tensor([reset]))


@pytest.fixture(scope="module")
def model() -> CameraDetector:
    torch.manual_seed(0)
    return CameraDetector(TINY, kmeans_anchors(_training_boxes(), 24, seed=0)).eval()


def test_backbone_pyramid_strides_and_frozen_batch_norm() -> None:
    backbone = CameraBackbone(BackboneKind.RESNET18, 32, "none", BackboneNorm.FROZEN_BN)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in backbone.modules())
    frozen = [m for m in backbone.modules() if isinstance(m, FrozenBatchNorm2d)]
    assert frozen and all(not b.requires_grad for m in frozen for b in m.buffers())
    before = frozen[0].running_mean.clone()
    pyramid = backbone.train()(torch.randn(2, 3, 3, H, W))
    assert [tuple(p.shape) for p in pyramid] == [(2, 3, 32, H // s, W // s) for s in (4, 8, 16, 32)]
    torch.testing.assert_close(frozen[0].running_mean, before)  # statistics never update


def test_random_init_backbone_uses_trainable_group_norm() -> None:
    # auto + no weights -> GroupNorm: 20 norm layers of ResNet-18, each with trainable affine
    # terms, no batch norm of any kind
    backbone = CameraBackbone(BackboneKind.RESNET18, 32, "none")
    assert backbone.norm == BackboneNorm.GROUP_NORM
    norms = [m for m in backbone.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert len(norms) == 20 and all(m.num_groups == 32 for m in norms)
    assert all(p.requires_grad for m in norms for p in m.parameters())
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, FrozenBatchNorm2d))
                   for m in backbone.modules())
    torch.manual_seed(0)
    images = torch.randn(1, 2, 3, H, W)
    # batch independent: a sample's output does not depend on the other rows of its batch
    both = backbone(torch.cat([images, torch.randn(1, 2, 3, H, W)]))
    alone = backbone(images)
    for level_both, level_alone in zip(both, alone):
        torch.testing.assert_close(level_both[:1], level_alone, atol=1e-5, rtol=1e-5)
    # config: auto means group norm without weights, frozen batch norm with them
    assert PerceptionConfig(backbone_weights="none").resolved_backbone_norm == \
        BackboneNorm.GROUP_NORM
    assert PerceptionConfig(backbone_weights="imagenet").resolved_backbone_norm == \
        BackboneNorm.FROZEN_BN
    assert PerceptionConfig(backbone_weights="none", backbone_norm=BackboneNorm.FROZEN_BN
                            ).resolved_backbone_norm == BackboneNorm.FROZEN_BN


def test_channels_last_layout_computes_the_same_pyramid() -> None:
    torch.manual_seed(0)
    fast = CameraBackbone(BackboneKind.RESNET18, 32, "none", channels_last=True)
    plain = CameraBackbone(BackboneKind.RESNET18, 32, "none")
    plain.load_state_dict(fast.state_dict())
    images = torch.randn(1, 2, 3, H, W)
    assert fast.resnet_features(images[0])["c2"].is_contiguous(
        memory_format=torch.channels_last)
    for a, b in zip(fast(images), plain(images)):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_backbone_learning_rate_split(model: CameraDetector) -> None:
    resnet, rest = backbone_parameters(model)
    names = {id(p): n for n, p in model.named_parameters()}
    assert resnet and all(names[id(p)].startswith(("backbone.stem", "backbone.stages"))
                          for p in resnet)
    assert any(names[id(p)].startswith("backbone.neck") for p in rest)
    assert len(resnet) + len(rest) == len(list(model.parameters()))


def test_imagenet_weights_offline_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def offline(*args, **kwargs):
        raise urllib.error.URLError("no network")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)
    with pytest.raises(WeightsError, match=r"imagenet: cannot download .*resnet18.*\.pth") as info:
        CameraBackbone(BackboneKind.RESNET18, 32, "imagenet")
    assert "\n" not in str(info.value)


def test_local_weights_file(tmp_path: Path) -> None:
    source = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(source.state_dict(), path)
    backbone = CameraBackbone(BackboneKind.RESNET18, 32, str(path))
    torch.testing.assert_close(backbone.stem[0].weight, source.conv1.weight)
    torch.testing.assert_close(backbone.stages[3][1].bn2.running_var,
                               source.layer4[1].bn2.running_var)
    with pytest.raises(WeightsError, match="does not fit the backbone"):
        CameraBackbone(BackboneKind.RESNET50, 32, str(path))
    with pytest.raises(WeightsError, match=r"group_norm layers.*unknown \['bn1.running_mean'"):
        CameraBackbone(BackboneKind.RESNET18, 32, str(path), BackboneNorm.GROUP_NORM)
    with pytest.raises(WeightsError, match="is not a file"):
        CameraBackbone(BackboneKind.RESNET18, 32, str(tmp_path / "missing.pth"))
    evil = tmp_path / "evil.pth"
    torch.save({"conv1.weight": Path("an arbitrary pickled object")}, evil)
    with pytest.raises(WeightsError, match="cannot read"):
        CameraBackbone(BackboneKind.RESNET18, 32, str(evil))


def test_box_encoding_round_trip_and_kmeans_anchors() -> None:
    boxes = _training_boxes()
    centre, size, yaw, velocity = decode_boxes(boxes)
    torch.testing.assert_close(encode_boxes(centre, size, yaw, velocity), boxes)
    anchors = kmeans_anchors(boxes, 24, seed=0)
    assert anchors.shape == (24, 10)
    torch.testing.assert_close(anchors, kmeans_anchors(boxes, 24, seed=0), atol=0, rtol=0)
    distance = anchors[:, :2].norm(dim=-1)
    assert bool((distance[1:] >= distance[:-1]).all())
    # each anchor is the mean of its cluster: every training centre is nearest to some anchor
    # closer than to the data mean, and the anchors span the data
    assert float(anchors[:, 0].max() - anchors[:, 0].min()) > 20
    with pytest.raises(ValueError, match="distinct training box centres"):
        kmeans_anchors(boxes[:10], 24, seed=0)


def _reference_kmeans_centres(centres: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Textbook k-means++ (every distance recomputed each draw) + Lloyd, the same draws."""
    rng = np.random.default_rng(seed)
    chosen = [centres[int(rng.integers(len(centres)))]]
    while len(chosen) < k:
        nearest = np.array([min(float(((p - c) ** 2).sum()) for c in chosen) for p in centres])
        chosen.append(centres[int(rng.choice(len(centres), p=nearest / nearest.sum()))])
    means = np.array(chosen)
    for _ in range(KMEANS_ITERATIONS):
        assignment = ((centres[:, None] - means[None]) ** 2).sum(-1).argmin(axis=1)
        means = np.array([centres[assignment == j].mean(axis=0) for j in range(k)])
    return means


def test_kmeans_anchors_equal_textbook_kmeans_plus_plus() -> None:
    boxes = _training_boxes(count=120, seed=4)
    anchors = kmeans_anchors(boxes, 16, seed=7)
    expected = _reference_kmeans_centres(boxes[:, :3].double().numpy(), 16, seed=7)
    order = np.argsort(np.linalg.norm(expected[:, :2], axis=1), kind="stable")
    torch.testing.assert_close(anchors[:, :3], torch.from_numpy(expected[order]).float(),
                               atol=1e-5, rtol=0)


def test_fixed_keypoints_of_a_rotated_box() -> None:
    generator = KeypointGenerator(channels=8, num_learned=0)
    box = encode_boxes(torch.tensor([10.0, 5.0, 1.0]), torch.tensor([2.0, 4.0, 1.5]),
                       torch.tensor(math.pi / 2), torch.zeros(2))
    points = generator(box[None, None], torch.zeros(1, 1, 8))[0, 0]  # (7, 3)
    # heading +y: the length (4 m) runs along y, the width (2 m) along -x
    expected = torch.tensor([[10, 5, 1], [10, 6.8, 1], [10, 3.2, 1], [9.1, 5, 1],
                             [10.9, 5, 1], [10, 5, 1.675], [10, 5, 0.325]])
    torch.testing.assert_close(points, expected, atol=1e-5, rtol=0)


def test_aggregation_weights_use_the_camera_embedding_as_sparsedrive() -> None:
    # SparseDrive's use_camera_embed=True: one weight head shared by the cameras (G * L * P
    # outputs) plus the camera encoder; camera_embedding=False gives one output block per camera
    anchors = kmeans_anchors(_training_boxes(), 24, seed=0)
    shared = CameraDetector(TINY, anchors).detector.layers[0].aggregation
    cfg = dataclasses.replace(TINY, detector=dataclasses.replace(TINY.detector,
                                                                 camera_embedding=False))
    per_camera = CameraDetector(cfg, anchors).detector.layers[0].aggregation
    points = shared.num_groups * shared.num_levels * shared.num_points
    assert shared.camera_encoder is not None and shared.weight_head.out_features == points
    assert per_camera.camera_encoder is None and per_camera.weight_head.out_features == V * points


def test_detector_output_shapes_and_determinism(model: CameraDetector) -> None:
    batch = _batch()
    with torch.no_grad():
        first, state = model(batch, model.initial_state(1))
        second, _ = model(batch, model.initial_state(1))
    assert len(first.layers) == 2
    final = first.final
    assert final.boxes.shape == (1, 24, 10) and final.class_logits.shape == (1, 24, 10)
    assert final.quality_logits.shape == (1, 24, 2) and final.features.shape == (1, 24, 32)
    torch.testing.assert_close(final.boxes, second.final.boxes, atol=0, rtol=0)
    state.validate()
    assert bool(state.valid.all()) and state.boxes.shape == (1, 8, 10)


def test_fresh_detector_starts_at_the_anchors(model: CameraDetector) -> None:
    # untrained, the refinement is the identity: the first matches and box losses are those of
    # the k-means anchors themselves (the class bias is the focal prior)
    with torch.no_grad():
        output, _ = model(_batch(), model.initial_state(1))
    anchors = model.detector.bank.anchors[None]
    for layer in output.layers:
        torch.testing.assert_close(layer.boxes, anchors, atol=0, rtol=0)
    bias = model.detector.layers[0].classify[-1].bias
    torch.testing.assert_close(bias.sigmoid(), torch.full_like(bias, CLASS_PRIOR))


def test_temporal_instances_only_in_a_continuous_cycle(model: CameraDetector) -> None:
    with torch.no_grad():
        _, state = model(_batch(scene=3, time_us=0), model.initial_state(1))
        fresh, _ = model(_batch(scene=3, time_us=500_000, seed=1), model.initial_state(1))
        carried, _ = model(_batch(scene=3, time_us=500_000, seed=1), state)
        assert bool(carried.temporal_valid.all()) and not bool(fresh.temporal_valid.any())
        assert float((carried.final.boxes - fresh.final.boxes).abs().max()) > 1e-3
        for broken in (_batch(scene=4, time_us=500_000, seed=1),  # a new scene
                       _batch(scene=3, time_us=1_600_000, seed=1),  # dt > 1 s
                       _batch(scene=3, time_us=500_000, reset=True, seed=1)):  # reset flag
            restarted, _ = model(broken, state)
            reference, _ = model(broken, model.initial_state(1))
            assert not bool(restarted.temporal_valid.any())
            for a, b in zip(restarted.layers, reference.layers):
                torch.testing.assert_close(a.boxes, b.boxes, atol=0, rtol=0)
                torch.testing.assert_close(a.class_logits, b.class_logits, atol=0, rtol=0)


def test_no_state_in_module_attributes(model: CameraDetector) -> None:
    before = {n: t.clone() for n, t in model.state_dict().items()}
    attributes = {id(m): dict(vars(m)) for m in model.modules()}
    with torch.no_grad():
        model(_batch(), model.initial_state(1))
    for name, tensor in model.state_dict().items():
        torch.testing.assert_close(tensor, before[name], atol=0, rtol=0)
    for module in model.modules():
        assert set(vars(module)) == set(attributes[id(module)]), type(module).__name__
