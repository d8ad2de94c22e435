"""The perception stage under torchrun: two gloo ranks in DistributedDataParallel on the bundled
real images (scene-0916) -- identical weights on both ranks, per-rank carried instances, one
checkpoint, a killed 2-rank job resumed bit for bit."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers.ddp_runs import assert_same_weights, torchrun
from stabledrive.checkpoint import load_checkpoint
from stabledrive.config import get_preset, with_overrides
from stabledrive.models.loading import perception_from_checkpoint
from stabledrive.training.perception.loop import train_perception
from stabledrive.training.step_log import read_log

#: camera-smoke shrunk so a step takes a fraction of a second on one core (as
#: test_perception_training); one row per rank: scene-0916's two segments, one each.
TINY = ["perception.d_model=32", "perception.detector.num_anchors=48",
        "perception.detector.num_temporal_instances=16", "perception.images.image_width=192",
        "perception.images.image_height=64", "perception.map.num_instances=16",
        "perception.map.num_temporal_instances=4", "train.checkpoint_every=2",
        "train.log_every=1", "train.batch_size=1"]
STEPS = 4
SAVE_MODULE = "stabledrive.training.engine"


def _args(cache: Path, out: Path) -> list[str]:
    args = ["train", "--stage", "perception", "--preset", "camera-smoke", "--cache", str(cache),
            "--split", "scene-0916", "--steps", str(STEPS), "--out", str(out), "--device",
            "cpu", "--log-samples", "--no-progress"]
    for item in TINY:
        args += ["--set", item]
    return args


@pytest.fixture(scope="module")
def straight(mini_cache_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-rank run of STEPS steps (checkpoints at 2 and 4), every rank's weights dumped."""
    tmp = tmp_path_factory.mktemp("perception_ddp")
    out = tmp / "straight"
    result = torchrun(tmp, SAVE_MODULE, _args(mini_cache_dir, out), dump=tmp / "weights")
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    assert result.stdout.count(f"train perception: step {STEPS} ") == 1  # rank 0 reports
    assert "2 rank(s), backend gloo" in result.stdout
    return out


@pytest.mark.slow
def test_two_ranks_keep_identical_weights_and_write_one_checkpoint(straight: Path) -> None:
    dump = straight.parent / "weights"
    first = assert_same_weights(dump, 2)
    last = assert_same_weights(dump, STEPS)
    assert any(not torch.equal(first[name], t) for name, t in last.items())  # it trained
    assert sorted(p.name for p in straight.iterdir() if p.suffix == ".pt") == ["checkpoint.pt"]
    assert not [p for p in straight.iterdir() if p.name.endswith(".tmp")]
    checkpoint = load_checkpoint(straight / "checkpoint.pt")
    assert checkpoint["step"] == STEPS and checkpoint["extra"]["world_size"] == 2
    for name, tensor in last.items():  # the checkpoint holds the ranks' common weights
        assert torch.equal(checkpoint["planner"][name], tensor), name
    front_end = perception_from_checkpoint(checkpoint)  # and loads as a front end
    assert sum(p.numel() for p in front_end.parameters()) > 0
    log = read_log(straight / "train_log.csv")
    assert log["step"].tolist() == list(range(1, STEPS + 1))
    assert np.isfinite(log["loss"]).all() and np.isfinite(log["grad_norm"]).all()
    assert np.isfinite(checkpoint["extra"]["last_loss"])


@pytest.mark.slow
def test_each_rank_carries_the_instances_of_its_own_rows(straight: Path, mini_cache) -> None:
    checkpoint = load_checkpoint(straight / "checkpoint.pt")
    data = checkpoint["scheduler"]["data"]
    assert len(data) == 2 and len(checkpoint["rng"]["ranks"]) == 2
    with open(straight / "train_samples.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == STEPS * 2
    tokens = {rank: [r["sample_token"] for r in rows if r["rank"] == rank] for rank in "01"}
    assert not set(tokens["0"]) & set(tokens["1"])  # each rank its own segments
    # a row uses carried instances iff it continues its own segment
    assert all(r["history_valid"] == ("0" if r["reset"] == "1" else "1") for r in rows)
    assert any(r["reset"] == "0" for r in rows)
    a = mini_cache.arrays
    for rank in range(2):
        # the instances a rank carries out of its last step are those of its own last sample:
        # timestamp and pose from the cache, independent of the model
        last = mini_cache.indices_of_tokens([tokens[str(rank)][-1]])
        for part in ("state", "map_state"):
            state = data[rank][part]
            assert state["valid"].all(), (rank, part)
            assert state["timestamps_us"].tolist() == a["timestamp_us"][last].tolist()
            np.testing.assert_array_equal(state["lidar2global"].numpy(), a["lidar2global"][last])
    for part in ("state", "map_state"):  # never averaged over ranks
        assert not torch.equal(data[0][part]["features"], data[1][part]["features"]), part
    assert data[0]["sampler"] != data[1]["sampler"]


@pytest.mark.slow
def test_killed_two_rank_run_resumes_bit_for_bit(straight: Path, mini_cache_dir: Path,
                                                 mini_cache, tmp_path: Path) -> None:
    out = tmp_path / "resumed"
    killed = torchrun(tmp_path, SAVE_MODULE, _args(mini_cache_dir, out), dump=tmp_path / "w",
                      kill_at=2)
    assert killed.returncode != 0
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 2
    resumed = torchrun(tmp_path, SAVE_MODULE, _args(mini_cache_dir, out))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resumed from step 2" in resumed.stdout
    a = load_checkpoint(straight / "checkpoint.pt")
    b = load_checkpoint(out / "checkpoint.pt")
    assert a["step"] == b["step"] == STEPS
    for name, tensor in a["planner"].items():
        assert torch.equal(tensor, b["planner"][name]), name
    for rank in range(2):  # each rank's carried instances and sampler across the kill
        assert a["scheduler"]["data"][rank]["sampler"] == b["scheduler"]["data"][rank]["sampler"]
        for part in ("state", "map_state"):
            for key, tensor in a["scheduler"]["data"][rank][part].items():
                assert torch.equal(tensor, b["scheduler"]["data"][rank][part][key]), (rank, key)
    np.testing.assert_array_equal(read_log(straight / "train_log.csv")["loss"],
                                  read_log(out / "train_log.csv")["loss"])
    # a 2-rank checkpoint is not resumed by one process (its rows were split in two)
    cfg = with_overrides(get_preset("camera-smoke"), [*TINY, f"train.steps={STEPS}"])
    with pytest.raises(ValueError, match="trained by 2 ranks, this run has 1"):
        train_perception(cfg, mini_cache, out, split="scene-0916", show_progress=False)
