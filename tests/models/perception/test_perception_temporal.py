"""Temporal propagation: ego-motion compensation on real poses and the continuity rule."""

from __future__ import annotations

import dataclasses
import math
import numpy as np
import pytest
import torch

from stabledrive.models.perception.instance_bank import encode_boxes
from stabledrive.models.perception.state import PerceptionState
from stabledrive.models.perception.temporal import (carry_instances, compensate_boxes,
                                                    current_from_previous,
                                                    propagation_validity)


@pytest.fixture(scope="module")
def scene_0916(nusc):
    """(devkit, [(sample, lidar2global (4, 4) float64 from the devkit's own transforms)])."""
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    scene = next(s for s in nusc.scene if s["name"] == "scene-0916")
    samples, token = [], scene["first_sample_token"]
    while token:
        sample = nusc.get("sample", token)
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", lidar["ego_pose_token"])
        calib = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
        lidar2global = (transform_matrix(pose["translation"], Quaternion(pose["rotation"]))
                        @ transform_matrix(calib["translation"], Quaternion(calib["rotation"])))
        samples.append((sample, lidar2global))
        token = sample["next"]
    return nusc, samples


def _to_lidar(lidar2global: np.ndarray, point: np.ndarray) -> np.ndarray:
    return (np.linalg.inv(lidar2global) @ np.append(point, 1.0))[:3]


@pytest.mark.parametrize("frame", [0, 17, 39])
def test_static_world_box_keeps_its_global_position(scene_0916, frame: int) -> None:
    nusc, samples = scene_0916
    (sample, previous), (next_sample, current) = samples[frame], samples[frame + 1]
    dt_s = (next_sample["timestamp"] - sample["timestamp"]) * 1e-6
    assert 0.3 < dt_s < 0.7
    boxes, world = [], []
    for token in sample["anns"][:20]:
        box = nusc.get_box(token)  # global frame
        centre = _to_lidar(previous, box.center)
        heading_global = box.orientation.rotation_matrix[:, 0]
        heading = np.linalg.inv(previous)[:3, :3] @ heading_global
        yaw = math.atan2(heading[1], heading[0])
        boxes.append(encode_boxes(torch.tensor(centre), torch.tensor(box.wlh),
                                  torch.tensor(yaw), torch.zeros(2)))  # static: v = 0
        world.append((box.center, heading_global))
    previous_boxes = torch.stack(boxes)[None].float()  # (1, K, 10)
    transform = current_from_previous(torch.tensor(current)[None], torch.tensor(previous)[None])
    moved = compensate_boxes(previous_boxes, transform, torch.tensor([dt_s]))
    for k, (centre_global, heading_global) in enumerate(world):
        back = current @ np.append(moved[0, k, :3].double().numpy(), 1.0)
        assert np.abs(back[:3] - centre_global).max() <= 1e-4
        # yaw lives in the lidar xy plane; the frames tilt by < 1 deg, so the heading agrees
        # with the global one seen from the current frame up to second-order tilt terms
        seen = np.linalg.inv(current)[:3, :3] @ heading_global
        yaw_error = math.remainder(math.atan2(float(moved[0, k, 6]), float(moved[0, k, 7]))
                                   - math.atan2(seen[1], seen[0]), 2 * math.pi)
        assert abs(yaw_error) <= 1e-3
    # the ego really moved between the frames, so the test is not vacuous
    assert np.linalg.norm(current[:3, 3] - previous[:3, 3]) > 0.5


def test_moving_box_is_advanced_by_its_velocity(scene_0916) -> None:
    nusc, samples = scene_0916
    (sample, previous), (next_sample, current) = samples[5], samples[6]
    dt_s = (next_sample["timestamp"] - sample["timestamp"]) * 1e-6
    centre_global = np.array([1700.0, 1000.0, 1.0]) + previous[:3, 3]
    velocity = np.array([3.0, -4.0, 0.0])  # in the previous lidar frame's xy plane
    velocity_global = previous[:3, :3] @ velocity
    box = encode_boxes(torch.tensor(_to_lidar(previous, centre_global)),
                       torch.tensor([2.0, 4.0, 1.5]), torch.tensor(0.3),
                       torch.tensor(velocity[:2]))[None, None].double()
    transform = current_from_previous(torch.tensor(current)[None], torch.tensor(previous)[None])
    moved = compensate_boxes(box, transform, torch.tensor([dt_s]))
    back = current @ np.append(moved[0, 0, :3].numpy(), 1.0)
    assert np.abs(back[:3] - (centre_global + velocity_global * dt_s)).max() <= 1e-6
    speed_after = current[:3, :3] @ np.append(moved[0, 0, 8:10].numpy(), 0.0)
    assert np.abs(speed_after[:2] - velocity_global[:2]).max() <= 2e-3  # up to the tilt


def _state(rows: int, scene: int, time_us: int) -> PerceptionState:
    base = PerceptionState.initial(rows, 3, 4)
    return dataclasses.replace(base, valid=torch.ones(rows, dtype=torch.bool),
                               scene_ids=torch.full((rows,), scene),
                               timestamps_us=torch.full((rows,), time_us),
                               features=torch.ones(rows, 3, 4),
                               confidence=torch.full((rows, 3), 0.5))


def test_continuity_rule() -> None:
    state = _state(6, scene=7, time_us=1_000_000)
    scene_ids = torch.tensor([7, 8, 7, 7, 7, 7])
    times = torch.tensor([1_500_000, 1_500_000, 2_000_001, 1_000_000, 2_000_000, 1_500_000])
    reset = torch.tensor([False, False, False, False, False, True])
    valid = propagation_validity(state, scene_ids, times, reset, max_gap_s=1.0)
    # continues | new scene | dt > 1 s | dt = 0 | dt = 1 s exactly | reset flag
    assert valid.tolist() == [True, False, False, False, True, False]
    empty = PerceptionState.initial(6, 3, 4)
    assert not bool(propagation_validity(empty, scene_ids, times, reset, 1.0).any())
    carried = carry_instances(state, torch.eye(4, dtype=torch.float64).expand(6, 4, 4),
                              times, valid)
    assert bool((carried.features[~valid] == 0).all()) and bool(carried.features[valid].eq(1).all())
    assert bool((carried.confidence[~valid] == 0).all())
