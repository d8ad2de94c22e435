"""Paired scene-level bootstrap of the difference between two planners' metrics (pure numpy).

Samples of one scene are correlated (consecutive cycles of one drive), so resampling them one by
one would understate the spread. :func:`paired_scene_bootstrap` resamples **scenes** with
replacement, takes every sample of a drawn scene as often as the scene was drawn, and evaluates
both planners on the same draw (paired). The statistic is the table's "avg": the mean over the
reported horizons of each horizon's masked sample mean,

    stat(values, mask, w) = mean_j ( sum_n w_n m_nj v_nj / sum_n w_n m_nj ),

with w_n the number of times sample n's scene was drawn. The interval is the percentile
interval of stat(a) - stat(b) over the draws. Draws come from ``numpy.random.default_rng(seed)``,
so the same inputs and seed give the same interval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Resamples of the reproduce tables' intervals.
DEFAULT_RESAMPLES = 2000


@dataclass(frozen=True)
class PairedDifference:
    """The difference a - b of a horizon-averaged metric, with a scene-bootstrap interval.

    Attributes:
        estimate: stat(a) - stat(b) on the evaluated samples (the tables' difference), in the
            metric's unit.
        low, high: the percentile interval of the bootstrap differences, same unit.
        confidence: the interval's nominal coverage (0.95).
        num_scenes: scenes resampled.
        num_resamples: bootstrap draws with a defined statistic.
        seed: the generator seed of the draws.
    """

    estimate: float
    low: float
    high: float
    confidence: float
    num_scenes: int
    num_resamples: int
    seed: int

    @property
    def excludes_zero(self) -> bool:
        """The interval lies strictly on one side of zero, from at least two scenes (one
        scene resampled is always itself: its zero-width interval is no evidence)."""
        return self.num_scenes >= 2 and (self.low > 0.0 or self.high < 0.0)


def horizon_mean(values: ArrayLike, mask: ArrayLike, weights: ArrayLike | None = None
                 ) -> float:
    """mean_j( sum_n w_n m_nj v_nj / sum_n w_n m_nj ) over the horizons j that have a sample.

    Args:
        values: (N, J) per-sample values at the reported horizons.
        mask: (N, J) bool, the value counts.
        weights: (N,) non-negative sample weights (default: ones).

    Returns:
        The statistic; NaN when no horizon has a weighted sample.
    """
    values = np.asarray(values, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    w = np.ones(len(values)) if weights is None else np.asarray(weights, dtype=np.float64)
    counts = (w[:, None] * mask).sum(axis=0)  # (J,)
    sums = (w[:, None] * np.where(mask, values, 0.0)).sum(axis=0)  # (J,)
    present = counts > 0
    if not present.any():
        return float("nan")
    return float((sums[present] / counts[present]).mean())


def paired_scene_bootstrap(values_a: ArrayLike, values_b: ArrayLike, mask: ArrayLike,
                           scenes: ArrayLike, *, num_resamples: int = DEFAULT_RESAMPLES,
                           confidence: float = 0.95, seed: int = 0) -> PairedDifference:
    """Scene-bootstrap interval of horizon_mean(a) - horizon_mean(b) (module docstring).

    Args:
        values_a, values_b: (N, J) the two planners' per-sample values on the same samples and
            horizons (e.g. L2 [m] at 1 .. 6 s).
        mask: (N, J) bool, which values count (the same for both planners: it depends on the
            data, not the plans).
        scenes: (N,) the scene of each sample (any hashable labels).
        num_resamples: bootstrap draws R.
        confidence: nominal coverage of the percentile interval, in (0, 1).
        seed: seed of ``numpy.random.default_rng``.

    Returns:
        A ``PairedDifference``. Draws whose statistic is undefined (no drawn sample counts at
        any horizon) are left out of the interval.

    Raises:
        ValueError: shapes disagree, no sample counts, or a bad ``num_resamples``/
            ``confidence``.
    """
    a = np.asarray(values_a, dtype=np.float64)
    b = np.asarray(values_b, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    scenes = np.asarray(scenes)
    if a.ndim != 2 or a.shape != b.shape or a.shape != mask.shape:
        raise ValueError(f"paired_scene_bootstrap: values_a, values_b and mask must share one "
                         f"(N, J) shape, got {a.shape}, {b.shape}, {mask.shape}")
    if scenes.shape != (len(a),):
        raise ValueError(f"paired_scene_bootstrap: scenes must have shape ({len(a)},), got "
                         f"{scenes.shape}")
    if num_resamples < 1:
        raise ValueError(f"paired_scene_bootstrap: num_resamples must be >= 1, got "
                         f"{num_resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"paired_scene_bootstrap: confidence must be in (0, 1), got "
                         f"{confidence}")
    if not mask.any():
        raise ValueError("paired_scene_bootstrap: no value counts (mask is all False)")
    finite = np.isfinite(a[mask]).all() and np.isfinite(b[mask]).all()
    if not finite:
        raise ValueError("paired_scene_bootstrap: values contain NaN or inf where mask is True")

    labels, scene_of = np.unique(scenes, return_inverse=True)  # scene_of: (N,)
    S = len(labels)
    # Per-scene sums and counts (S, J): a draw's statistic is a weighted sum over scenes.
    counts = np.zeros((S, mask.shape[1]))
    sums_a, sums_b = np.zeros_like(counts), np.zeros_like(counts)
    np.add.at(counts, scene_of, mask.astype(np.float64))
    np.add.at(sums_a, scene_of, np.where(mask, a, 0.0))
    np.add.at(sums_b, scene_of, np.where(mask, b, 0.0))

    rng = np.random.default_rng(seed)
    draws = rng.integers(0, S, size=(num_resamples, S))  # (R, S) drawn scene indices
    times = np.zeros((num_resamples, S))  # (R, S) how often each scene was drawn
    np.add.at(times, (np.repeat(np.arange(num_resamples), S), draws.ravel()), 1.0)
    drawn_counts = times @ counts  # (R, J)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio_a = (times @ sums_a) / drawn_counts
        ratio_b = (times @ sums_b) / drawn_counts
    present = drawn_counts > 0
    defined = present.any(axis=1)
    differences = _masked_row_mean(ratio_a - ratio_b, present)[defined]  # (R',)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(differences, [tail, 1.0 - tail])
    estimate = horizon_mean(a, mask) - horizon_mean(b, mask)
    return PairedDifference(estimate=float(estimate), low=float(low), high=float(high),
                            confidence=confidence, num_scenes=S,
                            num_resamples=int(defined.sum()), seed=seed)


def _masked_row_mean(values: NDArray[np.float64], mask: NDArray[np.bool_]) -> NDArray:
    """Row means of ``values`` over the True entries of ``mask`` (NaN for empty rows)."""
    total = np.where(mask, values, 0.0).sum(axis=1)
    count = mask.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / count
