"""Losses of the base planning objective and of MSTS, on hand-built tensors."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from stabledrive.config import LossConfig
from stabledrive.training.losses import (MotionStage, base_loss, focal_loss,
                                         longitudinal_kinematics, masked_l1,
                                         motion_stage_labels, msts_loss, plan_losses,
                                         winner_modes)
from stabledrive.types import PlanOutput, Targets

B, C, K, T, A, M, D = 3, 3, 4, 12, 2, 2, 8
CFG = LossConfig()


def make_targets(generator: torch.Generator) -> Targets:
    increments = torch.randn(B, T, 2, generator=generator)
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, 7:] = False  # a row near the scene end
    increments[1, 7:] = 0.0
    command = torch.zeros(B, C)
    command[torch.arange(B), torch.tensor([2, 0, 1])] = 1.0
    agent_mask = torch.ones(B, A, T, dtype=torch.bool)
    agent_mask[:, 1] = False  # a padded agent
    return Targets(ego_future_xy=increments.cumsum(1), ego_future_increments=increments,
                   ego_future_mask=mask, command=command,
                   agent_future_xy=torch.randn(B, A, T, 2, generator=generator),
                   agent_future_mask=agent_mask)


def make_output(generator: torch.Generator, increments: torch.Tensor | None = None) -> PlanOutput:
    if increments is None:
        increments = torch.randn(B, C, K, T, 2, generator=generator)
    return PlanOutput(
        increments=increments, positions=increments.cumsum(-2),
        logits=torch.randn(B, C, K, generator=generator),
        selected=torch.zeros(B, T, 2), selected_mode=torch.zeros(B, dtype=torch.int64),
        agent_increments=torch.randn(B, A, M, T, 2, generator=generator),
        agent_logits=torch.randn(B, A, M, generator=generator),
        queries=torch.randn(B, C, K, D, generator=generator),
        previous_queries=torch.zeros(B, C, K, D), history_valid=torch.zeros(B, dtype=torch.bool),
        history_weights=torch.zeros(B, 1, C, K))


AGENT_XY = torch.zeros(B, A, 2)
AGENT_MASK = torch.tensor([[True, False]] * B)


def test_motion_stage_labels_follow_the_thresholds() -> None:
    # Forward increments per 0.5 s step -> v = 2 dy, a = 2 dv.
    dy = torch.tensor([0.0, 0.1, 1.0, 1.0, 2.0, 0.5, 0.5, 0.7, 0.8, 0.5, 0.2, 0.0])
    increments = torch.stack([torch.zeros(T), dy], dim=-1)[None]  # (1, T, 2)
    _, v, a = longitudinal_kinematics(increments, 0.5)
    assert torch.allclose(v[0], 2 * dy)
    assert a[0, 0] == 0 and torch.allclose(a[0, 1:], 2 * (v[0, 1:] - v[0, :-1]))
    S, Ac, Cr, De = (int(s) for s in MotionStage)
    # v:  0  .2  2   2   4   1   1  1.4 1.6  1  .4  0
    # a:  0  .8 7.2  0   8  -6   0  .8  .4 -1.2 -1.2 -.8
    expected = [S, S, Ac, Cr, Ac, De, Cr, Ac, Cr, De, S, S]
    assert motion_stage_labels(increments, CFG)[0].tolist() == expected


def test_focal_loss_matches_the_formula_and_ignores_invalid_rows() -> None:
    logits = torch.tensor([[2.0, -1.0], [0.3, 0.1], [5.0, 5.0]])
    positive = torch.tensor([0, 1, 0])
    valid = torch.tensor([True, True, False])
    expected = 0.0
    for row in range(2):
        for mode in range(2):
            p = 1 / (1 + math.exp(-logits[row, mode].item()))
            if mode == positive[row]:
                expected += -0.25 * (1 - p) ** 2 * math.log(p)
            else:
                expected += -0.75 * p ** 2 * math.log(1 - p)
    got = focal_loss(logits, positive, valid, gamma=2.0, alpha=0.25)
    assert got.item() == pytest.approx(expected / 2, rel=1e-5)


def test_masked_l1_ignores_masked_elements_and_empty_masks() -> None:
    prediction, target = torch.tensor([[1.0, 5.0]]), torch.tensor([[0.0, -100.0]])
    assert masked_l1(prediction, target, torch.tensor([[True, False]])).item() == 1.0
    assert masked_l1(prediction, target, torch.zeros(1, 2, dtype=torch.bool)).item() == 0.0


def test_winner_is_chosen_on_valid_steps_only() -> None:
    target = torch.zeros(1, T, 2)
    mask = torch.zeros(1, T, dtype=torch.bool)
    mask[0, :4] = True
    positions = torch.zeros(1, 2, T, 2)
    positions[0, 0, :4] = 1.0  # mode 0 is off on the valid steps
    positions[0, 1, 4:] = 100.0  # mode 1 is exact on them, far off only where invalid
    assert winner_modes(positions, target, mask).tolist() == [1]


def test_plan_loss_is_zero_for_an_exact_winner_and_uses_the_command_branch_only() -> None:
    generator = torch.Generator().manual_seed(0)
    targets = make_targets(generator)
    increments = torch.randn(B, C, K, T, 2, generator=generator) * 5
    branch = targets.command.argmax(-1)
    for row in range(B):
        increments[row, branch[row], 2] = targets.ego_future_increments[row]
    increments[1, branch[1], 2, 7:] = 50.0  # beyond the valid steps: must not matter
    terms, winner, row_valid = plan_losses(increments, torch.zeros(B, C, K), targets, CFG)
    assert winner.tolist() == [2, 2, 2] and row_valid.all()
    assert terms["plan_reg"].item() == 0.0

    other = increments.clone()
    for row in range(B):
        for command in range(C):
            if command != branch[row]:
                other[row, command] = torch.randn(K, T, 2, generator=generator)
    terms_other, _, _ = plan_losses(other, torch.zeros(B, C, K), targets, CFG)
    assert terms_other["plan_reg"].item() == 0.0
    assert torch.equal(terms_other["plan_cls"], terms["plan_cls"])


def test_rows_without_valid_future_contribute_nothing() -> None:
    generator = torch.Generator().manual_seed(1)
    targets = make_targets(generator)
    keep = torch.tensor([True, True, False])
    targets = dataclasses.replace(targets, ego_future_mask=targets.ego_future_mask & keep[:, None])
    increments = torch.randn(B, C, K, T, 2, generator=generator, requires_grad=True)
    logits = torch.randn(B, C, K, generator=generator, requires_grad=True)
    terms, _, row_valid = plan_losses(increments, logits, targets, CFG)
    assert row_valid.tolist() == [True, True, False]
    (terms["plan_cls"] + terms["plan_reg"]).backward()
    assert increments.grad[2].abs().sum() == 0 and logits.grad[2].abs().sum() == 0
    assert increments.grad[0].abs().sum() > 0 and logits.grad[0].abs().sum() > 0


def test_agent_losses_ignore_padded_agents() -> None:
    generator = torch.Generator().manual_seed(2)
    targets, output = make_targets(generator), make_output(generator)
    agent_increments = output.agent_increments.clone().requires_grad_(True)
    output = dataclasses.replace(output, agent_increments=agent_increments)
    losses = base_loss(output, targets, AGENT_XY, AGENT_MASK, CFG)
    losses.total.backward()
    assert agent_increments.grad[:, 1].abs().sum() == 0
    assert agent_increments.grad[:, 0].abs().sum() > 0


def test_base_loss_is_the_configured_weighted_sum() -> None:
    generator = torch.Generator().manual_seed(3)
    targets, output = make_targets(generator), make_output(generator)
    cfg = LossConfig(cls_weight=0.3, reg_weight=2.0, agent_reg_weight=0.7, agent_cls_weight=0.1)
    losses = base_loss(output, targets, AGENT_XY, AGENT_MASK, cfg)
    t = losses.terms
    expected = (0.3 * t["plan_cls"] + 2.0 * t["plan_reg"] + 0.7 * t["agent_reg"]
                + 0.1 * t["agent_cls"])
    assert torch.allclose(losses.total, expected)
    assert all(torch.isfinite(v) and v > 0 for v in t.values())


def test_msts_loss_terms_vanish_on_a_perfect_refined_winner() -> None:
    generator = torch.Generator().manual_seed(4)
    targets, output = make_targets(generator), make_output(generator)
    refined = output.increments.clone()
    branch = targets.command.argmax(-1)
    for row in range(B):
        refined[row, branch[row], 1] = targets.ego_future_increments[row]
    labels = motion_stage_labels(targets.ego_future_increments, CFG)
    phase_logits = torch.nn.functional.one_hot(labels, 4).float() * 50.0
    losses = msts_loss(output, refined, phase_logits, targets, AGENT_XY, AGENT_MASK, CFG)
    t = losses.terms
    for name in ("plan_reg", "far", "long_y", "long_vy", "long_ay", "long"):
        assert t[name].item() == pytest.approx(0.0, abs=1e-6), name
    assert t["phase"].item() < 1e-6


def test_msts_loss_weights_and_masks() -> None:
    generator = torch.Generator().manual_seed(5)
    targets, output = make_targets(generator), make_output(generator)
    refined = torch.randn(B, C, K, T, 2, generator=generator)
    phase_logits = torch.randn(B, T, 4, generator=generator)
    losses = msts_loss(output, refined, phase_logits, targets, AGENT_XY, AGENT_MASK, CFG)
    t = losses.terms
    assert torch.allclose(t["long"], 0.5 * t["long_y"] + 0.3 * t["long_vy"] + 0.2 * t["long_ay"])
    assert torch.allclose(losses.total,
                          t["base"] + 0.05 * t["phase"] + 0.10 * t["far"] + 0.10 * t["long"])
    # L_base is evaluated on the refined plan, not the coarse one.
    coarse = base_loss(output, targets, AGENT_XY, AGENT_MASK, CFG)
    assert not torch.allclose(coarse.terms["plan_reg"], t["plan_reg"])

    # Phase logits of invalid steps (row 1, steps 8..12) do not matter.
    changed = phase_logits.clone()
    changed[1, 7:] = 1e3
    again = msts_loss(output, refined, changed, targets, AGENT_XY, AGENT_MASK, CFG)
    assert torch.equal(again.terms["phase"], t["phase"])


def test_msts_loss_of_the_command_branch_alone_equals_the_full_one() -> None:
    generator = torch.Generator().manual_seed(6)
    targets, output = make_targets(generator), make_output(generator)
    refined = torch.randn(B, C, K, T, 2, generator=generator)
    phase_logits = torch.randn(B, T, 4, generator=generator)
    full = msts_loss(output, refined, phase_logits, targets, AGENT_XY, AGENT_MASK, CFG)
    rows = torch.arange(B)
    branch = refined[rows, targets.command.argmax(-1)][:, None]  # (B, 1, K, T, 2)
    alone = msts_loss(output, branch, phase_logits, targets, AGENT_XY, AGENT_MASK, CFG)
    assert torch.equal(alone.total, full.total)
    assert all(torch.equal(alone.terms[k], v) for k, v in full.terms.items())


def test_far_loss_covers_steps_8_to_12_only() -> None:
    generator = torch.Generator().manual_seed(4)
    targets, output = make_targets(generator), make_output(generator)
    branch = targets.command.argmax(-1)
    labels = motion_stage_labels(targets.ego_future_increments, CFG)
    phase_logits = torch.nn.functional.one_hot(labels, 4).float() * 50.0

    def far_with_position_error_at(step: int) -> float:
        """L_far when the winner's cumulative x is 1 m off at 1-based ``step`` only (row 0)."""
        refined = output.increments.clone()
        for row in range(B):
            refined[row, branch[row], 1] = targets.ego_future_increments[row]
        refined[0, branch[0], 1, step - 1, 0] += 1.0
        if step < T:
            refined[0, branch[0], 1, step, 0] -= 1.0
        losses = msts_loss(output, refined, phase_logits, targets, AGENT_XY, AGENT_MASK, CFG)
        return losses.terms["far"].item()

    # Valid (step, coordinate) elements of steps 8..12: rows 0 and 2 (row 1 ends at step 7).
    elements = 2 * 5 * 2
    assert far_with_position_error_at(7) == pytest.approx(0.0, abs=1e-6)
    assert far_with_position_error_at(8) == pytest.approx(1.0 / elements, abs=1e-6)
    assert far_with_position_error_at(12) == pytest.approx(1.0 / elements, abs=1e-6)
