"""Losses of SparseDrive's motion-planning head (upstream ``loss_motion`` / ``loss_planning``).

Winner-takes-all on both sides: the winner mode is the one with the smallest masked mean L2
distance between *positions* (cumulated increments) and the ground truth; it gets a focal
classification target and an L1 regression. Planning looks only at the commanded branch,
regresses *increments* and averages over every element (masked ones count as zeros, as
mmdet's mean without ``avg_factor`` does); motion regresses *positions* of the detections the
detection head matched to ground truth and divides by their count. One set of terms per refine
op, suffixed with its index (``planning_loss_reg_0``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from stabledrive.config.sparsedrive_motion import MotionPlanningLossConfig
from stabledrive.models.sparsedrive.motion_planning_head import MotionPlanningOutput
from stabledrive.training.perception.losses import focal_loss

__all__ = ["motion_losses", "planning_losses", "winner_modes"]

#: Added to the motion losses' divisor, as mmdet does (float32 machine epsilon).
_EPS = float(torch.finfo(torch.float32).eps)


def winner_modes(increments: Tensor, target_increments: Tensor, mask: Tensor) -> Tensor:
    """The mode (B, M) closest to the target: argmin over K of the mean over T of the masked
    position error.

    Args:
        increments: (B, M, K, T, 2) predicted per-step displacements [m].
        target_increments: (B, M, T, 2) ground-truth displacements [m].
        mask: (B, M, T) valid steps (0/1 or bool).
    """
    error = torch.linalg.norm(target_increments.cumsum(dim=-2)[:, :, None]
                              - increments.cumsum(dim=-2), dim=-1)  # (B, M, K, T)
    return (error * mask[:, :, None].to(error.dtype)).mean(dim=-1).argmin(dim=-1)


def _take_mode(increments: Tensor, mode: Tensor) -> Tensor:
    """(B, M, K, T, 2) at ``mode`` (B, M) -> (B, M, T, 2)."""
    index = mode[..., None, None, None].expand(-1, -1, 1, *increments.shape[-2:])
    return torch.gather(increments, 2, index).squeeze(2)


def _focal(logits: Tensor, winner: Tensor, weight: Tensor,
           cfg: MotionPlanningLossConfig) -> Tensor:
    """Element-wise focal loss (R, K) of a one-hot ``winner`` (R,), times ``weight`` (R,)."""
    target = torch.nn.functional.one_hot(winner, logits.shape[-1]).to(logits.dtype)
    loss = focal_loss(logits, target, cfg.focal_alpha, cfg.focal_gamma)
    return loss * weight[:, None].to(loss.dtype)


def planning_losses(output: MotionPlanningOutput, target_increments: Tensor, mask: Tensor,
                    command: Tensor, ego_status: Tensor,
                    cfg: MotionPlanningLossConfig) -> dict[str, Tensor]:
    """The planning terms, already weighted.

    Args:
        output: the head's predictions.
        target_increments: (B, T, 2) the ego's future displacements [m], current lidar frame.
        mask: (B, T) valid future steps.
        command: (B, C) one-hot driving command (the ground truth's).
        ego_status: (B, S) the recorded ego status (CAN bus), the status target.
    """
    terms: dict[str, Tensor] = {}
    batch = target_increments.shape[0]
    rows = torch.arange(batch, device=command.device)
    branch = command.argmax(dim=-1)
    for index, (logits, increments, status) in enumerate(zip(
            output.plan_logits, output.plan_increments, output.plan_status)):
        num_commands = command.shape[-1]
        logits = logits.float().reshape(batch, num_commands, -1)[rows, branch]  # (B, K)
        increments = increments.float().reshape(batch, num_commands, logits.shape[-1],
                                                *increments.shape[-2:])[rows, branch]
        winner = winner_modes(increments[:, None], target_increments[:, None],
                              mask[:, None])[:, 0]  # (B,)
        weight = mask.bool().any(dim=-1)
        best = _take_mode(increments[:, None], winner[:, None])[:, 0]  # (B, T, 2)
        regression = (best - target_increments).abs() * mask[..., None].to(best.dtype)
        terms[f"planning_loss_cls_{index}"] = (
            cfg.plan_classification * _focal(logits, winner, weight, cfg).mean())
        terms[f"planning_loss_reg_{index}"] = cfg.plan_regression * regression.mean()
        terms[f"planning_loss_status_{index}"] = (
            cfg.plan_status * (status.float()[:, 0] - ego_status).abs().mean())
    return terms


def motion_losses(output: MotionPlanningOutput, matches: Sequence[tuple[Tensor, Tensor]],
                  agent_increments: Sequence[Tensor], agent_masks: Sequence[Tensor],
                  cfg: MotionPlanningLossConfig) -> dict[str, Tensor]:
    """The agent-motion terms, already weighted.

    Args:
        output: the head's predictions (N detections per sample).
        matches: per sample, (detection indices, ground-truth indices) of the detection head's
            last-layer assignment, int64 of equal length.
        agent_increments: per sample (G_b, Ta, 2) the ground-truth agents' future
            displacements [m], current lidar frame.
        agent_masks: per sample (G_b, Ta) their valid steps.
    """
    terms: dict[str, Tensor] = {}
    for index, (logits, increments) in enumerate(zip(output.motion_logits,
                                                     output.motion_increments)):
        logits, increments = logits.float(), increments.float()
        batch, num_agents, _, steps, _ = increments.shape
        target = increments.new_zeros(batch, num_agents, steps, 2)
        weight = increments.new_zeros(batch, num_agents, steps)
        matched = 0
        for row, (detection, truth) in enumerate(matches):
            if len(agent_increments[row]) == 0:
                continue
            target[row, detection] = agent_increments[row][truth].to(target.dtype)
            weight[row, detection] = agent_masks[row][truth].to(weight.dtype)
            matched += len(detection)
        divisor = max(float(matched), 1.0) + _EPS
        winner = winner_modes(increments, target, weight)  # (B, N)
        best = _take_mode(increments, winner)  # (B, N, Ta, 2)
        classification = _focal(logits.flatten(0, 1), winner.flatten(),
                                weight.bool().any(dim=-1).flatten(), cfg)
        position_error = (best.cumsum(dim=-2) - target.cumsum(dim=-2)).abs() * weight[..., None]
        terms[f"motion_loss_cls_{index}"] = (
            cfg.motion_classification * classification.sum() / divisor)
        terms[f"motion_loss_reg_{index}"] = cfg.motion_regression * position_error.sum() / divisor
    return terms
