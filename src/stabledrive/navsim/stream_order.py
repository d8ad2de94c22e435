"""Stream order over NAVSIM's training samples: each batch row walks one log in time order.

* **Sample identity.** NAVSIM's samples do not say which log and time they are (its ``Dataset``
  returns ``(features, targets)``; the cache folder is ``<log>/<first history token>``). The
  agent's target builder ``IDENTITY_BUILDER_NAME`` writes them from the ``Scene``
  (`sample_identity_targets`: ``scene_metadata.log_name`` and the current frame's
  ``timestamp``) into the cache beside the other targets, and `cached_identities` reads them
  back for a ``CacheOnlyDataset``'s tokens (`scene_loader_identities` for a ``SceneLoader``).
* **Segments.** `stream_segments` orders each log's samples by time and cuts them where two
  consecutive samples are not one 0.5 s cycle apart (a stream resets there), then into
  segments of at most ``segment_length`` samples (a log gives several rows' streams, as
  ``train.segments_per_scene`` does for a nuScenes scene). A split none of whose consecutive
  samples is one cycle apart (NAVSIM's default ``frame_interval: null`` cuts non-overlapping
  14-frame scenes) is refused: the stream needs ``scene_filter.frame_interval=1``.
* **Order.** `StreamBatchSampler` is the nuScenes loop's `data.sampler.SceneSequentialSampler`
  (segments permuted per epoch by the seed, shared out round-robin per DDP rank, each of the B
  rows playing its segment sample by sample, ``reset`` where a row starts one) as a torch batch
  sampler of ``(index, reset)`` pairs, the same number of batches on every rank.
  `StreamDataset` turns such a pair into the sample with the stream keys
  (`navsim.streaming`) added to its features.
"""

from __future__ import annotations

import gzip
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.data.nuscenes import scene_id_from_token
from stabledrive.data.sampler import SceneSequentialSampler
from stabledrive.evaluation.safe_pickle import loads_restricted
from stabledrive.navsim.streaming import (CYCLE_TOLERANCE_US, CYCLE_US, STREAM_LOG_KEY,
                                          STREAM_RESET_KEY, STREAM_TIMESTAMP_KEY)

LOGGER = logging.getLogger(__name__)

#: The agent's sample-identity target builder (its cache file ``<name>.gz``).
IDENTITY_BUILDER_NAME = "stabledrive_sample_identity"
#: Samples per segment by default: 40 cycles (20 s, a nuScenes scene).
DEFAULT_SEGMENT_LENGTH = 40


@dataclass(frozen=True)
class SampleIdentity:
    """Which log and time a sample is.

    Attributes:
        log_name: NAVSIM's ``scene_metadata.log_name``.
        timestamp_us: the current frame's timestamp [µs].
    """

    log_name: str
    timestamp_us: int


def log_id(log_name: str) -> int:
    """A stable int64 id of a log name (the stream key ``stream_log_id``)."""
    return scene_id_from_token(log_name)


def sample_identity_targets(scene: Any) -> Dict[str, Tensor]:
    """The identity target of a NAVSIM ``Scene``: ``sample_log_id`` (`log_id` of
    ``scene_metadata.log_name``) and ``sample_timestamp_us`` (the current frame's), 0-d int64
    tensors (so NAVSIM's collation stacks them as the other targets)."""
    metadata = scene.scene_metadata
    current = scene.frames[metadata.num_history_frames - 1]
    return {"sample_log_id": torch.tensor(log_id(str(metadata.log_name)), dtype=torch.int64),
            "sample_timestamp_us": torch.tensor(int(current.timestamp), dtype=torch.int64)}


