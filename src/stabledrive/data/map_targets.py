"""Map ground truth for the online map head: ``MapSource`` polylines in the current lidar frame.

For one sample: every polyline of the scene's ``MapSource`` whose kind is one of the head's
classes is moved into the sample's LIDAR_TOP frame (global (x, y, 0) through
``inv(lidar2global)``, as the planning cache moves its map chunks), clipped to the head's BEV
region of interest (x in [-roi_x/2, roi_x/2], y in [-roi_y/2, roi_y/2]; SparseDrive's 30 x 60 m),
and each piece left inside is resampled to N points evenly spaced in arc length, its direction
kept. A polyline that leaves and re-enters the ROI gives one instance per piece; pieces shorter
than ``min_length_m`` are dropped (a sliver at the ROI edge carries no shape to learn).

A GT instance is a map element clipped to the ROI, as in SparseDrive, not an arbitrary
arc-length chunk: the ``MapSource`` protocol only gives chunks, so the source is asked for short,
densely resampled chunks and a chunk whose first point is the previous chunk's last point (same
kind) is joined to it (``chunk_polyline`` cuts a polyline into exactly such a chain).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.data.maps import POLYLINE_KINDS, MapChunks, MapSource
from stabledrive.geometry import invert_se3, transform_points
from stabledrive.types import TensorContainer

if TYPE_CHECKING:
    from stabledrive.data.cache import PlanningCache

#: The source is asked for chunks of this arc length at ``SOURCE_CHUNK_POINTS`` points (0.5 m
#: apart), then consecutive chunks are joined back into whole polylines [m].
SOURCE_CHUNK_M = 10.0
SOURCE_CHUNK_POINTS = 21


def resample_polyline(points: NDArray[np.floating], num_points: int) -> NDArray[np.float64]:
    """``num_points`` points evenly spaced in arc length along a polyline (M, 2) -> (n, 2).

    The first and last points are kept; a polyline of zero length gives n copies of its point.
    """
    line = np.asarray(points, dtype=np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s = np.linspace(0.0, arc[-1], num_points)
    return np.stack([np.interp(s, arc, line[:, 0]), np.interp(s, arc, line[:, 1])], axis=-1)


def class_kind_indices(class_names: Sequence[str]) -> NDArray[np.int64]:
    """Index into ``POLYLINE_KINDS`` of each head class; a clear error for an unknown name."""
    unknown = [name for name in class_names if name not in POLYLINE_KINDS]
    if unknown:
        raise ValueError(f"map head classes {unknown} are not map-source kinds "
                         f"{list(POLYLINE_KINDS)}")
    return np.asarray([POLYLINE_KINDS.index(name) for name in class_names], dtype=np.int64)


def clip_polyline(line: NDArray[np.floating], roi_m: tuple[float, float]
                  ) -> list[NDArray[np.float64]]:
    """The pieces of a polyline (M, 2) inside the ROI rectangle centred on the origin.

    Liang-Barsky clipping of every segment at once; consecutive inside parts that join form one
    piece. Each piece keeps the polyline's direction; it starts/ends on the ROI edge where the
    line crosses it.

    Returns:
        A list of (M_i >= 2, 2) float64 pieces in order along the line.
    """
    p = np.asarray(line, dtype=np.float64)
    if len(p) < 2:
        return []
    start, delta = p[:-1], np.diff(p, axis=0)  # (S, 2)
    half = np.asarray([0.5 * roi_m[0], 0.5 * roi_m[1]])
    t_in = np.zeros(len(start))
    t_out = np.ones(len(start))
    for axis in range(2):
        d, s = delta[:, axis], start[:, axis]
        moving = d != 0
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (-half[axis] - s) / d, (half[axis] - s) / d
        low = np.where(moving, np.minimum(ta, tb), -np.inf)
        high = np.where(moving, np.maximum(ta, tb), np.inf)
        # A segment parallel to this axis' edges is inside iff its coordinate is.
        outside = ~moving & (np.abs(s) > half[axis])
        t_in = np.maximum(t_in, low)
        t_out = np.where(outside, -1.0, np.minimum(t_out, high))
    inside = t_in <= t_out
    pieces: list[NDArray[np.float64]] = []
    current: list[NDArray[np.float64]] = []
    for i in np.nonzero(inside)[0]:
        a = start[i] + t_in[i] * delta[i]
        b = start[i] + t_out[i] * delta[i]
        continues = bool(current) and t_in[i] == 0.0 and i > 0 and inside[i - 1] \
            and t_out[i - 1] == 1.0
        if not continues:
            if len(current) >= 2:
                pieces.append(np.stack(current))
            current = [a]
        current.append(b)
        if t_out[i] < 1.0:
            pieces.append(np.stack(current))
            current = []
    if len(current) >= 2:
        pieces.append(np.stack(current))
    return pieces


@dataclass(frozen=True)
class ScenePolylines:
    """A scene's whole map polylines in the global frame.

    Attributes:
        lines: one (M_i, 2) float64 array per polyline [m].
        kinds: (L,) int64 index into ``POLYLINE_KINDS``.
        centres: (L, 2) float64 centre of each polyline's bounding box [m].
        radii: (L,) float64 half-diagonal of that box [m] (a cheap far-away test).
    """

    lines: tuple[NDArray[np.float64], ...]
    kinds: NDArray[np.int64]
    centres: NDArray[np.float64]
    radii: NDArray[np.float64]


def join_chunks(chunks: MapChunks) -> ScenePolylines:
    """Join each chain of chunks (a chunk starting where the previous one of the same kind ends)
    into one polyline."""
    lines: list[NDArray[np.float64]] = []
    kinds: list[int] = []
    for points, kind in zip(np.asarray(chunks.points, dtype=np.float64), chunks.kind):
        if lines and kinds[-1] == int(kind) and np.array_equal(lines[-1][-1], points[0]):
            lines[-1] = np.concatenate([lines[-1], points[1:]])
        else:
            lines.append(points)
            kinds.append(int(kind))
    low = np.asarray([line.min(axis=0) for line in lines]).reshape(-1, 2)
    high = np.asarray([line.max(axis=0) for line in lines]).reshape(-1, 2)
    return ScenePolylines(lines=tuple(lines), kinds=np.asarray(kinds, dtype=np.int64),
                          centres=0.5 * (low + high),
                          radii=0.5 * np.linalg.norm(high - low, axis=1))


def scene_polylines(source: MapSource, scene_name: str) -> ScenePolylines:
    """The scene's polylines from ``source`` as whole polylines, 0.5 m apart."""
    return join_chunks(source.chunks(scene_name, SOURCE_CHUNK_M, SOURCE_CHUNK_POINTS))


