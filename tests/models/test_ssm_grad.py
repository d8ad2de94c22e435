"""The zero-start scan's hand-written backward equals autograd's on the plain recurrence, bit for
bit: its values, every gradient, and a Mamba block's parameter gradients (what keeps seeded MSTS
training runs, and the pinned reproduce tables, unchanged)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from stabledrive.models import ssm
from stabledrive.models.ssm import MambaBlock
from stabledrive.models.ssm_grad import sequential_scan_from_zero


def _recurrence(delta, delta_u, A, B, C):
    """The per-step recurrence from a zero state, every output, differentiated by autograd:
    the operations `ssm`'s plain scan runs (drive, decay, addcmul, bmm per step)."""
    outputs, state = [], None
    for step in range(delta.shape[-1]):
        drive = delta_u[:, :, step, None] * B[:, None, :, step]
        if state is None:
            state = drive
        else:
            state = torch.addcmul(drive, torch.exp(delta[:, :, step, None] * A), state)
        outputs.append(state @ C[:, :, step, None])
    return torch.cat(outputs, dim=-1)


def _leaves(batch: int, d_inner: int, length: int, d_state: int, seed: int,
            dtype: torch.dtype) -> list[torch.Tensor]:
    """u (B, E, L); dt, b, c in the block's token-major layout (B, L, *); A_log (E, N)."""
    gen = torch.Generator().manual_seed(seed)

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=dtype)

    a_log = (torch.log(torch.arange(1, d_state + 1, dtype=dtype)).repeat(d_inner, 1)
             + 0.1 * randn(d_inner, d_state))
    tensors = (randn(batch, d_inner, length), randn(batch, length, d_inner), a_log,
               randn(batch, length, 2 * d_state))
    return [t.requires_grad_() for t in tensors]


def _scan_and_grads(scan, leaves, grad_output):
    """The scan's output and the gradients of <output, grad_output> for every leaf, with the
    scan's inputs built as `MambaBlock` builds them (transposed views, an L-major delta)."""
    u, dt, a_log, bc = leaves
    delta = F.softplus(dt.transpose(1, 2) - 2.0)  # (B, E, L), L-major
    b, c = bc.split([a_log.shape[1]] * 2, dim=-1)
    output = scan(delta, delta * u, -torch.exp(a_log), b.transpose(1, 2), c.transpose(1, 2))
    grads = torch.autograd.grad((output * grad_output).sum(), leaves, allow_unused=True)
    return output.detach(), grads


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("active_rows", [None, 8, 1, 0])
def test_scan_and_its_gradients_equal_autograd_bit_for_bit(dtype, active_rows):
    """48 sequences as MSTS's (8 rows x 6 modes, E = 128, N = 16, L = 12); the output gradient
    reaches all rows, or only some (the loss reads the winning mode only), or none."""
    batch, length = 48, 12
    leaves = _leaves(batch, 128, length, 16, seed=3, dtype=dtype)
    grad_output = torch.randn(batch, 128, length, generator=torch.Generator().manual_seed(4),
                              dtype=dtype)
    if active_rows is not None:
        keep = torch.zeros(batch, dtype=dtype)
        keep[torch.randperm(batch, generator=torch.Generator().manual_seed(5))[:active_rows]] = 1
        grad_output = grad_output * keep[:, None, None]
    expected, expected_grads = _scan_and_grads(_recurrence, leaves, grad_output)
    output, grads = _scan_and_grads(sequential_scan_from_zero, leaves, grad_output)
    assert torch.equal(output, expected)
    for name, grad, expected_grad in zip(("u", "dt", "A_log", "b and c"), grads, expected_grads):
        assert torch.equal(grad, expected_grad), (
            f"{name}: max difference {(grad - expected_grad).abs().max().item():.3g}")


@pytest.mark.parametrize("length", [1, 2, 5])
def test_short_sequences_equal_autograd(length):
    """One step has no decay: delta and A get no gradient from the scan."""
    leaves = _leaves(6, 8, length, 4, seed=length, dtype=torch.float32)
    grad_output = torch.randn(6, 8, length, generator=torch.Generator().manual_seed(0))
    expected, expected_grads = _scan_and_grads(_recurrence, leaves, grad_output)
    output, grads = _scan_and_grads(sequential_scan_from_zero, leaves, grad_output)
    assert torch.equal(output, expected)
    for grad, expected_grad in zip(grads, expected_grads):
        assert (grad is None) == (expected_grad is None)
        assert grad is None or torch.equal(grad, expected_grad)


def test_scan_gradcheck():
    leaves = _leaves(3, 4, 5, 3, seed=1, dtype=torch.float64)

    def scan(u, dt, a_log, bc):
        delta = F.softplus(dt.transpose(1, 2))
        b, c = bc.split([3, 3], dim=-1)
        return sequential_scan_from_zero(delta, delta * u, -torch.exp(a_log), b.transpose(1, 2),
                                         c.transpose(1, 2))

    assert torch.autograd.gradcheck(scan, tuple(leaves))


def test_block_parameter_gradients_equal_the_plain_scan(monkeypatch):
    """The horizon block of MSTS (48 sequences of 12 tokens, D = 64), gradient on a few
    sequences only: every parameter's gradient is the plain recurrence's, bit for bit."""
    torch.manual_seed(0)
    block = MambaBlock(64, d_state=16, d_conv=4, expand=2)
    tokens = torch.randn(48, 12, 64, requires_grad=True)
    weight = torch.zeros(48, 1, 1)
    weight[::6] = 1.0  # the loss reads one candidate in six

    def gradients():
        block.zero_grad(set_to_none=True)
        tokens.grad = None
        (block(tokens) * weight).square().sum().backward()
        grads = [tokens.grad] + [p.grad for p in block.parameters()]
        assert all(g is not None for g in grads)
        return [g.clone() for g in grads if g is not None]

    fast = gradients()
    monkeypatch.setattr(ssm, "sequential_scan_from_zero", _recurrence)
    plain = gradients()
    names = ["tokens"] + [name for name, _ in block.named_parameters()]
    for name, fast_grad, plain_grad in zip(names, fast, plain):
        assert torch.equal(fast_grad, plain_grad), name
