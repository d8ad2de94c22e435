"""Camera scene encoder -> planner: top detections and map instances become the planner's
agents and map, detection confidence gates collision-aware rescoring, no GT enters, the oracle
path is unchanged."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers.camera_checkpoints import CONFIG, camera_planner

from stabledrive.camera_types import DETECTION_CLASS_OF_CATEGORY, DETECTION_CLASSES
from stabledrive.config import ModelConfig, Perception, PlanPrior
from stabledrive.data.map_targets import resample_polyline
from stabledrive.data.maps import POLYLINE_KINDS
from stabledrive.models.perception.camera_encoder import CameraSceneEncoder, resample_polylines
from stabledrive.models.perception.instance_bank import encode_boxes
from stabledrive.models.perception.map_head import MapInstances
from stabledrive.models.perception.state import Detections
from stabledrive.models.planner import Planner
from stabledrive.nuscenes_names import CATEGORIES
from stabledrive.types import MemoryState, SceneBatch

PD = 16  # perception width
MAP_CLASSES = ("lane", "lane_divider", "road_boundary")
CFG = ModelConfig(d_model=32, num_heads=4, num_blocks=1, ffn_ratio=2, max_agents=5,
                  max_polylines=3, perception=Perception.CAMERA)


def _scene_batch(B: int, A: int = 4, P: int = 2, seed: int = 0) -> SceneBatch:
    g = torch.Generator().manual_seed(seed)
    Hh, N = CFG.history_steps, CFG.map_points_per_polyline
    return SceneBatch(
        sample_tokens=tuple(f"s{i}" for i in range(B)), scene_ids=torch.arange(B),
        timestamps_us=torch.full((B,), 1_000_000), lidar2global=torch.eye(4).double()
        .expand(B, 4, 4).clone(), reset=torch.zeros(B, dtype=torch.bool),
        ego_history_xy=-torch.arange(1, Hh + 1).float()[None, :, None].expand(B, Hh, 2)
        * torch.tensor([0.0, 4.0]), ego_history_mask=torch.ones(B, Hh, dtype=torch.bool),
        agent_xy=torch.randn(B, A, 2, generator=g) * 10, agent_yaw=torch.randn(B, A, generator=g),
        agent_size=torch.rand(B, A, 3, generator=g) + 1, agent_velocity=torch.randn(B, A, 2,
                                                                                  generator=g),
        agent_velocity_mask=torch.ones(B, A, dtype=torch.bool),
        agent_category=torch.zeros(B, A, dtype=torch.int64),
        agent_history_xy=torch.randn(B, A, Hh, 2, generator=g),
        agent_history_mask=torch.ones(B, A, Hh, dtype=torch.bool),
        agent_mask=torch.ones(B, A, dtype=torch.bool),
        map_points=torch.randn(B, P, N, 2, generator=g) * 10,
        map_kind=torch.zeros(B, P, dtype=torch.int64), map_mask=torch.ones(B, P, dtype=torch.bool))


def _detections(B: int, Q: int, seed: int = 0) -> tuple[Detections, dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    centre = torch.randn(B, Q, 3, generator=g) * torch.tensor([10.0, 20.0, 0.5])
    size = torch.rand(B, Q, 3, generator=g) * 3 + 0.5  # w, l, h
    yaw = (torch.rand(B, Q, generator=g) * 2 - 1) * math.pi
    velocity = torch.randn(B, Q, 2, generator=g) * 3
    logits = torch.randn(B, Q, len(DETECTION_CLASSES), generator=g) * 3
    boxes = encode_boxes(centre, size, yaw, velocity)
    return (Detections(boxes=boxes, class_logits=logits,
                       quality_logits=torch.zeros(B, Q, 2),
                       features=torch.randn(B, Q, PD, generator=g)),
            {"centre": centre, "size": size, "yaw": yaw, "velocity": velocity})


def _map(B: int, M: int, seed: int = 0) -> MapInstances:
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(B, M, 20, 2, generator=g).cumsum(dim=2)
    return MapInstances(points=points,
                        class_logits=torch.randn(B, M, len(MAP_CLASSES), generator=g) * 3,
                        features=torch.randn(B, M, PD, generator=g))


def _encoder(seed: int = 0) -> CameraSceneEncoder:
    torch.manual_seed(seed)
    return CameraSceneEncoder(CFG, PD, MAP_CLASSES, map_points=20).eval()


def test_top_detections_become_the_planners_agents() -> None:
    B, Q = 2, 8
    detections, truth = _detections(B, Q)
    scene = _encoder()(_scene_batch(B), detections, _map(B, 6), torch.randn(B, PD))
    scores = torch.sigmoid(detections.class_logits.max(dim=-1).values)
    for b in range(B):
        order = sorted(range(Q), key=lambda q: -float(scores[b, q]))[:CFG.max_agents]
        assert scene.agent_index[b].tolist() == order
        torch.testing.assert_close(scene.agent_confidence[b], scores[b, order])
        perceived = scene.batch
        torch.testing.assert_close(perceived.agent_xy[b], truth["centre"][b, order, :2])
        torch.testing.assert_close(perceived.agent_size[b],  # (l, w, h) from (w, l, h)
                                   truth["size"][b, order][:, [1, 0, 2]])
        yaw_error = perceived.agent_yaw[b] - truth["yaw"][b, order]
        torch.testing.assert_close(torch.sin(yaw_error), torch.zeros(len(order)), atol=1e-5,
                                   rtol=0)
        torch.testing.assert_close(perceived.agent_velocity[b], truth["velocity"][b, order])
        labels = detections.class_logits[b, order].argmax(dim=-1)
        names = [CATEGORIES[i] for i in perceived.agent_category[b].tolist()]
        assert [DETECTION_CLASS_OF_CATEGORY[name] for name in names] == \
            [DETECTION_CLASSES[label] for label in labels.tolist()]
    assert scene.batch.agent_mask.all() and scene.batch.agent_velocity_mask.all()
    assert not scene.batch.agent_history_mask.any()
    scene.batch.validate()


def test_fewer_instances_than_slots_leave_padding() -> None:
    detections, _ = _detections(1, 3)
    scene = _encoder()(_scene_batch(1), detections, _map(1, 2), torch.randn(1, PD))
    assert scene.tokens.agent_mask.tolist() == [[True, True, True, False, False]]
    assert scene.agent_confidence[0, 3:].tolist() == [0.0, 0.0]
    assert scene.tokens.map_mask.tolist() == [[True, True, False]]
    assert scene.tokens.map[0, 2].abs().sum() == 0
    scene.batch.validate()


def test_top_map_instances_become_the_planners_map() -> None:
    instances = _map(2, 6)
    detections, _ = _detections(2, 8)
    scene = _encoder()(_scene_batch(2), detections, instances, torch.randn(2, PD))
    for b in range(2):
        order = instances.scores[b].argsort(descending=True)[:CFG.max_polylines]
        assert scene.map_index[b].tolist() == order.tolist()
        for slot, q in enumerate(order.tolist()):
            want = resample_polyline(instances.points[b, q].double().numpy(), 10)
            np.testing.assert_allclose(scene.batch.map_points[b, slot].numpy(), want, atol=1e-4)
            label = int(instances.class_logits[b, q].argmax())
            assert POLYLINE_KINDS[int(scene.batch.map_kind[b, slot])] == MAP_CLASSES[label]


def test_resample_polylines_matches_the_numpy_reference() -> None:
    g = torch.Generator().manual_seed(3)
    lines = torch.randn(4, 7, 2, generator=g).cumsum(dim=1).double()
    lines[1] = lines[1, :1]  # zero length
    lines[2, 3] = lines[2, 2]  # a repeated point
    got = resample_polylines(lines, 11)
    for line, out in zip(lines, got):
        np.testing.assert_allclose(out.numpy(), resample_polyline(line.numpy(), 11), atol=1e-12)


def test_no_ground_truth_reaches_the_camera_tokens() -> None:
    """By default the camera path reads nothing of SceneBatch's GT: replacing every GT agent
    and map field (values, counts, masks) and the ego's past poses changes no token."""
    detections, _ = _detections(2, 8)
    instances, ego = _map(2, 6), torch.randn(2, PD)
    encoder = _encoder()
    batch = _scene_batch(2)
    other = _scene_batch(2, A=7, P=5, seed=9)
    other = dataclasses.replace(other, ego_history_xy=batch.ego_history_xy * 2 + 1,
                                ego_history_mask=~batch.ego_history_mask)
    a, b = encoder(batch, detections, instances, ego), encoder(other, detections, instances, ego)
    for name in ("ego", "agents", "map"):
        torch.testing.assert_close(getattr(a.tokens, name), getattr(b.tokens, name), rtol=0,
                                   atol=0)
    torch.testing.assert_close(a.batch.agent_xy, b.batch.agent_xy, rtol=0, atol=0)


