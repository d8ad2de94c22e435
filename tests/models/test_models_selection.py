"""Selection: box overlap, path headings, collision-aware rescoring on hand-built scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stabledrive.models.selection import (AgentBoxes, boxes_overlap, command_branch,
                                          forecast_agent_boxes, path_headings, plan_collisions,
                                          rescore, select_plan)

T = 12
STRAIGHT = [0.0, 0.0, 1.0]
EGO = {"ego_length_m": 4.08, "ego_width_m": 1.73, "ego_inflation": 1.1}


def _overlap(a: tuple, b: tuple) -> bool:
    (xa, ya, yawa, la, wa), (xb, yb, yawb, lb, wb) = a, b
    t = torch.tensor
    return bool(boxes_overlap(t([xa, ya]), t(yawa), t(la), t(wa),
                              t([xb, yb]), t(yawb), t(lb), t(wb)))


def test_boxes_overlap_hand_cases() -> None:
    assert _overlap((0, 0, 0, 4, 2), (3, 0, 0, 4, 2))  # overlapping along x
    assert not _overlap((0, 0, 0, 4, 2), (4.1, 0, 0, 4, 2))  # 0.1 m gap
    assert _overlap((0, 0, 0, 4, 2), (4, 0, 0, 4, 2))  # touching edges count
    assert _overlap((0, 0, 0, 4, 2), (0, 0, math.pi / 2, 4, 2))  # a cross
    # Axis-aligned bounding boxes overlap, but a separating axis of the rotated box exists.
    assert not _overlap((0, 0, math.pi / 4, 2, 2), (1.3, 1.3, 0, 0.4, 0.4))
    assert _overlap((0, 0, math.pi / 4, 2, 2), (1.0, 0.0, 0, 0.4, 0.4))


def test_boxes_overlap_agrees_with_shapely() -> None:
    shapely = pytest.importorskip("shapely")
    from shapely.geometry import Polygon

    rng = np.random.default_rng(0)
    n = 400
    xy = rng.uniform(-4, 4, (n, 2, 2))
    yaw = rng.uniform(-math.pi, math.pi, (n, 2))
    size = rng.uniform(0.3, 5, (n, 2, 2))
    got = boxes_overlap(*(torch.from_numpy(v) for v in (
        xy[:, 0], yaw[:, 0], size[:, 0, 0], size[:, 0, 1],
        xy[:, 1], yaw[:, 1], size[:, 1, 0], size[:, 1, 1]))).numpy()

    def polygon(i: int, j: int) -> Polygon:
        c, s = math.cos(yaw[i, j]), math.sin(yaw[i, j])
        hl, hw = size[i, j] / 2
        corners = [(xy[i, j, 0] + c * a - s * b, xy[i, j, 1] + s * a + c * b)
                   for a, b in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
        return Polygon(corners)

    expected = np.array([polygon(i, 0).intersects(polygon(i, 1)) for i in range(n)])
    assert shapely is not None and 50 < expected.sum() < n - 50  # both outcomes exercised
    np.testing.assert_array_equal(got, expected)


def test_path_headings_straight_turn_and_stationary() -> None:
    forward = torch.stack([torch.zeros(T), torch.arange(1, T + 1.0)], -1)  # (T, 2) along +y
    origin, start = torch.zeros(2), torch.tensor(0.3)
    torch.testing.assert_close(path_headings(forward, origin, start), torch.full((T,), math.pi / 2))
    still = torch.zeros(T, 2)
    torch.testing.assert_close(path_headings(still, origin, start), torch.full((T,), 0.3))
    # Moves right (+x) for two steps, then stops: the heading stays 0 after the stop.
    stop = torch.tensor([[1.0, 0.0], [2.0, 0.0]] + [[2.0, 0.0]] * (T - 2))
    torch.testing.assert_close(path_headings(stop, origin, start), torch.zeros(T))


def _straight_plans(lateral_offsets: list[float]) -> torch.Tensor:
    """(1, K, T, 2) plans driving +y at 2 m per step with the given constant x offsets."""
    y = torch.arange(1, T + 1.0) * 2.0
    return torch.stack([torch.stack([torch.full((T,), x), y], -1) for x in lateral_offsets])[None]


def _boxes(xy: list[tuple[float, float]], active: list[bool] | None = None,
           yaw: float = math.pi / 2) -> AgentBoxes:
    """Static agent boxes (4 x 2 m) at the given centres for every step."""
    A = len(xy)
    centres = torch.tensor(xy, dtype=torch.float32)[None, :, None, :].expand(1, A, T, 2)
    return AgentBoxes(xy=centres, yaw=torch.full((1, A, T), yaw), length=torch.full((1, A), 4.0),
                      width=torch.full((1, A), 2.0),
                      active=torch.tensor([active or [True] * A]))


def test_plan_collisions_static_agent_on_one_path() -> None:
    plans = _straight_plans([0.0, 4.0, -4.0])  # K = 3
    boxes = _boxes([(0.0, 10.0)])  # sits on mode 0's lane, 10 m ahead
    collides = plan_collisions(plans, boxes, ego_length_m=4.5, ego_width_m=1.9)
    assert collides.tolist() == [[True, False, False]]
    inactive = _boxes([(0.0, 10.0)], active=[False])
    assert not plan_collisions(plans, inactive, ego_length_m=4.5, ego_width_m=1.9).any()


def test_plan_collisions_are_time_aligned() -> None:
    plans = _straight_plans([0.0])  # reaches y = 20 m at step 10
    # An agent at y = 20 m during steps 0-3 only (it leaves sideways afterwards): no collision,
    # since the ego is at y <= 8 m then.
    xy = torch.tensor([[0.0, 20.0]] * 4 + [[30.0, 20.0]] * (T - 4))[None, None]  # (1, 1, T, 2)
    boxes = AgentBoxes(xy=xy, yaw=torch.zeros(1, 1, T), length=torch.full((1, 1), 4.0),
                       width=torch.full((1, 1), 2.0), active=torch.tensor([[True]]))
    assert not plan_collisions(plans, boxes, ego_length_m=4.5, ego_width_m=1.9).any()
    staying = AgentBoxes(xy=torch.tensor([[0.0, 20.0]] * T)[None, None], yaw=boxes.yaw,
                         length=boxes.length, width=boxes.width, active=boxes.active)
    assert plan_collisions(plans, staying, ego_length_m=4.5, ego_width_m=1.9).all()


def test_rescore_blocks_colliding_modes_unless_all_collide() -> None:
    logits = torch.tensor([[3.0, 1.0, 2.0], [3.0, 1.0, 2.0]])
    collides = torch.tensor([[True, False, False], [True, True, True]])
    scores = rescore(logits, collides)
    assert scores[0].tolist() == [float("-inf"), 1.0, 2.0]
    assert scores[1].tolist() == [3.0, 1.0, 2.0]
    assert logits[0, 0] == 3.0  # input untouched


def test_select_plan_takes_branch_and_avoids_collision() -> None:
    C = 3
    branch_plans = _straight_plans([0.0, 4.0, -4.0])[0]  # (K, T, 2)
    positions = torch.stack([branch_plans + 100.0 * c for c in range(C)])[None]  # (1, C, K, T, 2)
    positions[0, 2] = branch_plans  # the straight branch holds the test plans
    logits = torch.tensor([[[9.0, 0.0, 0.0], [9.0, 0.0, 0.0], [5.0, 1.0, 2.0]]])
    command = torch.tensor([STRAIGHT])
    free = _boxes([(50.0, 50.0)])
    selected, mode = select_plan(positions, logits, command, free, **EGO)
    assert mode.tolist() == [0] and torch.equal(selected[0], branch_plans[0])
    blocking = _boxes([(0.0, 10.0)])
    selected, mode = select_plan(positions, logits, command, blocking, **EGO)
    assert mode.tolist() == [2] and torch.equal(selected[0], branch_plans[2])
    everywhere = _boxes([(0.0, 10.0), (4.0, 10.0), (-4.0, 10.0)])
    _, mode = select_plan(positions, logits, command, everywhere, **EGO)
    assert mode.tolist() == [0]  # every mode collides: plain argmax


def test_forecast_agent_boxes_top_mode_and_detection_confidence() -> None:
    B, A, M = 1, 3, 3
    increments = torch.zeros(B, A, M, T, 2)
    increments[0, 0, 1, :, 0] = 1.0  # agent 0, mode 1: drives +x at 1 m per step
    # Agent 1's motion scores are all low (sigmoid < 0.5): it is still a real, certain box.
    logits = torch.tensor([[[-1.0, 0.5, -2.0], [-3.0, -1.0, -0.5], [0.0, 0.0, 0.0]]])
    args = (torch.tensor([[[1.0, 2.0], [5.0, 5.0], [0.0, 0.0]]]), torch.tensor([[1.0, 1.0, 0.0]]),
            torch.tensor([[[4.0, 2.0, 1.5]] * 3]), torch.tensor([[True, True, False]]),
            increments, logits)
    boxes = forecast_agent_boxes(*args)  # oracle perception
    expected_x = 1.0 + torch.arange(1, T + 1.0)
    torch.testing.assert_close(boxes.xy[0, 0, :, 0], expected_x)
    torch.testing.assert_close(boxes.yaw[0, 0], torch.zeros(T))  # heading from the path
    torch.testing.assert_close(boxes.yaw[0, 1], torch.ones(T))  # not moving: current yaw
    assert boxes.active.tolist() == [[True, True, False]]  # every valid agent, no padding
    assert boxes.length.tolist() == [[4.0] * 3] and boxes.width.tolist() == [[2.0] * 3]
    # Camera perception: the detection confidence decides (>= 0.5 counts), padding never.
    detected = forecast_agent_boxes(*args, detection_confidence=torch.tensor([[0.5, 0.49, 1.0]]),
                                    confidence_threshold=0.5)
    assert detected.active.tolist() == [[True, False, False]]
    with pytest.raises(ValueError, match="detection_confidence"):
        forecast_agent_boxes(*args, detection_confidence=torch.ones(1, 2))


def test_ego_inflation_widens_the_swept_box() -> None:
    # Defaults of SPEC §3: 4.08 x 1.73 m inflated by 1.1.
    from stabledrive.config import ModelConfig

    cfg = ModelConfig()
    assert (cfg.ego_length_m, cfg.ego_width_m, cfg.ego_inflation) == (4.08, 1.73, 1.1)
    C = 3
    branch_plans = _straight_plans([0.0, 6.0, -6.0])[0]
    positions = branch_plans[None, None].expand(1, C, -1, -1, -1).clone()
    logits = torch.tensor([[[5.0, 1.0, 2.0]] * C])
    command = torch.tensor([STRAIGHT])
    # A 2 m wide box beside mode 0's lane: edge gap 1.9 - 1.0 - 1.73 / 2 = 0.035 m without
    # inflation, overlap 1.9 - 1.0 - 1.1 * 1.73 / 2 = -0.0515 m with it.
    beside = _boxes([(1.9, 10.0)])  # yaw pi/2: its 2 m width lies along x
    _, mode = select_plan(positions, logits, command, beside, ego_length_m=4.08,
                          ego_width_m=1.73, ego_inflation=1.0)
    assert mode.tolist() == [0]
    _, mode = select_plan(positions, logits, command, beside, ego_length_m=4.08,
                          ego_width_m=1.73, ego_inflation=1.1)
    assert mode.tolist() == [2]


def test_command_branch_rejects_non_one_hot() -> None:
    assert command_branch(torch.tensor([[1.0, 0, 0], [0, 0, 1.0]]), 3).tolist() == [0, 2]
    with pytest.raises(ValueError, match="one-hot"):
        command_branch(torch.tensor([[0.5, 0.5, 0.0]]), 3)
    with pytest.raises(ValueError, match="one-hot"):
        command_branch(torch.zeros(1, 2), 3)
