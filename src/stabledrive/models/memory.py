"""Cross-cycle planning memory: the shared cache lifecycle and three memory modules.

State lives only in ``MemoryState`` (types.py); the modules here are stateless ``nn.Module``s
that read it. One cycle of a planner:

    r = history_validity(memory, batch)          # (B,) r_t, one rule for every variant
    memory = clear_invalid_rows(memory, r)       # rows with r_t False forget everything
    readout = memory_module(queries, memory, r)  # q~ and the history weights sigma(s^)
    ... heads read readout.queries ...
    new_memory = write_memory(memory, readout.queries, logits, batch)

Modules:

- ``NoMemory``: q~ = q (the base planner).
- ``SelectiveMomentumMemory`` (SMM, paper Eq. 2-6): per slot (c, k), h = sigma(s^) * sg(q^) of
  each valid cached cycle, the causal sequence [h_{t-n}, ..., h_{t-1}, q_t] through a Mamba
  block, q~ = q + alpha_mem * LN(U[-1]); q~ = q exactly where r_t = 0.
- ``MomentumMemory`` (MomAD paper Eq. 1, trained weights): M = LSTM(sigma(S_prev) * MLP(Q_prev))
  over the cached modes, single-head attention of each current query over M (softmax over the
  modes), added to the query as a residual; q~ = q exactly where r_t = 0.

Decisions where the spec is silent:

- n-frame history keeps a *suffix* of valid cycles (a discontinuity clears the whole row), so a
  row with v valid cycles runs SMM on its own (v + 1)-token sequence: rows are grouped by v and
  each group runs the Mamba block on exactly its tokens, no padding tokens enter the scan. When
  every row reads all Hm cycles (the steady state of a drive) the grouping is skipped.
- MomentumMemory's LSTM runs over all C * K cached slots of a cycle in slot order (c, then k);
  with n frames the sequence is the valid cycles newest first, each as its C * K slots, so the
  valid tokens are a prefix and the causal LSTM never sees an invalid one before a valid one;
  invalid tokens are masked out of the attention. The attention's output projection starts at
  zero, so an untrained momentum planner equals its base planner (as SMM's alpha_mem = 1e-3
  nearly does); training moves it away from zero first, then W_Q, W_K and W_V.
- The history weights reported for plots are sigma(s^) of each cached cycle actually read (zero
  where invalid; all zero for ``NoMemory``, which reads nothing).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stabledrive.config import MemoryKind, ModelConfig
from stabledrive.models.scene_encoder import MaskedAttention, mlp
from stabledrive.models.ssm import MambaBlock
from stabledrive.camera_types import CameraBatch
from stabledrive.types import MemoryState, SceneBatch

#: Continuity rule of SPEC §2: same scene and 0 < dt <= 1.0 s.
MAX_HISTORY_GAP_S = 1.0


def history_validity(memory: MemoryState, batch: SceneBatch | CameraBatch,
                     max_gap_s: float = MAX_HISTORY_GAP_S) -> Tensor:
    """r_t per row: the cache holds this row's continuous previous cycle.

    r_t = cached cycle valid & same scene & 0 < dt <= max_gap_s & not ``batch.reset``, with dt
    the batch timestamp minus the cached one (so out-of-order timestamps reset).

    Args:
        memory: the state returned by the previous cycle (B rows).
        batch: this cycle's inputs (B rows).
        max_gap_s: the largest continuous time step [s].

    Returns:
        (B,) bool.
    """
    if memory.valid.shape[0] != batch.batch_size:
        raise ValueError(f"MemoryState has {memory.valid.shape[0]} rows, SceneBatch has "
                         f"{batch.batch_size}")
    dt_us = batch.timestamps_us - memory.timestamps_us  # (B,) int64
    max_gap_us = round(max_gap_s * 1e6)
    return (memory.valid[:, -1] & (memory.scene_ids == batch.scene_ids)
            & (dt_us > 0) & (dt_us <= max_gap_us) & ~batch.reset)


def clear_invalid_rows(memory: MemoryState, keep: Tensor) -> MemoryState:
    """The memory with every row where ``keep`` (B,) is False emptied (zeros, invalid)."""
    keep_q = keep[:, None, None, None, None]
    return dataclasses.replace(
        memory,
        queries=torch.where(keep_q, memory.queries, torch.zeros_like(memory.queries)),
        logits=torch.where(keep_q[..., 0], memory.logits, torch.zeros_like(memory.logits)),
        valid=memory.valid & keep[:, None],
    )


def write_memory(memory: MemoryState, queries: Tensor, logits: Tensor,
                 batch: SceneBatch | CameraBatch) -> MemoryState:
    """The next cycle's memory: this cycle's q~ and logits (detached) shifted in as newest.

    Args:
        memory: this cycle's memory after ``clear_invalid_rows``.
        queries: (B, C, K, D) q~ the heads read.
        logits: (B, C, K) their score logits.
        batch: this cycle's inputs (scene, timestamp and pose of the new entry).
    """
    return MemoryState(
        queries=torch.cat([memory.queries[:, 1:], queries.detach()[:, None]], dim=1),
        logits=torch.cat([memory.logits[:, 1:], logits.detach()[:, None]], dim=1),
        valid=torch.cat([memory.valid[:, 1:], torch.ones_like(memory.valid[:, :1])], dim=1),
        scene_ids=batch.scene_ids.clone(),
        timestamps_us=batch.timestamps_us.clone(),
        lidar2global=batch.lidar2global.clone(),
    )


def valid_suffix_length(valid: Tensor) -> Tensor:
    """(B, Hm) bool -> (B,) int64 number of trailing valid cycles (most recent last)."""
    return valid.flip(-1).to(torch.int64).cumprod(dim=-1).sum(dim=-1)


@dataclass(frozen=True)
class MemoryReadout:
    """What a memory module gives the planner.

    Attributes:
        queries: (B, C, K, D) q~.
        history_weights: (B, Hm, C, K) sigma(s^) of each cached cycle read (zeros elsewhere).
    """

    queries: Tensor
    history_weights: Tensor


class NoMemory(nn.Module):
    """The base planner's memory: reads nothing, q~ = q."""

    def forward(self, queries: Tensor, memory: MemoryState, history_valid: Tensor
                ) -> MemoryReadout:
        return MemoryReadout(queries=queries, history_weights=torch.zeros_like(memory.logits))


