"""Training losses: the base planning objective, GT motion stages and the MSTS objective.

Every loss is computed on the **GT-command branch** (the command only selects the branch, as at
evaluation) and is masked by the future validity masks of `Targets`: steps past the scene end and
padded agents never contribute. Rows without a single valid future step (the last keyframe of a
scene) contribute to no term. Weights and thresholds come from `LossConfig` (SPEC §4):

    L_base = 0.5 L_plan_cls + 1.0 L_plan_reg + 0.2 L_agent_reg + 0.2 L_agent_cls
    L_MSTS = L_base(refined plan) + 0.05 L_phase + 0.10 L_far
             + 0.10 (0.5 L_y + 0.3 L_vy + 0.2 L_ay)

Normalisation (where the paper is silent): focal terms are summed over modes and divided by the
number of rows (agents) with a valid future, i.e. by the number of positives, as mmdet's
``avg_factor``; L1 terms are means over the valid (step, coordinate) elements; the phase
cross-entropy is a mean over valid steps. The "winner" is the mode with the smallest masked mean
Euclidean position error to the GT; it is chosen without gradient.

Under torchrun every count above is the global batch's (`distributed.global_mean_count`, given
the job's ``context``): each rank divides its sum by the global count over the world size, so
the mean over ranks of the losses and of their gradients is the one-process value of the global
batch. Without a process group (``context`` None or a world of one) the counts are the rows'.

Frames and units: current LIDAR_TOP frame (x right, y forward), metres, seconds.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from stabledrive.config import LossConfig
from stabledrive.training.distributed import DistributedContext, global_mean_count
from stabledrive.types import PlanOutput, Targets

__all__ = [
    "Losses",
    "MotionStage",
    "add_scaffold_terms",
    "agent_motion_losses",
    "base_loss",
    "command_branch",
    "focal_loss",
    "longitudinal_kinematics",
    "masked_l1",
    "motion_stage_labels",
    "msts_loss",
    "plan_losses",
    "winner_modes",
]


class MotionStage(enum.IntEnum):
    """Longitudinal motion stage of one future step; the scaffold's fixed phase order."""

    STATIONARY = 0
    ACCELERATING = 1
    CRUISING = 2
    DECELERATING = 3


@dataclass(frozen=True)
class Losses:
    """One step's objective and its parts.

    Attributes:
        total: () float32 the weighted objective that is backpropagated.
        terms: unweighted scalar terms, for logging: "plan_cls", "plan_reg", "agent_reg",
            "agent_cls", "base" (the weighted L_base) and, for MSTS, "phase", "far", "long"
            (= 0.5 L_y + 0.3 L_vy + 0.2 L_ay), "long_y", "long_vy", "long_ay".
    """

    total: Tensor
    terms: dict[str, Tensor]


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------


def masked_l1(prediction: Tensor, target: Tensor, mask: Tensor,
              context: DistributedContext | None = None) -> Tensor:
    """Mean |prediction - target| over the elements where ``mask`` is True (0 if none).

    Args:
        prediction, target: (..., F) float tensors of the same shape.
        mask: (...) bool, broadcast over the trailing F, or the full shape.
        context: the job; under several ranks the mean is over the global batch's elements
            (module docstring).
    """
    if mask.dim() == prediction.dim() - 1:
        mask = mask[..., None].expand_as(prediction)
    weight = mask.to(prediction.dtype)
    return ((prediction - target).abs() * weight).sum() / global_mean_count(weight.sum(), context)


def focal_loss(logits: Tensor, positive: Tensor, valid: Tensor, gamma: float,
               alpha: float, context: DistributedContext | None = None) -> Tensor:
    """Sigmoid focal loss (Lin et al.) over modes, normalised by the number of valid rows.

    Args:
        logits: (R, M) float mode scores before sigmoid.
        positive: (R,) int64 index of the positive mode of each row.
        valid: (R,) bool rows that take part (each has exactly one positive).
        gamma, alpha: focusing exponent and positive-class weight.
        context: the job; under several ranks the count is the global batch's.

    Returns:
        () the summed loss of the valid rows over their M modes / max(1, number of valid rows).
    """
    target = F.one_hot(positive, logits.shape[-1]).to(logits.dtype)  # (R, M)
    probability = torch.sigmoid(logits)
    cross_entropy = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_true = probability * target + (1 - probability) * (1 - target)
    alpha_true = alpha * target + (1 - alpha) * (1 - target)
    loss = alpha_true * (1 - p_true) ** gamma * cross_entropy  # (R, M)
    weight = valid.to(logits.dtype)
    return (loss.sum(-1) * weight).sum() / global_mean_count(weight.sum(), context)