def identity_of(targets: Dict[str, Any], log_name: str, where: str) -> SampleIdentity:
    """The `SampleIdentity` of an identity target of log ``log_name`` (``where`` names the
    target in errors).

    Raises:
        ValueError: a key is missing, or the target's log id is not ``log_name``'s.
    """
    try:
        identity = SampleIdentity(log_name, int(targets["sample_timestamp_us"]))
        written = int(targets["sample_log_id"])
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{where}: expected the 0-d int64 sample_log_id and "
                         f"sample_timestamp_us, got {error!r}") from None
    if written != log_id(log_name):
        raise ValueError(f"{where}: sample_log_id {written} is not log {log_name}'s "
                         f"({log_id(log_name)})")
    return identity


def cached_identities(cache_path: Union[str, Path], tokens: Sequence[str]
                      ) -> List[SampleIdentity]:
    """The identities of a NAVSIM feature cache's samples ``tokens`` (a ``CacheOnlyDataset``'s
    ``tokens``, folders ``<cache>/<log>/<token>/``), read from their identity files.

    Raises:
        ValueError: a token has no folder or no identity file (a cache built before the
            agent had the identity builder: build it again).
    """
    folders = {token.name: token for log in sorted(Path(cache_path).iterdir()) if log.is_dir()
               for token in log.iterdir()}
    identities = []
    for token in tokens:
        if token not in folders:
            raise ValueError(f"{cache_path}: no sample folder <log>/{token}")
        path = folders[token] / f"{IDENTITY_BUILDER_NAME}.gz"
        if not path.is_file():
            raise ValueError(f"{path}: no sample identity (the cache predates the agent's "
                             f"{IDENTITY_BUILDER_NAME} target builder; cache the split again)")
        target = loads_restricted(gzip.decompress(path.read_bytes()), str(path))
        identities.append(identity_of(target, folders[token].parent.name, str(path)))
    return identities


def scene_loader_identities(scene_frames: Dict[str, List[Dict[str, Any]]], tokens: Sequence[str],
                            num_history_frames: int) -> List[SampleIdentity]:
    """The identities of a ``SceneLoader``'s samples ``tokens`` from its
    ``scene_frames_dicts`` (each scene's frame dicts, oldest first)."""
    identities = []
    for token in tokens:
        current = scene_frames[token][num_history_frames - 1]
        identities.append(SampleIdentity(str(current["log_name"]), int(current["timestamp"])))
    return identities


def stream_segments(identities: Sequence[SampleIdentity],
                    segment_length: int = DEFAULT_SEGMENT_LENGTH) -> List[NDArray[np.int64]]:
    """Sample indices (into ``identities``) cut into time-ordered segments (module docstring).

    Returns:
        Segments in log-name then time order; within one, consecutive samples are one cycle
        (0.5 s ± ``CYCLE_TOLERANCE_US``) apart.

    Raises:
        ValueError: ``segment_length`` < 1, two samples of a log share a timestamp, or no two
            consecutive samples of any log are one cycle apart.
    """
    if segment_length < 1:
        raise ValueError(f"segment_length must be >= 1 (got {segment_length})")
    by_log: Dict[str, List[int]] = {}
    for index, identity in enumerate(identities):
        by_log.setdefault(identity.log_name, []).append(index)
    segments: List[NDArray[np.int64]] = []
    continued = 0
    for log_name in sorted(by_log):
        order = sorted(by_log[log_name], key=lambda i: identities[i].timestamp_us)
        times = np.array([identities[i].timestamp_us for i in order], dtype=np.int64)
        gaps = np.diff(times)
        if (gaps == 0).any():
            raise ValueError(f"log {log_name}: two samples at timestamp "
                             f"{int(times[1:][gaps == 0][0])} µs")
        one_cycle = np.abs(gaps - CYCLE_US) <= CYCLE_TOLERANCE_US
        continued += int(one_cycle.sum())
        runs = np.split(np.asarray(order, dtype=np.int64), np.nonzero(~one_cycle)[0] + 1)
        for run in runs:
            segments.extend(np.array_split(run, math.ceil(len(run) / segment_length)))
    if identities and continued == 0:
        raise ValueError(f"{len(identities)} samples: no two consecutive samples of a log are "
                         f"one {CYCLE_US / 1e6:g} s cycle apart, so no memory can be carried; "
                         "train on a split with train_test_split.scene_filter.frame_interval=1")
    return segments


