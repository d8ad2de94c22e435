"""MomAD-compatible and aligned trajectory prediction consistency (TPC)."""

import math

import numpy as np
import pytest

from stabledrive.metrics.consistency import current_from_previous, tpc_aligned
from stabledrive.metrics.consistency import tpc_momad as tpc_momad_in_time

T = 12
STEP_S = 0.5


def tpc_momad(plans):
    """The MomAD TPC of rows already in time order (0.5 s apart)."""
    return tpc_momad_in_time(plans, np.arange(len(plans)) * 500_000)


def lidar_pose(x: float, y: float, heading: float) -> np.ndarray:
    """lidar2global of a lidar at (x, y) whose forward (+y) axis points along `heading`."""
    pose = np.eye(4)
    # Columns: the lidar's right (+x) and forward (+y) axes in global coordinates.
    pose[:2, 0] = [math.sin(heading), -math.cos(heading)]
    pose[:2, 1] = [math.cos(heading), math.sin(heading)]
    pose[:2, 3] = [x, y]
    return pose


def circle_drive(
    num_samples: int,
    radius: float = 30.0,
    speed: float = 4.0,
    acceleration: float = 1.5,
    start_angle: float = 0.3,
):
    """Accelerating counter-clockwise drive on a circle; keyframe poses and exact future plans.

    The acceleration makes consecutive plans differ in their own frames (at constant speed
    they would all be identical).
    """

    def state(time_s):
        angle = start_angle + (speed * time_s + 0.5 * acceleration * time_s**2) / radius
        return radius * math.cos(angle), radius * math.sin(angle), angle + math.pi / 2

    poses = np.stack([lidar_pose(*state(STEP_S * i)) for i in range(num_samples)])
    plans = np.zeros((num_samples, T, 2))
    for i in range(num_samples):
        global_from_lidar = poses[i]
        for h in range(T):
            x, y, _ = state(STEP_S * (i + h + 1))
            local = np.linalg.solve(global_from_lidar, [x, y, 0.0, 1.0])
            plans[i, h] = local[:2]
    return plans, poses


# ----------------------------------------------------------------------------- MomAD TPC


def test_momad_first_sample_is_compared_with_a_zero_plan():
    plans = np.zeros((2, T, 2))
    plans[0, :, 1] = np.arange(1, T + 1)
    plans[0, :, 0] = 0.5
    values = tpc_momad(plans)
    np.testing.assert_allclose(values[0], np.hypot(0.5, np.arange(1, T + 1)))


def test_momad_uses_the_same_index_without_a_pose_transform_and_no_scene_reset():
    rng = np.random.default_rng(0)
    plans = rng.normal(size=(5, T, 2))
    values = tpc_momad(plans)
    np.testing.assert_allclose(values[1:], np.linalg.norm(plans[1:] - plans[:-1], axis=-1))
    # Exact plans of an accelerating car still differ when compared at the same index.
    plans, _ = circle_drive(3)
    assert (tpc_momad(plans)[1:, 1:] > 0.5).all()


def test_momad_tpc_shape_and_errors():
    assert tpc_momad(np.zeros((4, T, 2))).shape == (4, T)
    with pytest.raises(ValueError, match="plans"):
        tpc_momad(np.zeros((T, 2)))
    with pytest.raises(ValueError, match="timestamps_us"):
        tpc_momad_in_time(np.zeros((3, T, 2)), np.zeros(2, dtype=np.int64))
    with pytest.raises(ValueError, match="timestamps_us"):
        tpc_momad_in_time(np.zeros((2, T, 2)), np.zeros(2))


def test_momad_predecessor_is_the_previous_sample_in_time_not_in_the_array():
    # Rows: scene B (t = 10 s, 10.5 s) listed before scene A (t = 1 s, 1.5 s).
    plans = np.zeros((4, T, 2))
    plans[:, :, 1] = np.array([10.0, 20.0, 1.0, 2.0])[:, None]
    stamps = np.array([10_000_000, 10_500_000, 1_000_000, 1_500_000])
    values = tpc_momad_in_time(plans, stamps)
    # In time: A0 (vs zeros), A1 (vs A0), B0 (vs A1, the last sample before it), B1 (vs B0).
    np.testing.assert_allclose(values[:, 0], [10.0 - 2.0, 10.0, 1.0, 1.0])
    # Equal timestamps keep the given order.
    np.testing.assert_allclose(tpc_momad_in_time(plans, np.zeros(4, dtype=np.int64))[:, 0],
                               [10.0, 10.0, 19.0, 1.0])


# ----------------------------------------------------------------------------- aligned TPC