def command_branch(values: Tensor, command: Tensor) -> Tensor:
    """The slice of the GT command's branch.

    Args:
        values: (B, C, ...) per-command values.
        command: (B, C) float one-hot [right, left, straight].

    Returns:
        (B, ...) the values of each row's command.
    """
    index = command.argmax(-1)  # (B,)
    return values[torch.arange(values.shape[0], device=values.device), index]


@torch.no_grad()
def winner_modes(positions: Tensor, target_xy: Tensor, mask: Tensor) -> Tensor:
    """The mode closest to the target by masked mean Euclidean position error.

    Args:
        positions: (R, M, T, 2) predicted positions [m].
        target_xy: (R, T, 2) GT positions [m], in the same frame and origin.
        mask: (R, T) bool valid steps.

    Returns:
        (R,) int64 winner index (0 for rows without a valid step; the caller masks them).
    """
    distance = torch.linalg.vector_norm(positions - target_xy[:, None], dim=-1)  # (R, M, T)
    weight = mask[:, None].to(distance.dtype)
    mean_error = (distance * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)  # (R, M)
    return mean_error.argmin(-1)


def _branch_of(values: Tensor, command: Tensor) -> Tensor:
    """`command_branch` of (B, C, ...) values; (B, 1, ...) values are that branch already
    (the scaffold refined the GT command's branch alone) -> (B, ...)."""
    return values[:, 0] if values.shape[1] == 1 else command_branch(values, command)


def _pick(values: Tensor, index: Tensor) -> Tensor:
    """values (R, M, ...) at index (R,) -> (R, ...)."""
    return values[torch.arange(values.shape[0], device=values.device), index]


def longitudinal_kinematics(increments: Tensor, step_s: float) -> tuple[Tensor, Tensor, Tensor]:
    """Forward position, velocity and acceleration of per-step displacements.

    v_h = dy_h / dt, a_h = (v_h - v_{h-1}) / dt with a_1 = 0 (paper Algorithm 1, step 1).

    Args:
        increments: (..., T, 2) per-step displacements [m] (x lateral, y forward).
        step_s: dt between steps [s].

    Returns:
        y (..., T) cumulative forward position [m], v (..., T) [m/s], a (..., T) [m/s^2].
    """
    forward = increments[..., 1]
    y = forward.cumsum(-1)
    velocity = forward / step_s
    acceleration = torch.cat([torch.zeros_like(velocity[..., :1]),
                              (velocity[..., 1:] - velocity[..., :-1]) / step_s], dim=-1)
    return y, velocity, acceleration


def motion_stage_labels(increments: Tensor, cfg: LossConfig) -> Tensor:
    """GT motion stage of every future step (SPEC §4), from GT increments.

    Stationary if |v| < ``stationary_speed_mps``; otherwise accelerating if
    a > ``accel_threshold_mps2``, decelerating if a < -``accel_threshold_mps2``, else cruising.
    Labels of steps that are not valid are meaningless: mask them with ``ego_future_mask``.

    Args:
        increments: (B, T, 2) float GT per-step displacements [m].
        cfg: thresholds and ``step_s``.

    Returns:
        (B, T) int64 `MotionStage` values.
    """
    _, velocity, acceleration = longitudinal_kinematics(increments, cfg.step_s)
    labels = torch.full_like(velocity, int(MotionStage.CRUISING), dtype=torch.int64)
    labels[acceleration > cfg.accel_threshold_mps2] = int(MotionStage.ACCELERATING)
    labels[acceleration < -cfg.accel_threshold_mps2] = int(MotionStage.DECELERATING)
    labels[velocity.abs() < cfg.stationary_speed_mps] = int(MotionStage.STATIONARY)
    return labels


# ---------------------------------------------------------------------------------------------
# The base objective
# ---------------------------------------------------------------------------------------------


