"""One-to-one assignment of SparseDrive's predictions to ground truth (both heads).

A cost matrix (A predictions x G targets) per sample is solved with
``scipy.optimize.linear_sum_assignment``; the matched pairs become dense per-prediction targets
(unmatched predictions get the background class and zero weights), as upstream's
``SparseBox3DTarget`` / ``SparsePoint3DTarget`` return them.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

__all__ = ["DenseTargets", "Match", "focal_cost", "solve_assignment"]

#: A cost this high stands in for a NaN or -inf entry (upstream's 1e8).
_INVALID_COST = 1e8


class Match(NamedTuple):
    """One sample's matched pairs: ``predictions[k]`` is assigned ``targets[k]`` (int64); a
    (detections, ground truth) pair as ``motion_losses`` reads it."""

    predictions: Tensor
    targets: Tensor


@dataclasses.dataclass(frozen=True)
class DenseTargets:
    """Per-prediction targets of one layer (batch B, predictions A, state S).

    Attributes:
        labels: (B, A) int64 class of the matched target, ``num_classes`` where unmatched.
        states: (B, A, S) the matched target state (zeros where unmatched).
        weights: (B, A, S) per-slot weights of the matched target (zeros where unmatched).
        matches: per sample, the matched pairs.
    """

    labels: Tensor
    states: Tensor
    weights: Tensor
    matches: list[Match]


def focal_cost(logits: Tensor, labels: Tensor, alpha: float, gamma: float,
               eps: float) -> Tensor:
    """Focal matching cost (A, G): for each prediction and target, the focal loss of
    predicting the target's class minus that of not predicting it.

    The same cost as `training.perception.matcher.focal_class_cost` in upstream's operation
    order: that one rounds differently, which moves one match of the golden training step and
    its motion loss by 1.4e-3, beyond the golden test's 1e-4.

    Args:
        logits: (A, C) class logits; labels: (G,) int64 target classes.
    """
    probability = logits.sigmoid()
    negative = -(1 - probability + eps).log() * (1 - alpha) * probability.pow(gamma)
    positive = -(probability + eps).log() * alpha * (1 - probability).pow(gamma)
    return positive[:, labels] - negative[:, labels]


def solve_assignment(cost: Tensor) -> Match:
    """Minimum-cost one-to-one assignment of a (A, G) cost; NaN / -inf count as 1e8."""
    values = cost.detach().cpu().double().numpy()
    values = np.where(np.isnan(values) | np.isneginf(values), _INVALID_COST, values)
    rows, cols = linear_sum_assignment(values)
    return Match(torch.as_tensor(rows, dtype=torch.int64, device=cost.device),
                 torch.as_tensor(cols, dtype=torch.int64, device=cost.device))
