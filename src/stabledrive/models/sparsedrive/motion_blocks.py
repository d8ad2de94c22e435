"""The refinement module of SparseDrive's motion-planning head, named as upstream names it.

Its five branches keep upstream's attribute names so the state-dict keys equal upstream's; the
head's attention and FFN ops are the shared ``blocks.MultiheadFlashAttention`` /
``blocks.AsymmetricFFN``.
"""

from __future__ import annotations

import math

from torch import Tensor, nn

from stabledrive.models.sparsedrive.blocks import linear_relu_norm

__all__ = ["MotionPlanningRefinementModule"]


class MotionPlanningRefinementModule(nn.Module):
    """Mode queries -> motion and plan logits and increments; ego feature -> ego status.

    Args:
        width: D.
        agent_steps, agent_modes: Ta, Km of the agents' motion.
        ego_steps, ego_modes: T, K of the plans; ``num_commands`` C branches of K modes.
        status_dims: the ego status width (10).
    """

    def __init__(self, width: int, agent_steps: int, agent_modes: int, ego_steps: int,
                 ego_modes: int, num_commands: int, status_dims: int) -> None:
        super().__init__()
        self.agent_steps, self.agent_modes = agent_steps, agent_modes
        self.ego_steps, self.num_plans = ego_steps, num_commands * ego_modes
        self.motion_cls_branch = nn.Sequential(*linear_relu_norm(width, 1, 2),
                                               nn.Linear(width, 1))
        self.motion_reg_branch = _mlp(width, agent_steps * 2)
        self.plan_cls_branch = nn.Sequential(*linear_relu_norm(width, 1, 2), nn.Linear(width, 1))
        self.plan_reg_branch = _mlp(width, ego_steps * 2)
        self.plan_status_branch = _mlp(width, status_dims)

    def reset_classification_bias(self, prior: float = 0.01) -> None:
        """Both classification biases to logit(``prior``) (upstream's ``init_weight``)."""
        bias = math.log(prior / (1 - prior))
        for branch in (self.motion_cls_branch, self.plan_cls_branch):
            last = branch[-1]
            assert isinstance(last, nn.Linear)
            nn.init.constant_(last.bias, bias)

    def forward(self, motion_query: Tensor, plan_query: Tensor, ego_feature: Tensor,
                ego_anchor_embed: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``motion_query`` (B, N, Km, D); ``plan_query`` (B, 1, C*K, D); ``ego_feature`` and
        ``ego_anchor_embed`` (B, 1, D).

        Returns motion logits (B, N, Km), motion increments (B, N, Km, Ta, 2) [m], plan logits
        (B, 1, C*K), plan increments (B, 1, C*K, T, 2) [m] and ego status (B, 1, status_dims).
        Increments are per-step displacements in the current lidar frame (x right, y forward).
        """
        batch, num_agents = motion_query.shape[:2]
        motion_logits = self.motion_cls_branch(motion_query).squeeze(-1)
        motion_increments = self.motion_reg_branch(motion_query).reshape(
            batch, num_agents, self.agent_modes, self.agent_steps, 2)
        plan_logits = self.plan_cls_branch(plan_query).squeeze(-1)
        plan_increments = self.plan_reg_branch(plan_query).reshape(
            batch, 1, self.num_plans, self.ego_steps, 2)
        status = self.plan_status_branch(ego_feature + ego_anchor_embed)
        return motion_logits, motion_increments, plan_logits, plan_increments, status


def _mlp(width: int, out_width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                         nn.Linear(width, out_width))
