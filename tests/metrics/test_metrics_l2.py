"""Per-step L2 error."""

import numpy as np
import pytest

from stabledrive.metrics.l2 import l2_per_step


def test_l2_is_euclidean_distance_per_step():
    plans = np.array([[[0.0, 1.0], [3.0, 4.0]], [[1.0, 1.0], [-2.0, 2.0]]])
    gt = np.array([[[0.0, 0.0], [0.0, 0.0]], [[1.0, 1.0], [1.0, -2.0]]])
    values, mask = l2_per_step(plans, gt)
    np.testing.assert_allclose(values, [[1.0, 5.0], [0.0, 5.0]])
    assert mask.dtype == bool and mask.all()


def test_masked_steps_are_zero_and_reported_in_the_mask():
    plans = np.ones((1, 3, 2))
    gt = np.zeros((1, 3, 2))
    gt_mask = np.array([[True, False, True]])
    values, mask = l2_per_step(plans, gt, gt_mask)
    np.testing.assert_allclose(values, [[np.sqrt(2.0), 0.0, np.sqrt(2.0)]])
    np.testing.assert_array_equal(mask, gt_mask)
    assert mask is not gt_mask


def test_l2_accepts_float32_and_returns_float64():
    plans = np.zeros((2, 12, 2), dtype=np.float32)
    values, _ = l2_per_step(plans, plans + np.float32(0.5))
    assert values.dtype == np.float64
    np.testing.assert_allclose(values, np.sqrt(0.5))


@pytest.mark.parametrize(
    ("plans", "gt", "gt_mask", "message"),
    [
        (np.zeros((2, 12, 2)), np.zeros((2, 11, 2)), None, "plans and gt"),
        (np.zeros((2, 12, 3)), np.zeros((2, 12, 3)), None, "plans"),
        (np.zeros((2, 12, 2)), np.full((2, 12, 2), np.nan), None, "gt"),
        (np.zeros((2, 12, 2)), np.zeros((2, 12, 2)), np.ones((2, 12)), "gt_mask"),
        (np.zeros((2, 12, 2)), np.zeros((2, 12, 2)), np.ones((2, 11), dtype=bool), "gt_mask"),
    ],
)
def test_bad_inputs_raise(plans, gt, gt_mask, message):
    with pytest.raises(ValueError, match=message):
        l2_per_step(plans, gt, gt_mask)


def test_inputs_are_not_mutated():
    rng = np.random.default_rng(0)
    plans, gt = rng.normal(size=(2, 4, 12, 2))
    plans_copy, gt_copy = plans.copy(), gt.copy()
    plans.setflags(write=False)
    gt.setflags(write=False)
    l2_per_step(plans, gt)
    np.testing.assert_array_equal(plans, plans_copy)
    np.testing.assert_array_equal(gt, gt_copy)
