"""Paired scene-level bootstrap: hand-computed cases and a naive resampling loop."""

from __future__ import annotations

import numpy as np
import pytest

from stabledrive.metrics.bootstrap import horizon_mean, paired_scene_bootstrap


def test_two_equal_scenes_by_hand() -> None:
    # Scene a: difference 1 on both samples; scene b: difference 3. The three possible draws
    # {aa, ab, bb} give 1, 2, 3, each with probability >= 1/4, so the 95 % interval is [1, 3].
    a = np.array([[1.0], [1.0], [3.0], [3.0]])
    result = paired_scene_bootstrap(a, np.zeros_like(a), np.ones_like(a, bool),
                                    ["a", "a", "b", "b"])
    assert result.estimate == 2.0
    assert (result.low, result.high) == (1.0, 3.0)
    assert result.excludes_zero and result.num_scenes == 2 and result.num_resamples == 2000


def test_one_scene_marks_nothing() -> None:
    # Every resample of one scene is that scene: a zero-width interval at the estimate.
    a = np.array([[1.0], [3.0]])
    result = paired_scene_bootstrap(a, np.zeros_like(a), np.ones_like(a, bool), ["a", "a"])
    assert (result.low, result.high) == (2.0, 2.0) and result.num_scenes == 1
    assert not result.excludes_zero


def test_scenes_are_weighted_by_their_samples_by_hand() -> None:
    # Scene a: 1 sample with difference 0; scene b: 3 samples with difference 4.
    # Draws: aa -> 0, ab -> (0 + 3 * 4) / 4 = 3, bb -> 4; the pooled estimate is 3.
    a = np.array([[5.0], [6.0], [6.0], [6.0]])
    b = np.array([[5.0], [2.0], [2.0], [2.0]])
    result = paired_scene_bootstrap(a, b, np.ones_like(a, bool), ["a", "b", "b", "b"])
    assert result.estimate == 3.0
    assert (result.low, result.high) == (0.0, 4.0)
    assert not result.excludes_zero  # the interval touches zero


def test_horizon_mean_by_hand() -> None:
    values = np.array([[1.0, 10.0], [3.0, 99.0]])
    mask = np.array([[True, True], [True, False]])
    # Horizon 0: (1 + 3) / 2 = 2; horizon 1: 10 (the second value is masked); mean 6.
    assert horizon_mean(values, mask) == 6.0
    # Weights 1 and 3: horizon 0 (1 + 9) / 4 = 2.5; horizon 1: 10.
    assert horizon_mean(values, mask, [1, 3]) == 6.25
    assert np.isnan(horizon_mean(values, np.zeros_like(mask)))


def _naive_interval(a: np.ndarray, b: np.ndarray, mask: np.ndarray, scenes: np.ndarray,
                    resamples: int, seed: int) -> tuple[float, float]:
    """Concatenate the drawn scenes' samples and compute the statistic with plain loops."""
    labels = sorted(set(scenes.tolist()))
    draws = np.random.default_rng(seed).integers(0, len(labels), size=(resamples, len(labels)))
    differences = []
    for draw in draws:
        rows = [n for k in draw for n in range(len(scenes)) if scenes[n] == labels[k]]
        stats = []
        for values in (a, b):
            per_horizon = []
            for j in range(a.shape[1]):
                kept = [values[n, j] for n in rows if mask[n, j]]
                if kept:
                    per_horizon.append(sum(kept) / len(kept))
            stats.append(sum(per_horizon) / len(per_horizon) if per_horizon else None)
        if stats[0] is not None:
            differences.append(stats[0] - stats[1])
    low, high = np.quantile(differences, [0.025, 0.975])
    return float(low), float(high)


def test_matches_a_naive_resampling_loop() -> None:
    rng = np.random.default_rng(3)
    N, J = 40, 6
    scenes = np.array([f"scene-{k}" for k in rng.integers(0, 5, N)])
    a = rng.normal(2.0, 1.0, (N, J))
    b = a + rng.normal(0.3, 0.5, (N, J))
    mask = rng.random((N, J)) > 0.2
    result = paired_scene_bootstrap(a, b, mask, scenes, num_resamples=300, seed=7)
    low, high = _naive_interval(a, b, mask, scenes, 300, 7)
    assert result.low == pytest.approx(low, abs=1e-12)
    assert result.high == pytest.approx(high, abs=1e-12)
    assert result.estimate == pytest.approx(horizon_mean(a, mask) - horizon_mean(b, mask))


def test_seeded_and_paired() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(30, 6))
    scenes = np.repeat(np.arange(6), 5)
    mask = np.ones_like(a, bool)
    first = paired_scene_bootstrap(a, a + 0.5, mask, scenes, seed=1)
    assert first == paired_scene_bootstrap(a, a + 0.5, mask, scenes, seed=1)
    # Paired: a constant shift of every sample gives a zero-width interval at the shift.
    assert first.low == pytest.approx(-0.5) and first.high == pytest.approx(-0.5)
    other = paired_scene_bootstrap(a, rng.normal(size=(30, 6)), mask, scenes, seed=1)
    assert other.low < other.estimate < other.high


def test_bad_inputs_name_the_argument() -> None:
    ok = np.zeros((4, 2))
    mask = np.ones((4, 2), bool)
    scenes = np.array([0, 0, 1, 1])
    with pytest.raises(ValueError, match="share one"):
        paired_scene_bootstrap(ok, np.zeros((4, 3)), mask, scenes)
    with pytest.raises(ValueError, match="scenes"):
        paired_scene_bootstrap(ok, ok, mask, scenes[:3])
    with pytest.raises(ValueError, match="mask is all False"):
        paired_scene_bootstrap(ok, ok, ~mask, scenes)
    with pytest.raises(ValueError, match="confidence"):
        paired_scene_bootstrap(ok, ok, mask, scenes, confidence=1.0)
    with pytest.raises(ValueError, match="NaN"):
        paired_scene_bootstrap(np.full((4, 2), np.nan), ok, mask, scenes)
