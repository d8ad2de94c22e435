"""The stream order over NAVSIM's samples (no images): sample identities written into and read
back from NAVSIM's cache layout, segments cut at gaps and refused without any one-cycle
neighbours, and the batch sampler's rows walking segments in time order, equal lengths on
every rank."""

from __future__ import annotations

import gzip
import pickle
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from stabledrive.navsim import stream_order as so
from stabledrive.navsim import streaming as st

CYCLE = st.CYCLE_US


def _identities(times_per_log: dict) -> list:
    """Identities of logs' samples, listed in a shuffled order (as a cache lists them)."""
    identities = [so.SampleIdentity(log, int(t)) for log, times in times_per_log.items()
                  for t in times]
    order = np.random.default_rng(0).permutation(len(identities))
    return [identities[i] for i in order]


def test_segments_are_time_ordered_cut_at_gaps_and_at_the_segment_length():
    jitter = np.array([0, 30_000, -20_000, 10_000, 0, 40_000, 0])
    identities = _identities({
        "log-b": 1_000_000 + CYCLE * np.arange(7) + jitter,           # one run of 7
        "log-a": np.r_[CYCLE * np.arange(3), CYCLE * np.arange(5, 9)],  # a 1 s gap after 3
    })
    segments = so.stream_segments(identities, segment_length=4)
    walked = [[(identities[i].log_name, identities[i].timestamp_us) for i in s] for s in segments]
    assert [len(s) for s in walked] == [3, 4, 4, 3]  # a: 3 | 4; b: 7 -> 4 + 3
    assert {name for name, _ in walked[0] + walked[1]} == {"log-a"}
    for segment in walked:
        assert len({name for name, _ in segment}) == 1
        gaps = np.diff([t for _, t in segment])
        assert (np.abs(gaps - CYCLE) <= st.CYCLE_TOLERANCE_US).all()
    assert sorted(i for s in segments for i in s.tolist()) == list(range(len(identities)))


def test_a_split_without_one_cycle_neighbours_is_refused():
    scenes = _identities({"log": 7_000_000 * np.arange(3)})  # frame_interval null: 14 frames
    with pytest.raises(ValueError, match="frame_interval=1"):
        so.stream_segments(scenes)
    with pytest.raises(ValueError, match="two samples at timestamp"):
        so.stream_segments(_identities({"log": [0, CYCLE, CYCLE]}))
    with pytest.raises(ValueError, match="segment_length"):
        so.stream_segments(_identities({"log": [0, CYCLE]}), segment_length=0)


def _batches(sampler: so.StreamBatchSampler, epochs: int) -> list:
    return [batch for _ in range(epochs) for batch in sampler]


def test_rows_walk_their_segments_in_order_and_ranks_step_together():
    identities = _identities({f"log-{n}": CYCLE * np.arange(length)
                              for n, length in enumerate((9, 6, 12, 5))})
    segments = so.stream_segments(identities, segment_length=4)
    position = {int(i): (k, j) for k, s in enumerate(segments) for j, i in enumerate(s)}
    samplers = [so.StreamBatchSampler(segments, batch_size=2, rank=rank, world_size=2, seed=3)
                for rank in range(2)]
    assert len(samplers[0]) == len(samplers[1]) == 32 // 4
    seen = []
    for sampler in samplers:
        batches = _batches(sampler, 2)
        assert all(len(batch) == 2 for batch in batches)
        for row in range(2):
            walk = [batch[row] for batch in batches]
            for (index, _), (after, reset_after) in zip(walk, walk[1:]):
                (k, j), (k2, j2) = position[index], position[after]
                # a row goes on with the next sample of its segment, or resets into a new one
                assert (k2, j2, reset_after) == (k, j + 1, False) or \
                    (reset_after and j2 == 0 and j == len(segments[k]) - 1)
            assert walk[0][1] and position[walk[0][0]][1] == 0
        seen.append({position[index][0] for batch in batches[:4] for index, _ in batch})
    assert not seen[0] & seen[1]  # the ranks' first segments are disjoint
    again = _batches(so.StreamBatchSampler(segments, 2, rank=0, world_size=2, seed=3), 2)
    other = _batches(so.StreamBatchSampler(segments, 2, rank=0, world_size=2, seed=4), 2)
    assert again == _batches(so.StreamBatchSampler(segments, 2, 0, 2, 3), 2) and again != other


