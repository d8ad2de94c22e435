"""Plan anchors: k-means of the training split's ego futures, per command (SPEC §3).

Anchors are computed once by a function and handed to ``Planner(cfg, anchors)``, which keeps
them as the buffer ``anchors`` of its state dict, so a checkpoint carries its own anchors and no
module ever reads a dataset.

Decisions where the spec is silent:

- Samples: only those with a complete 12-step future (``training_anchors``); a padded future
  would pull centres towards artificial stops at the scene end.
- k-means: Lloyd's algorithm on the flattened (T * 2) positions, k-means++ seeding from
  ``numpy.random.default_rng(seed)``, at most ``MAX_ITERATIONS`` iterations, ties broken by the
  lowest index; an empty cluster is re-seeded with the point farthest from its centre. Same
  inputs and seed give bit-identical anchors.
- A command with fewer than K distinct trajectories keeps each of them as an anchor and fills the
  remaining slots from the global k-means (K centres over all samples, every command), taking
  greedily the global centre farthest from the anchors chosen so far. A command without any
  sample gets the global centres.
- Within a command the anchors are sorted by end point (forward y, then lateral x), so slot k has
  a stable meaning across runs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

if TYPE_CHECKING:
    from stabledrive.data.cache import PlanningCache

MAX_ITERATIONS = 100


def kmeans(points: NDArray[np.float64], num_clusters: int, seed: int) -> NDArray[np.float64]:
    """Deterministic k-means (k-means++ seeding, Lloyd iterations).

    Args:
        points: (N, F) float samples with at least ``num_clusters`` distinct rows.
        num_clusters: k.
        seed: seed of the k-means++ draw.

    Returns:
        (k, F) float64 centres (unsorted).
    """
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"kmeans: points must be (N, F), got shape {x.shape}")
    if len(np.unique(x, axis=0)) < num_clusters:
        raise ValueError(f"kmeans: need at least {num_clusters} distinct points, got "
                         f"{len(np.unique(x, axis=0))}")
    rng = np.random.default_rng(seed)
    centres = _kmeans_plus_plus(x, num_clusters, rng)
    assignment = np.full(len(x), -1)
    for _ in range(MAX_ITERATIONS):
        distance = _squared_distances(x, centres)  # (N, k)
        new_assignment = distance.argmin(axis=1)
        if np.array_equal(new_assignment, assignment):
            break
        assignment = new_assignment
        for cluster in range(num_clusters):
            members = assignment == cluster
            if members.any():
                centres[cluster] = x[members].mean(axis=0)
            else:  # an empty cluster takes the point worst served by its current centre
                worst = distance[np.arange(len(x)), assignment].argmax()
                centres[cluster] = x[worst]
                assignment[worst] = cluster
    return centres


def _kmeans_plus_plus(x: NDArray[np.float64], k: int,
                      rng: np.random.Generator) -> NDArray[np.float64]:
    centres = [x[rng.integers(len(x))]]
    # Each point's squared distance to its nearest chosen centre, updated with the newest centre
    # only (O(N k) in all; the minimum is exact, so the draws equal a full recomputation's).
    nearest = _squared_distances(x, centres[0][None])[:, 0]  # (N,)
    for _ in range(1, k):
        # Distinct points exist (checked by the caller), so some nearest distance is > 0.
        centres.append(x[rng.choice(len(x), p=nearest / nearest.sum())])
        nearest = np.minimum(nearest, _squared_distances(x, centres[-1][None])[:, 0])
    return np.stack(centres).copy()


def _squared_distances(x: NDArray[np.float64], centres: NDArray[np.float64]) -> NDArray:
    return ((x[:, None, :] - centres[None, :, :]) ** 2).sum(-1)  # (N, k)


def compute_anchors(ego_future_xy: NDArray | Tensor, command: NDArray | Tensor, num_modes: int,
                    seed: int, num_commands: int = 3) -> Tensor:
    """Plan anchors per command from ground-truth ego futures (see the module docstring).

    Args:
        ego_future_xy: (N, T, 2) future lidar-origin positions in each sample's current lidar
            frame [m] (complete futures of the training split).
        command: (N,) int command index per sample, 0 right, 1 left, 2 straight.
        num_modes: K anchors per command.
        seed: k-means++ seed.
        num_commands: C.

    Returns:
        (C, K, T, 2) float32 anchor positions [m].
    """
    xy = np.asarray(ego_future_xy, dtype=np.float64)
    cmd = np.asarray(command)
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"compute_anchors: ego_future_xy must be (N, T, 2), got {xy.shape}")
    if cmd.shape != (len(xy),) or not np.issubdtype(cmd.dtype, np.integer):
        raise ValueError(f"compute_anchors: command must be (N,) = ({len(xy)},) integer "
                         f"indices, got shape {cmd.shape} dtype {cmd.dtype}")
    if len(cmd) and (cmd.min() < 0 or cmd.max() >= num_commands):
        raise ValueError(f"compute_anchors: command indices must lie in [0, {num_commands})")
    if num_modes < 1:
        raise ValueError(f"compute_anchors: num_modes must be >= 1, got {num_modes}")
    N, T, _ = xy.shape
    flat = xy.reshape(N, T * 2)
    if len(np.unique(flat, axis=0)) < num_modes:
        raise ValueError(f"compute_anchors: need at least num_modes={num_modes} distinct "
                         f"trajectories over all commands, got {len(np.unique(flat, axis=0))}")
    global_centres = kmeans(flat, num_modes, seed)
    anchors = np.empty((num_commands, num_modes, T * 2))
    for c in range(num_commands):
        own = flat[cmd == c]
        distinct = np.unique(own, axis=0)
        if len(distinct) >= num_modes:
            chosen = kmeans(own, num_modes, seed)
        else:
            chosen = _fill_from(distinct, global_centres, num_modes)
        anchors[c] = _sorted_by_end_point(chosen.reshape(num_modes, T, 2)).reshape(num_modes, -1)
    return torch.from_numpy(anchors.reshape(num_commands, num_modes, T, 2)).to(torch.float32)


def _fill_from(chosen: NDArray[np.float64], pool: NDArray[np.float64], total: int) -> NDArray:
    """``chosen`` plus pool rows picked greedily farthest from the set so far, up to ``total``."""
    rows = list(chosen)
    remaining = list(range(len(pool)))
    while len(rows) < total:
        if rows:
            gaps = _squared_distances(pool[remaining], np.stack(rows)).min(axis=1)
            pick = remaining[int(gaps.argmax())]
        else:
            pick = remaining[0]
        rows.append(pool[pick])
        remaining.remove(pick)
    return np.stack(rows)


def _sorted_by_end_point(anchors: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, T, 2) anchors ordered by end-point forward y, then lateral x."""
    end = anchors[:, -1]
    return anchors[np.lexsort((end[:, 0], end[:, 1]))]


def training_anchors(cache: PlanningCache, indices: NDArray[np.int64], num_modes: int,
                     seed: int, num_commands: int = 3) -> Tensor:
    """``compute_anchors`` on the samples of ``indices`` that have a complete future.

    Args:
        cache: an open planning cache.
        indices: (N,) sample indices of the training split (e.g. ``split_indices("mini_train")``).
        num_modes, seed, num_commands: as in ``compute_anchors``.

    Returns:
        (C, K, T, 2) float32 anchors [m].
    """
    idx = np.asarray(indices, dtype=np.int64)
    idx = idx[cache.complete_future(idx)]
    return compute_anchors(cache.arrays["ego_future_xy"][idx],
                           cache.arrays["command"][idx].astype(np.int64), num_modes, seed,
                           num_commands)
