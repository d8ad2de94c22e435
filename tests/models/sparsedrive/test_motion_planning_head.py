"""The motion-planning head: upstream's tensor names and shapes, the mode queries, the 6 s head."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch
from helpers.sparsedrive_golden import MOTION_PREFIX, golden_folder

from stabledrive.config.sparsedrive_motion import (REDUCED_MOTION, SPARSEDRIVE_6S_MOTION,
                                                   SPARSEDRIVE_STAGE2_MOTION,
                                                   MotionPlanningConfig)
from stabledrive.models.sparsedrive.instance_queue import MotionQueueState
from stabledrive.models.sparsedrive.motion_planning_head import (HeadInstances,
                                                                 MotionPlanningHead,
                                                                 sine_embedding)


@pytest.mark.parametrize(("file_name", "config"), [
    ("stage2_state_shapes.json", SPARSEDRIVE_STAGE2_MOTION),  # the official 3 s Stage 2
    ("stage2_6s_state_shapes.json", SPARSEDRIVE_6S_MOTION),  # MomAD's 6 s config of it
])
def test_paper_size_tensors_equal_upstream_key_for_key(file_name: str,
                                                       config: MotionPlanningConfig) -> None:
    path = golden_folder() / file_name
    if not path.exists():
        pytest.skip(f"golden data absent: {path} (scripts/ generator of issue #24 item 6a)")
    upstream = {key[len(MOTION_PREFIX):]: entry["shape"]
                for key, entry in json.loads(path.read_text())["state_dict"].items()
                if key.startswith(MOTION_PREFIX)}
    ours = {key: list(value.shape)
            for key, value in MotionPlanningHead(config).state_dict().items()}
    assert sorted(set(upstream) - set(ours)) == [] and sorted(set(ours) - set(upstream)) == []
    assert {k: v for k, v in ours.items() if upstream[k] != v} == {}


def test_sine_embedding_matches_its_formula() -> None:
    point = torch.tensor([[3.5, -12.25]])
    width = 16
    embedded = sine_embedding(point, width)[0]
    expected = []
    for coordinate in (-12.25, 3.5):  # y's half first
        for i in range(width // 2):
            phase = 2 * math.pi * coordinate / 10000 ** (2 * (i // 2) / (width // 2))
            expected.append(math.sin(phase) if i % 2 == 0 else math.cos(phase))
    torch.testing.assert_close(embedded, torch.tensor(expected), atol=1e-5, rtol=0)


def _inputs(batch: int, agents: int, width: int, seed: int) -> tuple[HeadInstances, ...]:
    g = torch.Generator().manual_seed(seed)
    detections = HeadInstances(
        torch.randn(batch, agents, width, generator=g),
        torch.randn(batch, agents, width, generator=g),
        torch.randn(batch, agents, 10, generator=g), torch.randn(batch, agents, 11, generator=g),
        torch.arange(agents).repeat(batch, 1), torch.randn(batch, agents, 2, generator=g))
    map_instances = HeadInstances(
        torch.randn(batch, 20, width, generator=g), torch.randn(batch, 20, width, generator=g),
        torch.randn(batch, 20, 3, generator=g), torch.randn(batch, 20, 40, generator=g))
    return detections, map_instances


def test_motion_anchors_turn_with_the_detected_heading() -> None:
    head = MotionPlanningHead(REDUCED_MOTION)
    anchors = torch.zeros_like(head.motion_anchor)
    anchors[3, :, :, 0] = 1.0  # class 3 moves along its own heading
    head.set_anchors(anchors, torch.zeros_like(head.plan_anchor))
    detections, _ = _inputs(1, 2, 32, 0)
    logits = torch.full((1, 2, 10), -5.0)
    logits[0, :, 3] = 5.0
    boxes = torch.zeros(1, 2, 11)
    boxes[0, 0, 6:8] = torch.tensor([1.0, 0.0])  # heading +y
    boxes[0, 1, 6:8] = torch.tensor([-0.6, 0.8])
    rotated = head.agent_motion_anchors(HeadInstances(detections.features,
                                                      detections.anchor_embed, logits, boxes))
    torch.testing.assert_close(rotated[0, 0, 0, 0], torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(rotated[0, 1, 0, 0], torch.tensor([0.8, -0.6]))


@pytest.mark.parametrize("config", [REDUCED_MOTION, replace(REDUCED_MOTION, ego_steps=12)])
def test_forward_shapes_and_the_queue_over_frames(config: MotionPlanningConfig) -> None:
    head = MotionPlanningHead(config).eval()
    encoder = torch.nn.Linear(11, 32)
    state: MotionQueueState | None = None
    for frame in range(3):
        detections, map_instances = _inputs(2, 50, 32, frame)
        with torch.no_grad():
            output, state = head(detections, map_instances, torch.randn(2, 32, 2, 6),
                                 torch.eye(4, dtype=torch.float64).repeat(2, 1, 1),
                                 None if frame == 0 else torch.tensor([True, False]), encoder,
                                 state)
    assert output.motion_increments[-1].shape == (2, 50, 6, 12, 2)
    assert output.plan_increments[-1].shape == (2, 1, 18, config.ego_steps, 2)
    assert output.plan_logits[-1].shape == (2, 1, 18)
    assert output.plan_status[-1].shape == (2, 1, 10)
    assert state is not None and state.agent_period[:, 0].tolist() == [3, 3]
    assert state.ego_period.tolist() == [[3], [1]]  # the second sample had a time gap


def test_the_6s_head_differs_from_the_3s_head_only_in_the_plan_regression() -> None:
    three = MotionPlanningHead(SPARSEDRIVE_STAGE2_MOTION).state_dict()
    six = MotionPlanningHead(SPARSEDRIVE_6S_MOTION).state_dict()
    assert set(three) == set(six)
    changed = {k: (list(three[k].shape), list(six[k].shape)) for k in three
               if three[k].shape != six[k].shape}
    assert changed == {"layers.21.plan_reg_branch.4.weight": ([12, 256], [24, 256]),
                       "layers.21.plan_reg_branch.4.bias": ([12], [24])}