def test_the_stream_dataset_adds_the_stream_keys():
    class Items(torch.utils.data.Dataset):
        def __len__(self):
            return 2

        def __getitem__(self, index):
            return {"camera_images": torch.full((1,), float(index))}, {"trajectory": index}

    identities = [so.SampleIdentity("log-a", 5), so.SampleIdentity("log-b", 7)]
    dataset = so.StreamDataset(Items(), identities)
    features, targets = dataset[(1, True)]
    assert targets == {"trajectory": 1} and float(features["camera_images"]) == 1.0
    assert bool(features[st.STREAM_RESET_KEY]) and int(features[st.STREAM_TIMESTAMP_KEY]) == 7
    assert int(features[st.STREAM_LOG_KEY]) == so.log_id("log-b") != so.log_id("log-a")
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=[[(0, True), (1, False)]])
    (batch, _), = list(loader)
    assert batch[st.STREAM_RESET_KEY].tolist() == [True, False]
    with pytest.raises(ValueError, match="identities: 1 for 2"):
        so.StreamDataset(Items(), identities[:1])


def _scene(log: str, timestamps: list) -> SimpleNamespace:
    return SimpleNamespace(scene_metadata=SimpleNamespace(log_name=log, num_history_frames=2),
                           frames=[SimpleNamespace(timestamp=t) for t in timestamps])


def test_identities_go_through_navsims_cache_layout(tmp_path):
    """NAVSIM's caching writes each builder's dict as ``<log>/<token>/<name>.gz`` (a gzip
    pickle); the identities read back are the scenes' current frames'."""
    written = {"tok-1": _scene("log-a", [10, 20, 30]), "tok-2": _scene("log-b", [40, 50, 60])}
    for token, scene in written.items():
        folder = tmp_path / scene.scene_metadata.log_name / token
        folder.mkdir(parents=True)
        (folder / f"{so.IDENTITY_BUILDER_NAME}.gz").write_bytes(
            gzip.compress(pickle.dumps(so.sample_identity_targets(scene))))
    assert so.cached_identities(tmp_path, ["tok-2", "tok-1"]) == [
        so.SampleIdentity("log-b", 50), so.SampleIdentity("log-a", 20)]
    with pytest.raises(ValueError, match="no sample folder"):
        so.cached_identities(tmp_path, ["tok-3"])
    (tmp_path / "log-c").mkdir()
    moved = (tmp_path / "log-a" / "tok-1").rename(tmp_path / "log-c" / "tok-1")
    with pytest.raises(ValueError, match="is not log log-c's"):
        so.cached_identities(tmp_path, ["tok-1"])
    (moved / f"{so.IDENTITY_BUILDER_NAME}.gz").unlink()
    with pytest.raises(ValueError, match="cache the split again"):
        so.cached_identities(tmp_path, ["tok-1"])


def test_scene_loader_identities_read_the_current_frame():
    frames = {"tok": [{"log_name": "log-a", "timestamp": t} for t in (1, 2, 3, 4, 5)]}
    assert so.scene_loader_identities(frames, ["tok"], 4) == [so.SampleIdentity("log-a", 4)]


def test_without_a_rank_the_sampler_takes_the_process_groups_when_first_used(monkeypatch):
    """Lightning starts the process group after the DataLoader is built: a sampler made
    without a rank reads it when first used, and then walks what that rank's sampler walks."""
    import torch.distributed as dist

    segments = so.stream_segments(_identities({"a": CYCLE * np.arange(8),
                                               "b": CYCLE * np.arange(8)}), segment_length=4)
    lazy = so.StreamBatchSampler(segments, batch_size=1, seed=2)
    monkeypatch.setattr(dist, "is_initialized", lambda: True)
    monkeypatch.setattr(dist, "get_rank", lambda: 1)
    monkeypatch.setattr(dist, "get_world_size", lambda: 2)
    assert len(lazy) == 16 // 2
    assert _batches(lazy, 1) == _batches(so.StreamBatchSampler(segments, 1, 1, 2, seed=2), 1)
    assert _batches(lazy, 1) != _batches(so.StreamBatchSampler(segments, 1, 0, 2, seed=2), 1)
    with pytest.raises(ValueError, match="give both or neither"):
        so.StreamBatchSampler(segments, 1, rank=0)
