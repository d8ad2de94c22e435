"""Every training loss of one SparseDrive step, as upstream's ``SparseDriveHead.loss`` sums them.

Detection terms of every refine layer, map terms of every refine layer, and, with the
motion-planning head, the motion terms (on the detections the detection head's *last* layer
matched to ground truth, as upstream's motion sampler reads them) and the planning terms (on
the commanded branch). Each term is already weighted by ``SparseDriveLossConfig``; the loss is
their sum (``total_loss``, mmdet's ``parse_losses``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from stabledrive.config.sparsedrive_losses import SparseDriveLossConfig
from stabledrive.data.sparsedrive_targets import (SparseDriveBatchTargets, SparseDriveTargets,
                                                  collate_targets)
from stabledrive.models.sparsedrive.model import SparseDriveOutput
from stabledrive.training.sparsedrive.detection_losses import detection_losses
from stabledrive.training.sparsedrive.map_losses import map_losses
from stabledrive.training.sparsedrive.motion_losses import motion_losses, planning_losses

__all__ = ["sparsedrive_losses", "total_loss"]


def sparsedrive_losses(output: SparseDriveOutput,
                       targets: Sequence[SparseDriveTargets] | SparseDriveBatchTargets,
                       config: SparseDriveLossConfig) -> dict[str, Tensor]:
    """The named, weighted loss terms of one step (scalars).

    Names: ``det_loss_{cls,box,cns,yns}_i`` and ``map_loss_{cls,line}_i`` per refine layer i;
    with ``output.motion``, ``motion_loss_{cls,reg}_j`` and ``planning_loss_{cls,reg,status}_j``
    per motion refine op j.

    Args:
        output: the model's train-mode forward on B samples (``SparseDrive.forward``).
        targets: the B samples' ground truth (``data.sparsedrive_targets``), or their collate;
            ego steps T must equal the plan's steps.
        config: the loss weights and assignment settings (upstream's by default).
    """
    batch = targets if isinstance(targets, SparseDriveBatchTargets) else collate_targets(targets)
    batch_size = output.det.classification[-1].shape[0]
    if len(batch.labels) != batch_size:
        raise ValueError(f"sparsedrive_losses: {len(batch.labels)} samples of targets for a "
                         f"model output of batch size {batch_size}")
    device = output.det.classification[-1].device
    batch = batch.to(device)
    terms, matches = detection_losses(output.det, batch.labels, batch.boxes, config.det)
    terms |= map_losses(output.map, batch.map_labels, batch.map_orderings, config.map)
    if output.motion is None:
        return terms
    plan_steps = output.motion.plan_increments[-1].shape[-2]
    if batch.ego_increments.shape[1] != plan_steps:
        raise ValueError(f"sparsedrive_losses: targets have {batch.ego_increments.shape[1]} "
                         f"ego steps, the plans {plan_steps} (build the targets with "
                         f"ego_steps={plan_steps})")
    motion_steps = output.motion.motion_increments[-1].shape[-2]
    agent_steps = {int(part.shape[1]) for part in batch.agent_increments if len(part)}
    if agent_steps - {motion_steps}:
        raise ValueError(f"sparsedrive_losses: targets have {sorted(agent_steps)} agent steps, "
                         f"the motion forecasts {motion_steps} (build the targets with "
                         f"agent_steps={motion_steps})")
    terms |= motion_losses(output.motion, matches, batch.agent_increments, batch.agent_mask,
                           config.motion)
    terms |= planning_losses(output.motion, batch.ego_increments, batch.ego_mask,
                             batch.command, batch.ego_status, config.motion)
    return terms


def total_loss(terms: Mapping[str, Tensor]) -> Tensor:
    """The loss to back-propagate: the sum of every term (each summed to a scalar first)."""
    return torch.stack([value.sum() for value in terms.values()]).sum()
