"""The training ground truth of the SparseDrive golden train step, rebuilt from the planning
cache and the bundled maps by the rules in ``reduced_stage2_train.json``'s ``notes``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stabledrive.camera_types import detection_labels
from stabledrive.data.map_targets import MapTargetBuilder
from stabledrive.data.maps import LanesJsonMapSource

TRAIN_MAP_CLASSES = ("ped_crossing", "lane_divider", "road_boundary")
BOX_RANGE_M = 55.0
MAP_ROI_M = (30.0, 60.0)
MAP_POINTS = 20
ORDERING_PADDING = 1e5
EGO_STEPS = 6


@dataclasses.dataclass(frozen=True)
class TrainTargets:
    """Boxes (G, 9), labels (G,), agents' future increments (G, Ta, 2) and their mask (G, Ta),
    map element orderings (M, P, N, 2), map labels (M,), the ego's future increments (1, T, 2)
    and their mask (1, T)."""

    boxes: torch.Tensor
    labels: torch.Tensor
    agent_increments: torch.Tensor
    agent_mask: torch.Tensor
    map_orderings: torch.Tensor
    map_labels: torch.Tensor
    ego_increments: torch.Tensor
    ego_mask: torch.Tensor


def point_orderings(line: np.ndarray, padding: float = ORDERING_PADDING) -> np.ndarray:
    """(N, 2) polyline -> (2 (N - 1), N, 2) orderings: a closed one (first point equals the
    last within 1 mm) starts at each of its N - 1 distinct points in both directions and is
    closed again; an open one is forward, then reversed, then rows of ``padding``."""
    num_points = len(line)
    count = 2 * (num_points - 1)
    if np.allclose(line[0], line[-1], atol=1e-3):
        ring = line[:-1]
        rows = [np.roll(ring, shift, axis=0) for shift in range(num_points - 1)]
        rows += [np.roll(ring[::-1], shift, axis=0) for shift in range(num_points - 1)]
        opened = np.stack(rows)
        return np.concatenate([opened, opened[:, :1]], axis=1)
    out = np.full((count, num_points, 2), padding)
    out[0], out[1] = line, line[::-1]
    return out


def train_targets(cache: Any, dataroot: Path, index: int) -> TrainTargets:
    """Sample ``index``'s detection and map ground truth in the golden train step's layout."""
    arrays = cache.arrays
    start, stop = (int(x) for x in cache.offsets["agent_counts"][index:index + 2])
    rows = np.arange(start, stop)
    labels, is_class = detection_labels(arrays["agent_category"][rows])
    near = np.linalg.norm(arrays["agent_xy"][rows], axis=-1) <= BOX_RANGE_M
    keep = is_class & (arrays["agent_num_lidar_pts"][rows] > 0) & near
    rows, labels = rows[keep], labels[keep]
    velocity = np.where(arrays["agent_box_velocity_mask"][rows][:, None],
                        arrays["agent_box_velocity"][rows], 0.0)
    boxes = np.concatenate([arrays["agent_xy"][rows], arrays["agent_z"][rows][:, None],
                            arrays["agent_size"][rows], arrays["agent_yaw"][rows][:, None],
                            velocity], axis=-1)
    positions = np.concatenate([arrays["agent_xy"][rows][:, None],
                                arrays["agent_future_xy"][rows]], axis=1)
    agent_mask = arrays["agent_future_mask"][rows]
    agent_increments = np.where(agent_mask[..., None], np.diff(positions, axis=1), 0.0)
    builder = MapTargetBuilder(cache, LanesJsonMapSource(dataroot / "maps"), TRAIN_MAP_CLASSES,
                               MAP_ROI_M, MAP_POINTS)
    sample_map = builder.sample(index)
    orderings = np.stack([point_orderings(line.astype(np.float64))
                          for line in sample_map.points])
    return TrainTargets(boxes=torch.from_numpy(boxes).float(),
                        labels=torch.from_numpy(labels).long(),
                        agent_increments=torch.from_numpy(agent_increments).float(),
                        agent_mask=torch.from_numpy(agent_mask).float(),
                        map_orderings=torch.from_numpy(orderings).float(),
                        map_labels=torch.from_numpy(sample_map.labels).long(),
                        ego_increments=torch.from_numpy(
                            arrays["ego_future_increments"][index][None, :EGO_STEPS]).float(),
                        ego_mask=torch.from_numpy(
                            arrays["ego_future_mask"][index][None, :EGO_STEPS]).float())