def test_current_from_previous_moves_points_from_the_previous_frame():
    poses = np.stack(
        [lidar_pose(0.0, 0.0, 0.0), lidar_pose(5.0, 1.0, 0.4), lidar_pose(9.0, 3.0, 0.9)]
    )
    transforms = current_from_previous(poses)
    np.testing.assert_array_equal(transforms[0], np.eye(4))
    for i in (1, 2):
        expected = np.linalg.inv(poses[i]) @ poses[i - 1]
        np.testing.assert_allclose(transforms[i], expected, atol=1e-12)
        point = np.array([2.0, 7.0, 0.0, 1.0])
        moved = poses[i] @ transforms[i] @ point
        np.testing.assert_allclose(moved, poses[i - 1] @ point, atol=1e-12)


def test_aligned_tpc_is_zero_for_a_perfectly_consistent_planner():
    plans, poses = circle_drive(6)
    continuous = np.array([False] + [True] * 5)
    values, mask = tpc_aligned(plans, poses, continuous)
    assert values.shape == (6, T - 1) and mask.shape == (6, T - 1)
    np.testing.assert_array_equal(mask, np.broadcast_to(continuous[:, None], (6, T - 1)))
    np.testing.assert_allclose(values[1:], 0.0, atol=1e-9)
    np.testing.assert_array_equal(values[0], 0.0)


def test_aligned_tpc_compares_our_step_h_with_previous_step_h_plus_one():
    # Parked ego (identity poses): previous step h+1 is 1 m further than our step h.
    plans = np.zeros((2, T, 2))
    plans[:, :, 1] = np.arange(1, T + 1)
    poses = np.stack([np.eye(4), np.eye(4)])
    values, mask = tpc_aligned(plans, poses, np.array([False, True]))
    np.testing.assert_allclose(values[1], np.ones(T - 1))
    assert mask[1].all() and not mask[0].any()


def test_aligned_tpc_drops_the_z_of_the_previous_plan():
    # A pitched previous frame: only (x, y, 0) is moved, and only x, y are kept.
    pitch = 0.1
    pose = np.eye(4)
    pose[1:3, 1:3] = [[math.cos(pitch), -math.sin(pitch)], [math.sin(pitch), math.cos(pitch)]]
    plans = np.zeros((2, T, 2))
    plans[0, :, 1] = np.arange(1, T + 1)
    values, _ = tpc_aligned(plans, np.stack([pose, np.eye(4)]), np.array([False, True]))
    expected = np.abs(np.arange(2, T + 1) * math.cos(pitch))  # previous steps 2..T, ours all zero
    np.testing.assert_allclose(values[1], expected)


def test_aligned_tpc_has_no_value_across_a_discontinuity():
    plans_a, poses_a = circle_drive(3)
    plans_b, poses_b = circle_drive(3, start_angle=2.0)
    plans = np.concatenate([plans_a, plans_b])
    poses = np.concatenate([poses_a, poses_b])
    continuous = np.array([False, True, True, False, True, True])
    values, mask = tpc_aligned(plans, poses, continuous)
    assert not mask[[0, 3]].any() and mask[[1, 2, 4, 5]].all()
    np.testing.assert_array_equal(values[[0, 3]], 0.0)
    np.testing.assert_allclose(values[mask], 0.0, atol=1e-9)
    # The MomAD variant does compare across the boundary (no reset).
    assert tpc_momad(plans)[3].max() > 1.0


def test_aligned_tpc_rejects_a_first_row_marked_continuous():
    plans, poses = circle_drive(2)
    with pytest.raises(ValueError, match="continuous"):
        tpc_aligned(plans, poses, np.array([True, True]))


@pytest.mark.parametrize(
    ("plans", "poses", "continuous", "message"),
    [
        (np.zeros((2, T, 2)), np.zeros((2, 3, 3)), np.array([False, True]), "lidar2global"),
        (np.zeros((2, T, 2)), np.stack([np.eye(4)] * 2), np.array([0, 1]), "continuous"),
        (np.zeros((2, T, 2)), np.stack([np.eye(4)] * 2), np.array([False]), "continuous"),
        (np.zeros((2, 1, 2)), np.stack([np.eye(4)] * 2), np.array([False, True]), "plans"),
    ],
)
def test_aligned_tpc_bad_inputs_raise(plans, poses, continuous, message):
    with pytest.raises(ValueError, match=message):
        tpc_aligned(plans, poses, continuous)


def test_inputs_are_not_mutated():
    plans, poses = circle_drive(4)
    continuous = np.array([False, True, True, True])
    copies = [plans.copy(), poses.copy(), continuous.copy()]
    for array in (plans, poses, continuous):
        array.setflags(write=False)
    tpc_aligned(plans, poses, continuous)
    tpc_momad(plans)
    for array, copy in zip((plans, poses, continuous), copies):
        np.testing.assert_array_equal(array, copy)
