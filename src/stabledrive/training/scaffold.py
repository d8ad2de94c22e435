"""The Motion-Stage Training Scaffold (MSTS, paper Algorithm 1): training only, then retired.

The scaffold reads planner intermediates of one cycle -- the memory-enhanced queries q~, the
coarse increments dY^0, the detached cached queries q^ of the previous cycle and the history
flag r_t -- and returns refined increments and per-step phase logits. Ground truth never enters
it (it is used only by `stabledrive.training.losses.msts_loss`), and the planner never imports
it: its tensors live under the checkpoint's "scaffold" key and are dropped by `retire`.

Algorithm 1, step by step (dt = 0.5 s; x lateral, y forward; current lidar frame):

1. motion tokens gamma (8-d) per slot and step: cumulative xy, increment xy, y, x, forward
   velocity v = dy/dt and forward acceleration a = dv/dt (a_1 = 0), from the coarse plan;
2. a shared phase head f_p over [mean_ck q~, mean_ck gamma_h, e_h] gives p_h over the 4 phases
   (stationary, accelerating, cruising, decelerating), embedded as u_h = W_p p_h;
3. candidate horizon tokens z = Proj[W_q q~, W_m r sg(q^), W_gamma gamma_h, e_h, u_h];
4. one horizon Mamba over the T tokens of each of the C*K candidates (parameters shared, every
   candidate its own sequence, so no state is exchanged between candidates);
5. gated residual refinement r = alpha_h sigmoid(f_g(U)) * f_r(U) on the cumulative positions,
   with f_r zero-initialised (MSTS starts as the identity) and alpha_h a learned per-step scale;
   refined increments by differencing the refined positions.

Where the paper leaves a choice open: Proj is a linear layer followed by LayerNorm (it keeps the
Mamba input at unit scale whatever the metre-valued motion tokens are); f_p is a two-layer MLP;
W_q, W_m, W_gamma, W_p, f_g and f_r are linear; e_h is a learned (T, D) table; alpha_h starts at
1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stabledrive.config import ScaffoldConfig
from stabledrive.models.ssm import MambaBlock
from stabledrive.training.losses import command_branch, longitudinal_kinematics

__all__ = ["MOTION_TOKEN_SIZE", "MotionStageScaffold", "ScaffoldOutput", "motion_tokens"]

#: Channels of a motion token gamma: cumulative x, y; increment x, y; y; x; v; a.
MOTION_TOKEN_SIZE = 8


@dataclass(frozen=True)
class ScaffoldOutput:
    """What the scaffold returns for one cycle.

    Attributes:
        increments: (B, C', K, T, 2) float32 refined per-step displacements [m]; C' = C
            branches, or 1 (the command's) when the scaffold was given a command.
        positions: (B, C', K, T, 2) float32 refined cumulative positions [m].
        phase_logits: (B, T, P) float32 phase scores before softmax, P = 4 in
            `stabledrive.training.losses.MotionStage` order.
    """

    increments: Tensor
    positions: Tensor
    phase_logits: Tensor


def motion_tokens(increments: Tensor, step_s: float) -> Tensor:
    """Motion tokens gamma of a plan (Algorithm 1, step 1).

    Args:
        increments: (..., T, 2) per-step displacements [m] (x lateral, y forward).
        step_s: dt between steps [s].

    Returns:
        (..., T, 8) [cum x, cum y, dx, dy, cum y, cum x, v [m/s], a [m/s^2]].
    """
    positions = increments.cumsum(-2)  # (..., T, 2)
    _, velocity, acceleration = longitudinal_kinematics(increments, step_s)
    return torch.cat([positions, increments, positions[..., 1:2], positions[..., 0:1],
                      velocity[..., None], acceleration[..., None]], dim=-1)


class MotionStageScaffold(nn.Module):
    """MSTS (paper Algorithm 1); see the module docstring for the computation.

    Args:
        cfg: width D (= the planner's d_model), number of phases, horizon Mamba shape, dt.
        horizon_steps: T, the plan horizon (12).
    """

    def __init__(self, cfg: ScaffoldConfig, horizon_steps: int) -> None:
        super().__init__()
        if horizon_steps < 1:
            raise ValueError(f"MotionStageScaffold: horizon_steps must be >= 1, got "
                             f"{horizon_steps}")
        D = cfg.d_model
        self.cfg = cfg
        self.horizon_steps = horizon_steps
        self.horizon_embedding = nn.Parameter(torch.randn(horizon_steps, D) * 0.02)  # e_h
        self.phase_head = nn.Sequential(  # f_p
            nn.Linear(2 * D + MOTION_TOKEN_SIZE, D), nn.ReLU(), nn.Linear(D, cfg.num_phases))
        self.phase_embedding = nn.Linear(cfg.num_phases, D, bias=False)  # W_p
        self.query_projection = nn.Linear(D, D)  # W_q
        self.memory_projection = nn.Linear(D, D)  # W_m
        self.motion_projection = nn.Linear(MOTION_TOKEN_SIZE, D)  # W_gamma
        self.token_projection = nn.Sequential(nn.Linear(5 * D, D), nn.LayerNorm(D))  # Proj
        self.horizon_mamba = MambaBlock(D, d_state=cfg.mamba.d_state, d_conv=cfg.mamba.d_conv,
                                        expand=cfg.mamba.expand)  # Phi_hor
        self.gate = nn.Linear(D, 2)  # f_g
        self.residual = nn.Linear(D, 2)  # f_r, zero-initialised: identity refinement at start
        nn.init.zeros_(self.residual.weight)
        nn.init.zeros_(self.residual.bias)
        self.horizon_scale = nn.Parameter(torch.ones(horizon_steps))  # alpha_h

    def forward(self, queries: Tensor, increments: Tensor, previous_queries: Tensor,
                history_valid: Tensor, command: Tensor | None = None) -> ScaffoldOutput:
        """Refine the coarse plan of one cycle.

        Args:
            queries: (B, C, K, D) memory-enhanced plan queries q~ (``PlanOutput.queries``).
            increments: (B, C, K, T, 2) coarse increments dY^0 [m] (``PlanOutput.increments``).
            previous_queries: (B, C, K, D) cached queries q^ of the previous cycle
                (``PlanOutput.previous_queries``); detached here, and zeroed where r_t = 0.
            history_valid: (B,) bool r_t (``PlanOutput.history_valid``).
            command: (B, C) float one-hot, or None. Given, only that command's branch is
                refined (what the training loss reads; the phase context still pools every
                branch): candidates are independent sequences, so the branch equals the same
                slice of the full refinement up to GEMM rounding, at 1 / C of the cost.

        Returns:
            The refined plan and the phase logits; the plan has C' = C branches, or C' = 1
            (the command's) when ``command`` is given.
        """
        B, C, K, D = queries.shape
        T = self.horizon_steps
        if increments.shape != (B, C, K, T, 2):
            raise ValueError(f"increments: expected shape (B, C, K, T, 2) = {(B, C, K, T, 2)}, "
                             f"got {tuple(increments.shape)}")
        if previous_queries.shape != queries.shape:
            raise ValueError(f"previous_queries: expected shape (B, C, K, D) = "
                             f"{tuple(queries.shape)}, got {tuple(previous_queries.shape)}")
        if history_valid.shape != (B,):
            raise ValueError(f"history_valid: expected shape (B,) = ({B},), got "
                             f"{tuple(history_valid.shape)}")
        gamma = motion_tokens(increments, self.cfg.step_s)  # (B, C, K, T, 8)
        embedding = self.horizon_embedding  # (T, D)

        # Step 2: one stage context per row and step, shared by all candidates.
        mean_query = queries.mean(dim=(1, 2))  # (B, D)
        mean_gamma = gamma.mean(dim=(1, 2))  # (B, T, 8)
        phase_input = torch.cat([mean_query[:, None].expand(B, T, D), mean_gamma,
                                 embedding[None].expand(B, T, D)], dim=-1)  # (B, T, 2D + 8)
        phase_logits = self.phase_head(phase_input)  # (B, T, P)
        phase = self.phase_embedding(phase_logits.softmax(-1))  # (B, T, D)

        # Step 3: candidate-specific horizon tokens; the cache enters only where r_t = 1.
        cached = previous_queries.detach() * history_valid.to(queries.dtype)[:, None, None, None]
        if command is not None:  # the command's branch alone: (B, 1, K, ...)
            if command.shape != (B, C):
                raise ValueError(f"command: expected shape (B, C) = {(B, C)}, got "
                                 f"{tuple(command.shape)}")
            queries, increments, cached, gamma = (command_branch(t, command)[:, None]
                                                  for t in (queries, increments, cached, gamma))
            C = 1
        tokens = torch.cat([
            self.query_projection(queries)[:, :, :, None].expand(B, C, K, T, D),
            self.memory_projection(cached)[:, :, :, None].expand(B, C, K, T, D),
            self.motion_projection(gamma),
            embedding.expand(B, C, K, T, D),
            phase[:, None, None].expand(B, C, K, T, D),
        ], dim=-1)  # (B, C, K, T, 5D), C = 1 with a command
        tokens = self.token_projection(tokens)  # (B, C, K, T, D)

        # Step 4: every candidate is its own sequence of T tokens.
        hidden = self.horizon_mamba(tokens.reshape(B * C * K, T, D)).reshape(B, C, K, T, D)

        # Step 5: gated residual on the cumulative positions, then back to increments.
        scale = self.horizon_scale[:, None]  # (T, 1)
        offset = scale * torch.sigmoid(self.gate(hidden)) * self.residual(hidden)  # (B,C,K,T,2)
        positions = increments.cumsum(-2) + offset
        # dY^ref_h = y^ref_h - y^ref_{h-1} = dY^0_h + r_h - r_{h-1}: written this way the
        # zero-initialised refinement returns the coarse increments bit for bit.
        start = torch.zeros_like(offset[..., :1, :])
        refined = increments + torch.diff(offset, dim=-2, prepend=start)
        return ScaffoldOutput(increments=refined, positions=positions, phase_logits=phase_logits)