def distributed_rank() -> Tuple[int, int]:
    """(rank, world size) of this process's ``torch.distributed`` group, (0, 1) without one."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class StreamBatchSampler(torch.utils.data.Sampler):
    """Batches of ``(sample index, reset)`` pairs, row r of every batch continuing row r's
    segment (module docstring). Infinite underneath (a row's segment goes on across epochs);
    an epoch is ``len(self)`` batches: the samples over the rows of all ranks, the same on
    every rank, at least 1.

    Args:
        segments: `stream_segments`' (the same on every rank).
        batch_size: rows per rank B.
        rank, world_size: this rank's share of the segments; None: this process's
            ``torch.distributed`` rank, read when the sampler is first used (Lightning starts
            the process group after the DataLoader is built, in a forked or spawned child).
        seed: seeds the per-epoch segment permutation.
    """

    def __init__(self, segments: List[NDArray[np.int64]], batch_size: int,
                 rank: Optional[int] = None, world_size: Optional[int] = None,
                 seed: int = 0) -> None:
        if (rank is None) != (world_size is None):
            raise ValueError("rank and world_size: give both or neither")
        self.segments = segments
        self.batch_size = batch_size
        self.seed = seed
        self._rank = rank
        self._world_size = world_size
        self._order: Optional[SceneSequentialSampler] = None

    @property
    def order(self) -> SceneSequentialSampler:
        """The rank's `SceneSequentialSampler` (made on first use)."""
        if self._order is None:
            rank, world_size = ((self._rank, self._world_size) if self._rank is not None
                                and self._world_size is not None else distributed_rank())
            self._order = SceneSequentialSampler(self.segments, self.batch_size, rank=rank,
                                                 world_size=world_size, seed=self.seed)
            LOGGER.info("stream order: rank %d of %d, %d rows, first segments %s", rank,
                        world_size, self.batch_size, self._order.state_dict()["queue"][:8])
        return self._order

    def __len__(self) -> int:
        samples = sum(len(segment) for segment in self.segments)
        return max(1, samples // (self.batch_size * self.order.world_size))

    def __iter__(self) -> Iterator[List[Tuple[int, bool]]]:
        order = self.order
        for _ in range(len(self)):
            indices, reset = next(order)
            yield [(int(i), bool(r)) for i, r in zip(indices.tolist(), reset.tolist())]


class StreamDataset(torch.utils.data.Dataset):
    """A NAVSIM dataset indexed by ``(index, reset)``: its sample with the stream keys
    (``stream_reset``, ``stream_log_id``, ``stream_timestamp_us``: 0-d tensors) added to the
    features.

    Args:
        dataset: NAVSIM's ``Dataset`` / ``CacheOnlyDataset`` (``(features, targets)`` items).
        identities: each sample's identity, in the dataset's order.
    """

    def __init__(self, dataset: Any, identities: Sequence[SampleIdentity]) -> None:
        if len(identities) != len(dataset):
            raise ValueError(f"identities: {len(identities)} for {len(dataset)} samples")
        self.dataset = dataset
        self.identities = list(identities)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: Tuple[int, bool]
                    ) -> Tuple[Dict[str, Any], Dict[str, Any]]:
        index, reset = key
        features, targets = self.dataset[index]
        identity = self.identities[index]
        return {**features, STREAM_RESET_KEY: torch.tensor(bool(reset)),
                STREAM_LOG_KEY: torch.tensor(log_id(identity.log_name), dtype=torch.int64),
                STREAM_TIMESTAMP_KEY: torch.tensor(identity.timestamp_us, dtype=torch.int64)
                }, targets
