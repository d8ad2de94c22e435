"""The selective scan from a zero state with a hand-written backward pass.

`sequential_scan_from_zero` computes what `stabledrive.models.ssm`'s per-step recurrence
(`_sequential_scan` with no initial state, every output) computes, with the same operations in
the same order, and returns the same tensors bit for bit; its gradients are bit-for-bit those
autograd derives from that recurrence on CPU (tests/models/test_ssm_grad.py compares both).
Why a hand-written backward: autograd's graph of the 12-step horizon scan (MSTS, training only)
runs every step through its own nodes, forms each step's outer product grad_y C^T with a batched
matmul of inner size 1, scatters every step's gradients into fresh zero tensors of the whole
sequence and adds them up, multiplies two saved tensors by addcmul's value 1, and differentiates
every sequence although the MSTS loss reads one mode in K (the winner: the gradient of the others
is exactly zero). The backward here runs only the rows that got a gradient (the others get
exact zeros), forms the outer product as a product (the same rounding: one multiply per
element), applies each elementwise product and sum to every step at once (the same operation
per element and per step, in the layout autograd had), and leaves only the state gradient's
recurrence a loop over steps. At MSTS's shapes on mini-cpu (48 sequences, 8 of them with a
gradient, E = 128, N = 16, L = 12) the scan's forward and backward took 8.2 ms of CPU time
instead of 17.1 ms (one thread, a loaded 2-core AMD EPYC, minimum of 40); the training step's
figures are in docs/results.md "MSTS step cost".

Bit for bit, with one exception: a gradient entry that is exactly zero may be +0 here where
autograd gave -0 (the skipped rows' zeros are +0). Zeros of either sign add and multiply alike
into every other value, so no loss, gradient norm or updated weight differs.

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
    (L - 1, B, E, N).

    The operations of `stabledrive.models.ssm`'s `_sequential_scan`, each applied to every
    step at once where no step waits for another (the drives, the decays, the outputs): an
    elementwise product or exponential, or a batched matmul per row and step, rounds alike
    for one step or for all.
    """
    length = delta.shape[-1]
    # delta_t u_t B_t of every step: (L, B, E, 1) * (L, B, 1, N) -> (L, B, E, N). The operands
    # step-major and contiguous, so is the product: each step's (B, E, N) state is laid out as
    # bmm got it. (No empty buffer: deterministic mode would fill it first.)
    states = (_steps(delta_u)[..., None] * _steps(B)[:, :, None, :]).contiguous()  # no copy
    decays = (_steps(delta)[1:, :, :, None] * A).exp_()  # (L - 1, B, E, N)
    for step in range(1, length):  # x_1 = drive_1: the zero start's decayed term vanishes
        torch.addcmul(states[step], decays[step - 1], states[step - 1], out=states[step])
    outputs = states @ C.permute(2, 0, 1)[..., None]  # (L, B, E, N) @ (L, B, N, 1)
    return outputs.squeeze(-1).permute(1, 2, 0).contiguous(), states, decays


def _steps(values: Tensor) -> Tensor:
    """(B, X, L) per-step values -> (L, B, X), contiguous (a small copy)."""
    return values.permute(2, 0, 1).contiguous()


def _sum(products: Tensor, dim: int) -> Tensor:
    """Per-step gradients (L, R, X, Y) summed over ``dim`` (2 or 3) -> (R, *, L).

    The products are made contiguous first: a product comes out in the layout of its operands
    (a transposed B, an L-major delta), and a sum may group, and so round, by layout; each step's
    product autograd formed was a contiguous (R, E, N) tensor.
    """
    return products.contiguous().sum(dim).permute(1, 2, 0)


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
        if compact:  # index_select copies whole rows: 4x faster here than t[rows]
            delta, delta_u, B, C, grad = (t.index_select(0, rows)
                                          for t in (delta, delta_u, B, C, grad))
            states, decays = states.index_select(1, rows), decays.index_select(1, rows)
        grad_y = _steps(grad)[..., None]  # (L, R, E, 1)
        # g_x_t = grad_y_t C_t^T + g_x_{t+1} d_{t+1}, from the last step back. The outer product
        # is a product per element, what bmm with inner size 1 rounds to.
        grad_states = grad_y * _steps(C)[:, :, None, :]  # (L, R, E, N)
        for step in range(length - 2, -1, -1):
            grad_states[step].add_(grad_states[step + 1] * decays[step])
        grad_exponents = grad_states[1:] * states[:-1] * decays  # (L - 1, R, E, N)
        # Each step's slice is added onto zeros, as autograd adds the zero-padded gradients of
        # the steps' slices: the same values, a -0 included (it becomes +0).
        zeros = [torch.zeros((len(rows), *t.shape[1:]), dtype=t.dtype, device=t.device)
                 for t in (delta, delta_u, B, C)]
        grad_delta, grad_delta_u, grad_B, grad_C = zeros  # (R, E, L) x 2, (R, N, L) x 2
        grad_delta[:, :, 1:].add_(_sum(grad_exponents * A, 3))
        grad_delta_u.add_(_sum(grad_states * _steps(B)[:, :, None, :], 3))
        grad_B.add_(_sum(grad_states * _steps(delta_u)[..., None], 2))
        grad_C.add_((states.transpose(2, 3) @ grad_y).squeeze(-1).permute(1, 2, 0))
        # g_A: per step a sum over all B rows, zeros included, of a contiguous (B, E, N) product
        # as autograd's (a sum over fewer rows may group, and so round, otherwise); then over
        # the steps from the last one back. The inactive rows of the one buffer stay zero.
        products = grad_exponents * _steps(delta)[1:, :, :, None]  # (L - 1, R, E, N)
        row_product = (torch.zeros((batch, *products.shape[2:]), dtype=A.dtype,
                                   device=A.device) if compact else None)  # (B, E, N)
        grad_A: Tensor | None = None
        for step in range(length - 2, -1, -1):
            if row_product is None:
                product = products[step].contiguous()
            else:
                product = row_product.index_copy_(0, rows, products[step])
            part = product.sum(0)  # (E, N)
            grad_A = part if grad_A is None else grad_A + part
        if compact:
            grad_delta, grad_delta_u, grad_B, grad_C = (
                torch.zeros((batch, *t.shape[1:]), dtype=t.dtype, device=t.device)
                .index_copy_(0, rows, t) for t in (grad_delta, grad_delta_u, grad_B, grad_C))
        # With one step, delta and A took no part (no decay): no gradient, as autograd gives.
        return (grad_delta if length > 1 else None, grad_delta_u, grad_A, grad_B, grad_C)
