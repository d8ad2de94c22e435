"""Ego boxes along plans and per-step collision (MomAD 6 s protocol)."""

import math

import numpy as np
import pytest

from stabledrive.metrics.collision import (
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    collision_per_step,
    ego_boxes_from_plan,
    plan_yaw,
)

shapely_geometry = pytest.importorskip("shapely.geometry")
shapely_affinity = pytest.importorskip("shapely.affinity")

T = 12
HALF_LENGTH = EGO_LENGTH_M / 2
HALF_WIDTH = EGO_WIDTH_M / 2


def straight_plan(speed_m_per_step: float = 2.0) -> np.ndarray:
    """(T, 2) straight ahead along +y."""
    return np.stack([np.zeros(T), speed_m_per_step * np.arange(1, T + 1)], axis=-1)


def far_gt() -> np.ndarray:
    """(T, 2) a GT trajectory 50 m to the left, touching nothing in these scenes."""
    return straight_plan() + np.array([-50.0, 0.0])


def pack_boxes(per_slot: dict[tuple[int, int], list[tuple]], num_samples: int):
    """Ragged layout from {(sample, step): [(x, y, length, width, yaw, num_points), ...]}."""
    rows, points, offsets = [], [], [0]
    for sample in range(num_samples):
        for step in range(T):
            for x, y, length, width, yaw, num_points in per_slot.get((sample, step), []):
                rows.append([x, y, length, width, yaw])
                points.append(num_points)
            offsets.append(len(rows))
    return (
        np.array(offsets, dtype=np.int64),
        np.array(rows, dtype=np.float64).reshape(-1, 5),
        np.array(points, dtype=np.int64),
    )


def run_single(plan, gt, per_step: dict[int, list[tuple]], **kwargs):
    offsets, boxes, points = pack_boxes({(0, step): row for step, row in per_step.items()}, 1)
    outputs = collision_per_step(plan[None], gt[None], offsets, boxes, points, **kwargs)
    return tuple(output[0] for output in outputs)


# ----------------------------------------------------------------------------- yaw rule


def test_yaw_straight_ahead_is_half_pi():
    np.testing.assert_allclose(plan_yaw(straight_plan()), np.full(T, math.pi / 2))


def test_yaw_uses_atan2_of_dy_dx_so_driving_right_is_zero():
    plan = np.stack([np.arange(1, T + 1, dtype=float), np.zeros(T)], axis=-1)
    np.testing.assert_allclose(plan_yaw(plan), np.zeros(T), atol=1e-15)


def test_yaw_central_differences_from_origin_and_backward_last_step():
    plan = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 3.0], [4.0, 3.0]])
    expected = [
        math.atan2(1.0 - 0.0, 1.0 - 0.0),  # p2 - p0, with p0 = origin
        math.atan2(3.0 - 1.0, 1.0 - 0.0),  # p3 - p1
        math.atan2(3.0 - 1.0, 4.0 - 1.0),  # p4 - p2
        math.atan2(3.0 - 3.0, 4.0 - 1.0),  # p4 - p3, backward
    ]
    np.testing.assert_allclose(plan_yaw(plan), expected)


def test_yaw_stationary_rule_measures_last_minus_first_point():
    # Moves sideways 0.44 m between p1 and p12 (< 0.5 m): every yaw is pi/2, not ~0.
    creeping_right = np.stack([0.04 * np.arange(1, T + 1), np.zeros(T)], axis=-1)
    np.testing.assert_array_equal(plan_yaw(creeping_right), np.full(T, math.pi / 2))
    # A plan far from the origin that stays put is stationary as well.
    parked_ahead = np.tile([3.0, 20.0], (T, 1))
    np.testing.assert_array_equal(plan_yaw(parked_ahead), np.full(T, math.pi / 2))
    # Exactly 0.5 m of travel is not stationary (strict <).
    half_metre = np.stack([np.linspace(0.0, 0.5, T), np.zeros(T)], axis=-1)
    np.testing.assert_allclose(plan_yaw(half_metre), np.zeros(T), atol=1e-12)


