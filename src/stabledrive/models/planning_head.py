"""Plan queries, scene interaction, and the plan and agent-motion heads (SPEC §3).

Plan slots: C commands x K modes, slot (c, k) anchored at ``anchors[c, k]``. A slot's query is
MLP(sine embedding of its anchor's end point) + the ego token (after the encoder's context
step); ``num_blocks`` interaction blocks then refine the 18 queries against the scene.

Both heads regress per-step displacement increments as residuals over a prior, so an untrained
head already outputs a plausible trajectory: the plan head over its slot's anchor increments, the
agent motion head over constant velocity (the agent's backward-difference velocity, zero where
unknown).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from stabledrive.config import ModelConfig
from stabledrive.models.scene_encoder import (FeedForward, MaskedAttention, ResidualSublayer,
                                              SceneTokens, mlp, sine_embedding)

#: Keyframe spacing of the horizon (SPEC §2: 12 steps at 0.5 s) [s].
STEP_S = 0.5

_SINE_FREQUENCIES = 8


def increments_from_positions(positions: Tensor) -> Tensor:
    """Per-step displacements of (..., T, 2) positions that start at the origin: (..., T, 2)."""
    previous = torch.cat([torch.zeros_like(positions[..., :1, :]), positions[..., :-1, :]], -2)
    return positions - previous


class PlanQueryEmbedding(nn.Module):
    """Initial plan-slot queries: MLP(sine(anchor end point)) + ego token."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.anchor_mlp = mlp(4 * _SINE_FREQUENCIES, cfg.d_model, cfg.d_model)

    def forward(self, anchors: Tensor, ego: Tensor) -> Tensor:
        """``anchors`` (C, K, T, 2) [m], ``ego`` (B, D) -> queries (B, C * K, D)."""
        C, K = anchors.shape[:2]
        embedding = self.anchor_mlp(sine_embedding(anchors[:, :, -1], _SINE_FREQUENCIES))
        return embedding.reshape(1, C * K, -1) + ego[:, None, :]  # (B, C*K, D)


class InteractionBlock(nn.Module):
    """Self-attention among the plan queries, cross-attention to agents, to the map, FFN."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        D, heads, p = cfg.d_model, cfg.num_heads, cfg.dropout
        self.self_attention = ResidualSublayer(MaskedAttention(D, heads, p), D, cfg.norm, p)
        self.agent_attention = ResidualSublayer(MaskedAttention(D, heads, p), D, cfg.norm, p)
        self.map_attention = ResidualSublayer(MaskedAttention(D, heads, p), D, cfg.norm, p)
        self.feed_forward = ResidualSublayer(FeedForward(D, cfg.ffn_ratio, p), D, cfg.norm, p)

    def forward(self, queries: Tensor, scene: SceneTokens) -> Tensor:
        """``queries`` (B, L, D) -> (B, L, D)."""
        queries = self.self_attention(queries, queries, None)
        queries = self.agent_attention(queries, scene.agents, scene.agent_mask)
        queries = self.map_attention(queries, scene.map, scene.map_mask)
        return self.feed_forward(queries)


class PlanHead(nn.Module):
    """Per slot: a score logit and T x 2 increments (residual over the anchor's increments, or
    over the ego's last displacement with ``plan_prior = velocity``)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.horizon_steps = cfg.horizon_steps
        self.regression = mlp(cfg.d_model, cfg.d_model, 2 * cfg.horizon_steps)
        self.score = mlp(cfg.d_model, cfg.d_model, 1)

    def forward(self, queries: Tensor, anchors: Tensor, ego_step: Tensor | None = None
                ) -> tuple[Tensor, Tensor]:
        """``queries`` (B, C, K, D), ``anchors`` (C, K, T, 2) [m], ``ego_step`` (B, 2) [m] the
        ego's last keyframe displacement (velocity prior; None = anchor prior) ->
        increments (B, C, K, T, 2) [m], logits (B, C, K)."""
        B, C, K, _ = queries.shape
        residual = self.regression(queries).view(B, C, K, self.horizon_steps, 2)
        if ego_step is None:
            prior = increments_from_positions(anchors)[None]  # (1, C, K, T, 2)
        else:
            prior = ego_step[:, None, None, None, :]  # (B, 1, 1, 1, 2)
        return prior + residual, self.score(queries).squeeze(-1)


class AgentMotionHead(nn.Module):
    """Per agent: M forecast modes of T x 2 increments (residual over constant velocity) and
    M score logits."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.modes = cfg.agent_modes
        self.horizon_steps = cfg.horizon_steps
        self.regression = mlp(cfg.d_model, cfg.d_model, cfg.agent_modes * cfg.horizon_steps * 2)
        self.score = mlp(cfg.d_model, cfg.d_model, cfg.agent_modes)

    def forward(self, agents: Tensor, velocity: Tensor, velocity_mask: Tensor
                ) -> tuple[Tensor, Tensor]:
        """``agents`` (B, A, D), ``velocity`` (B, A, 2) [m/s], ``velocity_mask`` (B, A) ->
        increments (B, A, M, T, 2) [m], logits (B, A, M)."""
        B, A, _ = agents.shape
        residual = self.regression(agents).view(B, A, self.modes, self.horizon_steps, 2)
        step = velocity * velocity_mask[..., None].to(velocity.dtype) * STEP_S  # (B, A, 2)
        return residual + step[:, :, None, None, :], self.score(agents)
