"""The instance queue: ego-motion transform, tracking, the ego instance and its resets."""

from __future__ import annotations

import math

import numpy as np
import torch

from stabledrive.config.sparsedrive_motion import REDUCED_MOTION
from stabledrive.models.sparsedrive.instance_queue import InstanceQueue, MotionQueueState
from stabledrive.models.sparsedrive.motion_boxes import current_from_previous, project_anchors

D = REDUCED_MOTION.embed_dims


def _pose(yaw: float, x: float, y: float, z: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:3, 3] = [x, y, z]
    return pose


def test_projection_keeps_world_points_and_turns_headings() -> None:
    # A point and a heading fixed in the world, seen from two lidar poses.
    previous_pose, current_pose = _pose(0.3, 100.0, -20.0, 1.0), _pose(0.55, 103.0, -18.5, 1.2)
    world_point = np.array([110.0, -15.0, 0.5, 1.0])
    world_yaw, world_velocity = 1.1, np.array([2.0, -1.0, 0.1])
    in_previous = np.linalg.inv(previous_pose) @ world_point
    in_current = np.linalg.inv(current_pose) @ world_point
    anchor = torch.zeros(1, 1, 11)
    anchor[0, 0, :3] = torch.tensor(in_previous[:3])
    anchor[0, 0, 3:6] = torch.tensor([0.1, 0.2, 0.3])
    anchor[0, 0, 6:8] = torch.tensor([math.sin(world_yaw - 0.3), math.cos(world_yaw - 0.3)])
    anchor[0, 0, 8:] = torch.tensor(previous_pose[:3, :3].T @ world_velocity)
    transform = current_from_previous(torch.tensor(current_pose)[None],
                                      torch.tensor(previous_pose)[None])
    projected = project_anchors(anchor, transform)[0, 0].double().numpy()
    np.testing.assert_allclose(projected[:3], in_current[:3], atol=1e-4)
    np.testing.assert_allclose(projected[3:6], [0.1, 0.2, 0.3], atol=0)
    yaw_in_current = world_yaw - 0.55
    np.testing.assert_allclose(projected[6:8], [math.sin(yaw_in_current),
                                                math.cos(yaw_in_current)], atol=1e-6)
    np.testing.assert_allclose(projected[8:], current_pose[:3, :3].T @ world_velocity,
                               atol=1e-5)


def _frame(queue: InstanceQueue, state: MotionQueueState | None, ids: list[int],
           continuous: bool | None, logits: torch.Tensor | None = None,
           speed: float = 3.0, seed: int = 0) -> tuple[MotionQueueState, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    count = len(ids)
    features = torch.randn(1, count, D, generator=generator)
    anchors = torch.randn(1, count, 11, generator=generator)
    readout = queue.read(state, features, anchors, torch.tensor([ids]),
                         torch.randn(1, D, 2, 6, generator=generator),
                         torch.eye(4, dtype=torch.float64)[None],
                         None if continuous is None else torch.tensor([continuous]))
    status = torch.zeros(1, 1, 10)
    status[..., 6] = speed
    logits = torch.full((1, count, 10), 3.0) if logits is None else logits
    closed = InstanceQueue.close(readout, torch.full((1, 1, D), 7.0), status, logits)
    assert torch.equal(readout.ego_anchor, closed.ego_anchors[:, :, -1])
    return closed, features


def test_tracked_agents_carry_their_queue_and_new_ones_start_empty() -> None:
    queue = InstanceQueue(REDUCED_MOTION).eval()
    logits = torch.full((1, 3, 10), 3.0)
    logits[0, 2] = -3.0  # id 12 ends below the tracking threshold (sigmoid 0.047 < 0.2)
    first, first_features = _frame(queue, None, [10, 11, 12], None, logits)
    second, second_features = _frame(queue, first, [11, 13, 12], True, seed=1)
    assert second.agent_period.tolist() == [[2, 1, 1]]
    assert torch.equal(second.agent_features[0, 0, 0], first_features[0, 1])  # id 11 moved
    assert torch.equal(second.agent_features[0, :, 1], second_features[0])
    assert torch.equal(second.agent_features[0, 1, 0], torch.zeros(D))  # id 13: nothing queued
    assert torch.equal(second.agent_features[0, 2, 0], torch.zeros(D))  # id 12: not trusted


def test_queue_holds_four_frames_and_the_mask_hides_older_entries() -> None:
    queue = InstanceQueue(REDUCED_MOTION).eval()
    state, _ = _frame(queue, None, [1, 2], None)
    for seed in range(1, 6):
        ids = [1, 2] if seed < 4 else [1, 9]
        state, _ = _frame(queue, state, ids, True, seed=seed)
    assert state.agent_features.shape[2] == 4
    assert state.agent_period.tolist() == [[4, 2]]
    readout = queue.read(state, torch.zeros(1, 2, D), torch.zeros(1, 2, 11),
                         torch.tensor([[1, 77]]), torch.zeros(1, D, 2, 6),
                         torch.eye(4, dtype=torch.float64)[None], torch.tensor([True]))
    ignore = readout.temporal_ignore[0].tolist()
    assert ignore[0] == [False] * 4  # tracked for >= 4 frames
    assert ignore[1] == [True, True, True, False]  # new: only the current entry
    assert ignore[2] == [False] * 4  # the ego


def test_ego_anchor_takes_the_predicted_speed_and_a_gap_resets_it() -> None:
    queue = InstanceQueue(REDUCED_MOTION).eval()
    first, _ = _frame(queue, None, [1], None, speed=4.5)
    assert first.ego_anchors[0, 0, -1, 9] == 0.0  # no previous prediction
    second, _ = _frame(queue, first, [1], True, speed=6.0)
    assert second.ego_anchors[0, 0, -1, 9] == 4.5  # vy = last frame's predicted speed
    assert second.ego_period.tolist() == [[2]]
    assert torch.equal(second.ego_features[0, 0, 0], torch.full((D,), 7.0))  # refined, kept
    gap, _ = _frame(queue, second, [1], False)
    assert gap.ego_anchors[0, 0, -1, 9] == 0.0
    assert gap.ego_period.tolist() == [[1]]
    torch.testing.assert_close(queue.ego_anchor[0, 3:6].exp(), torch.tensor([4.08, 1.73, 1.56]))
