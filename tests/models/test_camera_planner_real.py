"""The camera planner on the bundled real images: scene-0916 cycles carry the detector's and the
map head's instances and the planner memory; a scene change (scene-0061 k0) resets all three,
exactly where the oracle planner's memory resets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stabledrive.config import (BackboneKind, CameraInputConfig, DetectorConfig, MapHeadConfig,
                                ModelConfig, Perception, PerceptionConfig)
from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items
from stabledrive.models.camera_planner import CameraPlanner
from stabledrive.models.perception.instance_bank import kmeans_anchors
from stabledrive.models.perception.map_head import default_map_anchors
from stabledrive.models.planner import Planner

pytestmark = pytest.mark.slow

MODEL = ModelConfig(d_model=32, num_heads=4, num_blocks=1, ffn_ratio=2, max_agents=8,
                    max_polylines=4, perception=Perception.CAMERA)
PERCEPTION = PerceptionConfig(
    backbone=BackboneKind.RESNET18, backbone_weights="none", d_model=32,
    detector=DetectorConfig(num_anchors=24, num_temporal_instances=8, num_layers=2,
                            num_heads=4, num_groups=4, num_learned_points=2, dropout=0.0),
    images=CameraInputConfig(image_width=352, image_height=128),
    map=MapHeadConfig(num_instances=12, num_temporal_instances=4, num_layers=2, num_heads=4,
                      num_groups=4, keypoint_heights_m=(0.0,), num_learned_offsets=1,
                      dropout=0.0))


def _plan_anchors() -> torch.Tensor:
    steps = torch.arange(1, 13).float()[:, None] * torch.tensor([0.0, 2.0])
    return steps.expand(3, 6, 12, 2).clone()


def test_camera_cycles_carry_and_reset_state_like_the_oracle_memory(mini_cache) -> None:
    a = mini_cache.arrays
    scene = np.nonzero(a["scene_name"] == "scene-0916")[0][:3]
    other = np.nonzero(a["scene_name"] == "scene-0061")[0][:1]
    order = np.concatenate([scene, other])  # three continuous cycles, then a new scene
    dataset = CameraDataset(mini_cache, PERCEPTION.images)
    torch.manual_seed(0)
    boxes = torch.cat([torch.randn(64, 3) * 10, torch.zeros(64, 3), torch.zeros(64, 1),
                       torch.ones(64, 1), torch.zeros(64, 2)], dim=1)
    model = CameraPlanner(MODEL, PERCEPTION, _plan_anchors(), kmeans_anchors(boxes, 24, 0),
                          default_map_anchors(12, 20, PERCEPTION.map.roi_m)).eval()
    oracle_cfg = ModelConfig(d_model=32, num_heads=4, num_blocks=1, ffn_ratio=2, max_agents=8,
                             max_polylines=4)
    oracle = Planner(oracle_cfg, _plan_anchors()).eval()
    state, memory = model.initial_state(1), model.initial_memory(1)
    oracle_memory = oracle.initial_memory(1)
    seen = []
    with torch.no_grad():
        for index in order:
            batch, targets = mini_cache.batch([int(index)], MODEL.max_agents,
                                              MODEL.max_polylines)
            camera, _ = collate_camera_items([dataset[int(index)]])
            output, memory, state = model(batch, camera, state, memory, targets.command)
            oracle_output, oracle_memory = oracle(batch, oracle_memory, targets.command)
            output.plan.validate()
            assert torch.isfinite(output.plan.selected).all()
            seen.append((bool(output.detections.temporal_valid), bool(output.map.temporal_valid),
                         bool(output.plan.history_valid), bool(oracle_output.history_valid)))
            assert output.scene.batch.agent_mask.sum() == MODEL.max_agents
            assert output.map.final.points.shape == (1, 12, 20, 2)
    assert seen == [(False, False, False, False), (True, True, True, True),
                    (True, True, True, True), (False, False, False, False)]
    # A reset flag on the planner batch drops the perception state too.
    def cycle(index: int, state, memory, reset: bool = False):
        batch, targets = mini_cache.batch([index], MODEL.max_agents, MODEL.max_polylines,
                                          reset=[reset])
        camera, _ = collate_camera_items([dataset[index]])
        return model(batch, camera, state, memory, targets.command)

    with torch.no_grad():
        _, memory, state = cycle(int(scene[0]), model.initial_state(1), model.initial_memory(1))
        output, _, _ = cycle(int(scene[1]), state, memory, reset=True)
    assert not output.detections.temporal_valid.any() and not output.map.temporal_valid.any()
    assert not output.plan.history_valid.any()
    camera, _ = collate_camera_items([dataset[int(scene[1])]])
    batch, targets = mini_cache.batch([int(scene[2])], MODEL.max_agents, MODEL.max_polylines)
    # Mismatched inputs are one clear error.
    with pytest.raises(ValueError, match="different samples"):
        model(batch, camera, state, memory, targets.command)