@dataclass(frozen=True)
class SampleMapTargets:
    """The map GT of one sample.

    Attributes:
        points: (G, N, 2) float32 polylines [m], current lidar frame.
        labels: (G,) int64 index into the head's class names.
    """

    points: NDArray[np.float32]
    labels: NDArray[np.int64]


def clipped_pieces(polylines: ScenePolylines, lidar2global: NDArray[np.float64],
                   class_names: Sequence[str], roi_m: tuple[float, float],
                   min_length_m: float = 1.0) -> tuple[list[NDArray[np.float64]], list[int]]:
    """The parts of a scene's polylines inside one sample's ROI, in its lidar frame, unresampled.

    Args:
        polylines: the scene's whole polylines in the global frame (``scene_polylines``).
        lidar2global: (4, 4) float64 pose of the sample's LIDAR_TOP frame.
        class_names: the head's classes (``POLYLINE_KINDS`` names), label = position.
        roi_m: (x, y) ROI extent [m].
        min_length_m: shorter pieces are dropped [m].

    Returns:
        pieces (each (M_i, 2) [m]) and their labels, by source polyline, then along it.
    """
    kind_of_class = class_kind_indices(class_names)
    pose = np.asarray(lidar2global, dtype=np.float64)
    lidar_from_global = invert_se3(pose)
    reach = 0.5 * float(np.hypot(*roi_m))  # the ROI lies within this radius of the origin
    near = np.linalg.norm(polylines.centres - pose[:2, 3], axis=1) <= polylines.radii + reach + 1.0
    pieces, labels = [], []
    for index in np.nonzero(near)[0]:
        label = np.nonzero(kind_of_class == polylines.kinds[index])[0]
        if not len(label):
            continue
        local = transform_points(lidar_from_global, polylines.lines[index])
        for piece in clip_polyline(local, roi_m):
            if np.linalg.norm(np.diff(piece, axis=0), axis=1).sum() >= min_length_m:
                pieces.append(piece)
                labels.append(int(label[0]))
    return pieces, labels