class SelectiveMomentumMemory(nn.Module):
    """SMM (paper Eq. 2-6): gated cached queries and the current query through a Mamba block.

    Parameters: ``mamba`` (MambaBlock over D channels), ``norm`` (LayerNorm of the last Mamba
    output), ``alpha`` (scalar residual scale alpha_mem, initialised to cfg.memory_alpha_init).

    Only U[-1] is read, so the block runs with ``last_only`` (the gate, the scan output and
    out_proj for the last token alone; equal to ``mamba(tokens)[:, -1]`` up to rounding).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.mamba = MambaBlock(cfg.d_model, d_state=cfg.mamba.d_state, d_conv=cfg.mamba.d_conv,
                                expand=cfg.mamba.expand)
        self.norm = nn.LayerNorm(cfg.d_model)
        self.alpha = nn.Parameter(torch.tensor(float(cfg.memory_alpha_init)))

    def forward(self, queries: Tensor, memory: MemoryState, history_valid: Tensor
                ) -> MemoryReadout:
        """``queries`` (B, C, K, D) q; ``memory`` already cleared where ``history_valid`` (B,)
        is False. Returns q~ and sigma(s^) of the cycles read."""
        Hm = memory.valid.shape[1]
        if bool(history_valid.all()) and bool(memory.valid.all()):
            # Steady state: every row reads all Hm cycles, so no read mask, no row groups.
            weights = torch.sigmoid(memory.logits)  # (B, Hm, C, K)
            return MemoryReadout(queries=self._enhance(queries, weights, memory.queries, Hm),
                                 history_weights=weights)

        lengths = torch.where(history_valid, valid_suffix_length(memory.valid),
                              torch.zeros_like(history_valid, dtype=torch.int64))  # (B,)
        read = torch.arange(Hm, device=queries.device)[None] >= Hm - lengths[:, None]  # (B, Hm)
        weights = torch.sigmoid(memory.logits) * read[..., None, None]  # (B, Hm, C, K)
        if self.training and not bool(history_valid.any()):
            # Keep every parameter in the graph (DDP) even when no row has history; the select
            # discards the result (r_t = 0 everywhere), so it contributes zero gradient.
            enhanced = self._enhance(queries, weights, memory.queries, 1)
            q_tilde = torch.where(history_valid[:, None, None, None], enhanced, queries)
            return MemoryReadout(queries=q_tilde, history_weights=weights)
        # Rows grouped by how many cycles they read; r_t = 0 rows (length 0) are left as q bit
        # for bit, and neither the Mamba block nor the norm runs on them.
        q_tilde = queries
        for v in range(1, Hm + 1):
            rows = lengths == v
            if bool(rows.any()):
                index = rows.nonzero().squeeze(-1)  # (Bv,)
                enhanced = self._enhance(queries[index], weights[index], memory.queries[index], v)
                q_tilde = q_tilde.index_put((index,), enhanced)
        return MemoryReadout(queries=q_tilde, history_weights=weights)

    def _enhance(self, queries: Tensor, weights: Tensor, cached: Tensor, length: int) -> Tensor:
        """q + alpha_mem * LN(U[-1]) of [h_{t-length}, ..., h_{t-1}, q_t] per slot.

        ``queries`` (n, C, K, D) q, ``weights`` (n, Hm, C, K) sigma(s^), ``cached`` (n, Hm, C, K,
        D) q^; the last ``length`` cycles are read. Returns (n, C, K, D).
        """
        n, Hm, C, K, D = cached.shape
        history = weights[:, Hm - length:, ..., None] * cached[:, Hm - length:].detach()
        # Slot-major sequences straight from the cycle-major cache: (n, C, K, length + 1, D).
        tokens = torch.cat([history.permute(0, 2, 3, 1, 4), queries[:, :, :, None]], dim=3)
        last = self.mamba(tokens.reshape(n * C * K, length + 1, D), last_only=True)  # (nCK, D)
        return torch.addcmul(queries, self.alpha, self.norm(last).reshape(n, C, K, D))


class MomentumMemory(nn.Module):
    """MomAD-style momentum (paper Eq. 1): LSTM over score-weighted cached modes + attention.

    Parameters: ``encoder`` (the MLP on Q_prev), ``lstm`` (D -> D), ``attention`` (single head,
    W_Q, W_K, W_V and an output projection that starts at zero).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        D = cfg.d_model
        self.encoder = mlp(D, D, D)
        self.lstm = nn.LSTM(D, D, batch_first=True)
        self.attention = MaskedAttention(D, num_heads=1, dropout=cfg.dropout)
        nn.init.zeros_(self.attention.out.weight)
        nn.init.zeros_(self.attention.out.bias)

    def forward(self, queries: Tensor, memory: MemoryState, history_valid: Tensor
                ) -> MemoryReadout:
        """``queries`` (B, C, K, D) q; ``memory`` already cleared where ``history_valid`` (B,)
        is False. Returns q~ and sigma(S_prev) of the cycles read."""
        B, C, K, D = queries.shape
        Hm = memory.valid.shape[1]
        read = memory.valid & history_valid[:, None]  # (B, Hm)
        weights = torch.sigmoid(memory.logits) * read[..., None, None]  # (B, Hm, C, K)
        tokens = weights[..., None] * self.encoder(memory.queries.detach())  # (B, Hm, C, K, D)
        tokens = tokens.flip(1).reshape(B, Hm * C * K, D)  # newest cycle first
        token_mask = read.flip(1)[:, :, None].expand(B, Hm, C * K).reshape(B, Hm * C * K)
        history, _ = self.lstm(tokens)  # (B, Hm*C*K, D)
        attended = self.attention(queries.reshape(B, C * K, D), history, token_mask)
        enhanced = queries + attended.reshape(B, C, K, D)
        q_tilde = torch.where(history_valid[:, None, None, None], enhanced, queries)
        return MemoryReadout(queries=q_tilde, history_weights=weights)


def build_memory(cfg: ModelConfig) -> nn.Module:
    """The memory module named by ``cfg.memory``."""
    if cfg.memory == MemoryKind.NONE:
        return NoMemory()
    if cfg.memory == MemoryKind.SMM:
        return SelectiveMomentumMemory(cfg)
    if cfg.memory == MemoryKind.MOMENTUM:
        return MomentumMemory(cfg)
    raise ValueError(f"ModelConfig.memory: unknown kind {cfg.memory!r}")
