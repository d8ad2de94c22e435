"""The selective scan from a zero state with a hand-written backward pass.

`sequential_scan_from_zero` computes what `stabledrive.models.ssm`'s per-step recurrence
(`_sequential_scan` with no initial state, every output) computes, with the same operations in
the same order, and returns the same tensors bit for bit; its gradients are bit-for-bit those
autograd derives from that recurrence on CPU (tests/models/test_ssm_grad.py compares both).
Why a hand-written backward: autograd's graph of the 12-step horizon scan (MSTS, training only)
forms each step's outer product grad_y C^T with a batched matmul of inner size 1, scatters every
step's gradients into fresh zero tensors of the whole sequence and adds them up, and multiplies
two saved tensors by addcmul's value 1; the backward here forms the outer product as a product
(the same rounding: one multiply per element), writes each step into one buffer and skips the
multiplications by one. Per MSTS training step at mini-cpu sizes (48 sequences, E = 128,
N = 16, L = 12) the scan's forward and backward took about a quarter less CPU time
(benchmarks/bench_msts.py, docs/results.md "MSTS step cost").

Dimensions as in `stabledrive.models.ssm`: B rows, E inner channels, N state size, L steps.

The gradient formulas, for step t (x_t the state, d_t = exp(delta_t A) the decay):
    x_t = delta_t u_t B_t + d_t * x_{t-1} (x_0 = delta_0 u_0 B_0),   y_t = <x_t, C_t>;
    g_x_t = grad_y_t C_t + g_x_{t+1} * d_{t+1},   g_C_t = x_t^T grad_y_t,
    g_(delta u)_t = <g_x_t, B_t>,   g_B_t = sum_e g_x_t (delta u)_t,
    g_delta_t = <g_x_t * x_{t-1} * d_t, A>,   g_A = sum_t sum_b g_x_t * x_{t-1} * d_t delta_t,
the sum over t taken from the last step back, as autograd's engine accumulates it.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["sequential_scan_from_zero"]


def sequential_scan_from_zero(delta: Tensor, delta_u: Tensor, A: Tensor, B: Tensor,
                              C: Tensor) -> Tensor:
    """Outputs <x_t, C_t> of the recurrence from a zero state, every step; differentiable.

    Args:
        delta: (B, E, L) step sizes after bias and softplus, in the state dtype.
        delta_u: (B, E, L) their product with the input u.
        A: (E, N) state matrix diagonal.
        B: (B, N, L) input projection per step.
        C: (B, N, L) output projection per step.

    Returns:
        (B, E, L) the outputs before skip and gate, contiguous.
    """
    output = _ZeroStartScan.apply(delta, delta_u, A, B, C)
    assert isinstance(output, Tensor)
    return output


def _forward_states(delta: Tensor, delta_u: Tensor, A: Tensor, B: Tensor, C: Tensor
                    ) -> tuple[Tensor, Tensor, Tensor]:
    """The recurrence: outputs (B, E, L), states x_1..x_L (L, B, E, N) and decays d_2..d_L
    (L - 1, B, E, N). The operations of `stabledrive.models.ssm`'s `_sequential_scan`, one for
    one, each step written into its slot of the two buffers."""
    batch, d_inner, length = delta.shape
    states = delta.new_empty((length, batch, d_inner, A.shape[1]))
    decays = delta.new_empty((max(length - 1, 0), batch, d_inner, A.shape[1]))
    outputs = []
    for step in range(length):
        drive = delta_u[:, :, step, None] * B[:, None, :, step]  # (B, E, N)
        if step == 0:
            states[0] = drive  # zero start: the decayed term vanishes
        else:
            decay = torch.mul(delta[:, :, step, None], A, out=decays[step - 1]).exp_()
            torch.addcmul(drive, decay, states[step - 1], out=states[step])
        outputs.append(states[step] @ C[:, :, step, None])  # (B, E, N) @ (B, N, 1) -> (B, E, 1)
    return torch.cat(outputs, dim=-1), states, decays


class _ZeroStartScan(torch.autograd.Function):
    """`sequential_scan_from_zero` as an autograd function (module docstring)."""

    @staticmethod
    def forward(ctx: Any, delta: Tensor, delta_u: Tensor, A: Tensor, B: Tensor,
                C: Tensor) -> Tensor:
        output, states, decays = _forward_states(delta, delta_u, A, B, C)
        ctx.save_for_backward(delta, delta_u, A, B, C, states, decays)
        return output

    @staticmethod
    def backward(ctx: Any, grad: Tensor
                 ) -> tuple[Tensor | None, Tensor, Tensor | None, Tensor, Tensor]:
        delta, delta_u, A, B, C, states, decays = ctx.saved_tensors
        batch, length = delta.shape[0], delta.shape[-1]
        # Rows whose outputs got no gradient get none (exact zeros): only the others run.
        rows = grad.reshape(batch, -1).ne(0).any(1).nonzero().squeeze(1)  # (R,)
        compact = rows.numel() < batch
        if compact:
            delta, delta_u, B, C, grad = (t[rows] for t in (delta, delta_u, B, C, grad))
            states, decays = states[:, rows], decays[:, rows]
        # Each step's slice is added onto zeros, as autograd adds the zero-padded gradients of
        # the steps' slices: the same values, a -0 included (it becomes +0).
        grad_delta = torch.zeros(delta.shape, dtype=delta.dtype, device=delta.device)
        grad_delta_u = torch.zeros(delta_u.shape, dtype=delta_u.dtype, device=delta_u.device)
        grad_B = torch.zeros(B.shape, dtype=B.dtype, device=B.device)  # (R, N, L)
        grad_C = torch.zeros(C.shape, dtype=C.dtype, device=C.device)  # (R, N, L)
        grad_A: Tensor | None = None
        # g_A sums over all B rows, zeros included: a reduction over fewer rows may round
        # otherwise (it groups them differently).
        product = (torch.zeros((batch, *states.shape[2:]), dtype=A.dtype, device=A.device)
                   if compact else None)  # (B, E, N)
        carried: Tensor | None = None  # g_x_{t+1} * d_{t+1}
        for step in range(length - 1, -1, -1):
            grad_y = grad.narrow(-1, step, 1)  # (R, E, 1)
            # grad_y C_t^T: a product per element, what bmm with inner size 1 rounds to.
            grad_state = grad_y * C[:, :, step, None].transpose(1, 2)  # (R, E, N)
            if carried is not None:
                grad_state = grad_state + carried
            grad_C[:, :, step, None].add_(states[step].transpose(1, 2).bmm(grad_y))  # (R,N,1)
            if step > 0:
                decay = decays[step - 1]
                grad_exponent = grad_state * states[step - 1] * decay  # (R, E, N)
                grad_delta[:, :, step, None].add_((grad_exponent * A).sum(2, keepdim=True))
                part = grad_exponent * delta[:, :, step, None]  # (R, E, N)
                if product is not None:
                    part = product.index_copy_(0, rows, part)
                part = part.sum(0, keepdim=True).view(A.shape)  # (E, N)
                grad_A = part if grad_A is None else grad_A + part
                carried = grad_state * decay
            grad_delta_u[:, :, step, None].add_(
                (grad_state * B[:, None, :, step]).sum(2, keepdim=True))
            grad_B[:, :, step].add_(
                (grad_state * delta_u[:, :, step, None]).sum(1, keepdim=True).squeeze(1))
        if compact:
            grad_delta, grad_delta_u, grad_B, grad_C = (
                torch.zeros((batch, *t.shape[1:]), dtype=t.dtype, device=t.device)
                .index_copy_(0, rows, t) for t in (grad_delta, grad_delta_u, grad_B, grad_C))
        # With one step, delta and A took no part (no decay): no gradient, as autograd gives.
        return (grad_delta if length > 1 else None, grad_delta_u, grad_A, grad_B, grad_C)
