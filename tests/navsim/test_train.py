"""``stabledrive.navsim.train`` without NAVSIM, Hydra or Lightning (CI): its training DataLoader
over a feature cache in NAVSIM's layout walks the logs in stream order with the stream keys,
and a run that could not read the identities is refused before NAVSIM is imported. The whole
entry point against NAVSIM's code: tests/navsim/test_protocol.py (skipped without it)."""

from __future__ import annotations

import gzip
import pickle
from types import SimpleNamespace

import pytest
import torch

from stabledrive.navsim import stream_order as so
from stabledrive.navsim import streaming as st
from stabledrive.navsim import train


class CachedSamples(torch.utils.data.Dataset):
    """What the DataLoader needs of NAVSIM's ``CacheOnlyDataset``: ``tokens`` and items."""

    def __init__(self, tokens):
        self.tokens = list(tokens)

    def __len__(self):
        return len(self.tokens)

    def __getitem__(self, index):
        return {"sample": torch.tensor(index)}, {"trajectory": torch.zeros(8, 3)}


def _cache(tmp_path, logs: dict) -> list:
    """A cache folder with each sample's identity file (NAVSIM's gzip pickle); the tokens in
    an order unlike time (``iterdir``'s)."""
    tokens = []
    for log, count in logs.items():
        for k in range(count):
            token = f"{log}-tok{(k * 7) % count}"
            scene = SimpleNamespace(
                scene_metadata=SimpleNamespace(log_name=log, num_history_frames=1),
                frames=[SimpleNamespace(timestamp=((k * 7) % count) * st.CYCLE_US)])
            folder = tmp_path / log / token
            folder.mkdir(parents=True)
            (folder / f"{so.IDENTITY_BUILDER_NAME}.gz").write_bytes(
                gzip.compress(pickle.dumps(so.sample_identity_targets(scene))))
            tokens.append(token)
    return tokens


def test_the_training_loader_walks_each_log_in_time_order(tmp_path):
    tokens = _cache(tmp_path, {"log-a": 6, "log-b": 4})
    dataset = CachedSamples(tokens)
    params = {"batch_size": 2, "num_workers": 0, "pin_memory": False, "prefetch_factor": None}
    loader = train.stream_dataloader(dataset, str(tmp_path), params, segment_length=3, seed=0)
    assert len(loader) == 10 // 2
    walks: dict[int, list] = {0: [], 1: []}
    for features, _ in loader:
        assert set(features) == {"sample", *st.STREAM_KEYS}
        for row in range(2):
            walks[row].append((tokens[int(features["sample"][row])],
                               bool(features[st.STREAM_RESET_KEY][row]),
                               int(features[st.STREAM_TIMESTAMP_KEY][row])))
    for walk in walks.values():
        assert walk[0][1]
        for (token, _, time), (after, reset, later) in zip(walk, walk[1:]):
            if not reset:  # the next sample of the same log, one cycle later
                assert after.split("-tok")[0] == token.split("-tok")[0]
                assert later - time == st.CYCLE_US


def test_a_run_without_the_cache_is_refused_before_navsim_is_imported():
    cfg = SimpleNamespace(use_cache_without_dataset=False, cache_path="/tmp/cache")
    with pytest.raises(ValueError, match="use_cache_without_dataset=true"):
        train.run(cfg, segment_length=40)
