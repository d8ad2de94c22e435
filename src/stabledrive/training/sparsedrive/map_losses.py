"""Training targets and losses of SparseDrive's polyline head (upstream ``SparsePoint3DTarget``
with ``HungarianLinesAssigner`` / ``MapQueriesCost``, ``Sparse4DHead.loss``,
``SparseLineLoss``).

A polyline is N points (x, y) [m] in the current lidar frame, flattened to 2N. Points are
normalised to the map region (x + 15) / 30, (y + 30) / 60 for upstream's 30 x 60 m ``roi_size``
before cost and loss. Each ground-truth element comes with P orderings of its points (closed:
every start point, both directions; open: forward, reversed, padding far away); the matching cost
of a prediction and an element is its best ordering's mean smooth-L1 distance, and the matched
prediction regresses that ordering. Per refine layer: ``map_loss_cls_i`` (sigmoid focal) and
``map_loss_line_i`` (smooth L1 per point coordinate, over the number of points), divided by
the number of matches (at least 1); only matches above the score threshold are regressed.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from stabledrive.config.sparsedrive_losses import MapLossConfig
from stabledrive.models.sparsedrive.head import HeadOutput
from stabledrive.training.perception.losses import focal_loss
from stabledrive.training.sparsedrive.assignment import (DenseTargets, Match, focal_cost,
                                                          solve_assignment)
from stabledrive.training.sparsedrive.detection_losses import mean_over_matches

__all__ = ["map_losses", "map_targets", "normalise_points"]

#: Added to the region's extent before dividing (upstream's 1e-5) [m].
_EXTENT_EPS = 1e-5


def normalise_points(points: Tensor, roi_size: tuple[float, float]) -> Tensor:
    """(..., 2N) polylines [m] -> (..., 2N) in the region's unit square."""
    pairs = points.reshape(points.shape[:-1] + (points.shape[-1] // 2, 2))
    half = pairs.new_tensor([roi_size[0] / 2, roi_size[1] / 2])
    extent = pairs.new_tensor([roi_size[0], roi_size[1]]) + _EXTENT_EPS
    return ((pairs + half) / extent).flatten(-2)


def map_targets(logits: Tensor, points: Tensor, labels: Sequence[Tensor],
                element_points: Sequence[Tensor], cfg: MapLossConfig) -> DenseTargets:
    """Match one layer's polylines to the ground-truth elements.

    Args:
        logits: (B, A, C) class logits; points: (B, A, 2N) predicted polylines [m].
        labels: per sample (G,) int64 classes.
        element_points: per sample (G, P, N, 2) or (G, P, 2N) every ordering of each element [m].
    """
    batch, num_predictions, num_classes = logits.shape
    out_labels = torch.full((batch, num_predictions), num_classes, dtype=torch.int64,
                            device=logits.device)
    out_states = points.new_zeros(points.shape)
    out_weights = points.new_zeros(points.shape)
    num_points = points.shape[-1] // 2
    matches = []
    for sample in range(batch):
        sample_labels = labels[sample].to(logits.device)
        orderings = element_points[sample].to(points)
        orderings = orderings.flatten(2) if orderings.dim() == 4 else orderings
        if len(sample_labels) == 0:
            empty = torch.zeros(0, dtype=torch.int64, device=logits.device)
            matches.append(Match(empty, empty))
            continue
        num_elements, num_orderings = orderings.shape[:2]
        predicted = normalise_points(points[sample], cfg.roi_size)  # (A, 2N)
        target = normalise_points(orderings, cfg.roi_size).flatten(end_dim=1)  # (G P, 2N)
        distance = F.smooth_l1_loss(
            predicted[:, None].expand(-1, len(target), -1),
            target[None].expand(num_predictions, -1, -1), reduction="none",
            beta=cfg.cost_beta).sum(dim=-1) / num_points
        distance, best = distance.reshape(num_predictions, num_elements,
                                          num_orderings).min(dim=-1)
        classification = focal_cost(logits[sample], sample_labels, cfg.focal_alpha,
                                    cfg.focal_gamma, cfg.cost_eps)
        match = solve_assignment(classification * cfg.cost_classification
                                 + distance * cfg.cost_points)
        ordering = best[match.predictions, match.targets]
        out_labels[sample, match.predictions] = sample_labels[match.targets]
        out_states[sample, match.predictions] = orderings[match.targets, ordering]
        out_weights[sample, match.predictions] = 1.0
        matches.append(match)
    return DenseTargets(out_labels, out_states, out_weights, matches)


def _layer_losses(logits: Tensor, points: Tensor, targets: DenseTargets, cfg: MapLossConfig,
                  suffix: str) -> dict[str, Tensor]:
    """The two terms of one refine layer."""
    matched = ~torch.all(targets.states == 0, dim=-1)
    count = torch.clamp(matched.sum().to(points.dtype), min=1.0)
    regressed = (matched & (logits.max(dim=-1).values.sigmoid()
                            > cfg.regression_score_threshold)).flatten()
    num_classes = logits.shape[-1]
    one_hot = F.one_hot(targets.labels.flatten(), num_classes + 1)[:, :num_classes]
    classification = focal_loss(logits.flatten(end_dim=1), one_hot.to(logits.dtype),
                                cfg.focal_alpha, cfg.focal_gamma)
    prediction = normalise_points(points.flatten(end_dim=1)[regressed], cfg.roi_size)
    target = normalise_points(targets.states.flatten(end_dim=1)[regressed], cfg.roi_size)
    weights = targets.weights.flatten(end_dim=1)[regressed]
    line = F.smooth_l1_loss(prediction, target, reduction="none", beta=cfg.points_beta) * weights
    num_points = points.shape[-1] // 2
    return {f"map_loss_cls{suffix}": cfg.classification * mean_over_matches(classification, count),
            f"map_loss_line{suffix}": cfg.points * mean_over_matches(line, count) / num_points}


def map_losses(output: HeadOutput, labels: Sequence[Tensor], element_points: Sequence[Tensor],
               cfg: MapLossConfig) -> dict[str, Tensor]:
    """Every refine layer's map terms, already weighted (see ``map_targets`` for the inputs)."""
    terms: dict[str, Tensor] = {}
    # (no zip(strict=): Python 3.9, NAVSIM's)
    assert len(output.classification) == len(output.prediction)
    for index, (logits, points) in enumerate(zip(output.classification, output.prediction)):
        targets = map_targets(logits, points, labels, element_points, cfg)
        terms.update(_layer_losses(logits, points, targets, cfg, f"_{index}"))
    return terms
