"""The planning decoder: the command's branch, the collision veto and its geometry."""

from __future__ import annotations

import math

import numpy as np
import torch
from shapely.geometry import Point, Polygon

from stabledrive.models.sparsedrive.planning_decoder import (corners_in_boxes, decode_planning,
                                                             trajectory_yaw)

K, T = 6, 6


def _straight_plans(lateral_m: list[float]) -> torch.Tensor:
    """(K, T, 2) increments: mode k drifts ``lateral_m[k]`` per step sideways, 2 m forward."""
    plans = torch.zeros(K, T, 2)
    plans[..., 0] = torch.tensor(lateral_m)[:, None]
    plans[..., 1] = 2.0
    return plans


def _agents(centres: list[tuple[float, float]], confidence: list[float]
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Standing agents (4 m x 2 m, heading +y): logits (1, N, 6), increments (1, N, 6, 12, 2),
    anchors (1, N, 11), confidence (1, N)."""
    count = len(centres)
    anchors = torch.zeros(1, count, 11)
    anchors[0, :, :2] = torch.tensor(centres)
    anchors[0, :, 3:6] = torch.tensor([4.0, 2.0, 1.5]).log()
    anchors[0, :, 6] = 1.0  # sin yaw: heading +y
    return (torch.zeros(1, count, 6), torch.zeros(1, count, 6, 12, 2), anchors,
            torch.tensor([confidence]))


def _decode(logits: torch.Tensor, plans: torch.Tensor, command: int,
            agents: tuple[torch.Tensor, ...], rescore: bool = True):
    one_hot = torch.zeros(1, 3)
    one_hot[0, command] = 1.0
    motion_logits, motion_increments, anchors, confidence = agents
    return decode_planning(logits.reshape(1, 1, 3 * K), plans.reshape(1, 1, 3 * K, T, 2),
                           one_hot, motion_logits, motion_increments, anchors, confidence, K,
                           use_rescore=rescore)


def test_the_command_picks_the_branch_and_its_best_mode() -> None:
    logits = torch.zeros(3, K)
    logits[0, 1], logits[1, 2], logits[2, 4] = 5.0, 6.0, 4.0  # best per branch: 1, 2, 4
    plans = torch.stack([_straight_plans([0.1 * k + b for k in range(K)]) for b in range(3)])
    quiet = _agents([(0.0, 6.0)], [0.3])  # below 0.5: ignored
    for command, mode in ((0, 1), (1, 2), (2, 4)):
        decision = _decode(logits, plans, command, quiet)
        assert decision.command.tolist() == [command] and decision.mode.tolist() == [mode]
        torch.testing.assert_close(decision.final_plan[0], plans[command, mode].cumsum(0))
        torch.testing.assert_close(decision.scores[0], logits.sigmoid())
    torch.testing.assert_close(decision.plans[0], plans.cumsum(-2))


def test_a_confident_agent_ahead_vetoes_the_modes_that_reach_it() -> None:
    logits = torch.zeros(3, K)
    logits[2] = torch.tensor([6.0, 5.0, 4.0, 3.0, 2.0, 1.0])
    lateral = [0.0, 0.05, 1.5, 2.0, 2.5, 3.0]  # modes 0, 1 stay in lane, 2.. leave it
    plans = torch.stack([_straight_plans(lateral)] * 3)
    blocker = _agents([(0.0, 9.0)], [0.9])
    decision = _decode(logits, plans, 2, blocker)
    assert decision.mode.tolist() == [2]
    assert decision.scores[0, 2, 0] < 1e-6 and decision.scores[0, 2, 1] < 1e-6
    torch.testing.assert_close(decision.scores[0, 2, 2:], logits[2, 2:].sigmoid())
    unchecked = _decode(logits, plans, 2, blocker, rescore=False)
    assert unchecked.mode.tolist() == [0]
    # Every mode blocked: nothing is vetoed.
    walls = _agents([(1.5 * k, 9.0 - 2.0 * (k > 1)) for k in range(4)] + [(6.0, 7.0)], [0.9] * 5)
    crowded = _decode(logits, plans, 2, walls)
    assert crowded.mode.tolist() == [0]
    torch.testing.assert_close(crowded.scores[0, 2], logits[2].sigmoid())


def test_corner_test_equals_polygon_containment() -> None:
    generator = torch.Generator().manual_seed(3)
    count = 400
    boxes = torch.zeros(count, 7)
    others = torch.zeros(count, 7)
    for table in (boxes, others):
        table[:, :2] = torch.rand(count, 2, generator=generator) * 8 - 4
        table[:, 3:5] = torch.rand(count, 2, generator=generator) * 4 + 0.5
        table[:, 6] = torch.rand(count, generator=generator) * 2 * math.pi - math.pi

    def corners(box: torch.Tensor) -> list[tuple[float, float]]:
        x, y, _, along, across, _, yaw = box.double().tolist()
        c, s = math.cos(yaw), math.sin(yaw)
        return [(x + c * a - s * b, y + s * a + c * b)
                for a, b in ((along / 2, across / 2), (-along / 2, across / 2),
                             (-along / 2, -across / 2), (along / 2, -across / 2))]

    expected = [any(Polygon(corners(b)).covers(Point(p)) for p in corners(o))
                for b, o in zip(boxes, others)]
    assert corners_in_boxes(boxes, others).tolist() == expected
    assert 50 < sum(expected) < count - 50  # both outcomes are exercised


def test_yaw_follows_the_track_unless_it_stands() -> None:
    moving = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0], [2.0, 2.0]])
    yaw = trajectory_yaw(moving, 0.7)
    np.testing.assert_allclose(yaw.numpy(), [0.7, math.atan2(1, 2), math.atan2(2, 1),
                                             math.pi / 2], atol=1e-6)
    standing = torch.tensor([[0.0, 0.0], [0.2, 0.1], [0.1, 0.3], [0.3, 0.2]])
    np.testing.assert_allclose(trajectory_yaw(standing, 0.7).numpy(), [0.7] * 4, atol=1e-7)


def test_upstream_misplaced_forward_shift_is_kept() -> None:
    """Upstream shifts rows 0 and 1 of the flattened (agent, mode, step) box table by 0.5 x
    cos / sin of row 6 instead of each box's x / y by its heading: here only that shift (mode
    0, step 1, x + 0.5 and narrower) reaches a small agent just right of mode 0's first box."""
    logits = torch.zeros(3, K)
    logits[2] = torch.tensor([6.0, 5.0, 4.0, 3.0, 2.0, 1.0])
    plans = torch.stack([_straight_plans([0.0, 0.0, -1.0, -1.5, -2.0, -2.5])] * 3)
    motion_logits, motion_increments, anchors, confidence = _agents([(1.3, 2.0)], [0.9])
    anchors[0, :, 3:6] = torch.tensor([0.4, 0.4, 1.0]).log()
    decision = _decode(logits, plans, 2, (motion_logits, motion_increments, anchors, confidence))
    assert decision.mode.tolist() == [1]  # mode 0 vetoed by the shifted box alone