def test_yaw_broadcasts_over_leading_shapes():
    plans = np.broadcast_to(straight_plan(), (2, 3, T, 2))
    assert plan_yaw(plans).shape == (2, 3, T)


def test_ego_box_centre_is_shifted_forward_along_yaw():
    plan = np.stack([np.arange(1, T + 1, dtype=float), np.zeros(T)], axis=-1)  # driving right
    boxes = ego_boxes_from_plan(plan)
    np.testing.assert_allclose(boxes[:, 0], plan[:, 0] + 0.5)
    np.testing.assert_allclose(boxes[:, 1], 0.0, atol=1e-15)
    np.testing.assert_array_equal(boxes[:, 2:4], np.tile([EGO_LENGTH_M, EGO_WIDTH_M], (T, 1)))
    forward = ego_boxes_from_plan(straight_plan())
    np.testing.assert_allclose(forward[:, 1], straight_plan()[:, 1] + 0.5)


# ----------------------------------------------------------------------------- hand-built scenes


def test_box_exactly_touching_the_front_collides():
    plan = straight_plan()
    front = plan[4, 1] + 0.5 + HALF_LENGTH  # front edge of the shifted ego box at step 5
    touching = {4: [(0.0, front + 1.0, 2.0, 2.0, 0.0, 5)]}
    collides, gt_collides, mask = run_single(plan, far_gt(), touching)
    np.testing.assert_array_equal(collides, np.arange(T) == 4)
    assert not gt_collides.any() and mask.all()

    gap = {4: [(0.0, front + 1.0 + 1e-6, 2.0, 2.0, 0.0, 5)]}
    assert not run_single(plan, far_gt(), gap)[0].any()


def test_box_touching_the_side_collides():
    plan = straight_plan()
    side = HALF_WIDTH  # right side of the ego box, x = +0.925
    touching = {2: [(side + 1.5, plan[2, 1] + 0.5, 2.0, 3.0, math.pi / 2, 1)]}
    assert run_single(plan, far_gt(), touching)[0][2]


def test_rotated_box_corner_poking_into_the_side():
    plan = straight_plan()
    half_diagonal = math.sqrt(2.0)  # of a 2 m square rotated 45 degrees
    center_y = plan[6, 1] + 0.5
    poking = {6: [(HALF_WIDTH + half_diagonal - 0.01, center_y, 2.0, 2.0, math.pi / 4, 3)]}
    clear = {6: [(HALF_WIDTH + half_diagonal + 0.01, center_y, 2.0, 2.0, math.pi / 4, 3)]}
    assert run_single(plan, far_gt(), poking)[0][6]
    assert not run_single(plan, far_gt(), clear)[0].any()


def test_forward_shift_moves_boxes_into_and_out_of_collision():
    plan = straight_plan()
    step = 3
    y = plan[step, 1]
    # 1 m squares: `ahead` starts 0.3 m beyond the unshifted front (0.2 m inside the shifted
    # one); `behind` ends 0.2 m inside the unshifted rear (0.3 m short of the shifted one).
    ahead = (0.0, y + HALF_LENGTH + 0.3 + 0.5, 1.0, 1.0, 0.0, 2)
    behind = (0.0, y - HALF_LENGTH + 0.2 - 0.5, 1.0, 1.0, 0.0, 2)
    shifted = run_single(plan, far_gt(), {step: [ahead]})[0]
    unshifted = run_single(plan, far_gt(), {step: [ahead]}, forward_shift_m=0.0)[0]
    assert shifted[step] and not unshifted[step]
    shifted = run_single(plan, far_gt(), {step: [behind]})[0]
    unshifted = run_single(plan, far_gt(), {step: [behind]}, forward_shift_m=0.0)[0]
    assert not shifted[step] and unshifted[step]


def test_stationary_plan_box_points_straight_ahead():
    # 0.22 m of travel: stationary.
    creeping_right = np.stack([0.02 * np.arange(1, T + 1), np.zeros(T)], axis=-1)
    # Clear of an upright ego box (x <= ~1.17), inside a sideways one (x up to ~2.8).
    obstacle = {step: [(2.0, 0.5, 1.0, 1.0, 0.0, 1)] for step in range(T)}
    assert not run_single(creeping_right, far_gt(), obstacle)[0].any()
    sideways = run_single(creeping_right, far_gt(), obstacle, stationary_threshold_m=0.1)[0]
    assert sideways.all()


