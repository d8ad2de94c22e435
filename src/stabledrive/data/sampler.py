"""Scene-sequential sampling: each batch row plays one contiguous scene segment in time order.

Every scene of the split is cut into ``segments_per_scene`` contiguous segments. Each epoch the
segments are permuted with a seeded generator (the same on every rank) and dealt round-robin to
the ranks, so ranks see disjoint segments. On a rank, each of the B batch rows takes the next
segment from the rank's queue and plays it sample by sample; the step at which a row starts a new
segment carries ``reset=True`` so the memory of that row starts empty (the memory also resets by
itself on any discontinuity). The sampler is infinite (training counts optimiser steps) and its
state is a small dict of ints, saved in checkpoints for exact resume.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray


def scene_segments(scene_names: Sequence[str], indices: NDArray[np.int64],
                   segments_per_scene: int) -> list[NDArray[np.int64]]:
    """Cut the samples ``indices`` (time-ordered within scenes) into contiguous segments.

    Args:
        scene_names: (N,) scene name of each entry of ``indices``.
        indices: (N,) sample indices, scenes contiguous, time order within a scene.
        segments_per_scene: pieces per scene (a scene shorter than that gives one per sample).
    """
    if segments_per_scene < 1:
        raise ValueError(f"segments_per_scene must be >= 1 (got {segments_per_scene})")
    names = np.asarray(scene_names)
    idx = np.asarray(indices, dtype=np.int64)
    if len(names) != len(idx):
        raise ValueError(f"scene_names ({len(names)}) and indices ({len(idx)}) differ in length")
    segments: list[NDArray[np.int64]] = []
    boundaries = np.nonzero(names[1:] != names[:-1])[0] + 1
    for scene in np.split(idx, boundaries):
        if len(scene) == 0:
            continue
        pieces = min(segments_per_scene, len(scene))
        segments.extend(np.array_split(scene, pieces))
    return segments


@dataclass
class SceneSequentialSampler:
    """Infinite iterator of (sample indices (B,), reset (B,)) for one rank.

    Attributes:
        segments: contiguous sample-index segments (the same list on every rank).
        batch_size: rows per rank B.
        rank, world_size: this rank's share of the segments (disjoint across ranks).
        seed: seeds the per-epoch segment permutation.
    """

    segments: list[NDArray[np.int64]]
    batch_size: int
    rank: int = 0
    world_size: int = 1
    seed: int = 0
    epoch: int = 0
    _queue: list[int] = field(default_factory=list, repr=False)
    _row_segment: list[int] = field(default_factory=list, repr=False)
    _row_position: list[int] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} not in [0, world_size={self.world_size})")
        if len(self.segments) < self.world_size:
            raise ValueError(f"{len(self.segments)} segments cannot be shared by "
                             f"{self.world_size} ranks; use more segments_per_scene")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 (got {self.batch_size})")
        if not self._row_segment:
            self._queue = self._epoch_queue(self.epoch)
            self._row_segment = [-1] * self.batch_size
            self._row_position = [0] * self.batch_size

    def _epoch_queue(self, epoch: int) -> list[int]:
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.segments))
        return [int(s) for s in order[self.rank::self.world_size]]

    def _next_segment(self) -> int:
        if not self._queue:
            self.epoch += 1
            self._queue = self._epoch_queue(self.epoch)
        return self._queue.pop(0)

    def __iter__(self) -> "SceneSequentialSampler":
        return self

    def __next__(self) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        indices = np.zeros(self.batch_size, dtype=np.int64)
        reset = np.zeros(self.batch_size, dtype=bool)
        for row in range(self.batch_size):
            segment = self._row_segment[row]
            if segment < 0 or self._row_position[row] >= len(self.segments[segment]):
                segment = self._next_segment()
                self._row_segment[row] = segment
                self._row_position[row] = 0
                reset[row] = True
            indices[row] = self.segments[segment][self._row_position[row]]
            self._row_position[row] += 1
        return indices, reset

    def state_dict(self) -> dict[str, Any]:
        """Plain ints and lists: enough to continue exactly where this sampler is."""
        return {"epoch": self.epoch, "queue": list(self._queue),
                "row_segment": list(self._row_segment),
                "row_position": list(self._row_position), "seed": self.seed,
                "rank": self.rank, "world_size": self.world_size,
                "num_segments": len(self.segments), "batch_size": self.batch_size}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for key, mine in (("num_segments", len(self.segments)), ("batch_size", self.batch_size),
                          ("seed", self.seed), ("rank", self.rank),
                          ("world_size", self.world_size)):
            if state.get(key) != mine:
                raise ValueError(f"sampler state: {key} is {state.get(key)} in the checkpoint "
                                 f"but {mine} here")
        self.epoch = int(state["epoch"])
        self._queue = [int(s) for s in state["queue"]]
        self._row_segment = [int(s) for s in state["row_segment"]]
        self._row_position = [int(p) for p in state["row_position"]]
