"""The detection and map targets and losses on hand-built cases with values known by hand."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from stabledrive.config.sparsedrive_losses import (DetectionLossConfig, MapLossConfig,
                                                   SparseDriveLossConfig)
from stabledrive.models.sparsedrive.head import HeadOutput
from stabledrive.training.sparsedrive.detection_losses import (box_states, detection_losses,
                                                               detection_targets,
                                                               gaussian_focal_loss)
from stabledrive.training.sparsedrive.map_losses import map_losses

DET = DetectionLossConfig()
MAP = MapLossConfig()
CAR, BARRIER, CONE = 0, 5, 9
CONFIDENT = 3.0  # logit: sigmoid 0.95, above the 0.05 regression gate
UNSURE = -4.0  # logit: sigmoid 0.018, below it


def _output(logits: torch.Tensor, states: torch.Tensor,
            quality: torch.Tensor | None = None) -> HeadOutput:
    return HeadOutput(classification=[logits], prediction=[states], quality=[quality],
                      instance_feature=torch.zeros(1), anchor_embed=torch.zeros(1),
                      instance_id=None, temporal_mask=None)


def _box(x: float, y: float, yaw: float = 0.0) -> list[float]:
    return [x, y, 0.5, 4.0, 2.0, 1.5, yaw, 1.0, 0.0]


def test_box_assignment_is_the_cheapest_permutation() -> None:
    generator = torch.Generator().manual_seed(0)
    logits = 4 * torch.randn(1, 4, 10, generator=generator)
    boxes = torch.tensor([_box(1.0, 2.0), _box(-3.0, 0.5, 1.0), _box(10.0, -4.0, -2.0)])
    labels = torch.tensor([CAR, CONE, BARRIER])
    target = box_states(boxes)
    states = target[torch.tensor([2, 0, 1, 1])][None] + 0.5 * torch.randn(1, 4, 10,
                                                                           generator=generator)
    # The cost written out directly: focal cost from probabilities, weighted L1 on states.
    probability = logits[0].sigmoid()

    def cost(prediction: int, element: int) -> float:
        p = probability[prediction, labels[element]]
        focal = (-math.log(p) * 0.25 * (1 - p) ** 2 + math.log(1 - p) * 0.75 * p ** 2)
        weights = torch.tensor([2.0] * 3 + [0.5] * 3 + [0.0] * 4)
        if labels[element] == CONE:  # its own row replaces the "known slot" ones
            weights = weights * torch.tensor([2.0] * 3 + [1.0] * 3 + [0.0, 0.0, 1.0, 1.0])
        l1 = float(((states[0, prediction] - target[element]).abs() * weights).sum())
        return 2.0 * float(focal) + 0.25 * l1

    best = min(itertools.permutations(range(4), 3),
               key=lambda rows: sum(cost(row, col) for col, row in enumerate(rows)))
    targets = detection_targets(logits, states, [labels], [boxes], DET)
    match = targets.matches[0]
    assert dict(zip(match.targets.tolist(), match.predictions.tolist(), strict=True)) == {
        col: row for col, row in enumerate(best)}
    unmatched = sorted(set(range(4)) - set(best))
    assert targets.labels[0, unmatched].tolist() == [10]
    assert targets.labels[0, list(best)].tolist() == labels.tolist()
    assert torch.equal(targets.weights[0, best[1]], torch.tensor(
        [2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0]))


def test_gaussian_focal_loss_matches_its_formula() -> None:
    probability = torch.tensor([0.9, 0.2, 0.7])
    target = torch.tensor([1.0, 0.0, 0.5])
    expected = [-math.log(0.9) * 0.1 ** 2, -math.log(0.8) * 0.2 ** 2,
                -math.log(0.3) * 0.7 ** 2 * 0.5 ** 4]
    loss = gaussian_focal_loss(probability, target)
    assert torch.allclose(loss, torch.tensor(expected), rtol=1e-6)


def _one_box_terms(label: int, logit: float, yaw_error: float) -> dict[str, float]:
    boxes = torch.tensor([_box(1.0, 2.0, 0.3)])
    states = box_states(boxes)
    states[0, 6:8] = torch.tensor([math.sin(0.3 + yaw_error), math.cos(0.3 + yaw_error)])
    logits = torch.full((1, 1, 10), -9.0)
    logits[0, 0, label] = logit
    quality = torch.zeros(1, 1, 2)
    terms, _ = detection_losses(_output(logits, states[None], quality), [torch.tensor([label])],
                                [boxes], DET)
    return {name: float(value) for name, value in terms.items()}


def test_barrier_yaw_may_point_backwards_a_car_s_may_not() -> None:
    car = _one_box_terms(CAR, CONFIDENT, math.pi)
    barrier = _one_box_terms(BARRIER, CONFIDENT, math.pi)
    # sin and cos both flip: |2 sin 0.3| + |2 cos 0.3|, times the box weight 0.25.
    assert math.isclose(car["det_loss_box_0"], 0.25 * 2 * (math.sin(0.3) + math.cos(0.3)),
                        rel_tol=1e-4)
    assert barrier["det_loss_box_0"] < 1e-5
    # Yawness at sigmoid(0) = 0.5: target 0 for the car, 1 for the reversed barrier (equal loss
    # by symmetry), so the distinction is the box term.
    assert math.isclose(car["det_loss_yns_0"], -math.log(0.5) * 0.25, rel_tol=1e-5)


def test_matches_below_the_score_gate_are_counted_not_regressed() -> None:
    confident = _one_box_terms(CAR, CONFIDENT, 0.5)
    unsure = _one_box_terms(CAR, UNSURE, 0.5)
    assert confident["det_loss_box_0"] > 0.1 and confident["det_loss_cns_0"] > 0.1
    assert unsure["det_loss_box_0"] == 0.0 and unsure["det_loss_cns_0"] == 0.0
    assert unsure["det_loss_yns_0"] == 0.0 and unsure["det_loss_cls_0"] > 0.0


def _line(reverse: bool) -> torch.Tensor:
    x = torch.linspace(-5.0, 5.0, 20)
    points = torch.stack([x, 0.5 * x], dim=-1)
    return points.flip(0) if reverse else points


def _map_terms(logit: float, predicted: torch.Tensor) -> dict[str, float]:
    orderings = torch.full((1, 38, 20, 2), 1e5)
    orderings[0, 0], orderings[0, 1] = _line(False), _line(True)
    logits = torch.full((1, 2, 3), -9.0)
    logits[0, :, 1] = logit
    states = torch.stack([predicted.flatten(), torch.full((40,), 12.0)])[None]
    terms = map_losses(_output(logits, states), [torch.tensor([1])], [orderings], MAP)
    return {name: float(value) for name, value in terms.items()}


def test_map_matching_takes_the_best_ordering_and_gates_on_score() -> None:
    assert _map_terms(CONFIDENT, _line(True))["map_loss_line_0"] < 1e-9
    shifted = _line(True) + torch.tensor([0.3, 0.0])
    # Smooth L1 past beta on x / (30 + 1e-5): (0.3 / 30 - 0.005) per point, 20 points, over
    # the 20 points, times the weight 10.
    expected = 10.0 * (0.3 / (30 + 1e-5) - 0.005)
    assert math.isclose(_map_terms(CONFIDENT, shifted)["map_loss_line_0"], expected,
                        rel_tol=1e-4)
    assert _map_terms(UNSURE, shifted)["map_loss_line_0"] == 0.0


def test_loss_configs_refuse_malformed_weights() -> None:
    assert SparseDriveLossConfig().det.classification == 2.0
    with pytest.raises(ValueError, match=r"class_box_weights\[9\] has 9 weights"):
        DetectionLossConfig(class_box_weights=((9, (1.0,) * 9),))
    with pytest.raises(ValueError, match="regression_score_threshold"):
        MapLossConfig(regression_score_threshold=1.5)