def test_step_where_gt_collides_is_excluded():
    plan = straight_plan()
    gt = plan + np.array([0.3, 0.0])
    obstacle = (0.0, plan[5, 1] + 0.5, 1.0, 1.0, 0.0, 4)  # hit by both ego boxes at step 6
    other = (plan[8, 0], plan[8, 1] + 0.5, 1.0, 1.0, 0.0, 4)  # hit by both at step 9
    collides, gt_collides, _ = run_single(plan, gt, {5: [obstacle], 8: [other]})
    assert not collides.any()
    np.testing.assert_array_equal(gt_collides, np.isin(np.arange(T), [5, 8]))
    only_plan = run_single(plan, far_gt(), {5: [obstacle]})
    assert only_plan[0][5] and not only_plan[1].any()


def test_boxes_with_too_few_lidar_points_are_ignored():
    plan = straight_plan()
    obstacle_y = plan[1, 1] + 0.5
    no_points = {1: [(0.0, obstacle_y, 1.0, 1.0, 0.0, 0)]}
    assert not run_single(plan, far_gt(), no_points)[0].any()
    one_point = {1: [(0.0, obstacle_y, 1.0, 1.0, 0.0, 1)]}
    assert run_single(plan, far_gt(), one_point)[0][1]
    assert not run_single(plan, far_gt(), one_point, min_lidar_points=2)[0].any()


def test_boxes_count_only_at_their_own_step():
    plan = straight_plan()
    # Sits on the step-9 ego box but is listed under step 4, where the ego box is 10 m behind.
    listed_at_three = {3: [(0.0, plan[8, 1] + 0.5, 1.0, 1.0, 0.0, 1)]}
    assert not run_single(plan, far_gt(), listed_at_three)[0].any()


def test_masked_steps_report_nothing():
    plan = straight_plan()
    obstacle = {step: [(0.0, plan[step, 1] + 0.5, 1.0, 1.0, 0.0, 1)] for step in range(T)}
    gt_mask = np.arange(T) < 7
    collides, gt_collides, mask = run_single(plan, far_gt(), obstacle, gt_mask=gt_mask[None])
    np.testing.assert_array_equal(collides, gt_mask)
    np.testing.assert_array_equal(mask, gt_mask)
    assert not gt_collides.any()


def test_samples_are_kept_apart():
    plans = np.stack([straight_plan(), straight_plan() + np.array([10.0, 0.0])])
    gts = np.stack([far_gt(), far_gt()])
    # Sample 1's box sits where sample 0's ego is: it must not hit sample 0.
    obstacle = [(0.0, plans[0, 2, 1] + 0.5, 1.0, 1.0, 0.0, 1)]
    offsets, boxes, points = pack_boxes({(1, 2): obstacle}, 2)
    collides, _, _ = collision_per_step(plans, gts, offsets, boxes, points)
    assert not collides.any()
    offsets, boxes, points = pack_boxes({(0, 2): obstacle}, 2)
    collides, _, _ = collision_per_step(plans, gts, offsets, boxes, points)
    np.testing.assert_array_equal(np.argwhere(collides), [[0, 2]])


