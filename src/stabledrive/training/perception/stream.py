"""The camera training stream: each step's scene-sequential rows with their images and GT.

`CameraStream` draws rows from a `SceneSequentialSampler` (the planner's sampler, so each row
continues its own previous frame until its segment ends), decodes and augments the six JPEGs
of every row in DataLoader workers (`data.camera_dataset.CameraDataset`, augmentation draw =
the step number, so a run is reproducible), and adds the detection GT (in the worker) and the
map GT (`data.map_targets.MapTargetBuilder`, computed once per sample in this process). The
perception stage and the camera planner stages read the same stream.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stabledrive.camera_types import CameraBatch, DetectionTargets
from stabledrive.config import CameraInputConfig, MapHeadConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items
from stabledrive.data.map_expansion import map_source_for_cache
from stabledrive.data.map_targets import MapTargetBuilder, MapTargets, SampleMapTargets
from stabledrive.data.sampler import SceneSequentialSampler

__all__ = ["CameraStep", "CameraStream", "augments", "map_target_builder"]


def augments(images: CameraInputConfig) -> bool:
    """Whether the train-time pipeline changes anything (else every draw is the test one)."""
    return (images.flip or images.photometric or tuple(images.resize_range) != (1.0, 1.0)
            or tuple(images.rotation_range_deg) != (0.0, 0.0))


def map_target_builder(cache: PlanningCache, head: MapHeadConfig) -> MapTargetBuilder:
    """The map GT of the cache's samples for a map head: the scene's ``MapSource`` (the map
    expansion when the dataroot has it, else the bundled lanes), in the lidar frame."""
    return MapTargetBuilder(cache, map_source_for_cache(cache), head.classes, head.roi_m,
                            head.num_points)


class _MemoizedItems(torch.utils.data.Dataset):
    """A `CameraDataset` whose items are decoded once and kept (in the process that reads it).

    Used when the pipeline has no augmentation, so every draw of a sample is the same: on a
    CPU the JPEG decode and resize of six 1600 x 900 images then costs once per sample, not
    once per step (the bundled 41 frames take ~0.1 GB at 352 x 128).
    """

    def __init__(self, dataset: CameraDataset) -> None:
        self.dataset = dataset
        self.items: dict[int, Any] = {}

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Any:
        index = int(key[0])
        if index not in self.items:
            self.items[index] = self.dataset[key]
        return self.items[index]


class _StepKeys:
    """The DataLoader's batch sampler: each step's (index, draw) keys, from the main process.

    DataLoader workers run ahead of the training step, so each step's indices, reset flags and
    the sampler position after it are queued here and read back in step order.
    """

    def __init__(self, sampler: SceneSequentialSampler, step: int) -> None:
        self.sampler = sampler
        self.step = step
        self.records: deque[tuple[np.ndarray, np.ndarray, dict[str, Any]]] = deque()

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        while True:
            indices, reset = next(self.sampler)
            self.step += 1
            self.records.append((np.asarray(indices), reset, self.sampler.state_dict()))
            yield [(int(i), self.step) for i in indices]


@dataclass(frozen=True)
class CameraStep:
    """The rows of one training step (B = rows of this rank).

    Attributes:
        indices: (B,) int64 cache sample indices.
        reset: (B,) bool the row starts a new segment (also in ``cameras.reset``).
        sampler_state: the sampler's position after this step (what a checkpoint stores).
        cameras: the rows' camera inputs, on the stream's device.
        detection: their detection GT (losses only).
        map: their map GT (losses only).
    """

    indices: np.ndarray
    reset: np.ndarray
    sampler_state: dict[str, Any]
    cameras: CameraBatch
    detection: DetectionTargets
    map: MapTargets


class CameraStream:
    """Iterator of `CameraStep`s from step ``start + 1`` on (module docstring).

    Args:
        cache: the planning cache (camera fields).
        sampler: the rank's scene-sequential sampler, at its position after step ``start``.
        images: the image pipeline (train-time augmentation).
        seed: seeds the augmentation draws.
        start: the last finished step (0 for a fresh run).
        map_targets: the map GT builder (`map_target_builder`).
        device: where the tensors go.
        num_workers: DataLoader workers decoding the JPEGs (0: in this process).
    """

    def __init__(self, cache: PlanningCache, sampler: SceneSequentialSampler,
                 images: CameraInputConfig, seed: int, start: int,
                 map_targets: MapTargetBuilder, device: torch.device,
                 num_workers: int = 0) -> None:
        dataset: torch.utils.data.Dataset = CameraDataset(cache, images, train=True, seed=seed)
        if not augments(images) and num_workers == 0:
            dataset = _MemoizedItems(dataset)  # type: ignore[arg-type]
        self.keys = _StepKeys(sampler, start)
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=self.keys,
                                             num_workers=num_workers,
                                             collate_fn=collate_camera_items)
        self.batches = iter(loader)
        self.map_targets = map_targets
        self.device = device
        self._maps: dict[int, SampleMapTargets] = {}

    def __iter__(self) -> CameraStream:
        return self

    def __next__(self) -> CameraStep:
        cameras, detection = next(self.batches)
        indices, reset, sampler_state = self.keys.records.popleft()
        for index in indices:
            if int(index) not in self._maps:
                self._maps[int(index)] = self.map_targets.sample(int(index))
        maps = MapTargets.stack([self._maps[int(i)] for i in indices],
                                self.map_targets.num_points)
        cameras = dataclasses.replace(cameras, reset=torch.from_numpy(reset))
        return CameraStep(indices, reset, sampler_state, cameras.to(self.device),
                          detection.to(self.device), maps.to(self.device))
