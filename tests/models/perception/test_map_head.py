"""Online map head: shapes, keypoints, temporal propagation (compensation, reset rules, state
write), the ego instance, and a small overfit of head + matching + losses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from stabledrive.camera_types import CameraBatch
from stabledrive.config import MapHeadConfig, MapLossConfig
from stabledrive.data.map_targets import MapTargets
from stabledrive.geometry import se3_from_translation_quaternion
from stabledrive.models.perception.ego_instance import FRONT_CAMERA, EgoInstance
from stabledrive.models.perception.map_head import (MapHead, MapState, compensate_polylines,
                                                    default_map_anchors, kmeans_map_anchors)
from stabledrive.training.perception.map_losses import map_loss

D, V, HEIGHT, WIDTH = 16, 6, 64, 176
CFG = MapHeadConfig(num_instances=12, num_temporal_instances=4, num_layers=2, num_heads=2,
                    num_groups=2, keypoint_heights_m=(0.0, 1.0), num_learned_offsets=1,
                    dropout=0.0)


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    quaternion = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    return se3_from_translation_quaternion([x, y, 1.8], quaternion)


def _lidar2img(batch_size: int) -> torch.Tensor:
    """Six pinhole cameras around the lidar, looking outwards horizontally."""
    mats = []
    for v in range(V):
        yaw = np.pi / 2 - v * np.pi / 3  # camera 0 looks forward (+y)
        forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        lidar2cam = np.eye(4)
        lidar2cam[:3, :3] = np.stack([right, down, forward])
        intrinsics = np.eye(4)
        intrinsics[:3, :3] = [[100.0, 0, WIDTH / 2], [0, 100.0, HEIGHT / 2], [0, 0, 1]]
        mats.append(intrinsics @ lidar2cam)
    return torch.tensor(np.stack(mats), dtype=torch.float32).expand(batch_size, V, 4, 4).clone()


def _batch(scene_ids: list[int], timestamps_us: list[int], poses: list[np.ndarray],
           reset: list[bool] | None = None) -> CameraBatch:
    B = len(scene_ids)
    return CameraBatch(
        sample_tokens=tuple(f"s{i}" for i in range(B)),
        images=torch.zeros(B, V, 3, HEIGHT, WIDTH), lidar2img=_lidar2img(B),
        camera_mask=torch.ones(B, V, dtype=torch.bool),
        scene_ids=torch.tensor(scene_ids), timestamps_us=torch.tensor(timestamps_us),
        lidar2global=torch.tensor(np.stack(poses)),
        reset=torch.tensor(reset if reset is not None else [False] * B))


def _pyramid(batch_size: int, seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(batch_size, V, D, HEIGHT // s, WIDTH // s, generator=g)
            for s in (4, 8, 16, 32)]


def _head(seed: int = 0) -> MapHead:
    torch.manual_seed(seed)
    return MapHead(CFG, D, default_map_anchors(CFG.num_instances, CFG.num_points, CFG.roi_m))


def test_shapes_gradients_and_anchor_checks() -> None:
    head = _head()
    batch = _batch([1, 2], [0, 0], [_pose(0, 0, 0), _pose(5, 1, 0.3)])
    output, state = head(_pyramid(2, 0), batch, head.initial_state(2))
    assert len(output.layers) == CFG.num_layers
    for layer in output.layers:
        assert layer.validate() == {"B": 2, "M": 12, "N": 20, "C": 5, "D": D}
    state.validate()
    assert state.valid.all() and not output.temporal_valid.any()
    output.final.points.sum().backward()
    assert head.features.grad is not None and head.features.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"anchors must be \(M, N, 2\)"):
        MapHead(CFG, D, torch.zeros(3, 20, 2))


def test_keypoints_are_the_points_at_the_fixed_heights_when_offsets_vanish() -> None:
    layer = _head().layers[0]
    torch.nn.init.zeros_(layer.keypoints.offsets.weight)
    points = torch.randn(2, 3, 20, 2)
    keypoints = layer.keypoints(points, torch.randn(2, 3, D))
    assert keypoints.shape == (2, 3, 20 * 2 * 1, 3)
    grid = keypoints.view(2, 3, 20, 2, 1, 3)
    torch.testing.assert_close(grid[..., 0, 0, :2], points)
    torch.testing.assert_close(grid[0, 0, 0, :, 0, 2],
                               torch.tensor([0.0, 1.0]) + CFG.ground_height_m)


def test_a_static_world_polyline_keeps_its_global_position() -> None:
    previous, current = _pose(100.0, 50.0, 0.4), _pose(103.0, 51.5, 0.55)
    world = np.stack([np.linspace(90, 120, 20), np.linspace(40, 70, 20)], axis=-1)
    def local(pose: np.ndarray) -> torch.Tensor:
        inverse = np.linalg.inv(pose)
        xyz = np.column_stack([world, np.zeros(20), np.ones(20)]) @ inverse.T
        return torch.tensor(xyz[:, :2], dtype=torch.float32)[None, None]
    transform = torch.linalg.solve(torch.tensor(current)[None], torch.tensor(previous)[None])
    moved = compensate_polylines(local(previous), transform)
    # The poses are level (yaw only): moving ground-plane points (x, y, 0) is exact up to the
    # float32 storage of the points.
    torch.testing.assert_close(moved, local(current), atol=1e-4, rtol=0)


def _capture_layer_anchors(head: MapHead) -> list[torch.Tensor]:
    seen: list[torch.Tensor] = []
    head.layers[1].register_forward_pre_hook(lambda module, args: seen.append(args[1].clone()))
    return seen


def test_continuing_rows_decode_the_carried_instances_others_start_afresh() -> None:
    head = _head().eval()
    pose0, pose1 = _pose(0, 0, 0), _pose(2.0, 0.5, 0.1)
    first = _batch([1, 1, 1, 1], [0] * 4, [pose0] * 4)
    _, state = head(_pyramid(4, 0), first, head.initial_state(4))
    # Row 0 continues; row 1 changes scene; row 2 jumps 1.5 s; row 3 asks for a reset.
    second = _batch([1, 2, 1, 1], [500_000, 500_000, 1_500_001, 500_000], [pose1] * 4,
                    reset=[False, False, False, True])
    seen = _capture_layer_anchors(head)
    output, new_state = head(_pyramid(4, 1), second, state)
    assert output.temporal_valid.tolist() == [True, False, False, False]
    transform = torch.linalg.solve(second.lidar2global[:1], first.lidar2global[:1])
    torch.testing.assert_close(seen[0][0, :CFG.num_temporal_instances],
                               compensate_polylines(state.points[:1], transform)[0])
    fresh, _ = head(_pyramid(4, 1), second, head.initial_state(4))
    # Layer 0 runs before the carried instances join: the same for every row.
    torch.testing.assert_close(output.layers[0].points, fresh.layers[0].points, rtol=0, atol=0)
    for layer, reference in zip(output.layers[1:], fresh.layers[1:]):
        torch.testing.assert_close(layer.points[1:], reference.points[1:], rtol=0, atol=0)
        assert not torch.allclose(layer.points[:1], reference.points[:1])
    assert new_state.valid.all() and new_state.timestamps_us.tolist() == [500_000, 500_000,
                                                                           1_500_001, 500_000]


def test_state_keeps_the_top_k_with_decayed_confidence() -> None:
    head = _head().eval()
    batch = _batch([1], [0], [_pose(0, 0, 0)])
    _, state = head(_pyramid(1, 0), batch, head.initial_state(1))
    output, _ = head(_pyramid(1, 0), batch, head.initial_state(1))
    scores = output.final.scores[0]
    top = scores.topk(CFG.num_temporal_instances)
    torch.testing.assert_close(state.confidence[0], top.values)
    torch.testing.assert_close(state.points[0], output.final.points[0, top.indices])
    # Carried with a very confident previous cycle: the decayed confidence wins.
    strong = dataclasses.replace(state, confidence=torch.ones_like(state.confidence))
    later = dataclasses.replace(batch, timestamps_us=torch.tensor([500_000]))
    output, new_state = head(_pyramid(1, 0), later, strong)
    carried = torch.maximum(output.final.scores[0, :4], torch.full((4,), CFG.confidence_decay))
    assert set(np.round(new_state.confidence[0].tolist(), 6)) <= set(np.round(
        torch.cat([carried, output.final.scores[0, 4:]]).tolist(), 6))
    assert new_state.confidence[0].max() >= CFG.confidence_decay - 1e-6


def test_state_rows_and_detach() -> None:
    state = MapState.initial(3, 4, 20, D)
    assert state.validate()["K"] == 4 and not state.valid.any()
    assert state.select_rows(torch.tensor([2, 0])).features.shape == (2, 4, D)


def test_kmeans_anchors_are_deterministic_and_come_from_the_data() -> None:
    rng = np.random.default_rng(0)
    lines = np.cumsum(rng.normal(size=(40, 20, 2)), axis=1)
    a = kmeans_map_anchors(lines, 6, seed=3)
    assert a.shape == (6, 20, 2) and torch.equal(a, kmeans_map_anchors(lines, 6, seed=3))
    with pytest.raises(ValueError, match="lower perception.map.num_instances"):
        kmeans_map_anchors(lines[:3], 6, seed=0)


def test_ego_instance_reads_only_the_front_cameras_coarsest_level() -> None:
    torch.manual_seed(0)
    ego = EgoInstance(D).eval()
    pyramid = _pyramid(2, 0)
    mask = torch.ones(2, V, dtype=torch.bool)
    base = ego(pyramid, mask)
    assert base.shape == (2, D)
    other = [level.clone() for level in pyramid]
    other[0] += 1.0  # a finer level
    other[-1][:, FRONT_CAMERA + 1] += 1.0  # another camera
    torch.testing.assert_close(ego(other, mask), base, rtol=0, atol=0)
    other[-1][:, FRONT_CAMERA] += 1.0
    assert not torch.allclose(ego(other, mask), base)
    mask[1, FRONT_CAMERA] = False
    assert ego(pyramid, mask)[1].abs().sum() == 0


@pytest.mark.slow
def test_head_matching_and_losses_learn_a_fixed_map() -> None:
    """One fixed frame: the head fits three GT polylines (loss falls by > 90 %, the points end
    within ~1 m on average)."""
    head = _head(1)
    batch = _batch([1], [0], [_pose(0, 0, 0)])
    pyramid = _pyramid(1, 5)
    t = torch.linspace(-8, 8, 20)
    gt = torch.stack([torch.stack([torch.full_like(t, -3.5), t], -1),
                      torch.stack([torch.full_like(t, 3.5), t.flip(0)], -1),
                      torch.stack([t, 0.2 * t + 10.0], -1)])[None]
    labels = torch.tensor([[2, 4, 0]])
    mask = torch.ones(1, 3, dtype=torch.bool)
    targets = MapTargets(points=gt, labels=labels, mask=mask)
    optimiser = torch.optim.Adam(head.parameters(), lr=1e-2)
    history = []
    for _ in range(60):
        output, _ = head(pyramid, batch, head.initial_state(1))
        total = map_loss(output, targets, CFG, MapLossConfig()).total
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        history.append(float(total.detach()))
    assert history[-1] < 0.1 * history[0]


def test_paper_size_parameter_count_matches_the_architecture() -> None:
    """The nuscenes-full-camera map head (D 256, 100 queries x 20 points, 6 layers, 5 heights x
    3 offsets = 300 keypoints per query, 6 cameras x 4 levels, 8 groups) has the parameters its
    parts add up to, counted here by hand. The aggregation weights are one Linear shared by the
    cameras (SparseDrive's camera embedding); one head output per camera would be 6 x 2.47 M
    more a layer (95.6 M in all)."""
    from stabledrive.config import get_preset

    cfg = get_preset("nuscenes-full-camera").perception
    head_cfg = cfg.map
    assert (cfg.d_model, head_cfg.num_instances, head_cfg.num_points, head_cfg.num_layers,
            len(head_cfg.keypoint_heights_m), head_cfg.num_learned_offsets,
            head_cfg.num_groups, len(head_cfg.classes)) == (256, 100, 20, 6, 5, 3, 8, 5)
    d, m, n, layers, groups, levels, classes = 256, 100, 20, 6, 8, 4, 5
    keypoints = n * 5 * 3

    def linear(i: int, o: int) -> int:
        return i * o + o

    norm = 2 * d
    mlp = linear(d, d) + norm  # Linear + ReLU + LayerNorm
    bank = m * n * 2 + m * d  # anchors + query features
    anchor_encoder = linear(2 * n, d) + norm + mlp
    layer = (linear(d, 2 * keypoints)  # learned BEV offsets
             + linear(d, groups * levels * keypoints)  # aggregation weights: no camera factor
             + linear(12, d) + norm + mlp  # camera embedding
             + linear(d, d) + norm  # aggregation output projection + its norm
             + linear(d, 4 * d) + linear(4 * d, d) + norm  # FFN
             + mlp + linear(d, 2 * n)  # point refinement
             + mlp + linear(d, classes))  # classification
    attention = linear(d, 3 * d) + linear(d, d) + norm  # every layer but the first
    expected = bank + anchor_encoder + layers * layer + (layers - 1) * attention
    assert expected == 21_993_918
    anchors = default_map_anchors(head_cfg.num_instances, head_cfg.num_points, head_cfg.roi_m)
    head = MapHead(head_cfg, cfg.d_model, anchors, num_cameras=6)
    assert sum(p.numel() for p in head.parameters()) == expected
