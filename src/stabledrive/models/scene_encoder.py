"""Oracle-perception scene encoder: current boxes, their past, map polylines, ego past -> tokens.

The planner reads only ``SceneBatch`` (current and past; never the future). The encoder turns it
into ``SceneTokens``: one ego token, one token per agent and one per polyline, with padding masks,
after a light context step in which the ego and agent tokens attend to each other and to the map.
A learned camera front end can replace this module as long as it returns ``SceneTokens``.

Also home of the attention layers the planning head shares (``MaskedAttention``,
``FeedForward``, ``ResidualSublayer``): attention over a key set that is entirely padding (no map,
no agents) returns exactly zeros, never NaN, and keeps NaN out of the gradients too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stabledrive.config import ModelConfig, NormStyle
from stabledrive.data.maps import PLANNER_POLYLINE_KINDS
from stabledrive.types import SceneBatch

# Input scales: bring metres and m/s to roughly unit range before the first linear layer.
POSITION_SCALE_M = 50.0  # agents and map chunks lie within ~60 m of the ego
HISTORY_SCALE_M = 10.0  # 2 s of past motion, relative to the current position
SIZE_SCALE_M = 5.0
SPEED_SCALE_MPS = 10.0


def sine_embedding(xy: Tensor, num_frequencies: int = 8, scale_m: float = POSITION_SCALE_M
                   ) -> Tensor:
    """Fourier features of planar positions.

    Args:
        xy: (..., 2) positions [m].
        num_frequencies: F octaves, pi * 2^0 ... pi * 2^(F-1) per unit of ``scale_m``.
        scale_m: length that maps to 1 [m].

    Returns:
        (..., 4F) [sin, cos] of each coordinate at each frequency.
    """
    freqs = math.pi * 2.0 ** torch.arange(num_frequencies, device=xy.device, dtype=xy.dtype)
    angles = (xy / scale_m)[..., None] * freqs  # (..., 2, F)
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)  # (..., 4F)


def mlp(in_features: int, hidden: int, out_features: int) -> nn.Sequential:
    """Linear-ReLU-Linear."""
    return nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(),
                         nn.Linear(hidden, out_features))


class MaskedAttention(nn.Module):
    """Multi-head attention with a key padding mask that tolerates an all-padding key set.

    A query row whose keys are all padding gets an output of exactly zero: the softmax runs over
    all keys (finite, so no NaN in values or gradients) and the result is multiplied by 0.
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.query = nn.Linear(d_model, d_model)
        self.key_value = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor, context: Tensor, context_mask: Tensor | None = None) -> Tensor:
        """Attend from ``x`` (B, L, D) to ``context`` (B, S, D); ``context_mask`` (B, S) True =
        real key. Returns (B, L, D)."""
        B, L, D = x.shape
        S, H = context.shape[1], self.num_heads
        q = self.query(x).view(B, L, H, D // H).transpose(1, 2)  # (B, H, L, D/H)
        k, v = self.key_value(context).view(B, S, 2, H, D // H).permute(2, 0, 3, 1, 4)
        attn_mask = None
        has_keys = None
        if context_mask is not None:
            has_keys = context_mask.any(dim=1)  # (B,)
            # Rows without any real key attend to everything; their output is zeroed below.
            attn_mask = (context_mask | ~has_keys[:, None])[:, None, None, :]  # (B, 1, 1, S)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                             dropout_p=self.dropout if self.training else 0.0)
        out = self.out(out.transpose(1, 2).reshape(B, L, D))  # (B, L, D)
        if has_keys is not None:
            out = out * has_keys[:, None, None].to(out.dtype)
        return out


class FeedForward(nn.Module):
    def __init__(self, d_model: int, ffn_ratio: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_model, ffn_ratio * d_model), nn.ReLU(),
                                 nn.Dropout(dropout), nn.Linear(ffn_ratio * d_model, d_model))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class ResidualSublayer(nn.Module):
    """``x + f(x)`` with a LayerNorm before f (pre-norm) or after the sum (post-norm)."""

    def __init__(self, layer: nn.Module, d_model: int, norm: NormStyle, dropout: float) -> None:
        super().__init__()
        self.layer = layer
        self.norm = nn.LayerNorm(d_model)
        self.pre_norm = norm == NormStyle.PRE
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, *args: Tensor | None) -> Tensor:
        if self.pre_norm:
            return x + self.dropout(self.layer(self.norm(x), *args))
        return self.norm(x + self.dropout(self.layer(x, *args)))


@dataclass(frozen=True)
class SceneTokens:
    """Encoded scene of one cycle.

    Attributes:
        ego: (B, D) the ego token after the context step.
        agents: (B, A, D) agent tokens after the context step (zeros are never used: masked).
        agent_mask: (B, A) bool real agent.
        map: (B, P, D) polyline tokens.
        map_mask: (B, P) bool real polyline.
    """

    ego: Tensor
    agents: Tensor
    agent_mask: Tensor
    map: Tensor
    map_mask: Tensor


