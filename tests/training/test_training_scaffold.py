"""The MSTS scaffold (paper Algorithm 1): identity start, information flow, no GT input."""

from __future__ import annotations

import inspect

import pytest
import torch

from stabledrive.config import MambaConfig, ScaffoldConfig
from stabledrive.models.ssm import MambaBlock
from stabledrive.training.scaffold import MotionStageScaffold, motion_tokens

B, C, K, T, D = 2, 3, 6, 12, 32
CFG = ScaffoldConfig(d_model=D, mamba=MambaConfig(d_state=8))


def inputs(seed: int = 0) -> tuple[torch.Tensor, ...]:
    generator = torch.Generator().manual_seed(seed)
    return (torch.randn(B, C, K, D, generator=generator),
            torch.randn(B, C, K, T, 2, generator=generator),
            torch.randn(B, C, K, D, generator=generator),
            torch.tensor([True, False]))


def trained_scaffold() -> MotionStageScaffold:
    """A scaffold whose refinement is no longer zero (as after some training)."""
    torch.manual_seed(0)
    scaffold = MotionStageScaffold(CFG, T)
    torch.nn.init.normal_(scaffold.residual.weight, std=0.5)
    return scaffold


def test_motion_tokens_layout() -> None:
    increments = torch.tensor([[0.1, 1.0], [0.2, 2.0], [0.0, 2.0]])
    gamma = motion_tokens(increments, 0.5)
    assert gamma.shape == (3, 8)
    assert torch.allclose(gamma[:, 0:2], increments.cumsum(0))
    assert torch.allclose(gamma[:, 2:4], increments)
    assert torch.allclose(gamma[:, 4], increments.cumsum(0)[:, 1])
    assert torch.allclose(gamma[:, 5], increments.cumsum(0)[:, 0])
    assert torch.allclose(gamma[:, 6], torch.tensor([2.0, 4.0, 4.0]))
    assert torch.allclose(gamma[:, 7], torch.tensor([0.0, 4.0, 0.0]))


def test_starts_as_the_identity_refinement() -> None:
    torch.manual_seed(0)
    scaffold = MotionStageScaffold(CFG, T)
    queries, increments, previous, valid = inputs()
    out = scaffold(queries, increments, previous, valid)
    assert torch.equal(out.increments, increments)
    assert torch.allclose(out.positions, increments.cumsum(-2))
    assert out.phase_logits.shape == (B, T, 4)
    assert isinstance(scaffold.horizon_mamba, MambaBlock)
    assert scaffold.horizon_scale.shape == (T,) and scaffold.horizon_scale.requires_grad


def test_refinement_gradient_reaches_the_planner_intermediates() -> None:
    scaffold = trained_scaffold()
    queries, increments, previous, valid = inputs()
    queries.requires_grad_(True)
    increments.requires_grad_(True)
    previous.requires_grad_(True)
    out = scaffold(queries, increments, previous, valid)
    (out.positions.square().sum() + out.phase_logits.sum()).backward()
    assert queries.grad.abs().sum() > 0 and increments.grad.abs().sum() > 0
    assert previous.grad is None  # the cache is detached: sg(q^)


def test_refined_positions_difference_to_refined_increments() -> None:
    scaffold = trained_scaffold()
    out = scaffold(*inputs())
    assert torch.allclose(out.increments.cumsum(-2), out.positions, atol=1e-5)


def test_cache_enters_only_with_valid_history_and_only_its_own_candidate() -> None:
    scaffold = trained_scaffold()
    queries, increments, previous, valid = inputs()
    base = scaffold(queries, increments, previous, valid)
    changed = previous.clone()
    changed[1] += 10.0  # row 1 has r_t = 0: its cache must be ignored
    assert torch.equal(scaffold(queries, increments, changed, valid).increments, base.increments)
    changed = previous.clone()
    changed[0, 1, 2] += 10.0  # row 0, candidate (c=1, k=2): only that candidate may move
    moved = scaffold(queries, increments, changed, valid)
    difference = (moved.increments - base.increments).abs().sum(dim=(-1, -2))  # (B, C, K)
    assert difference[0, 1, 2] > 0
    difference[0, 1, 2] = 0
    assert difference.sum() == 0
    assert torch.equal(moved.phase_logits, base.phase_logits)  # the cache is no phase input


def test_horizon_is_causal() -> None:
    scaffold = trained_scaffold()
    queries, increments, previous, valid = inputs()
    base = scaffold(queries, increments, previous, valid)
    changed = increments.clone()
    changed[..., 8:, :] += 1.0
    moved = scaffold(queries, changed, previous, valid)
    assert torch.equal(moved.positions[..., :8, :], base.positions[..., :8, :])
    assert not torch.equal(moved.positions[..., 8:, :], base.positions[..., 8:, :])


def test_takes_no_ground_truth_and_checks_shapes() -> None:
    parameters = set(inspect.signature(MotionStageScaffold.forward).parameters)
    # The command is the planner's navigation input (given at inference too), not a target.
    assert parameters == {"self", "queries", "increments", "previous_queries", "history_valid",
                          "command"}
    scaffold = MotionStageScaffold(CFG, T)
    queries, increments, previous, valid = inputs()
    with pytest.raises(ValueError, match="increments"):
        scaffold(queries, increments[..., :5, :], previous, valid)
    with pytest.raises(ValueError, match="history_valid"):
        scaffold(queries, increments, previous, valid[:1])
    with pytest.raises(ValueError, match="command"):
        scaffold(queries, increments, previous, valid, torch.ones(B, C + 1))


def test_command_branch_alone_is_that_branch_of_the_full_refinement() -> None:
    scaffold = trained_scaffold()
    queries, increments, previous, valid = inputs()
    command = torch.nn.functional.one_hot(torch.tensor([2, 0]), C).float()
    full = scaffold(queries, increments, previous, valid)
    branch = scaffold(queries, increments, previous, valid, command)
    rows = torch.arange(B)
    assert branch.increments.shape == (B, 1, K, T, 2)
    assert torch.equal(branch.phase_logits, full.phase_logits)  # pooled over every branch
    assert not torch.allclose(full.increments[rows, 2 - 2 * rows], full.increments[rows, 1])
    # Other GEMM shapes: equal to rounding (tests/conftest.py).
    torch.testing.assert_close(branch.increments[:, 0], full.increments[rows, 2 - 2 * rows],
                               rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(branch.positions[:, 0], full.positions[rows, 2 - 2 * rows],
                               rtol=1e-6, atol=1e-6)
