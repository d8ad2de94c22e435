"""Training targets and losses of SparseDrive's box head (upstream ``SparseBox3DTarget``,
``Sparse4DHead.loss``, ``SparseBox3DLoss``).

Box state layout (S = 10): x, y, z [m], log w, log l, log h, sin yaw, cos yaw, vx, vy [m/s] in
the current lidar frame. Every refine layer is matched to the ground truth on its own
(Hungarian on focal + weighted L1 cost) and gives four terms suffixed with its index:
``det_loss_cls_i`` (sigmoid focal over all predictions), ``det_loss_box_i`` (weighted L1),
``det_loss_cns_i`` (centerness: sigmoid BCE against exp(-centre error)) and ``det_loss_yns_i``
(yawness: Gaussian focal against "the yaw points the right way"). Only matches whose best class
probability exceeds ``regression_score_threshold`` are regressed; every term is divided by the
number of matches (at least 1). The carried (temporal) instances are ordinary predictions here:
upstream's loss matches all A instances of a layer, carried or not.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from stabledrive.config.sparsedrive_losses import DetectionLossConfig
from stabledrive.models.sparsedrive.head import HeadOutput
from stabledrive.training.perception.losses import focal_loss
from stabledrive.training.sparsedrive.assignment import (DenseTargets, Match, focal_cost,
                                                          solve_assignment)

__all__ = ["box_states", "detection_losses", "detection_targets", "gaussian_focal_loss",
           "mean_over_matches"]

#: Added to every divisor, as mmdet's ``weight_reduce_loss`` does (float32 machine epsilon).
_EPS = float(torch.finfo(torch.float32).eps)
_XYZ = slice(0, 3)
_YAW = slice(6, 8)


def box_states(boxes: Tensor) -> Tensor:
    """Ground-truth boxes (G, 9) [x, y, z, size (3), yaw, vx, vy] -> states (G, 10)."""
    return torch.cat([boxes[:, 0:3], boxes[:, 3:6].log(), boxes[:, 6:7].sin(),
                      boxes[:, 6:7].cos(), boxes[:, 7:]], dim=-1)


def _target_weights(states: Tensor, labels: Tensor, cfg: DetectionLossConfig) -> Tensor:
    """(G, S) per-slot weights: 1 where the state is known, a class's own row for its boxes."""
    weights = (~states.isnan()).to(states.dtype)
    for label, row in cfg.class_box_weights:
        weights = torch.where((labels == label)[:, None], weights.new_tensor(row), weights)
    return weights


def detection_targets(logits: Tensor, states: Tensor, labels: Sequence[Tensor],
                      boxes: Sequence[Tensor], cfg: DetectionLossConfig) -> DenseTargets:
    """Match one layer's predictions to the ground truth.

    Args:
        logits: (B, A, C) class logits; states: (B, A, S) predicted box states.
        labels: per sample (G,) int64 classes; boxes: per sample (G, 9) boxes (``box_states``).
    """
    batch, num_predictions, num_classes = logits.shape
    out_labels = torch.full((batch, num_predictions), num_classes, dtype=torch.int64,
                            device=logits.device)
    out_states = states.new_zeros(states.shape)
    out_weights = states.new_zeros(states.shape)
    cost_weights = states.new_tensor(cfg.cost_box_weights)
    matches = []
    for sample in range(batch):
        sample_labels = labels[sample].to(logits.device)
        if len(sample_labels) == 0:
            empty = torch.zeros(0, dtype=torch.int64, device=logits.device)
            matches.append(Match(empty, empty))
            continue
        target = box_states(boxes[sample].to(states))
        weights = _target_weights(target, sample_labels, cfg)
        classification = focal_cost(logits[sample], sample_labels, cfg.focal_alpha,
                                    cfg.focal_gamma, cfg.cost_eps) * cfg.cost_classification
        box = ((states[sample, :, None] - target[None]).abs() * weights[None]
               * cost_weights).sum(dim=-1) * cfg.cost_box
        match = solve_assignment(classification + box)
        out_labels[sample, match.predictions] = sample_labels[match.targets]
        out_states[sample, match.predictions] = target[match.targets]
        out_weights[sample, match.predictions] = weights[match.targets]
        matches.append(match)
    return DenseTargets(out_labels, out_states, out_weights, matches)


