"""Losses of the online map head: sigmoid focal classification and L1 on matched polylines.

Per decoder layer (each layer's output is supervised, as in SparseDrive), after
``MapHungarianMatcher``: the class targets are one-hot at the matched GT class for matched
queries and all-zero for the rest; the regression target of a matched query is the GT in the
point order the matcher chose. Both sums are divided by the number of matched queries in the
batch (at least 1), so the loss does not depend on how many queries are unmatched. The focal
terms are the detector's (`losses.focal_loss`, same alpha / gamma defaults); the detector divides
by its number of GT boxes, which is the number of matched instances as here whenever the queries
outnumber the GT.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from stabledrive.config import MapHeadConfig, MapLossConfig
from stabledrive.data.map_targets import MapTargets
from stabledrive.models.perception.map_head import MapHeadOutput
from stabledrive.training.distributed import DistributedContext, global_mean_count
from stabledrive.training.perception.losses import focal_loss
from stabledrive.training.perception.map_matching import (MapHungarianMatcher, MapMatch,
                                                          normalise_points)


def map_layer_losses(logits: Tensor, points: Tensor, matches: list[MapMatch], target_labels: Tensor,
                     roi_m: tuple[float, float], alpha: float = 0.25, gamma: float = 2.0,
                     context: DistributedContext | None = None) -> tuple[Tensor, Tensor]:
    """Classification and points losses of one decoder layer.

    Args:
        logits: (B, Q, C) class logits.
        points: (B, Q, N, 2) predicted polylines [m].
        matches: one ``MapMatch`` per row (its ``target_points`` in the chosen order).
        target_labels: (B, G) int64 GT classes.
        roi_m: (x, y) ROI extent that normalises coordinates [m].
        alpha, gamma: focal parameters.
        context: the job; under several ranks the number of matches is the global batch's
            over the world size (`distributed.global_mean_count`).

    Returns:
        classification (), points () (unweighted).
    """
    class_target = torch.zeros_like(logits)
    point_terms = []
    for b, match in enumerate(matches):
        class_target[b, match.prediction, target_labels[b, match.target]] = 1.0
        difference = normalise_points(points[b, match.prediction], roi_m) \
            - normalise_points(match.target_points, roi_m)  # (G', N, 2)
        point_terms.append(difference.abs().sum(-1).mean(-1).sum())
    num_matched = float(global_mean_count(
        logits.new_tensor(float(sum(len(m.prediction) for m in matches))), context))
    classification = focal_loss(logits, class_target, alpha, gamma).sum() / num_matched
    points_loss = torch.stack(point_terms).sum() / num_matched
    return classification, points_loss


@dataclass(frozen=True)
class MapLosses:
    """The map head's losses of one cycle (summed over decoder layers).

    Attributes:
        total: () class_weight * classification + points_weight * points.
        classification: () the focal terms. points: () the L1 terms (unweighted).
    """

    total: Tensor
    classification: Tensor
    points: Tensor


def direction_free_classes(cfg: MapHeadConfig, device: torch.device | str = "cpu") -> Tensor:
    """(C,) bool: the head's classes outside ``cfg.directed_classes``."""
    return torch.tensor([name not in cfg.directed_classes for name in cfg.classes],
                        device=device)


def map_loss(output: MapHeadOutput, targets: MapTargets, head: MapHeadConfig,
             cfg: MapLossConfig, context: DistributedContext | None = None) -> MapLosses:
    """Match and supervise every decoder layer of the map head (module docstring).

    Args:
        output: the head's per-layer instances.
        targets: the batch's map GT (``data.map_targets.MapTargetBuilder``).
        head: the head config (classes, directed classes, ROI).
        cfg: matching and loss weights.
        context: as for `map_layer_losses`.
    """
    matcher = MapHungarianMatcher(cfg.match_class_weight, cfg.match_points_weight, head.roi_m,
                                  cfg.focal_alpha, cfg.focal_gamma)
    direction_free = direction_free_classes(head, targets.points.device)
    classification = targets.points.new_zeros(())
    points = targets.points.new_zeros(())
    for layer in output.layers:
        logits, predicted = layer.class_logits.float(), layer.points.float()
        matches = matcher(logits, predicted, targets.points, targets.labels, targets.mask,
                          direction_free)
        layer_class, layer_points = map_layer_losses(logits, predicted, matches, targets.labels,
                                                     head.roi_m, cfg.focal_alpha,
                                                     cfg.focal_gamma, context)
        classification = classification + layer_class
        points = points + layer_points
    return MapLosses(total=cfg.class_weight * classification + cfg.points_weight * points,
                     classification=classification, points=points)
