"""Map matching and losses: direction equivalence, cyclic shifts, a perfect prediction is free."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from stabledrive.config import MapHeadConfig, MapLossConfig
from stabledrive.data.map_targets import MapTargetBuilder
from stabledrive.data.maps import LanesJsonMapSource
from stabledrive.models.perception.map_head import MapHeadOutput, MapInstances
from stabledrive.training.perception.map_losses import (direction_free_classes,
                                                        map_layer_losses, map_loss)
from stabledrive.training.perception.map_matching import (
    MapHungarianMatcher,
    points_cost,
    polyline_orders,
)

ROI = (30.0, 60.0)


def _wiggly(generator: torch.Generator, count: int, points: int = 20) -> torch.Tensor:
    steps = torch.randn(count, points, 2, generator=generator)
    return steps.cumsum(dim=1)  # (count, N, 2) open polylines [m]


def test_reverse_is_an_equally_good_match_only_for_a_direction_free_class() -> None:
    g = torch.Generator().manual_seed(0)
    gt = _wiggly(g, 1)
    predictions = torch.stack([gt[0], gt[0].flip(0)])  # (2, N, 2): as given, reversed
    for direction_free, reverse_cost_zero in ((True, True), (False, False)):
        orders, valid = polyline_orders(gt, torch.tensor([direction_free]))
        cost, best = points_cost(predictions, orders, valid, ROI)
        assert cost[0, 0] == 0.0 and best[0, 0] == 0
        assert (cost[1, 0] == 0.0) == reverse_cost_zero
        if direction_free:
            assert best[1, 0] == gt.shape[1] - 1  # the reversed order
    # A direction-free class: the reverse costs exactly what the original does, for any guess.
    guess = _wiggly(g, 4)
    orders, valid = polyline_orders(gt, torch.tensor([True]))
    orders_rev, valid_rev = polyline_orders(gt.flip(1), torch.tensor([True]))
    torch.testing.assert_close(points_cost(guess, orders, valid, ROI)[0],
                               points_cost(guess, orders_rev, valid_rev, ROI)[0])


def test_closed_polygon_matches_every_cyclic_shift_and_direction() -> None:
    square = torch.tensor([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]])
    orders, valid = polyline_orders(square[None], torch.tensor([True]))
    assert valid.all() and orders.shape == (1, 8, 5, 2)
    for shift in range(4):
        ring = torch.roll(square[:-1], shift, dims=0)
        for candidate in (ring, ring.flip(0)):
            closed = torch.cat([candidate, candidate[:1]])[None]
            cost, _ = points_cost(closed, orders, valid, ROI)
            assert cost.item() == 0.0
    # An open polyline of the same points is not closed: only itself (and its reverse) match.
    open_line = square[:-1]
    orders, valid = polyline_orders(open_line[None], torch.tensor([True]))
    assert valid.sum() == 2


def test_matcher_recovers_a_shuffled_reversed_prediction_and_loss_is_zero() -> None:
    g = torch.Generator().manual_seed(1)
    G, Q, C = 3, 7, 3
    gt = _wiggly(g, G)[None] * 2.0  # (1, G, N, 2)
    labels = torch.tensor([[0, 1, 2]])
    direction_free = torch.tensor([False, True, True])
    slots = torch.tensor([5, 0, 3])  # query of each GT
    points = _wiggly(g, Q)[None] * 5.0 + 40.0  # far-away decoys
    points[0, slots[0]] = gt[0, 0]
    points[0, slots[1]] = gt[0, 1].flip(0)  # reversed, direction-free: still perfect
    points[0, slots[2]] = gt[0, 2]
    logits = torch.full((1, Q, C), -100.0)
    logits[0, slots, labels[0]] = 100.0
    mask = torch.ones(1, G, dtype=torch.bool)
    match, = MapHungarianMatcher(roi_m=ROI)(logits, points, gt, labels, mask, direction_free)
    order = match.target.argsort()
    assert match.prediction[order].tolist() == slots.tolist()
    torch.testing.assert_close(match.target_points[order[1]], gt[0, 1].flip(0))
    classification, regression = map_layer_losses(logits, points, [match], labels, ROI)
    assert classification.item() == 0.0 and regression.item() == 0.0
    # The same reversed prediction on a directed class is not free.
    match, = MapHungarianMatcher(roi_m=ROI)(logits, points, gt, labels, mask,
                                            torch.tensor([False, False, True]))
    _, regression = map_layer_losses(logits, points, [match], labels, ROI)
    roi = torch.tensor(ROI)
    want = ((gt[0, 1].flip(0) - gt[0, 1]) / roi).abs().sum(-1).mean() / G
    torch.testing.assert_close(regression, want)
    assert regression.item() > 0.0


def test_padding_gt_is_ignored_and_gradients_reach_the_matched_queries_only() -> None:
    g = torch.Generator().manual_seed(2)
    gt = _wiggly(g, 2)[None]
    labels = torch.tensor([[1, 0]])
    mask = torch.tensor([[True, False]])  # second GT is padding
    points = (gt[:, :1].repeat(1, 4, 1, 1) + 0.5).requires_grad_(True)
    logits = torch.zeros(1, 4, 2, requires_grad=True)
    match, = MapHungarianMatcher(roi_m=ROI)(logits, points, gt, labels, mask,
                                            torch.tensor([True, True]))
    assert match.target.tolist() == [0]
    _, regression = map_layer_losses(logits, points, [match], labels, ROI)
    regression.backward()
    moved = points.grad.abs().flatten(2).sum(-1)[0] > 0  # type: ignore[union-attr]
    assert moved.tolist() == [i == int(match.prediction) for i in range(4)]


def test_no_gt_rows_give_a_pure_background_loss() -> None:
    logits = torch.zeros(2, 5, 3)
    points = torch.zeros(2, 5, 20, 2)
    empty = torch.zeros(2, 0, 20, 2)
    matches = MapHungarianMatcher(roi_m=ROI)(logits, points, empty,
                                             torch.zeros(2, 0, dtype=torch.int64),
                                             torch.zeros(2, 0, dtype=torch.bool),
                                             torch.ones(3, dtype=torch.bool))
    classification, regression = map_layer_losses(logits, points, matches,
                                                   torch.zeros(2, 0, dtype=torch.int64), ROI)
    # Every one of 2 * 5 * 3 logits at p = 0.5 against target 0: (1 - a) * 0.5^2 * log 2.
    expected = 30 * 0.75 * 0.25 * torch.log(torch.tensor(2.0))
    torch.testing.assert_close(classification, expected)
    assert regression.item() == 0.0


def test_a_perfect_prediction_of_the_real_scene_0916_map_has_zero_loss(mini_cache,
                                                                      dataroot) -> None:
    """Every layer predicts the real GT (direction-free lines reversed, in shuffled slots) with
    certain classes: the loss of every term is exactly zero."""
    head = MapHeadConfig()
    rows = np.nonzero(mini_cache.arrays["scene_name"] == "scene-0916")[0][::20]
    targets = MapTargetBuilder(mini_cache, LanesJsonMapSource(dataroot / "maps"), head.classes,
                               head.roi_m, head.num_points).batch(rows)
    targets.validate()
    B, G = targets.mask.shape
    Q = G + 7
    g = torch.Generator().manual_seed(0)
    points = torch.randn(B, Q, head.num_points, 2, generator=g) * 20
    logits = torch.full((B, Q, len(head.classes)), -100.0)
    free = direction_free_classes(head)
    for b in range(B):
        slots = torch.randperm(Q, generator=g)[:G]
        for slot, gt, label, real in zip(slots, targets.points[b], targets.labels[b],
                                         targets.mask[b]):
            if real:
                points[b, slot] = gt.flip(0) if free[label] else gt
                logits[b, slot, label] = 100.0
    layer = MapInstances(points=points, class_logits=logits, features=torch.zeros(B, Q, 4))
    output = MapHeadOutput(layers=(layer, layer), temporal_valid=torch.zeros(B, dtype=torch.bool))
    losses = map_loss(output, targets, head, MapLossConfig())
    assert int(targets.mask.sum()) > 10
    assert losses.total.item() == 0.0 and losses.points.item() == 0.0
    # Reversing the prediction of one directed lane makes it cost something.
    lanes = torch.nonzero((targets.labels == 0) & targets.mask)
    assert len(lanes) > 0
    b, g_index = (int(v) for v in lanes[0])
    slot = int(torch.nonzero((points[b] == targets.points[b, g_index]).all(-1).all(-1))[0])
    points = points.clone()
    points[b, slot] = points[b, slot].flip(0)
    layer = dataclasses.replace(layer, points=points)
    reversed_lane = map_loss(dataclasses.replace(output, layers=(layer,)), targets, head,
                             MapLossConfig())
    assert reversed_lane.points.item() > 0.0