def test_no_boxes_at_all():
    offsets, boxes, points = pack_boxes({}, 3)
    plans = np.broadcast_to(straight_plan(), (3, T, 2))
    collides, gt_collides, mask = collision_per_step(plans, plans, offsets, boxes, points)
    assert collides.shape == (3, T) and not collides.any() and not gt_collides.any() and mask.all()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: {**a, "box_offsets": a["box_offsets"][:-1]}, "box_offsets"),
        (lambda a: {**a, "box_offsets": a["box_offsets"].astype(float)}, "box_offsets"),
        (lambda a: {**a, "box_offsets": a["box_offsets"][::-1].copy()}, "box_offsets"),
        (lambda a: {**a, "boxes": a["boxes"][:, :4]}, "boxes"),
        (lambda a: {**a, "boxes": np.full_like(a["boxes"], np.nan)}, "boxes"),
        (lambda a: {**a, "box_num_lidar_pts": a["box_num_lidar_pts"][:-1]}, "box_num_lidar_pts"),
        (lambda a: {**a, "gt": a["gt"][:, :-1]}, "gt"),
        (lambda a: {**a, "plans": np.full_like(a["plans"], np.inf)}, "plans"),
        (lambda a: {**a, "gt_mask": np.ones((1, T), dtype=int)}, "gt_mask"),
    ],
)
def test_bad_inputs_raise_naming_the_field(change, message):
    offsets, boxes, points = pack_boxes({(0, 0): [(0.0, 3.0, 1.0, 1.0, 0.0, 1)]}, 1)
    arguments = dict(
        plans=straight_plan()[None],
        gt=far_gt()[None],
        box_offsets=offsets,
        boxes=boxes,
        box_num_lidar_pts=points,
    )
    with pytest.raises(ValueError, match=message):
        collision_per_step(**change(arguments))


# ----------------------------------------------------------------------------- random scenes


def random_scene(seed: int, num_samples: int = 40):
    """Plans, GT and boxes crowded around both so that collisions are common."""
    rng = np.random.default_rng(seed)

    def trajectories():
        speed = rng.choice([0.0, 0.02, 1.0, 3.0, 6.0], size=(num_samples, 1, 1))
        heading = math.pi / 2 + np.cumsum(rng.normal(0.0, 0.15, size=(num_samples, T)), axis=1)
        steps = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * speed
        return np.cumsum(steps + rng.normal(0.0, 0.05, size=steps.shape), axis=1)

    plans, gts = trajectories(), trajectories()
    per_slot = {}
    for sample in range(num_samples):
        for step in range(T):
            rows = []
            for _ in range(rng.integers(0, 7)):
                anchor = (plans if rng.random() < 0.5 else gts)[sample, step]
                x, y = anchor + rng.uniform(-5.0, 5.0, size=2)
                if rng.random() < 0.3:
                    x, y = rng.uniform(-60.0, 60.0, size=2)
                rows.append(
                    (
                        x,
                        y,
                        rng.uniform(0.5, 6.0),
                        rng.uniform(0.4, 2.5),
                        rng.uniform(-math.pi, math.pi),
                        int(rng.integers(0, 4)),
                    )
                )
            per_slot[(sample, step)] = rows
    offsets, boxes, points = pack_boxes(per_slot, num_samples)
    return plans, gts, offsets, boxes, points


def reference_yaw(trajectory: np.ndarray) -> list[float]:
    """The upstream yaw rule, one step at a time."""
    if math.dist(trajectory[-1], trajectory[0]) < 0.5:
        return [math.pi / 2] * len(trajectory)
    points = [(0.0, 0.0)] + [tuple(point) for point in trajectory]
    yaws = []
    for step in range(1, len(points)):
        after = points[step + 1] if step + 1 < len(points) else points[step]
        before = points[step - 1]
        yaws.append(math.atan2(after[1] - before[1], after[0] - before[0]))
    return yaws


def reference_polygon(x: float, y: float, length: float, width: float, yaw: float):
    polygon = shapely_geometry.box(-length / 2, -width / 2, length / 2, width / 2)
    polygon = shapely_affinity.rotate(polygon, yaw, origin=(0.0, 0.0), use_radians=True)
    return shapely_affinity.translate(polygon, x, y)