def sample_map_targets(polylines: ScenePolylines, lidar2global: NDArray[np.float64],
                       class_names: Sequence[str], roi_m: tuple[float, float],
                       num_points: int, min_length_m: float = 1.0) -> SampleMapTargets:
    """One sample's map GT: ``clipped_pieces`` resampled to ``num_points`` each (see the module
    docstring; arguments as there).

    Returns:
        ``SampleMapTargets`` ordered by source polyline, then along it.
    """
    pieces, labels = clipped_pieces(polylines, lidar2global, class_names, roi_m, min_length_m)
    if not pieces:
        return SampleMapTargets(np.zeros((0, num_points, 2), np.float32), np.zeros(0, np.int64))
    return SampleMapTargets(
        np.stack([resample_polyline(piece, num_points) for piece in pieces]).astype(np.float32),
        np.asarray(labels, dtype=np.int64))


@dataclass(frozen=True)
class MapTargets(TensorContainer):
    """Map ground truth of a batch (losses and evaluation only), in each row's lidar frame.

    Attributes:
        points: (B, G, N, 2) float32 polylines [m] (zeros on padding).
        labels: (B, G) int64 index into the map head's classes.
        mask: (B, G) bool real polyline (False = padding).
    """

    points: Tensor
    labels: Tensor
    mask: Tensor

    _shapes = {"points": ("B", "G", "N", 2), "labels": ("B", "G"), "mask": ("B", "G")}
    _dtypes = {"points": torch.float32, "labels": torch.int64, "mask": torch.bool}

    @staticmethod
    def stack(samples: Sequence[SampleMapTargets], num_points: int) -> MapTargets:
        """Pad per-sample targets to the largest G of the batch."""
        G = max([len(s.labels) for s in samples] + [0])
        points = torch.zeros(len(samples), G, num_points, 2)
        labels = torch.zeros(len(samples), G, dtype=torch.int64)
        mask = torch.zeros(len(samples), G, dtype=torch.bool)
        for b, sample in enumerate(samples):
            count = len(sample.labels)
            points[b, :count] = torch.from_numpy(sample.points)
            labels[b, :count] = torch.from_numpy(sample.labels)
            mask[b, :count] = True
        return MapTargets(points=points, labels=labels, mask=mask)


class MapTargetBuilder:
    """Map GT of cache samples from a ``MapSource``, each scene's polylines read once.

    Args:
        cache: the planning cache (scene names and lidar poses of its samples).
        source: the map source (``LanesJsonMapSource`` for the bundled data).
        class_names, roi_m, num_points: the map head's classes, ROI [m] and points (N).
        min_length_m: clipped pieces shorter than this are dropped [m].
    """

    def __init__(self, cache: PlanningCache, source: MapSource, class_names: Sequence[str],
                 roi_m: tuple[float, float], num_points: int, min_length_m: float = 1.0) -> None:
        class_kind_indices(class_names)  # a clear error for an unknown class, now
        self.cache, self.source = cache, source
        self.class_names, self.roi_m, self.num_points = tuple(class_names), roi_m, num_points
        self.min_length_m = min_length_m
        self._scenes: dict[str, ScenePolylines] = {}

    def sample(self, index: int) -> SampleMapTargets:
        """The GT of cache sample ``index``."""
        scene = str(self.cache.arrays["scene_name"][index])
        if scene not in self._scenes:
            self._scenes[scene] = scene_polylines(self.source, scene)
        polylines = self._scenes[scene]
        if not polylines.lines:
            return SampleMapTargets(np.zeros((0, self.num_points, 2), np.float32),
                                    np.zeros(0, np.int64))
        return sample_map_targets(polylines, self.cache.arrays["lidar2global"][index],
                                  self.class_names, self.roi_m, self.num_points,
                                  self.min_length_m)

    def batch(self, indices: Sequence[int]) -> MapTargets:
        """``MapTargets`` of the given samples, padded."""
        return MapTargets.stack([self.sample(int(i)) for i in indices], self.num_points)