def plan_losses(increments: Tensor, logits: Tensor, targets: Targets, cfg: LossConfig,
                context: DistributedContext | None = None
                ) -> tuple[dict[str, Tensor], Tensor, Tensor]:
    """Ego plan classification and regression on the GT-command branch.

    Args:
        increments: (B, C, K, T, 2) per-step displacements of every plan slot [m], or
            (B, 1, K, T, 2) those of the GT command's branch alone.
        logits: (B, C, K) slot scores before sigmoid.
        targets: the GT of the rows.
        cfg: focal parameters.
        context: the job (counts of the global batch under several ranks).

    Returns:
        ({"plan_cls", "plan_reg"} unweighted scalars, winner (B,) int64 mode of the command
        branch, row_valid (B,) bool rows with at least one valid step).
    """
    mask = targets.ego_future_mask  # (B, T)
    branch_increments = _branch_of(increments, targets.command)  # (B, K, T, 2)
    branch_logits = command_branch(logits, targets.command)  # (B, K)
    winner = winner_modes(branch_increments.cumsum(-2), targets.ego_future_xy, mask)
    row_valid = mask.any(-1)
    terms = {
        "plan_cls": focal_loss(branch_logits, winner, row_valid, cfg.focal_gamma,
                               cfg.focal_alpha, context),
        "plan_reg": masked_l1(_pick(branch_increments, winner), targets.ego_future_increments,
                              mask, context),
    }
    return terms, winner, row_valid


def agent_motion_losses(agent_increments: Tensor, agent_logits: Tensor, agent_xy: Tensor,
                        agent_mask: Tensor, targets: Targets, cfg: LossConfig,
                        context: DistributedContext | None = None) -> dict[str, Tensor]:
    """Agent forecast losses: winner-mode L1 on positions and focal scores.

    Forecast positions are the agent's current centre plus the cumulative increments; the GT is
    the agent's future centres. Padded agents and invalid future steps are excluded.

    Args:
        agent_increments: (B, A, M, T, 2) per-mode per-step displacements [m].
        agent_logits: (B, A, M) mode scores before sigmoid.
        agent_xy: (B, A, 2) current centres [m] (a planner input, ``SceneBatch.agent_xy``).
        agent_mask: (B, A) bool real agents.
        targets: ``agent_future_xy`` (B, A, T, 2) and ``agent_future_mask`` (B, A, T).
        cfg: focal parameters.
        context: the job (counts of the global batch under several ranks).

    Returns:
        {"agent_reg", "agent_cls"} unweighted scalars.
    """
    B, A, M, T, _ = agent_increments.shape
    mask = (targets.agent_future_mask & agent_mask[..., None]).reshape(B * A, T)
    displacement = agent_increments.cumsum(-2).reshape(B * A, M, T, 2)
    target = (targets.agent_future_xy - agent_xy[:, :, None]).reshape(B * A, T, 2)
    winner = winner_modes(displacement, target, mask)  # (B*A,)
    return {
        "agent_reg": masked_l1(_pick(displacement, winner), target, mask, context),
        "agent_cls": focal_loss(agent_logits.reshape(B * A, M), winner, mask.any(-1),
                                cfg.focal_gamma, cfg.focal_alpha, context),
    }


def _weighted_base(terms: dict[str, Tensor], cfg: LossConfig) -> Tensor:
    return (cfg.cls_weight * terms["plan_cls"] + cfg.reg_weight * terms["plan_reg"]
            + cfg.agent_reg_weight * terms["agent_reg"]
            + cfg.agent_cls_weight * terms["agent_cls"])


def base_loss(output: PlanOutput, targets: Targets, agent_xy: Tensor, agent_mask: Tensor,
              cfg: LossConfig, context: DistributedContext | None = None) -> Losses:
    """The base planning objective L_base of one cycle (SPEC §4).

    Args:
        output: the planner's output (coarse increments and logits are used).
        targets: GT of the rows.
        agent_xy: (B, A, 2) current agent centres [m] (``SceneBatch.agent_xy``).
        agent_mask: (B, A) bool (``SceneBatch.agent_mask``).
        cfg: weights.
        context: the job: under several ranks every term is normalised by the global batch's
            counts (module docstring); None: one process.
    """
    terms, _, _ = plan_losses(output.increments, output.logits, targets, cfg, context)
    terms.update(agent_motion_losses(output.agent_increments, output.agent_logits, agent_xy,
                                     agent_mask, targets, cfg, context))
    total = _weighted_base(terms, cfg)
    terms["base"] = total.detach()
    return Losses(total=total, terms=terms)


# ---------------------------------------------------------------------------------------------
# The MSTS objective
# ---------------------------------------------------------------------------------------------