class SceneEncoder(nn.Module):
    """``SceneBatch`` -> ``SceneTokens`` (oracle perception; see the module docstring).

    Features per token (all in the current lidar frame):
        ego: past positions / 10 m and their masks (Hh x 3).
        agent: centre / 50 m, cos and sin of yaw, size / 5 m, velocity / 10 m/s (zero where
            unknown) and its mask, past positions relative to the current centre / 10 m and their
            masks, plus a learned category embedding.
        polyline: points / 50 m (N x 2) plus a learned kind embedding.
    Then one context block: [ego; agents] self-attention (padding masked), cross-attention to the
    map tokens, FFN.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        D, Hh, N = cfg.d_model, cfg.history_steps, cfg.map_points_per_polyline
        self.history_steps = Hh
        self.points_per_polyline = N
        self.ego_encoder = nn.Sequential(mlp(3 * Hh, D, D), nn.LayerNorm(D))
        self.agent_encoder = nn.Sequential(mlp(10 + 3 * Hh, D, D), nn.LayerNorm(D))
        self.agent_category = nn.Embedding(cfg.num_agent_categories, D)
        self.map_encoder = nn.Sequential(mlp(2 * N, D, D), nn.LayerNorm(D))
        self.map_kind = nn.Embedding(len(PLANNER_POLYLINE_KINDS), D)
        self.self_attention = ResidualSublayer(
            MaskedAttention(D, cfg.num_heads, cfg.dropout), D, cfg.norm, cfg.dropout)
        self.map_attention = ResidualSublayer(
            MaskedAttention(D, cfg.num_heads, cfg.dropout), D, cfg.norm, cfg.dropout)
        self.feed_forward = ResidualSublayer(
            FeedForward(D, cfg.ffn_ratio, cfg.dropout), D, cfg.norm, cfg.dropout)

    def forward(self, batch: SceneBatch) -> SceneTokens:
        Hh = self.history_steps
        if batch.ego_history_xy.shape[1] < Hh:
            raise ValueError(f"SceneBatch.ego_history_xy: the encoder reads Hh={Hh} history "
                             f"steps, the batch has {batch.ego_history_xy.shape[1]}")
        if batch.map_points.shape[2] != self.points_per_polyline:
            raise ValueError(f"SceneBatch.map_points: expected N={self.points_per_polyline} "
                             f"points per polyline, got {batch.map_points.shape[2]}")
        ego = self._ego_tokens(batch)  # (B, D)
        agents = self._agent_tokens(batch)  # (B, A, D)
        map_tokens = self._map_tokens(batch)  # (B, P, D)

        tokens = torch.cat([ego[:, None], agents], dim=1)  # (B, 1 + A, D)
        ego_present = torch.ones_like(batch.agent_mask[:, :1])
        token_mask = torch.cat([ego_present, batch.agent_mask], dim=1)  # (B, 1 + A)
        tokens = self.self_attention(tokens, tokens, token_mask)
        tokens = self.map_attention(tokens, map_tokens, batch.map_mask)
        tokens = self.feed_forward(tokens)
        return SceneTokens(ego=tokens[:, 0], agents=tokens[:, 1:], agent_mask=batch.agent_mask,
                           map=map_tokens, map_mask=batch.map_mask)

    def _ego_tokens(self, batch: SceneBatch) -> Tensor:
        Hh = self.history_steps
        mask = batch.ego_history_mask[:, :Hh, None].to(batch.ego_history_xy.dtype)  # (B, Hh, 1)
        xy = batch.ego_history_xy[:, :Hh] / HISTORY_SCALE_M * mask
        return self.ego_encoder(torch.cat([xy, mask], dim=-1).flatten(1))  # (B, 3Hh) -> (B, D)

    def _agent_tokens(self, batch: SceneBatch) -> Tensor:
        Hh = self.history_steps
        dtype = batch.agent_xy.dtype
        velocity_mask = batch.agent_velocity_mask[..., None].to(dtype)  # (B, A, 1)
        history_mask = batch.agent_history_mask[..., :Hh, None].to(dtype)  # (B, A, Hh, 1)
        history = (batch.agent_history_xy[..., :Hh, :] - batch.agent_xy[..., None, :]) \
            / HISTORY_SCALE_M * history_mask  # (B, A, Hh, 2)
        features = torch.cat([
            batch.agent_xy / POSITION_SCALE_M,
            torch.cos(batch.agent_yaw)[..., None], torch.sin(batch.agent_yaw)[..., None],
            batch.agent_size / SIZE_SCALE_M,
            batch.agent_velocity / SPEED_SCALE_MPS * velocity_mask, velocity_mask,
            torch.cat([history, history_mask], dim=-1).flatten(-2),  # (B, A, 3Hh)
        ], dim=-1)  # (B, A, 10 + 3Hh)
        _check_index("SceneBatch.agent_category", batch.agent_category,
                     self.agent_category.num_embeddings)
        tokens = self.agent_encoder(features) + self.agent_category(batch.agent_category)
        return tokens * batch.agent_mask[..., None].to(dtype)  # padding tokens are zero

    def _map_tokens(self, batch: SceneBatch) -> Tensor:
        points = batch.map_points / POSITION_SCALE_M  # (B, P, N, 2)
        _check_index("SceneBatch.map_kind", batch.map_kind, self.map_kind.num_embeddings)
        tokens = self.map_encoder(points.flatten(-2)) + self.map_kind(batch.map_kind)  # (B, P, D)
        return tokens * batch.map_mask[..., None].to(tokens.dtype)


def _check_index(name: str, index: Tensor, size: int) -> None:
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= size):
        raise ValueError(f"{name}: indices must lie in [0, {size}), got "
                         f"[{int(index.min())}, {int(index.max())}]")