def reference_collisions(plans, gts, offsets, boxes, points, min_lidar_points=1):
    """Per-sample, per-box shapely loop of the protocol, written independently."""
    num_samples = plans.shape[0]
    collides = np.zeros((num_samples, T), dtype=bool)
    gt_collides = np.zeros((num_samples, T), dtype=bool)

    def ego_hits(trajectory, step, yaws, obstacles):
        yaw = yaws[step]
        x = trajectory[step][0] + 0.5 * math.cos(yaw)
        y = trajectory[step][1] + 0.5 * math.sin(yaw)
        ego = reference_polygon(x, y, EGO_LENGTH_M, EGO_WIDTH_M, yaw)
        return any(ego.intersects(obstacle) for obstacle in obstacles)

    for sample in range(num_samples):
        plan_yaws, gt_yaws = reference_yaw(plans[sample]), reference_yaw(gts[sample])
        for step in range(T):
            slot = sample * T + step
            obstacles = [
                reference_polygon(*boxes[row])
                for row in range(offsets[slot], offsets[slot + 1])
                if points[row] >= min_lidar_points
            ]
            gt_collides[sample, step] = ego_hits(gts[sample], step, gt_yaws, obstacles)
            plan_hit = ego_hits(plans[sample], step, plan_yaws, obstacles)
            collides[sample, step] = plan_hit and not gt_collides[sample, step]
    return collides, gt_collides


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_collision_matches_shapely_reference(seed):
    plans, gts, offsets, boxes, points = random_scene(seed)
    expected_collides, expected_gt = reference_collisions(plans, gts, offsets, boxes, points)
    collides, gt_collides, mask = collision_per_step(plans, gts, offsets, boxes, points)
    # The scene must exercise both outcomes and the exclusion, or the comparison is vacuous.
    assert 0 < expected_collides.sum() < expected_collides.size
    assert expected_gt.any()
    np.testing.assert_array_equal(collides, expected_collides)
    np.testing.assert_array_equal(gt_collides, expected_gt)
    assert mask.all()


def test_min_lidar_points_matches_shapely_reference():
    plans, gts, offsets, boxes, points = random_scene(3, num_samples=15)
    expected = reference_collisions(plans, gts, offsets, boxes, points, min_lidar_points=3)
    actual = collision_per_step(plans, gts, offsets, boxes, points, min_lidar_points=3)
    np.testing.assert_array_equal(actual[0], expected[0])
    np.testing.assert_array_equal(actual[1], expected[1])


def test_mirroring_the_scene_leaves_collisions_unchanged():
    # x -> -x maps yaw -> pi - yaw, including the stationary pi/2: the protocol is symmetric.
    plans, gts, offsets, boxes, points = random_scene(4)
    mirror = np.array([-1.0, 1.0])
    mirrored_boxes = boxes.copy()
    mirrored_boxes[:, 0] *= -1.0
    mirrored_boxes[:, 4] = math.pi - boxes[:, 4]
    original = collision_per_step(plans, gts, offsets, boxes, points)
    mirrored = collision_per_step(plans * mirror, gts * mirror, offsets, mirrored_boxes, points)
    for before, after in zip(original, mirrored):
        np.testing.assert_array_equal(before, after)


def test_rotating_the_scene_about_the_origin_leaves_collisions_unchanged():
    # Only for moving plans: the stationary yaw (pi/2) is fixed in the frame by definition.
    plans, gts, offsets, boxes, points = random_scene(5)
    moving = (np.linalg.norm(plans[:, -1] - plans[:, 0], axis=-1) >= 0.6) & (
        np.linalg.norm(gts[:, -1] - gts[:, 0], axis=-1) >= 0.6
    )
    angle = 0.7
    rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    rotated_boxes = boxes.copy()
    rotated_boxes[:, :2] = boxes[:, :2] @ rotation.T
    rotated_boxes[:, 4] = boxes[:, 4] + angle
    original = collision_per_step(plans, gts, offsets, boxes, points)
    rotated = collision_per_step(
        plans @ rotation.T, gts @ rotation.T, offsets, rotated_boxes, points
    )
    assert moving.sum() > 10
    for before, after in zip(original[:2], rotated[:2]):
        np.testing.assert_array_equal(before[moving], after[moving])


def test_inputs_are_not_mutated():
    arrays = random_scene(6, num_samples=5)
    copies = [array.copy() for array in arrays]
    for array in arrays:
        array.setflags(write=False)
    mask = np.ones((5, T), dtype=bool)
    mask.setflags(write=False)
    collision_per_step(*arrays, gt_mask=mask)
    ego_boxes_from_plan(arrays[0])
    for array, copy in zip(arrays, copies):
        np.testing.assert_array_equal(array, copy)
