"""The motion-planning losses on hand-built cases with known values."""

from __future__ import annotations

import math

import torch

from stabledrive.config.sparsedrive_motion import MotionPlanningLossConfig
from stabledrive.models.sparsedrive.motion_planning_head import MotionPlanningOutput
from stabledrive.training.sparsedrive.motion_losses import motion_losses, planning_losses

CFG = MotionPlanningLossConfig()
# Focal loss of a zero logit: alpha_t * (1 - 0.5) ** 2 * ln 2 for a positive / a negative.
POSITIVE = 0.25 * 0.25 * math.log(2)
NEGATIVE = 0.75 * 0.25 * math.log(2)


def _output(plan_increments: torch.Tensor, motion_increments: torch.Tensor,
            status: torch.Tensor) -> MotionPlanningOutput:
    return MotionPlanningOutput(
        motion_logits=(torch.zeros(motion_increments.shape[:3]),),
        motion_increments=(motion_increments,), plan_logits=(torch.zeros(1, 1, 18),),
        plan_increments=(plan_increments,), plan_status=(status,),
        plan_queries=(torch.zeros(1, 1, 18, 8),))


def test_planning_winner_uses_masked_positions_of_the_commanded_branch() -> None:
    target = torch.tensor([[[0.0, 1.0], [0.0, 2.0]]])  # (1, T=2, 2)
    plans = torch.full((1, 1, 18, 2, 2), 5.0)
    plans[0, 0, 12 + 3] = torch.tensor([[0.0, 1.0], [0.0, 102.0]])  # exact, then far off
    plans[0, 0, 12 + 2] = torch.tensor([[0.5, 1.0], [-0.5, 2.0]])  # 0.5 m off, then back
    plans[0, 0, 3] = target[0]  # exact, but in the "right" branch
    straight = torch.tensor([[0.0, 0.0, 1.0]])
    output = _output(plans, torch.zeros(1, 2, 6, 12, 2), torch.zeros(1, 1, 10))
    terms = planning_losses(output, target, torch.tensor([[1.0, 0.0]]), straight,
                            torch.ones(1, 10), CFG)
    # Step 2 masked: mode 3 wins with zero error; its masked step 2 is not regressed.
    assert math.isclose(terms["planning_loss_reg_0"].item(), 0.0, abs_tol=1e-7)
    expected_cls = 0.5 * (POSITIVE + 5 * NEGATIVE) / 6
    assert math.isclose(terms["planning_loss_cls_0"].item(), expected_cls, rel_tol=1e-5)
    assert math.isclose(terms["planning_loss_status_0"].item(), 1.0, rel_tol=1e-6)
    # Both steps valid: mode 2 wins (mean position error 0.25 m vs 50 m); L1 on increments
    # averages over all T x 2 elements.
    terms = planning_losses(output, target, torch.ones(1, 2), straight, torch.ones(1, 10), CFG)
    assert math.isclose(terms["planning_loss_reg_0"].item(), (0.5 + 0.5) / 4, rel_tol=1e-6)


def test_motion_regresses_matched_positions_per_match() -> None:
    target = [torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])]  # one ground-truth agent, Ta = 2
    masks = [torch.ones(1, 2)]
    motion = torch.zeros(1, 3, 6, 2, 2)
    motion[0, 1] = torch.tensor([[1.0, 1.0], [1.0, 0.0]])  # every mode: 1 m off from step 1
    motion[0, 1, 4] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # mode 4 exact
    matches = [(torch.tensor([1]), torch.tensor([0]))]
    output = _output(torch.zeros(1, 1, 18, 6, 2), motion, torch.zeros(1, 1, 10))
    terms = motion_losses(output, matches, target, masks, CFG)
    assert math.isclose(terms["motion_loss_reg_0"].item(), 0.0, abs_tol=1e-7)
    assert math.isclose(terms["motion_loss_cls_0"].item(),
                        0.2 * (POSITIVE + 5 * NEGATIVE), rel_tol=1e-5)
    motion[0, 1, 4] = motion[0, 1, 0]
    terms = motion_losses(output, matches, target, masks, CFG)
    # Positions, not increments: 1 m off at both steps, divided by the one match.
    assert math.isclose(terms["motion_loss_reg_0"].item(), 0.2 * 2.0, rel_tol=1e-5)
