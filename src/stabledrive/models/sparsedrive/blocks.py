"""Small building blocks shared by SparseDrive's heads (attention, FFN, MLP stacks).

Attribute names follow upstream's modules (``attn.in_proj_weight``, ``pre_norm``,
``layers.0.0``, ``identity_fc``) so that an upstream state dict loads by identity.
"""

from __future__ import annotations

import torch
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
    their shapes agree. All tensors are batch-first, (B, Nq | Nk, D).
    """

    def __init__(self, embed_dims: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.embed_dims = embed_dims
        self.attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout,
                                          batch_first=True)
        self.dropout_layer = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, key: torch.Tensor | None = None,
                value: torch.Tensor | None = None, query_pos: torch.Tensor | None = None,
                key_pos: torch.Tensor | None = None,
                attn_mask: torch.Tensor | None = None) -> torch.Tensor:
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
        out = self.attn(query, key, value, attn_mask=attn_mask, need_weights=False)[0]
        return identity + self.dropout_layer(out)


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
