"""Building blocks of SparseDrive's motion-planning head, named as upstream names them.

The attribute names are chosen so the state-dict keys equal upstream's: an attention op keeps
its ``torch.nn.MultiheadAttention`` as ``attn`` (mmcv's ``MultiheadAttention`` and SparseDrive's
``MultiheadFlashAttention`` both do; the flash variant computes the same softmax attention), the
FFN has ``pre_norm`` / ``layers`` / ``identity_fc``, the refinement module five branches.
"""

from __future__ import annotations

import math

from torch import Tensor, nn

__all__ = ["AsymmetricFFN", "MotionPlanningRefinementModule", "ResidualAttention",
           "linear_relu_norm"]


def linear_relu_norm(width: int, linear_per_norm: int, num_norms: int,
                     input_width: int | None = None) -> list[nn.Module]:
    """``num_norms`` x (``linear_per_norm`` x (Linear, ReLU), LayerNorm) as a flat layer list.

    The flat list keeps upstream's Sequential indices (Linear at 0, LayerNorm at 2, ...).
    """
    layers: list[nn.Module] = []
    in_width = width if input_width is None else input_width
    for _ in range(num_norms):
        for _ in range(linear_per_norm):
            layers += [nn.Linear(in_width, width), nn.ReLU(inplace=True)]
            in_width = width
        layers.append(nn.LayerNorm(width))
    return layers


class ResidualAttention(nn.Module):
    """Multi-head attention with the query as residual: ``query + attn(q + q_pos, k + k_pos, v)``.

    Args:
        width: the attention width (2D for the decoupled ops).
        num_heads: heads.
        dropout: attention-weight dropout and output dropout (training only).
    """

    def __init__(self, width: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(width, num_heads, dropout=dropout, batch_first=True)
        self.output_dropout = nn.Dropout(dropout)

    def forward(self, query: Tensor, key: Tensor | None = None, value: Tensor | None = None,
                query_pos: Tensor | None = None, key_pos: Tensor | None = None,
                key_padding_mask: Tensor | None = None) -> Tensor:
        """``query`` (B, Q, W); ``key`` (B, S, W), default ``query``; ``value`` (B, S, W), default
        ``key`` (before its position is added); ``key_padding_mask`` (B, S) bool, True = ignore.
        A missing ``key_pos`` takes ``query_pos`` when the shapes agree (mmcv's rule).
        Returns (B, Q, W)."""
        key = query if key is None else key
        value = key if value is None else value
        if key_pos is None and query_pos is not None and query_pos.shape == key.shape:
            key_pos = query_pos
        attended_query = query if query_pos is None else query + query_pos
        attended_key = key if key_pos is None else key + key_pos
        out = self.attn(attended_query, attended_key, value, key_padding_mask=key_padding_mask,
                        need_weights=False)[0]
        return query + self.output_dropout(out)


class AsymmetricFFN(nn.Module):
    """Pre-norm two-layer FFN with a projected identity: ``fc(norm(x)) + identity_fc(norm(x))``.

    Upstream decides whether ``identity_fc`` is a Linear by comparing the *hidden* width with the
    output width, so it is a Linear whenever ``hidden_width != width`` (the motion head's
    512 vs 256) even though input and output widths agree; kept, the checkpoint has its weights.

    Args:
        width: input and output width D.
        hidden_width: the hidden layer's width.
        dropout: dropout after each layer (training only).
    """

    def __init__(self, width: int, hidden_width: int, dropout: float) -> None:
        super().__init__()
        self.pre_norm = nn.LayerNorm(width)
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(width, hidden_width), nn.ReLU(inplace=True),
                          nn.Dropout(dropout)),
            nn.Linear(hidden_width, width),
            nn.Dropout(dropout),
        )
        self.identity_fc: nn.Module = (nn.Identity() if hidden_width == width
                                       else nn.Linear(width, width))

    def forward(self, x: Tensor) -> Tensor:
        """(..., D) -> (..., D)."""
        normed = self.pre_norm(x)
        return self.identity_fc(normed) + self.layers(normed)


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