def test_the_ego_history_ablation_reads_the_past_poses_and_nothing_else() -> None:
    """``model.ego_history_input=true``: the ego's past enters the ego token; the GT agents
    and map still do not."""
    detections, _ = _detections(2, 8)
    instances, ego = _map(2, 6), torch.randn(2, PD)
    torch.manual_seed(0)
    encoder = CameraSceneEncoder(dataclasses.replace(CFG, ego_history_input=True), PD,
                                 MAP_CLASSES, 20)
    batch = _scene_batch(2)
    other = _scene_batch(2, A=7, P=5, seed=9)
    other = dataclasses.replace(other, ego_history_xy=batch.ego_history_xy,
                                ego_history_mask=batch.ego_history_mask)
    a, b = encoder(batch, detections, instances, ego), encoder(other, detections, instances, ego)
    torch.testing.assert_close(a.tokens.ego, b.tokens.ego, rtol=0, atol=0)
    moved = dataclasses.replace(batch, ego_history_xy=batch.ego_history_xy * 2)
    assert not torch.allclose(encoder(moved, detections, instances, ego).tokens.ego, a.tokens.ego)


def test_the_velocity_prior_needs_the_ego_history_ablation() -> None:
    """The velocity prior reads the previous pose: the camera planner refuses it unless the
    ablation is on, naming both fields."""
    velocity = dataclasses.replace(CONFIG.model, plan_prior=PlanPrior.VELOCITY)
    with pytest.raises(ValueError, match=r"plan_prior=velocity.*ego_history_input=true"):
        camera_planner(dataclasses.replace(CONFIG, model=velocity))
    ablation = dataclasses.replace(velocity, ego_history_input=True)
    assert camera_planner(dataclasses.replace(CONFIG, model=ablation)).planner.encoder.ego_history


