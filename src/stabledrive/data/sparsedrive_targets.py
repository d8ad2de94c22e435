"""The training ground truth of the SparseDrive camera model, per sample, in upstream's layout.

Built from the planning cache and the map source only from the sample's current GT (boxes at
time t, the map around the ego) and its future GT (agents' and the ego's future positions):
these go to the losses, never to the model. Everything is in the sample's current LIDAR_TOP
frame (x right, y forward) [m]. The rules are upstream's train pipeline (``sparsedrive_small_
stage2.py``): boxes of the 10 detection classes with lidar points within 55 m
(``CircleObjectRangeFilter``); map elements clipped to the 30 x 60 m ROI, resampled to 20
points, each with every point ordering (``VectorizeMap(permute=True)``); the ego's and agents'
future per-step displacements with validity masks.

Map classes: upstream's ped_crossing / divider (lane and road dividers) / boundary
(``UPSTREAM_MAP_CLASSES``). Where a scene's map comes from the nuScenes map expansion they are
upstream's classes; from the bundled lanes (no pedestrian crossings) they are labelled
"bundled-lanes fallback classes" (``SparseDriveTargets.map_classes_label``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.camera_types import detection_labels
from stabledrive.data.map_expansion import MAP_NAME_PREFIX, map_source_for_cache
from stabledrive.data.map_targets import MapTargetBuilder
from stabledrive.data.maps import (BUNDLED_CLASSES_LABEL, UPSTREAM_CLASSES_LABEL,
                                   UPSTREAM_MAP_CLASSES)
from stabledrive.types import TensorContainer

if TYPE_CHECKING:
    from stabledrive.data.cache import PlanningCache

__all__ = ["NO_MAP_LABEL", "NUM_COMMANDS", "SparseDriveBatchTargets", "SparseDriveTargetBuilder",
           "SparseDriveTargets", "collate_targets", "point_orderings", "sparsedrive_targets"]

NO_MAP_LABEL = "no map"
#: Boxes farther than this from the ego are not targets [m] (``class_dist_thred`` 55).
BOX_RANGE_M = 55.0
#: The map ROI (x, y) [m] and points per element (``roi_size``, ``num_sample``).
MAP_ROI_M = (30.0, 60.0)
MAP_POINTS = 20
#: Upstream keeps every clipped piece; this only drops a zero-length touch of the ROI edge
#: (shapely's clip returns a point there, not a line) [m].
UPSTREAM_MIN_PIECE_M = 1e-6
#: The coordinate of an open line's padding orderings (upstream's ``permute_line`` 1e5) [m].
ORDERING_PADDING = 1e5
#: Driving commands of the one-hot ``command`` [right, left, straight].
NUM_COMMANDS = 3
#: Upstream's ego status (CAN-bus accel, rotation rate, velocity, steering): 10 numbers.
EGO_STATUS_DIMS = 10
#: A closed element's first and last points agree within this [m].
_CLOSED_ATOL_M = 1e-3


def point_orderings(line: NDArray[np.floating], padding: float = ORDERING_PADDING
                    ) -> NDArray[np.float64]:
    """Every point ordering of one map element: (N, 2) -> (2 (N - 1), N, 2) [m].

    A closed element (first point equals the last within 1 mm) starts at each of its N - 1
    distinct points in both directions and is closed again; an open one is forward, then
    reversed, then rows of ``padding`` (far from any prediction, so never the best ordering).
    """
    points = np.asarray(line, dtype=np.float64)
    num_points = len(points)
    if np.allclose(points[0], points[-1], atol=_CLOSED_ATOL_M):
        ring = points[:-1]
        rows = [np.roll(ring, shift, axis=0) for shift in range(num_points - 1)]
        rows += [np.roll(ring[::-1], shift, axis=0) for shift in range(num_points - 1)]
        opened = np.stack(rows)
        return np.concatenate([opened, opened[:, :1]], axis=1)
    out = np.full((2 * (num_points - 1), num_points, 2), padding)
    out[0], out[1] = points, points[::-1]
    return out


@dataclass(frozen=True)
class SparseDriveTargets(TensorContainer):
    """One sample's training ground truth (G boxes, M map elements, P = 2 (N - 1) orderings of
    N points, Ta agent steps, T ego steps), current lidar frame (x right, y forward).

    Attributes:
        boxes: (G, 9) float32 [x, y, z (box centre) [m], size (length, width, height) [m],
            yaw [rad], vx, vy [m/s] (0 where unknown)].
        labels: (G,) int64 index into ``DETECTION_CLASSES``.
        agent_increments: (G, Ta, 2) float32 each box's future per-step displacements [m]
            (step 0 from the current position; 0 where the step is unknown).
        agent_mask: (G, Ta) bool known future steps.
        map_orderings: (M, P, N, 2) float32 every point ordering of each element [m]
            (``point_orderings``).
        map_labels: (M,) int64 index into the map classes.
        ego_increments: (T, 2) float32 the ego's future per-step displacements [m] (0 where
            the step is unknown).
        ego_mask: (T,) bool known future steps (False past the scene's end).
        command: (3,) float32 one-hot driving command [right, left, straight].
        ego_status: (10,) float32 the ego-status target: zeros (the cache has no CAN bus;
            upstream writes zeros then too).
        map_classes_label: what the map classes are (``UPSTREAM_CLASSES_LABEL`` from the map
            expansion, ``BUNDLED_CLASSES_LABEL`` from the bundled lanes, or "no map").
    """

    boxes: Tensor
    labels: Tensor
    agent_increments: Tensor
    agent_mask: Tensor
    map_orderings: Tensor
    map_labels: Tensor
    ego_increments: Tensor
    ego_mask: Tensor
    command: Tensor
    ego_status: Tensor
    map_classes_label: str

    _shapes = {"boxes": ("G", 9), "labels": ("G",), "agent_increments": ("G", "Ta", 2),
               "agent_mask": ("G", "Ta"), "map_orderings": ("M", "P", "N", 2),
               "map_labels": ("M",), "ego_increments": ("T", 2), "ego_mask": ("T",),
               "command": (NUM_COMMANDS,), "ego_status": (EGO_STATUS_DIMS,)}
    _dtypes = {"boxes": torch.float32, "labels": torch.int64,
               "agent_increments": torch.float32, "agent_mask": torch.bool,
               "map_orderings": torch.float32, "map_labels": torch.int64,
               "ego_increments": torch.float32, "ego_mask": torch.bool,
               "command": torch.float32, "ego_status": torch.float32}


@dataclass(frozen=True)
class SparseDriveBatchTargets:
    """A batch of ``SparseDriveTargets``: per-sample tuples where G and M vary, stacked ego
    fields (B samples; fields as ``SparseDriveTargets``).

    Attributes:
        boxes, labels, agent_increments, agent_mask, map_orderings, map_labels: B-tuples of
            the per-sample tensors.
        ego_increments: (B, T, 2) float32 [m]; ego_mask: (B, T) bool.
        command: (B, 3) float32 one-hot; ego_status: (B, 10) float32.
        map_classes_labels: B-tuple of ``map_classes_label``.
    """

    boxes: tuple[Tensor, ...]
    labels: tuple[Tensor, ...]
    agent_increments: tuple[Tensor, ...]
    agent_mask: tuple[Tensor, ...]
    map_orderings: tuple[Tensor, ...]
    map_labels: tuple[Tensor, ...]
    ego_increments: Tensor
    ego_mask: Tensor
    command: Tensor
    ego_status: Tensor
    map_classes_labels: tuple[str, ...]

    def to(self, device: torch.device | str) -> SparseDriveBatchTargets:
        """Every tensor on ``device``."""
        def moved(parts: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
            return tuple(part.to(device) for part in parts)

        return SparseDriveBatchTargets(
            moved(self.boxes), moved(self.labels), moved(self.agent_increments),
            moved(self.agent_mask), moved(self.map_orderings), moved(self.map_labels),
            self.ego_increments.to(device), self.ego_mask.to(device), self.command.to(device),
            self.ego_status.to(device), self.map_classes_labels)


def collate_targets(samples: Sequence[SparseDriveTargets]) -> SparseDriveBatchTargets:
    """B samples' targets -> one batch (all with the same number T of ego steps)."""
    if not samples:
        raise ValueError("collate_targets: no samples")
    steps = {len(sample.ego_increments) for sample in samples}
    if len(steps) != 1:
        raise ValueError(f"collate_targets: the samples' ego_increments have different step "
                         f"counts {sorted(steps)}; build them with one ego_steps")
    return SparseDriveBatchTargets(
        boxes=tuple(s.boxes for s in samples), labels=tuple(s.labels for s in samples),
        agent_increments=tuple(s.agent_increments for s in samples),
        agent_mask=tuple(s.agent_mask for s in samples),
        map_orderings=tuple(s.map_orderings for s in samples),
        map_labels=tuple(s.map_labels for s in samples),
        ego_increments=torch.stack([s.ego_increments for s in samples]),
        ego_mask=torch.stack([s.ego_mask for s in samples]),
        command=torch.stack([s.command for s in samples]),
        ego_status=torch.stack([s.ego_status for s in samples]),
        map_classes_labels=tuple(s.map_classes_label for s in samples))


class SparseDriveTargetBuilder:
    """``SparseDriveTargets`` of cache samples (each scene's map read once).

    Args:
        cache: the planning cache (its agents, ego future, commands and lidar poses).
        dataroot: the nuScenes dataroot holding ``maps/`` (expansion or bundled lanes).
        ego_steps: T, the ego's future steps (6: 3 s, upstream; 12: 6 s, MomAD's variant).
        agent_steps: Ta, the agents' future steps (upstream's ``fut_ts`` 12).
        map_classes: class name -> the ``POLYLINE_KINDS`` it is made of, in label order.
        box_range_m, map_roi_m, map_points: box range [m], map ROI (x, y) [m], points N.
        map_min_length_m: clipped map pieces shorter than this are dropped [m].
    """

    def __init__(self, cache: PlanningCache, dataroot: str | Path, *, ego_steps: int,
                 agent_steps: int,
                 map_classes: Mapping[str, Sequence[str]] = UPSTREAM_MAP_CLASSES,
                 box_range_m: float = BOX_RANGE_M,
                 map_roi_m: tuple[float, float] = MAP_ROI_M, map_points: int = MAP_POINTS,
                 map_min_length_m: float = UPSTREAM_MIN_PIECE_M) -> None:
        horizon = cache.arrays["ego_future_increments"].shape[1]
        for name, steps in (("ego_steps", ego_steps), ("agent_steps", agent_steps)):
            if not 0 < steps <= horizon:
                raise ValueError(f"SparseDriveTargetBuilder: {name}={steps} must be in "
                                 f"1..{horizon} (the cache's horizon_steps)")
        if map_points < 2 or not map_classes:
            raise ValueError(f"SparseDriveTargetBuilder: map_points={map_points} must be >= 2 "
                             f"and map_classes {dict(map_classes)} non-empty")
        self.cache, self.ego_steps, self.agent_steps = cache, ego_steps, agent_steps
        self.box_range_m = box_range_m
        kinds = [kind for members in map_classes.values() for kind in members]
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"SparseDriveTargetBuilder: map_classes {dict(map_classes)} "
                             "name a map kind twice")
        # The builder labels by kind; each kind's label is then its class's position.
        self.label_of_kind = torch.as_tensor(
            [label for label, members in enumerate(map_classes.values()) for _ in members],
            dtype=torch.int64)
        self.map_source = map_source_for_cache(cache, dataroot)
        self.map_builder = MapTargetBuilder(cache, self.map_source, kinds, map_roi_m,
                                            map_points, map_min_length_m)

    def sample(self, index: int) -> SparseDriveTargets:
        """The targets of cache sample ``index``."""
        if not 0 <= index < self.cache.num_samples:
            raise ValueError(f"SparseDriveTargetBuilder.sample: index {index} is not a sample "
                             f"of the cache ({self.cache.num_samples} samples)")
        arrays = self.cache.arrays
        start, stop = (int(x) for x in self.cache.offsets["agent_counts"][index:index + 2])
        rows = np.arange(start, stop)
        labels, is_class = detection_labels(arrays["agent_category"][rows])
        near = np.linalg.norm(arrays["agent_xy"][rows], axis=-1) <= self.box_range_m
        keep = is_class & (arrays["agent_num_lidar_pts"][rows] > 0) & near
        rows, labels = rows[keep], labels[keep]
        velocity = np.where(arrays["agent_box_velocity_mask"][rows][:, None],
                            arrays["agent_box_velocity"][rows], 0.0)
        boxes = np.concatenate([arrays["agent_xy"][rows], arrays["agent_z"][rows][:, None],
                                arrays["agent_size"][rows], arrays["agent_yaw"][rows][:, None],
                                velocity], axis=-1)
        steps = slice(0, self.agent_steps)
        positions = np.concatenate([arrays["agent_xy"][rows][:, None],
                                    arrays["agent_future_xy"][rows][:, steps]], axis=1)
        agent_mask = arrays["agent_future_mask"][rows][:, steps].astype(bool)
        agent_increments = np.where(agent_mask[..., None], np.diff(positions, axis=1), 0.0)
        sample_map = self.map_builder.sample(index)
        orderings = np.stack([point_orderings(line) for line in sample_map.points]) \
            if len(sample_map.points) else np.zeros((0, 2 * (self.map_builder.num_points - 1),
                                                     self.map_builder.num_points, 2))
        command = torch.zeros(NUM_COMMANDS)
        command[int(arrays["command"][index])] = 1.0
        ego_mask = arrays["ego_future_mask"][index][:self.ego_steps].astype(bool)
        ego_increments = np.where(ego_mask[:, None],
                                  arrays["ego_future_increments"][index][:self.ego_steps], 0.0)
        return SparseDriveTargets(
            boxes=torch.from_numpy(boxes).float(), labels=torch.from_numpy(labels).long(),
            agent_increments=torch.from_numpy(agent_increments).float(),
            agent_mask=torch.from_numpy(agent_mask),
            map_orderings=torch.from_numpy(orderings).float(),
            map_labels=self.label_of_kind[torch.from_numpy(sample_map.labels)],
            ego_increments=torch.from_numpy(ego_increments).float(),
            ego_mask=torch.from_numpy(ego_mask),
            command=command, ego_status=torch.zeros(EGO_STATUS_DIMS),
            map_classes_label=self.map_classes_label(index))

    def map_classes_label(self, index: int) -> str:
        """What sample ``index``'s map classes are, by where its scene's map comes from."""
        name = self.map_source.map_name(str(self.cache.arrays["scene_name"][index]))
        if name is None:
            return NO_MAP_LABEL
        return UPSTREAM_CLASSES_LABEL if name.startswith(MAP_NAME_PREFIX) \
            else BUNDLED_CLASSES_LABEL


def sparsedrive_targets(cache: PlanningCache, dataroot: str | Path, index: int, *,
                        ego_steps: int, agent_steps: int,
                        map_classes: Mapping[str, Sequence[str]] = UPSTREAM_MAP_CLASSES,
                        box_range_m: float = BOX_RANGE_M,
                        map_roi_m: tuple[float, float] = MAP_ROI_M,
                        map_points: int = MAP_POINTS,
                        map_min_length_m: float = UPSTREAM_MIN_PIECE_M) -> SparseDriveTargets:
    """The targets of cache sample ``index`` (arguments as ``SparseDriveTargetBuilder``; for
    many samples keep one builder, which reads each scene's map once)."""
    return SparseDriveTargetBuilder(
        cache, dataroot, ego_steps=ego_steps, agent_steps=agent_steps, map_classes=map_classes,
        box_range_m=box_range_m, map_roi_m=map_roi_m, map_points=map_points,
        map_min_length_m=map_min_length_m).sample(index)