def scaffold_terms(refined_increments: Tensor, phase_logits: Tensor, winner: Tensor,
                   targets: Targets, cfg: LossConfig,
                   context: DistributedContext | None = None) -> dict[str, Tensor]:
    """The scaffold's own MSTS terms: ``phase`` (cross-entropy of the phase logits against the
    GT motion stages), ``far`` (L1 of the winner's refined positions from ``far_first_step``
    on) and ``long`` (its longitudinal position, velocity and acceleration, with ``long_y``,
    ``long_vy``, ``long_ay``); the objective adds ``phase_weight * phase + far_weight * far +
    long_weight * long`` to L_base.

    Args:
        refined_increments: (B, C, K, T, 2) or (B, 1, K, T, 2) (the GT command's branch).
        phase_logits: (B, T, P) the scaffold's phase logits.
        winner: (B,) int64 the winning mode of the GT command's refined branch.
        targets, cfg, context: as for `msts_loss`.
    """
    terms: dict[str, Tensor] = {}
    mask = targets.ego_future_mask  # (B, T)
    labels = motion_stage_labels(targets.ego_future_increments, cfg)  # (B, T)
    cross_entropy = F.cross_entropy(phase_logits.reshape(-1, phase_logits.shape[-1]),
                                    labels.reshape(-1), reduction="none")  # (B*T,)
    step_weight = mask.reshape(-1).to(cross_entropy.dtype)
    terms["phase"] = ((cross_entropy * step_weight).sum()
                      / global_mean_count(step_weight.sum(), context))

    increments = _pick(_branch_of(refined_increments, targets.command), winner)  # (B, T, 2)
    first = cfg.far_first_step - 1  # 1-based step -> index
    terms["far"] = masked_l1(increments.cumsum(-2)[:, first:], targets.ego_future_xy[:, first:],
                             mask[:, first:], context)

    predicted = longitudinal_kinematics(increments, cfg.step_s)
    actual = longitudinal_kinematics(targets.ego_future_increments, cfg.step_s)
    assert len(predicted) == len(actual) == 3  # (no zip(strict=): Python 3.9, NAVSIM's)
    for name, p, a in zip(("long_y", "long_vy", "long_ay"), predicted, actual):
        terms[name] = masked_l1(p[..., None], a[..., None], mask, context)
    terms["long"] = (cfg.long_y_weight * terms["long_y"] + cfg.long_vy_weight * terms["long_vy"]
                     + cfg.long_ay_weight * terms["long_ay"])
    return terms


def add_scaffold_terms(base: Tensor, terms: Mapping[str, Tensor], cfg: LossConfig) -> Tensor:
    """The MSTS objective from L_base and `scaffold_terms`: ``base + phase_weight * phase +
    far_weight * far + long_weight * long`` (summed in that order)."""
    return (base + cfg.phase_weight * terms["phase"] + cfg.far_weight * terms["far"]
            + cfg.long_weight * terms["long"])


def msts_loss(output: PlanOutput, refined_increments: Tensor, phase_logits: Tensor,
              targets: Targets, agent_xy: Tensor, agent_mask: Tensor,
              cfg: LossConfig, context: DistributedContext | None = None) -> Losses:
    """The MSTS-assisted objective (paper Eq. msts_objective, SPEC §4).

    L_base is evaluated on the refined plan (the planner's logits and agent forecasts as they
    are); the winner of the refined GT-command branch also carries L_far and L_long.

    Args:
        output: the planner's output (logits, agent forecasts).
        refined_increments: (B, C, K, T, 2) the scaffold's refined increments [m], or
            (B, 1, K, T, 2) those of the GT command's branch alone (all the loss reads).
        phase_logits: (B, T, P) the scaffold's phase logits, P = 4 in `MotionStage` order.
        targets: GT of the rows (GT motion stages are derived here, never given to a model).
        agent_xy, agent_mask: as for `base_loss`.
        cfg: weights, the far-horizon start and motion-stage thresholds.
        context: as for `base_loss`.
    """
    terms, winner, _ = plan_losses(refined_increments, output.logits, targets, cfg, context)
    terms.update(agent_motion_losses(output.agent_increments, output.agent_logits, agent_xy,
                                     agent_mask, targets, cfg, context))
    base = _weighted_base(terms, cfg)
    terms["base"] = base.detach()

    terms.update(scaffold_terms(refined_increments, phase_logits, winner, targets, cfg,
                                context))
    return Losses(total=add_scaffold_terms(base, terms, cfg), terms=terms)
