"""Plan anchors: deterministic per-command k-means, the fill rule, the training-split helper."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stabledrive.models.anchors import compute_anchors, kmeans, training_anchors

T, K = 12, 6


def _straight(end_x: float, end_y: float) -> np.ndarray:
    """(T, 2) a straight line from the origin to (end_x, end_y)."""
    return np.linspace(0, 1, T + 1)[1:, None] * np.array([end_x, end_y])


def _blobs(centres: list[tuple[float, float]], per_blob: int, rng: np.random.Generator
           ) -> np.ndarray:
    trajectories = [_straight(*c) + rng.normal(0, 0.05, (T, 2))
                    for c in centres for _ in range(per_blob)]
    return np.stack(trajectories)


def test_kmeans_recovers_separated_clusters_deterministically() -> None:
    rng = np.random.default_rng(1)
    centres = [(0, 5), (0, 20), (0, 40), (10, 30), (-10, 30), (0, 70)]
    points = _blobs(centres, 20, rng).reshape(-1, 2 * T)
    first, second = kmeans(points, K, seed=3), kmeans(points, K, seed=3)
    np.testing.assert_array_equal(first, second)
    ends = sorted(map(tuple, np.round(first.reshape(K, T, 2)[:, -1], 0)))
    assert ends == sorted((float(x), float(y)) for x, y in centres)


def test_compute_anchors_per_command_sorted_and_float32() -> None:
    rng = np.random.default_rng(0)
    right = _blobs([(5 + i, 10 + 8 * i) for i in range(K)], 5, rng)
    left = _blobs([(-5 - i, 10 + 8 * i) for i in range(K)], 5, rng)
    straight = _blobs([(0, 5 + 10 * i) for i in range(K)], 5, rng)
    xy = np.concatenate([right, left, straight])
    command = np.repeat([0, 1, 2], len(right))
    anchors = compute_anchors(xy, command, K, seed=0)
    assert anchors.shape == (3, K, T, 2) and anchors.dtype == torch.float32
    end = anchors[:, :, -1]
    assert (end[0, :, 0] > 4).all() and (end[1, :, 0] < -4).all() and (end[2, :, 0].abs() < 1).all()
    assert (end[:, 1:, 1] >= end[:, :-1, 1]).all()  # sorted by forward end point
    torch.testing.assert_close(anchors, compute_anchors(xy, command, K, seed=0), rtol=0, atol=0)


def test_sparse_command_keeps_its_samples_and_fills_from_global() -> None:
    rng = np.random.default_rng(0)
    straight = _blobs([(0, 5 + 10 * i) for i in range(K)], 5, rng)
    right = np.stack([_straight(8, 20), _straight(12, 30)])  # only 2 right samples
    xy = np.concatenate([straight, right])
    command = np.array([2] * len(straight) + [0, 0])
    anchors = compute_anchors(xy, command, K, seed=0).numpy().astype(np.float64)
    flat = anchors[0].reshape(K, -1)
    for sample in right:  # both right samples are anchors of the right branch
        assert np.abs(flat - sample.reshape(1, -1)).max(axis=1).min() < 1e-5
    assert len(np.unique(np.round(flat, 4), axis=0)) == K  # the fill adds distinct anchors
    # Left has no sample: it gets the global centres.
    global_centres = np.sort(kmeans(xy.reshape(len(xy), -1), K, 0).reshape(K, T, 2)[:, -1, 1])
    np.testing.assert_allclose(np.sort(anchors[1, :, -1, 1]), global_centres, rtol=1e-6)


def test_compute_anchors_rejects_bad_input() -> None:
    xy = np.zeros((10, T, 2))
    with pytest.raises(ValueError, match="distinct"):
        compute_anchors(xy, np.zeros(10, int), K, seed=0)
    with pytest.raises(ValueError, match="command"):
        compute_anchors(np.random.default_rng(0).normal(size=(10, T, 2)), np.full(10, 3), K, 0)
    with pytest.raises(ValueError, match=r"\(N, T, 2\)"):
        compute_anchors(np.zeros((10, T)), np.zeros(10, int), K, 0)


def test_training_anchors_on_the_bundled_split(mini_cache) -> None:
    train = mini_cache.split_indices("mini_train")
    anchors = training_anchors(mini_cache, train, K, seed=0)
    assert anchors.shape == (3, K, T, 2) and bool(torch.isfinite(anchors).all())
    # Right turns end to the right, left turns to the left (SPEC §2 command rule, threshold 2 m).
    assert (anchors[0, :, -1, 0] >= 2.0 - 1e-4).all() and (anchors[1, :, -1, 0] <= -2.0).all()
    torch.testing.assert_close(anchors, training_anchors(mini_cache, train, K, seed=0),
                               rtol=0, atol=0)