def gaussian_focal_loss(probability: Tensor, target: Tensor, alpha: float = 2.0,
                        gamma: float = 4.0) -> Tensor:
    """Element-wise Gaussian focal loss (CornerNet) of probabilities against targets in
    [0, 1]: targets equal to 1 are positives, the rest negatives down-weighted by
    (1 - target) ** gamma."""
    eps = 1e-12
    positive = -(probability + eps).log() * (1 - probability).pow(alpha) * target.eq(1)
    negative = (-(1 - probability + eps).log() * probability.pow(alpha)
                * (1 - target).pow(gamma))
    return positive + negative


def mean_over_matches(loss: Tensor, count: Tensor) -> Tensor:
    """Sum of ``loss`` over the number of matches (mmdet's ``avg_factor`` mean)."""
    return loss.sum() / (count + _EPS)


def _layer_losses(logits: Tensor, states: Tensor, quality: Tensor | None,
                  targets: DenseTargets, cfg: DetectionLossConfig,
                  suffix: str) -> dict[str, Tensor]:
    """The four terms of one refine layer."""
    width = len(cfg.box_loss_weights)
    states = states[..., :width]
    target_states = targets.states[..., :width]
    matched = ~torch.all(target_states == 0, dim=-1)  # (B, A)
    count = torch.clamp(matched.sum().to(states.dtype), min=1.0)
    regressed = matched & (logits.max(dim=-1).values.sigmoid()
                           > cfg.regression_score_threshold)
    num_classes = logits.shape[-1]
    one_hot = F.one_hot(targets.labels.flatten(), num_classes + 1)[:, :num_classes]
    classification = focal_loss(logits.flatten(end_dim=1), one_hot.to(logits.dtype),
                                cfg.focal_alpha, cfg.focal_gamma)
    terms = {f"det_loss_cls{suffix}":
             cfg.classification * mean_over_matches(classification, count)}
    flat = regressed.flatten()
    prediction = states.flatten(end_dim=1)[flat]
    target = target_states.flatten(end_dim=1)[flat]
    target = torch.where(target.isnan(), target.new_zeros(()), target)
    weights = (targets.weights * states.new_tensor(cfg.box_loss_weights)).flatten(end_dim=1)[flat]
    labels = targets.labels.flatten()[flat]
    similarity = F.cosine_similarity(target[:, _YAW], prediction[:, _YAW], dim=-1)
    reverse = torch.isin(labels, labels.new_tensor(cfg.reversible_classes)) & (similarity < 0)
    target = torch.cat([target[:, :6], torch.where(reverse[:, None], -target[:, _YAW],
                                                   target[:, _YAW]), target[:, 8:]], dim=-1)
    box = (prediction - target).abs() * weights
    terms[f"det_loss_box{suffix}"] = cfg.box * mean_over_matches(box, count)
    if quality is not None:
        quality = quality.flatten(end_dim=1)[flat]
        centre_error = torch.linalg.norm(target[:, _XYZ] - prediction[:, _XYZ], dim=-1)
        centerness = F.binary_cross_entropy_with_logits(
            quality[:, 0], torch.exp(-centre_error), reduction="none")
        terms[f"det_loss_cns{suffix}"] = cfg.centerness * mean_over_matches(centerness, count)
        right_way = (F.cosine_similarity(target[:, _YAW], prediction[:, _YAW], dim=-1) > 0)
        yawness = gaussian_focal_loss(quality[:, 1].sigmoid(), right_way.to(quality.dtype))
        terms[f"det_loss_yns{suffix}"] = cfg.yawness * mean_over_matches(yawness, count)
    return terms


def detection_losses(output: HeadOutput, labels: Sequence[Tensor], boxes: Sequence[Tensor],
                     cfg: DetectionLossConfig) -> tuple[dict[str, Tensor], list[Match]]:
    """Every refine layer's detection terms, already weighted, and the last layer's matches
    (what the motion loss reads).

    Args:
        output: the box head's per-layer logits (B, A, C), states (B, A, S) and quality.
        labels: per sample (G,) int64 classes; boxes: per sample (G, 9) ground-truth boxes
            [x, y, z (centre), size (3, upstream's order), yaw, vx, vy] in the current lidar
            frame [m, rad, m/s].
    """
    terms: dict[str, Tensor] = {}
    matches: list[Match] = []
    layers = len(output.classification)  # (no zip(strict=): Python 3.9, NAVSIM's)
    assert len(output.prediction) == len(output.quality) == layers
    for index, (logits, states, quality) in enumerate(
            zip(output.classification, output.prediction, output.quality)):
        width = len(cfg.box_loss_weights)
        targets = detection_targets(logits, states[..., :width], labels, boxes, cfg)
        terms.update(_layer_losses(logits, states, quality, targets, cfg, f"_{index}"))
        matches = targets.matches
    return terms, matches
