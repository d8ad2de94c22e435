"""Hungarian matching of detector instances to ground-truth boxes (DETR's HungarianMatcher).

cost[q, m] = class_weight * focal cost of instance q predicting GT m's class
           + box_weight * sum_i terms_i * |box_q,i - target_m,i|

on the detached predictions, solved per row with ``scipy.optimize.linear_sum_assignment``. The
focal cost is the focal loss of a positive minus that of a negative at the GT class, as in
SparseDrive's target assigner; box parameters follow `instance_bank` (targets from
`encode_targets`). Velocity terms count only where the GT velocity is known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from stabledrive.camera_types import DetectionTargets
from stabledrive.config import DetectionLossConfig
from stabledrive.models.perception.instance_bank import VX, VY, encode_boxes

__all__ = ["HungarianMatcher", "Match", "assign", "encode_targets", "focal_class_cost"]

#: Stand-in for non-finite costs (never chosen while a finite alternative exists).
_LARGE_COST = 1e8


@dataclass(frozen=True)
class Match:
    """One row's assignment: ``instances[j]`` is matched to GT box ``targets[j]`` (int64)."""

    instances: Tensor
    targets: Tensor


def focal_class_cost(logits: Tensor, labels: Tensor, alpha: float, gamma: float,
                     eps: float = 1e-12) -> Tensor:
    """Focal matching cost (Q, M) of each instance predicting each GT's class: the focal loss of
    a positive minus that of a negative at that class (mmdet's ``FocalLossCost``).

    Args:
        logits: (Q, NC) class logits. labels: (M,) int64 GT classes.
        alpha, gamma: focal parameters. eps: keeps the logarithms finite.
    """
    probability = logits.sigmoid()[:, labels]  # (Q, M)
    positive = -alpha * (1 - probability) ** gamma * (probability + eps).log()
    negative = -(1 - alpha) * probability ** gamma * (1 - probability + eps).log()
    return positive - negative


def assign(cost: Tensor) -> tuple[Tensor, Tensor]:
    """Minimum-cost one-to-one assignment of a (Q, M) cost matrix (rows: instances).

    Returns the matched (row, column) indices (int64, min(Q, M) each, sorted by row).
    Non-finite costs are replaced by a large finite one.
    """
    values = cost.detach().double().cpu().numpy()
    values = np.where(np.isfinite(values), values, _LARGE_COST)
    rows, cols = linear_sum_assignment(values)
    return torch.as_tensor(rows, dtype=torch.int64), torch.as_tensor(cols, dtype=torch.int64)


def encode_targets(targets: DetectionTargets) -> tuple[Tensor, Tensor]:
    """GT boxes in the 10-parameter layout and per-parameter validity.

    Returns:
        boxes: (B, M, 10) float32. known: (B, M, 10) bool (the velocity terms are False where
        the GT velocity is unknown; everything is False for padding).
    """
    boxes = encode_boxes(targets.center, targets.size, targets.yaw,
                         torch.nan_to_num(targets.velocity))
    known = targets.mask[..., None].expand_as(boxes).clone()
    known[..., VX:VY + 1] &= targets.velocity_mask[..., None]
    return boxes, known


class HungarianMatcher(torch.nn.Module):
    """Per-row one-to-one matching of instances to GT boxes (module docstring).

    Args:
        cfg: the weights: ``match_class_weight``, ``match_box_weight``, ``match_box_terms``
            and the focal ``focal_alpha`` / ``focal_gamma``.
    """

    def __init__(self, cfg: DetectionLossConfig) -> None:
        super().__init__()
        self.class_weight = cfg.match_class_weight
        self.box_weight = cfg.match_box_weight
        self.box_terms: Tensor
        self.register_buffer("box_terms", torch.tensor(cfg.match_box_terms), persistent=False)
        self.alpha = cfg.focal_alpha
        self.gamma = cfg.focal_gamma

    def cost(self, class_logits: Tensor, boxes: Tensor, target_labels: Tensor,
             target_boxes: Tensor, target_known: Tensor) -> Tensor:
        """One row's (Q, M) cost: ``class_logits`` (Q, NC), ``boxes`` (Q, 10), ``target_labels``
        (M,), ``target_boxes`` (M, 10), ``target_known`` (M, 10)."""
        box_l1 = ((boxes.float()[:, None] - target_boxes[None]).abs()
                  * (self.box_terms * target_known)[None]).sum(-1)  # (Q, M)
        classification = focal_class_cost(class_logits.float(), target_labels, self.alpha,
                                          self.gamma)
        return self.class_weight * classification + self.box_weight * box_l1

    @torch.no_grad()
    def forward(self, class_logits: Tensor, boxes: Tensor, targets: DetectionTargets
                ) -> list[Match]:
        """Match every row: ``class_logits`` (B, Q, NC), ``boxes`` (B, Q, 10)."""
        target_boxes, known = encode_targets(targets)
        matches = []
        for row in range(class_logits.shape[0]):
            real = targets.mask[row].nonzero().squeeze(-1)  # (M_row,)
            if real.numel() == 0:
                empty = torch.zeros(0, dtype=torch.int64)
                matches.append(Match(empty, empty))
                continue
            cost = self.cost(class_logits[row], boxes[row], targets.label[row, real],
                             target_boxes[row, real], known[row, real])
            instances, columns = assign(cost)
            matches.append(Match(instances.to(boxes.device), real[columns.to(real.device)]))
        return matches