def _planner() -> Planner:
    torch.manual_seed(0)
    anchors = torch.linspace(0, 1, CFG.horizon_steps)[:, None] * torch.tensor([0.0, 30.0])
    anchors = anchors.expand(CFG.num_commands, CFG.num_modes, -1, -1).clone()
    return Planner(CFG, anchors, encoder=CameraSceneEncoder(CFG, PD, MAP_CLASSES, 20))


def test_camera_planner_plans_and_trains_through_features_not_geometry() -> None:
    planner = _planner()
    B = 2
    detections, _ = _detections(B, 8)
    detections = dataclasses.replace(detections,
                                     features=detections.features.requires_grad_(True),
                                     boxes=detections.boxes.requires_grad_(True))
    instances = _map(B, 6)
    instances = dataclasses.replace(instances, features=instances.features.requires_grad_(True))
    ego = torch.randn(B, PD, requires_grad=True)
    scene = planner.encoder(_scene_batch(B), detections, instances, ego)
    command = torch.tensor([[0.0, 0.0, 1.0]] * B)
    output, memory = planner.plan(scene.tokens, scene.batch, planner.initial_memory(B), command,
                                  scene.agent_confidence)
    output.validate()
    assert isinstance(memory, MemoryState)
    (output.logits.sum() + output.agent_increments.sum()).backward()
    assert detections.features.grad is not None and detections.features.grad.abs().sum() > 0
    assert instances.features.grad is not None and instances.features.grad.abs().sum() > 0
    assert ego.grad is not None and ego.grad.abs().sum() > 0
    assert detections.boxes.grad is None  # decoded geometry is detached
    with pytest.raises(ValueError, match="call Planner.plan"):
        planner(_scene_batch(B), planner.initial_memory(B), command)


def test_perception_setting_and_encoder_must_agree() -> None:
    anchors = torch.zeros(3, 6, 12, 2)
    with pytest.raises(ValueError, match="needs the camera scene encoder"):
        Planner(CFG, anchors)
    oracle = dataclasses.replace(CFG, perception=Perception.ORACLE)
    with pytest.raises(ValueError, match="needs no encoder argument"):
        Planner(oracle, anchors, encoder=CameraSceneEncoder(oracle, PD, MAP_CLASSES, 20))


def test_low_confidence_detection_in_the_path_does_not_veto_a_mode() -> None:
    """Hand-built: mode 0 drives straight through a detected car 10 m ahead, mode 1 swerves 6 m
    right and scores lower. A 0.3-confidence detection leaves mode 0 chosen; at 0.9 it vetoes
    mode 0; with no confidence given (oracle) the valid agent always counts."""
    planner = _planner()
    T, K = CFG.horizon_steps, CFG.num_modes
    steps = torch.arange(1, T + 1).float()
    straight = torch.stack([torch.zeros(T), 2.0 * steps], -1)  # 2 m per step forward
    swerve = torch.stack([torch.full((T,), 6.0), 2.0 * steps], -1)
    positions = torch.zeros(1, 3, K, T, 2)
    positions[0, :, 0], positions[0, :, 1:] = straight, swerve
    logits = torch.full((1, 3, K), -5.0)
    logits[0, :, 0], logits[0, :, 1] = 3.0, 1.0
    command = torch.tensor([[0.0, 0.0, 1.0]])
    batch = _scene_batch(1, A=1)
    batch = dataclasses.replace(batch, agent_xy=torch.tensor([[[0.0, 10.0]]]),
                                agent_yaw=torch.tensor([[math.pi / 2]]),
                                agent_size=torch.tensor([[[4.5, 2.0, 1.6]]]))
    agent_increments = torch.zeros(1, 1, CFG.agent_modes, T, 2)  # a parked car
    agent_logits = torch.full((1, 1, CFG.agent_modes), 5.0)
    def chosen(confidence: torch.Tensor | None) -> int:
        _, mode = planner.select(positions, logits, command, batch, agent_increments,
                                 agent_logits, confidence)
        return int(mode)
    assert chosen(torch.tensor([[0.3]])) == 0
    assert chosen(torch.tensor([[0.9]])) == 1
    assert chosen(torch.tensor([[0.5]])) == 1  # at the threshold counts
    assert chosen(None) == 1
