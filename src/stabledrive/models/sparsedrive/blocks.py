"""Small building blocks shared by SparseDrive's heads (attention, FFN, MLP stacks).

Attribute names follow upstream's modules (``attn.in_proj_weight``, ``pre_norm``,
``layers.0.0``, ``identity_fc``) so that an upstream state dict loads by identity.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def linear_relu_norm(width: int, in_loops: int, out_loops: int,
                     input_dims: int | None = None) -> list[nn.Module]:
    """``out_loops`` x (``in_loops`` x (Linear, ReLU), LayerNorm) as a flat module list.

    The first Linear maps ``input_dims`` (default ``width``) to ``width``; every later one is
    width -> width. Wrapped in ``nn.Sequential`` the indices are upstream's ``linear_relu_ln``.
    """
    layers: list[nn.Module] = []
    in_dims = width if input_dims is None else input_dims
    for _ in range(out_loops):
        for _ in range(in_loops):
            layers += [nn.Linear(in_dims, width), nn.ReLU(inplace=True)]
            in_dims = width
        layers.append(nn.LayerNorm(width))
    return layers


class Scale(nn.Module):
    """Multiplies the last dimension by a learned vector (``scale``, initialised to ones)."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(size))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale


class MultiheadFlashAttention(nn.Module):
    """Multi-head attention with a residual: ``query + dropout(attn(query + pos, key + pos,
    value))``, the semantics of upstream's flash-attention block in plain PyTorch.

    Without ``key`` the query attends to itself; without ``value`` the key (before its position
    is added) is the value; without ``key_pos`` the query's position is used for the key when
    their shapes agree (mmcv's rule); ``key_padding_mask`` (B, Nk) bool marks keys to ignore
    (True). All tensors are batch-first, (B, Nq | Nk, D). The motion-planning head's attention
    ops (upstream: mmcv's ``MultiheadAttention``, the same softmax attention) use it too.

    The parameters live in ``attn``, an ``nn.MultiheadAttention`` (``in_proj_weight``,
    ``in_proj_bias``, ``out_proj``: upstream's names), but the product is computed explicitly as
    softmax(q k^T / sqrt(d)) v per head: fused kernels round differently, and 1e-7 changes in
    attention grow to 1e-4 over the decoder layers and frames of the golden test.
    """

    def __init__(self, embed_dims: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout,
                                          batch_first=True)
        self.dropout_layer = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, key: torch.Tensor | None = None,
                value: torch.Tensor | None = None, query_pos: torch.Tensor | None = None,
                key_pos: torch.Tensor | None = None,
                key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        """(B, Nq, D) queries attending to (B, Nk, D) keys -> (B, Nq, D)."""
        key = query if key is None else key
        value = key if value is None else value
        if key_pos is None and query_pos is not None and query_pos.shape == key.shape:
            key_pos = query_pos
        identity = query
        if query_pos is not None:
            query = query + query_pos
        if key_pos is not None:
            key = key + key_pos
        return identity + self.dropout_layer(self.attention(query, key, value, key_padding_mask))

    def attention(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                  key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Scaled dot-product attention of (B, Nq, D) on (B, Nk, D) with ``attn``'s weights;
        keys where ``key_padding_mask`` (B, Nk) is True get zero weight."""
        weight_q, weight_k, weight_v = self.attn.in_proj_weight.chunk(3)
        bias_q, bias_k, bias_v = self.attn.in_proj_bias.chunk(3)
        batch, num_query, width = query.shape
        head_dims = width // self.num_heads
        q = F.linear(query, weight_q, bias_q).reshape(batch, num_query, self.num_heads, -1)
        k = F.linear(key, weight_k, bias_k).reshape(batch, key.shape[1], self.num_heads, -1)
        v = F.linear(value, weight_v, bias_v).reshape(batch, key.shape[1], self.num_heads, -1)
        logits = torch.einsum("bqhd,bkhd->bhqk", q, k) * head_dims**-0.5  # (B, h, Nq, Nk)
        if key_padding_mask is not None:
            logits = logits.masked_fill(key_padding_mask[:, None, None, :], float("-inf"))
        weights = F.dropout(logits.softmax(dim=-1), self.attn.dropout, self.training)
        heads = torch.einsum("bhqk,bkhd->bqhd", weights, v)  # (B, Nq, h, D / h)
        return self.attn.out_proj(heads.reshape(batch, num_query, width))


class AsymmetricFFN(nn.Module):
    """Pre-norm FFN whose input may be wider than its output (the "cat" residual's 2 D).

    ``y = identity_fc(norm(x)) + fc2(relu(fc1(norm(x))))``: the identity branch is taken after
    the pre-norm, as upstream does, and is a Linear when the widths differ.
    """

    def __init__(self, in_channels: int, embed_dims: int, feedforward_channels: int,
                 dropout: float = 0.0) -> None:
        super().__init__()
        self.pre_norm = nn.LayerNorm(in_channels)
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(in_channels, feedforward_channels), nn.ReLU(inplace=True),
                          nn.Dropout(dropout)),
            nn.Linear(feedforward_channels, embed_dims),
            nn.Dropout(dropout),
        )
        # Upstream compares the FFN's hidden width (not its input width) with embed_dims.
        self.identity_fc: nn.Module = (nn.Identity() if feedforward_channels == embed_dims
                                       else nn.Linear(in_channels, embed_dims))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., in_channels) -> (..., embed_dims)."""
        x = self.pre_norm(x)
        return self.identity_fc(x) + self.layers(x)
