"""The box parametrisation of the detector and its instance bank of k-means anchors.

Every 3D box of the detector (anchor, prediction, regression target) is a vector of
``BOX_PARAMETERS`` = 10 numbers in the current lidar frame (x right, y forward, z up):

    index  0  1  2  3      4      5      6         7         8   9
           x  y  z  log w  log l  log h  sin yaw   cos yaw   vx  vy
    unit   m  m  m  log m  log m  log m  -         -         m/s m/s

with l the extent along the heading (cos yaw, sin yaw), w across it, h vertical; yaw counter-
clockwise from +x (SPEC §2). The velocity is the box's own (global-frame) velocity expressed in
the lidar frame, not relative to the ego.

The instance bank holds N learned anchors (initialised by `kmeans_anchors`: k-means of the
training boxes' centres, each anchor with the mean log size of its cluster, yaw 0 and zero
velocity) and N learned instance features; it is plain parameters, no state between cycles
(that lives in `PerceptionState`).
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

__all__ = ["BOX_PARAMETERS", "COS", "InstanceBank", "LOG_H", "LOG_L", "LOG_W", "SIN", "VX", "VY",
           "X", "Y", "Z", "decode_boxes", "encode_boxes", "kmeans_anchors"]

X, Y, Z, LOG_W, LOG_L, LOG_H, SIN, COS, VX, VY = range(10)
BOX_PARAMETERS = 10
#: Sizes are clamped to this before the log so degenerate annotations stay finite [m].
MIN_SIZE_M = 1e-3
KMEANS_ITERATIONS = 50


def encode_boxes(center: Tensor, size: Tensor, yaw: Tensor, velocity: Tensor) -> Tensor:
    """Boxes -> parameters.

    Args:
        center: (..., 3) x, y, z [m]. size: (..., 3) w, l, h [m]. yaw: (...) [rad].
        velocity: (..., 2) vx, vy [m/s].

    Returns:
        (..., 10) the box layout of the module docstring.
    """
    return torch.cat([center, size.clamp(min=MIN_SIZE_M).log(), torch.sin(yaw)[..., None],
                      torch.cos(yaw)[..., None], velocity], dim=-1)


def decode_boxes(boxes: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Parameters -> (center (..., 3) [m], size w l h (..., 3) [m], yaw (...) [rad],
    velocity (..., 2) [m/s]); sin/cos need not be normalised."""
    return (boxes[..., X:Z + 1], boxes[..., LOG_W:LOG_H + 1].exp(),
            torch.atan2(boxes[..., SIN], boxes[..., COS]), boxes[..., VX:VY + 1])


def _squared_distances(points: NDArray[np.float64], centres: NDArray[np.float64]
                       ) -> NDArray[np.float64]:
    return ((points[:, None, :] - centres[None, :, :]) ** 2).sum(-1)  # (M, N)


def kmeans_anchors(boxes: Tensor, num_anchors: int, seed: int) -> Tensor:
    """Instance-bank anchors from training boxes (deterministic for a seed).

    k-means (k-means++ seeding from ``numpy.random.default_rng(seed)``, Lloyd iterations, an
    empty cluster re-seeded with the point farthest from its centre) of the box centres; each
    anchor gets the mean log size of its cluster, yaw 0 (sin 0, cos 1) and zero velocity.
    Anchors are sorted by distance from the lidar origin, so index i has a stable meaning.

    Args:
        boxes: (M, 10) training boxes in the box layout (any frame convention of the data).
        num_anchors: N (at most the number of distinct centres).
        seed: seed of the k-means++ draw.

    Returns:
        (N, 10) float32 anchors.
    """
    data = boxes.detach().cpu().double().numpy()
    centres_in = data[:, X:Z + 1]
    distinct = len(np.unique(centres_in, axis=0))
    if distinct < num_anchors:
        raise ValueError(f"kmeans_anchors: {num_anchors} anchors need at least as many distinct "
                         f"training box centres, got {distinct}; lower "
                         "perception.detector.num_anchors")
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(centres_in)))]
    # k-means++: draw proportionally to the squared distance to the nearest chosen centre,
    # kept up to date with the newest centre only (O(M N) in all, not O(M N^2))
    nearest = _squared_distances(centres_in, centres_in[chosen])[:, 0]
    while len(chosen) < num_anchors:
        chosen.append(int(rng.choice(len(centres_in), p=nearest / nearest.sum())))
        nearest = np.minimum(nearest, _squared_distances(centres_in,
                                                         centres_in[chosen[-1:]])[:, 0])
    centres = centres_in[chosen]
    assignment = np.full(len(centres_in), -1)
    for _ in range(KMEANS_ITERATIONS):
        distance = _squared_distances(centres_in, centres)
        new_assignment = distance.argmin(axis=1)
        if np.array_equal(new_assignment, assignment):
            break
        assignment = new_assignment
        for k in range(num_anchors):
            members = assignment == k
            if members.any():
                centres[k] = centres_in[members].mean(axis=0)
            else:
                farthest = int(distance[np.arange(len(centres_in)), assignment].argmax())
                centres[k] = centres_in[farthest]
    assignment = _squared_distances(centres_in, centres).argmin(axis=1)
    mean_log_size = data[:, LOG_W:LOG_H + 1].mean(axis=0)
    anchors = np.zeros((num_anchors, BOX_PARAMETERS))
    anchors[:, X:Z + 1] = centres
    for k in range(num_anchors):
        members = assignment == k
        anchors[k, LOG_W:LOG_H + 1] = (data[members, LOG_W:LOG_H + 1].mean(axis=0)
                                       if members.any() else mean_log_size)
    anchors[:, COS] = 1.0
    order = np.argsort(np.linalg.norm(anchors[:, X:Y + 1], axis=1), kind="stable")
    return torch.from_numpy(anchors[order]).float()


class InstanceBank(nn.Module):
    """N learned anchors (N, 10) and instance features (N, D): the detector's fresh queries.

    Args:
        anchors: (N, 10) initial anchors (`kmeans_anchors`), kept as the parameter ``anchors``
            so a checkpoint carries them.
        channels: D.
    """

    def __init__(self, anchors: Tensor, channels: int) -> None:
        super().__init__()
        if anchors.dim() != 2 or anchors.shape[1] != BOX_PARAMETERS:
            raise ValueError(f"InstanceBank: anchors must be (N, {BOX_PARAMETERS}), got "
                             f"{tuple(anchors.shape)}")
        self.anchors = nn.Parameter(anchors.detach().clone().float())
        self.features = nn.Parameter(torch.empty(anchors.shape[0], channels))
        nn.init.xavier_uniform_(self.features)

    @property
    def num_anchors(self) -> int:
        return int(self.anchors.shape[0])

    def forward(self, batch_size: int) -> tuple[Tensor, Tensor]:
        """(features (B, N, D), anchors (B, N, 10)) for every row."""
        return (self.features[None].expand(batch_size, -1, -1),
                self.anchors[None].expand(batch_size, -1, -1))
