"""Accumulating per-step metrics and reporting them per horizon (SPEC §5).

Per-step values are accumulated as float64 sums with integer counts (:class:`MetricAccumulator`),
so batches and ranks combine by plain addition. Per-step means then go through one of two
named reporting styles:

- :func:`momad_cumulative`: the MomAD / ST-P3 table. The value "at T s" is the mean of the
  per-step means over steps 1 .. 2T (cumulative), and "avg" is the mean of the 1, 2 and 3 s
  values. Collision rates use the same formula on the per-step rates.
- :func:`paper_horizons`: the StableDrive paper's tables. The value at T s is the per-step mean
  at step 2T (or, with ``cumulative=True``, the MomAD cumulative value), and "avg" is the mean
  over all whole-second horizons (1 .. 6 s for T = 12 steps).

Both return plain fractions/metres; scale collision rates by 100 for percent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STEPS_PER_SECOND = 2
# MomAD's "avg" column: the cumulative values at these horizons [s].
MOMAD_AVERAGE_HORIZONS_S = (1, 2, 3)


def cumulative_mean(per_step_mean: np.ndarray) -> np.ndarray:
    """Running mean of per-step means: output[k] = mean(per_step_mean[: k + 1]).

    Args:
        per_step_mean: (T,) float per-step means.

    Returns:
        (T,) float64, the MomAD table columns at 0.5 s .. T/2 s.
    """
    per_step_mean = _as_series(per_step_mean)
    return np.array([per_step_mean[: k + 1].mean() for k in range(per_step_mean.shape[0])])


def momad_cumulative(
    per_step_mean: np.ndarray,
    steps_per_second: int = STEPS_PER_SECOND,
) -> dict[str, float]:
    """MomAD / ST-P3 reporting: cumulative mean up to each whole second, and its 1-2-3 s "avg".

    Args:
        per_step_mean: (T,) float per-step means (step k at k / steps_per_second s).
        steps_per_second: steps per second of horizon.

    Returns:
        {"1s": ..., "2s": ..., ..., "avg": ...} for every whole second the steps cover;
        "avg" needs at least 3 s of steps.
    """
    cumulative = cumulative_mean(per_step_mean)
    horizons = _whole_seconds(cumulative.shape[0], steps_per_second)
    if horizons[-1] < max(MOMAD_AVERAGE_HORIZONS_S):
        raise ValueError(
            f"momad_cumulative: the 'avg' needs {max(MOMAD_AVERAGE_HORIZONS_S)} s of steps, "
            f"got {cumulative.shape[0]} steps"
        )
    report = {f"{second}s": float(cumulative[second * steps_per_second - 1]) for second in horizons}
    report["avg"] = sum(report[f"{second}s"] for second in MOMAD_AVERAGE_HORIZONS_S) / len(
        MOMAD_AVERAGE_HORIZONS_S
    )
    return report


def paper_horizons(
    per_step_mean: np.ndarray,
    steps_per_second: int = STEPS_PER_SECOND,
    *,
    cumulative: bool = False,
) -> dict[str, float]:
    """StableDrive paper reporting: a value at each whole second, and their mean ("Avg.").

    Args:
        per_step_mean: (T,) float per-step means (step k at k / steps_per_second s).
        steps_per_second: steps per second of horizon.
        cumulative: report the MomAD cumulative value at each second instead of the per-step
            mean at that second. The rows the paper copies from MomAD's README are of this kind
            (e.g. MomAD's L2 "Avg." 1.41 is the mean of its six cumulative values).

    Returns:
        {"1s": value at step steps_per_second, ..., "avg": mean of all those values}.
    """
    per_step_mean = _as_series(per_step_mean)
    series = cumulative_mean(per_step_mean) if cumulative else per_step_mean
    horizons = _whole_seconds(series.shape[0], steps_per_second)
    report = {f"{second}s": float(series[second * steps_per_second - 1]) for second in horizons}
    report["avg"] = float(np.mean([report[f"{second}s"] for second in horizons]))
    return report


@dataclass(frozen=True, eq=False)
class MetricAccumulator:
    """Per-step sums and counts of one metric, immutable; ``add`` and ``merge`` return new ones.

    Attributes:
        sums: (S,) float64 sum of the valid values at each step.
        counts: (S,) int64 number of valid values at each step.
    """

    sums: np.ndarray
    counts: np.ndarray

    def __post_init__(self) -> None:
        sums = np.asarray(self.sums, dtype=np.float64)
        counts = np.asarray(self.counts)
        if sums.ndim != 1 or counts.shape != sums.shape:
            raise ValueError(
                f"MetricAccumulator: sums and counts must both be (S,), got {sums.shape} and "
                f"{counts.shape}"
            )
        if (counts < 0).any() or not np.array_equal(counts, np.round(counts)):
            raise ValueError("MetricAccumulator: counts must be non-negative whole numbers")
        object.__setattr__(self, "sums", sums.copy())
        object.__setattr__(self, "counts", counts.astype(np.int64))

    @classmethod
    def empty(cls, num_steps: int) -> MetricAccumulator:
        """An accumulator with zero sums and counts over ``num_steps`` steps."""
        return cls(np.zeros(num_steps), np.zeros(num_steps, dtype=np.int64))

    @property
    def num_steps(self) -> int:
        return int(self.sums.shape[0])

    def add(self, values: np.ndarray, mask: np.ndarray | None = None) -> MetricAccumulator:
        """Add per-sample values (bool collisions count as 0/1).

        Args:
            values: (N, S) per-sample per-step values.
            mask: (N, S) or (N,) bool; only True entries are added (default: all).

        Returns:
            A new accumulator with the values added.
        """
        values = np.asarray(values)
        if values.ndim != 2 or values.shape[1] != self.num_steps:
            raise ValueError(
                f"MetricAccumulator.add: values must be (N, {self.num_steps}), got {values.shape}"
            )
        values = values.astype(np.float64)
        if mask is None:
            mask = np.ones(values.shape, dtype=bool)
        else:
            mask = np.asarray(mask)
            if mask.dtype != bool or mask.shape not in (values.shape, values.shape[:1]):
                raise ValueError(
                    f"MetricAccumulator.add: mask must be bool (N, S) or (N,) for values "
                    f"{values.shape}, "
                    f"got {mask.dtype} {mask.shape}"
                )
            if mask.ndim == 1:
                mask = np.broadcast_to(mask[:, None], values.shape)
        if not np.isfinite(values[mask]).all():
            raise ValueError(
                "MetricAccumulator.add: values contain non-finite entries under the mask"
            )
        return MetricAccumulator(
            self.sums + np.where(mask, values, 0.0).sum(axis=0),
            self.counts + mask.sum(axis=0),
        )

    def merge(self, other: MetricAccumulator) -> MetricAccumulator:
        """The sum of two accumulators (e.g. from two batches or ranks)."""
        if other.num_steps != self.num_steps:
            raise ValueError(
                f"MetricAccumulator.merge: {self.num_steps} steps vs {other.num_steps}"
            )
        return MetricAccumulator(self.sums + other.sums, self.counts + other.counts)

    def to_array(self) -> np.ndarray:
        """(2, S) float64 [sums; counts], ready for an all-reduce sum (counts exact below 2**53)."""
        return np.stack([self.sums, self.counts.astype(np.float64)])

    @classmethod
    def from_array(cls, array: np.ndarray) -> MetricAccumulator:
        """Inverse of :meth:`to_array`."""
        array = np.asarray(array, dtype=np.float64)
        if array.ndim != 2 or array.shape[0] != 2:
            raise ValueError(f"MetricAccumulator.from_array: expected (2, S), got {array.shape}")
        return cls(array[0], array[1])

    def finalize(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-step means and counts.

        Returns:
            means: (S,) float64 sums / counts; NaN where the count is 0.
            counts: (S,) int64.
        """
        with np.errstate(invalid="ignore", divide="ignore"):
            means = np.where(self.counts > 0, self.sums / self.counts, np.nan)
        return means, self.counts.copy()


def _as_series(per_step_mean: np.ndarray) -> np.ndarray:
    per_step_mean = np.asarray(per_step_mean, dtype=np.float64)
    if per_step_mean.ndim != 1 or per_step_mean.shape[0] == 0:
        raise ValueError(
            f"per_step_mean must have shape (T,) with T >= 1, got {per_step_mean.shape}"
        )
    return per_step_mean


def _whole_seconds(num_steps: int, steps_per_second: int) -> list[int]:
    if steps_per_second < 1:
        raise ValueError(f"steps_per_second must be >= 1, got {steps_per_second}")
    horizons = list(range(1, num_steps // steps_per_second + 1))
    if not horizons:
        raise ValueError(
            f"{num_steps} steps cover no whole second at {steps_per_second} steps per second"
        )
    return horizons
