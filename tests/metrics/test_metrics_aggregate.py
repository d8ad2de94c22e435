"""Per-step accumulation and the two reporting styles."""

import numpy as np
import pytest

from stabledrive.metrics.aggregate import (
    MetricAccumulator,
    cumulative_mean,
    momad_cumulative,
    paper_horizons,
)

STEPS = np.arange(1.0, 13.0)  # per-step means 1, 2, ..., 12


def upstream_style_table(per_step_mean):
    """The released MomAD table, re-derived: running means, then the 1-2-3 s average."""
    running = [float(np.mean(per_step_mean[: k + 1])) for k in range(len(per_step_mean))]
    return running, (running[1] + running[3] + running[5]) / 3


def test_cumulative_mean_is_the_running_mean():
    np.testing.assert_allclose(cumulative_mean(STEPS), (STEPS + 1.0) / 2.0)


def test_momad_cumulative_reports_whole_seconds_and_the_short_average():
    report = momad_cumulative(STEPS)
    assert list(report) == ["1s", "2s", "3s", "4s", "5s", "6s", "avg"]
    # Mean of steps 1..2T is (2T + 1) / 2.
    for second in range(1, 7):
        assert report[f"{second}s"] == pytest.approx((2 * second + 1) / 2)
    assert report["avg"] == pytest.approx((1.5 + 2.5 + 3.5) / 3)


def test_momad_cumulative_matches_the_upstream_table_on_random_values():
    per_step = np.random.default_rng(0).uniform(0.0, 3.0, size=12)
    running, average = upstream_style_table(per_step)
    report = momad_cumulative(per_step)
    for second in range(1, 7):
        assert report[f"{second}s"] == pytest.approx(running[2 * second - 1], abs=1e-15)
    assert report["avg"] == pytest.approx(average, abs=1e-15)


def test_paper_horizons_report_the_step_at_each_second_and_the_six_horizon_mean():
    report = paper_horizons(STEPS)
    assert list(report) == ["1s", "2s", "3s", "4s", "5s", "6s", "avg"]
    for second in range(1, 7):
        assert report[f"{second}s"] == 2 * second
    assert report["avg"] == pytest.approx(np.mean([2, 4, 6, 8, 10, 12]))


def test_paper_horizons_of_cumulative_values_average_all_six_seconds():
    report = paper_horizons(STEPS, cumulative=True)
    momad = momad_cumulative(STEPS)
    for second in range(1, 7):
        assert report[f"{second}s"] == momad[f"{second}s"]
    assert report["avg"] == pytest.approx(np.mean([1.5, 2.5, 3.5, 4.5, 5.5, 6.5]))


def test_eleven_steps_cover_five_seconds():
    # The aligned TPC has steps 1..11 only.
    assert list(paper_horizons(STEPS[:11])) == ["1s", "2s", "3s", "4s", "5s", "avg"]
    assert paper_horizons(STEPS[:11])["avg"] == pytest.approx(6.0)
    assert list(momad_cumulative(STEPS[:11])) == ["1s", "2s", "3s", "4s", "5s", "avg"]


def test_reporting_rejects_too_short_series():
    with pytest.raises(ValueError, match="avg"):
        momad_cumulative(STEPS[:4])
    with pytest.raises(ValueError, match="whole second"):
        paper_horizons(STEPS[:1])
    with pytest.raises(ValueError, match="per_step_mean"):
        cumulative_mean(np.zeros((2, 6)))


def test_accumulator_means_and_counts_with_step_masks():
    values = np.array([[1.0, 2.0, 3.0], [3.0, 100.0, 5.0]])
    mask = np.array([[True, True, True], [True, False, True]])
    means, counts = MetricAccumulator.empty(3).add(values, mask).finalize()
    np.testing.assert_allclose(means, [2.0, 2.0, 4.0])
    np.testing.assert_array_equal(counts, [2, 1, 2])
    assert counts.dtype == np.int64


def test_accumulator_with_sample_mask_and_bool_values():
    collisions = np.array([[True, False], [True, True], [False, False]])
    sample_mask = np.array([True, True, False])
    means, counts = MetricAccumulator.empty(2).add(collisions, sample_mask).finalize()
    np.testing.assert_allclose(means, [1.0, 0.5])
    np.testing.assert_array_equal(counts, [2, 2])


def test_accumulator_steps_without_values_are_nan():
    mask = np.array([[True, False]] * 2)
    means, counts = MetricAccumulator.empty(2).add(np.ones((2, 2)), mask).finalize()
    assert means[0] == 1.0 and np.isnan(means[1]) and counts[1] == 0


def test_accumulator_batches_merge_and_round_trip_like_one_pass():
    rng = np.random.default_rng(1)
    values = rng.uniform(size=(50, 12))
    mask = rng.random((50, 12)) < 0.8
    whole = MetricAccumulator.empty(12).add(values, mask)
    first = MetricAccumulator.empty(12).add(values[:20], mask[:20])
    second = MetricAccumulator.empty(12).add(values[20:], mask[20:])
    # An all-reduce sums the (2, S) arrays of the ranks.
    reduced = MetricAccumulator.from_array(first.to_array() + second.to_array())
    for combined in (first.merge(second), first.add(values[20:], mask[20:]), reduced):
        np.testing.assert_allclose(combined.sums, whole.sums, rtol=1e-14)
        np.testing.assert_array_equal(combined.counts, whole.counts)
    expected = [values[mask[:, step], step].mean() for step in range(12)]
    np.testing.assert_allclose(whole.finalize()[0], expected)


def test_accumulator_is_immutable():
    empty = MetricAccumulator.empty(2)
    empty.add(np.ones((3, 2)))
    np.testing.assert_array_equal(empty.sums, 0.0)
    np.testing.assert_array_equal(empty.counts, 0)


def test_accumulator_accepts_no_samples():
    accumulator = MetricAccumulator.empty(3).add(np.zeros((0, 3)), np.zeros(0, dtype=bool))
    means, counts = accumulator.finalize()
    assert np.isnan(means).all() and (counts == 0).all()


@pytest.mark.parametrize(
    ("values", "mask", "message"),
    [
        (np.ones((2, 4)), None, "values"),
        (np.ones((2, 3)), np.ones((2, 3)), "mask"),
        (np.ones((2, 3)), np.ones(3, dtype=bool), "mask"),
        (np.full((2, 3), np.nan), None, "non-finite"),
    ],
)
def test_accumulator_bad_inputs_raise(values, mask, message):
    with pytest.raises(ValueError, match=message):
        MetricAccumulator.empty(3).add(values, mask)


def test_accumulator_nan_under_a_false_mask_is_ignored():
    values = np.array([[1.0, np.nan]])
    means, _ = MetricAccumulator.empty(2).add(values, np.array([[True, False]])).finalize()
    assert means[0] == 1.0


def test_accumulator_rejects_mismatched_merge_and_bad_arrays():
    with pytest.raises(ValueError, match="steps"):
        MetricAccumulator.empty(2).merge(MetricAccumulator.empty(3))
    with pytest.raises(ValueError, match="from_array"):
        MetricAccumulator.from_array(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="whole numbers"):
        MetricAccumulator(np.zeros(2), np.array([0.5, 1.0]))
