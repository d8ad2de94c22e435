"""Detection losses: focal classification, L1 box and quality terms, summed over decoder layers.

For every decoder layer the instances are matched to the GT boxes (`matcher.HungarianMatcher`)
and:

- classification: sigmoid focal loss over all instances and the NC classes (a matched instance's
  target is its GT class, every other target 0), divided by the number of GT boxes;
- box: L1 on the decoded 10 parameters of matched instances (x, y, z, log w, log l, log h,
  sin, cos, vx, vy) with per-parameter weights, velocity only where the GT velocity is known,
  divided by the number of GT boxes;
- quality: binary cross-entropy of the centerness logit against exp(-|centre error| [m]) and of
  the yawness logit against [cos(yaw error) > 0], on matched instances (targets detached).

Weights and normalisation follow SparseDrive's detection head; the number of GT boxes is summed
over the batch (at least 1) so a batch without boxes trains the classifier towards background.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from stabledrive.camera_types import DetectionTargets
from stabledrive.config import DetectionLossConfig
from stabledrive.models.perception.instance_bank import COS, SIN, X, Z
from stabledrive.models.perception.state import DetectorOutput, Detections
from stabledrive.training.distributed import DistributedContext, global_mean_count
from stabledrive.training.perception.matcher import HungarianMatcher, Match, encode_targets

__all__ = ["DETECTION_TERMS", "DetectionLosses", "detection_loss", "focal_loss", "layer_losses"]

DETECTION_TERMS = ("classification", "box", "centerness", "yawness")


@dataclass(frozen=True)
class DetectionLosses:
    """The weighted total and the unweighted terms, each summed over decoder layers.

    Attributes:
        total: scalar, what training minimises.
        terms: ``DETECTION_TERMS`` -> scalar.
        matches: the last layer's assignment per row (for logging and tests).
    """

    total: Tensor
    terms: dict[str, Tensor]
    matches: list[Match]


def focal_loss(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """Element-wise sigmoid focal loss (Lin et al. 2017) of ``logits`` against 0/1 ``targets``."""
    probability = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = probability * targets + (1 - probability) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t) ** gamma * ce


def layer_losses(detections: Detections, targets: DetectionTargets, matches: list[Match],
                 cfg: DetectionLossConfig, context: DistributedContext | None = None
                 ) -> dict[str, Tensor]:
    """The unweighted terms of one decoder layer given its assignment, normalised by the number
    of GT boxes (under several ranks ``context``: the global batch's over the world size,
    `distributed.global_mean_count`)."""
    target_boxes, known = encode_targets(targets)
    # losses in float32 also when the detector ran under autocast
    class_logits = detections.class_logits.float()
    boxes = detections.boxes.float()
    quality_logits = detections.quality_logits.float()
    B, Q, NC = class_logits.shape
    device = boxes.device
    rows = torch.cat([torch.full_like(m.instances, row) for row, m in enumerate(matches)])
    instances = torch.cat([m.instances for m in matches]).to(device)
    gts = torch.cat([m.targets for m in matches]).to(device)
    rows = rows.to(device)
    normaliser = float(global_mean_count(targets.mask.sum().float().to(device), context))

    class_target = torch.zeros(B, Q, NC, device=device)
    class_target[rows, instances, targets.label[rows, gts]] = 1.0
    classification = focal_loss(class_logits, class_target, cfg.focal_alpha,
                                cfg.focal_gamma).sum() / normaliser

    predicted = boxes[rows, instances]  # (S, 10)
    wanted = target_boxes[rows, gts]
    weights = torch.tensor(cfg.box_terms, device=device) * known[rows, gts]
    box = ((predicted - wanted).abs() * weights).sum() / normaliser

    quality = quality_logits[rows, instances]  # (S, 2)
    centre_error = (predicted[:, X:Z + 1] - wanted[:, X:Z + 1]).detach().norm(dim=-1)
    heading = F.cosine_similarity(predicted[:, [SIN, COS]].detach(), wanted[:, [SIN, COS]],
                                  dim=-1)
    centerness = F.binary_cross_entropy_with_logits(
        quality[:, 0], torch.exp(-centre_error), reduction="sum") / normaliser
    yawness = F.binary_cross_entropy_with_logits(
        quality[:, 1], (heading > 0).float(), reduction="sum") / normaliser
    return {"classification": classification, "box": box, "centerness": centerness,
            "yawness": yawness}


def detection_loss(output: DetectorOutput, targets: DetectionTargets,
                   matcher: HungarianMatcher, cfg: DetectionLossConfig,
                   context: DistributedContext | None = None) -> DetectionLosses:
    """Match and score every decoder layer; sum the terms over layers (``context``: as for
    `layer_losses`)."""
    terms = {name: torch.zeros((), device=output.final.boxes.device) for name in DETECTION_TERMS}
    matches: list[Match] = []
    for detections in output.layers:
        matches = matcher(detections.class_logits, detections.boxes, targets)
        for name, value in layer_losses(detections, targets, matches, cfg, context).items():
            terms[name] = terms[name] + value
    total = (cfg.class_weight * terms["classification"] + cfg.box_weight * terms["box"]
             + cfg.quality_weight * (terms["centerness"] + terms["yawness"]))
    return DetectionLosses(total=total, terms=terms, matches=matches)
