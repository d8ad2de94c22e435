"""Hungarian matching and the detection losses on hand-built cases."""

from __future__ import annotations

import math

import torch
from torchvision.ops import sigmoid_focal_loss

from stabledrive.camera_types import DetectionTargets
from stabledrive.config import DetectionLossConfig
from stabledrive.models.perception.instance_bank import encode_boxes
from stabledrive.models.perception.state import DetectorOutput, Detections
from stabledrive.training.perception.losses import detection_loss, focal_loss
from stabledrive.training.perception.matcher import HungarianMatcher, assign, encode_targets

CFG = DetectionLossConfig()


def _targets() -> DetectionTargets:
    """One row with 3 GT boxes (slots 0, 2, 3) and a padding slot in between (slot 1)."""
    center = torch.tensor([[[10.0, 5.0, -1.0], [0.0, 0.0, 0.0], [-4.0, 20.0, -0.5],
                            [3.0, -8.0, 0.0]]])
    size = torch.tensor([[[1.9, 4.5, 1.6], [1.0, 1.0, 1.0], [0.7, 0.8, 1.8], [2.5, 11.0, 3.4]]])
    return DetectionTargets(
        center=center, size=size, yaw=torch.tensor([[0.3, 0.0, -2.0, math.pi / 2]]),
        velocity=torch.tensor([[[1.0, 0.5], [0.0, 0.0], [0.0, 1.2], [0.0, 0.0]]]),
        velocity_mask=torch.tensor([[True, False, True, False]]),
        label=torch.tensor([[0, 0, 8, 3]]), mask=torch.tensor([[True, False, True, True]]))


def test_hand_built_cost_matrix_gives_the_known_assignment() -> None:
    # Optimum: 0->1, 1->0, 2->2 (cost 5); greedy smallest-first takes (1, 1) = 0 and ends at 6.
    cost = torch.tensor([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])
    rows, cols = assign(cost)
    assert rows.tolist() == [0, 1, 2] and cols.tolist() == [1, 0, 2]
    # more instances than targets: every target matched once, to its cheapest free instance
    rows, cols = assign(torch.tensor([[9.0, 9.0], [1.0, 9.0], [9.0, 9.0], [9.0, 0.5]]))
    assert sorted(zip(rows.tolist(), cols.tolist())) == [(1, 0), (3, 1)]
    # non-finite costs are never preferred over finite ones
    rows, cols = assign(torch.tensor([[float("nan"), 1.0], [2.0, float("inf")]]))
    assert cols.tolist() == [1, 0]


def _perfect_detections(targets: DetectionTargets, planted: dict[int, int], queries: int
                        ) -> Detections:
    """``queries`` instances; instance ``planted[m]`` is GT slot m exactly (confident, right
    class). Instance 0 is a decoy of GT slot 0: its class, slightly more confident, 5 m off."""
    boxes_gt, _ = encode_targets(targets)
    generator = torch.Generator().manual_seed(0)
    boxes = torch.randn(1, queries, 10, generator=generator) * 5
    logits = torch.full((1, queries, 10), -6.0)
    for m, q in planted.items():
        boxes[0, q] = boxes_gt[0, m]
        logits[0, q, targets.label[0, m]] = 6.0
    boxes[0, 0] = boxes_gt[0, 0] + torch.tensor([5.0] + [0.0] * 9)
    logits[0, 0, targets.label[0, 0]] = 6.5
    return Detections(boxes=boxes, class_logits=logits, quality_logits=torch.zeros(1, queries, 2),
                      features=torch.zeros(1, queries, 4))


PLANTED = {0: 7, 2: 2, 3: 5}


def test_matcher_finds_the_planted_instances() -> None:
    targets = _targets()
    detections = _perfect_detections(targets, PLANTED, queries=9)
    matches = HungarianMatcher(CFG)(detections.class_logits, detections.boxes, targets)
    pairs = sorted(zip(matches[0].targets.tolist(), matches[0].instances.tolist()))
    # GT slots (never the padding slot 1) to the planted instances; the box cost beats the
    # decoy's higher confidence
    assert pairs == sorted(PLANTED.items())


def test_perfect_prediction_has_zero_box_loss() -> None:
    targets = _targets()
    detections = _perfect_detections(targets, PLANTED, queries=9)
    output = DetectorOutput(layers=(detections,), temporal_valid=torch.tensor([False]))
    losses = detection_loss(output, targets, HungarianMatcher(CFG), CFG)
    assert float(losses.terms["box"]) == 0.0
    # moving one matched box by 1 m in x costs exactly box_terms[x] / number of GT boxes
    shifted = detections.boxes.clone()
    shifted[0, 2, 0] += 1.0
    moved = DetectorOutput(layers=(Detections(shifted, detections.class_logits,
                                              detections.quality_logits, detections.features),),
                           temporal_valid=torch.tensor([False]))
    box = detection_loss(moved, targets, HungarianMatcher(CFG), CFG).terms["box"]
    torch.testing.assert_close(box, torch.tensor(CFG.box_terms[0] / 3))


def test_focal_loss_equals_torchvision() -> None:
    generator = torch.Generator().manual_seed(3)
    logits = torch.randn(4, 7, 10, generator=generator) * 3
    targets = (torch.rand(4, 7, 10, generator=generator) > 0.8).float()
    ours = focal_loss(logits, targets, alpha=0.25, gamma=2.0)
    torch.testing.assert_close(ours, sigmoid_focal_loss(logits, targets, alpha=0.25, gamma=2.0))


def test_unknown_velocity_is_not_supervised() -> None:
    targets = _targets()
    _, known = encode_targets(targets)
    assert known[0, 3, 8:].tolist() == [False, False] and bool(known[0, 3, :8].all())
    assert bool(known[0, 2].all()) and not bool(known[0, 1].any())
    boxes = encode_boxes(targets.center, targets.size, targets.yaw, targets.velocity)
    assert torch.allclose(boxes[0, 0, 6:8], torch.tensor([math.sin(0.3), math.cos(0.3)]))
