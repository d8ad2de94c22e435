"""The camera planner's training stages on the bundled real images (scene-0916): motion targets
of detected agents, the stage chain perception -> base -> smm-init -> T0 / T1 -> retire ->
midpoint, exact resume, carried state, bad initialisations, mixed precision, two gloo ranks."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers.ddp_runs import assert_same_weights, torchrun
from helpers.killed_runs import kill_after_first_checkpoint
from stabledrive.checkpoint import (CheckpointError, load_checkpoint, merge_checkpoints, retire,
                                    save_checkpoint)
from stabledrive.config import get_preset, with_overrides
from stabledrive.models.camera_planner import CameraPlanner
from stabledrive.models.perception.backbone import backbone_parameters
from stabledrive.training import camera_loop, run_state
from stabledrive.training.camera_loop import (DetectionFutures, detected_agent_targets,
                                              detection_futures)
from stabledrive.training.run import config_for_stage, train
from stabledrive.training.step_log import read_log
from stabledrive.training.perception.loop import train_perception
from stabledrive.training.perception.matcher import Match
from stabledrive.types import Targets

SCENE = ["scene-0916"]
#: camera-smoke shrunk so a step takes about a second on one core.
TINY = ["model.perception=camera", "perception.d_model=32", "perception.detector.num_anchors=48",
        "perception.detector.num_temporal_instances=16", "perception.images.image_width=192",
        "perception.images.image_height=64", "perception.map.num_instances=16",
        "perception.map.num_temporal_instances=4", "model.d_model=32", "scaffold.d_model=32",
        "model.num_heads=2", "model.num_blocks=1", "model.max_agents=8", "model.max_polylines=4",
        "model.mamba.d_state=8", "perception.backbone_lr_mult=0.5", "train.batch_size=2",
        "train.log_every=1",
        "train.checkpoint_every=100", "optim.warmup_steps=2"]


def _config(stage: str, steps: int, *extra: str):
    return config_for_stage(get_preset("camera-smoke"), stage,
                            [*TINY, f"train.steps={steps}", *extra])


# ---------------------------------------------------------------------------------------------
# Motion targets of detected agents (hand-built)
# ---------------------------------------------------------------------------------------------


def test_detected_agents_take_the_future_displacements_of_their_matched_gt() -> None:
    B, A, T, Q = 1, 3, 2, 5
    agent_xy = torch.tensor([[[10.0, 0.0], [0.0, 5.0], [3.0, 3.0]]])
    agents = SimpleBatch(agent_xy=agent_xy, agent_mask=torch.tensor([[True, True, False]]))
    # agent 0 = instance 4, agent 1 = instance 2, agent 2 = padding (instance 0)
    scene = SimpleScene(batch=agents, agent_index=torch.tensor([[4, 2, 0]]))
    futures = DetectionFutures(
        future_xy=torch.tensor([[[[1.0, 1.0], [2.0, 2.0]], [[9.0, 1.0], [9.0, 3.0]]]]),
        future_mask=torch.tensor([[[True, True], [True, False]]]),
        current_xy=torch.tensor([[[0.0, 0.0], [9.0, 0.0]]]))
    targets = Targets(ego_future_xy=torch.zeros(B, T, 2),
                      ego_future_increments=torch.zeros(B, T, 2),
                      ego_future_mask=torch.ones(B, T, dtype=torch.bool),
                      command=torch.tensor([[0.0, 0.0, 1.0]]),
                      agent_future_xy=torch.full((B, A, T, 2), 99.0),
                      agent_future_mask=torch.ones(B, A, T, dtype=torch.bool))
    # instance 4 -> GT 1, instance 0 -> GT 0 (but it is only padding), instance 2 unmatched
    matches = [Match(instances=torch.tensor([0, 4]), targets=torch.tensor([0, 1]))]
    out = detected_agent_targets(targets, scene, matches, futures, Q)  # type: ignore[arg-type]
    # agent 0: its detected centre (10, 0) + GT 1's displacements (0, 1), (0, 3)
    torch.testing.assert_close(out.agent_future_xy[0, 0], torch.tensor([[10.0, 1.0], [10.0, 3.0]]))
    assert out.agent_future_mask[0, 0].tolist() == [True, False]
    assert not out.agent_future_mask[0, 1].any()  # unmatched detection: no motion loss
    assert not out.agent_future_mask[0, 2].any()  # padding, although instance 0 is matched
    torch.testing.assert_close(out.ego_future_xy, targets.ego_future_xy)


@dataclasses.dataclass(frozen=True)
class SimpleBatch:
    agent_xy: torch.Tensor
    agent_mask: torch.Tensor


@dataclasses.dataclass(frozen=True)
class SimpleScene:
    batch: SimpleBatch
    agent_index: torch.Tensor


def test_detection_futures_are_the_cache_chains_of_the_detection_targets(mini_cache) -> None:
    from stabledrive.data.camera_dataset import detection_targets

    indices = [int(i) for i in np.nonzero(mini_cache.arrays["scene_name"] == "scene-0916")[0][:2]]
    boxes = detection_targets(mini_cache, indices)
    futures = detection_futures(mini_cache, indices, boxes.mask.shape[1])
    # the current centres are the detection targets' centres, box for box
    torch.testing.assert_close(futures.current_xy[boxes.mask], boxes.center[..., :2][boxes.mask])
    assert not futures.future_mask[~boxes.mask].any()
    # a target's future, one step ahead, is the same instance's centre in the next sample,
    # moved into this sample's lidar frame (independent path: instance tokens and poses)
    a = mini_cache.arrays
    offsets = mini_cache.offsets["agent_counts"]
    first, second = indices
    now = slice(offsets[first], offsets[first + 1])
    later = slice(offsets[second], offsets[second + 1])
    later_ids = {tok: j for j, tok in enumerate(a["agent_instance"][later])}
    lidar_from_global = np.linalg.inv(a["lidar2global"][first])
    checked = 0
    for g in range(int(boxes.mask[0].sum())):
        centre = boxes.center[0, g, :2].numpy()
        row = int(np.argmin(np.linalg.norm(a["agent_xy"][now] - centre, axis=1)))
        instance = a["agent_instance"][now][row]
        if instance not in later_ids or not futures.future_mask[0, g, 0]:
            continue
        j = later_ids[instance]
        xy = np.append(a["agent_xy"][later][j], [0.0, 1.0])
        world = a["lidar2global"][second] @ np.array([xy[0], xy[1], 0.0, 1.0])
        expected = (lidar_from_global @ world)[:2]
        np.testing.assert_allclose(futures.future_xy[0, g, 0].numpy(), expected, atol=0.05)
        checked += 1
    assert checked > 5


# ---------------------------------------------------------------------------------------------
# The stage chain on real images
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def chain(mini_cache, tmp_path_factory) -> dict[str, Path]:
    """perception (2 steps) -> base (3, from it) -> smm-init (1) -> smm (2), msts (2) ->
    retire -> midpoint; returns the checkpoint paths."""
    root = tmp_path_factory.mktemp("camera_chain")
    cfg = with_overrides(get_preset("camera-smoke"), [*TINY, "train.steps=2",
                                                      "train.checkpoint_every=2"])
    paths = {"perception": train_perception(cfg, mini_cache, root / "perception", split=SCENE,
                                            show_progress=False).checkpoint}
    previous = paths["perception"]
    for stage, steps in (("base", 3), ("smm-init", 1), ("smm", 2), ("msts", 2),
                         ("momentum", 1)):
        init = {"smm": paths.get("smm-init"), "msts": paths.get("smm-init"),
                "momentum": paths.get("base")}.get(stage, previous)
        result = train(_config(stage, steps), stage, mini_cache, root / stage, init=init,
                       split=SCENE, show_progress=False, log_samples=stage == "base")
        paths[stage] = previous = result.checkpoint
    retired = retire(load_checkpoint(paths["msts"]))
    save_checkpoint(root / "t1_off.pt", retired)
    paths["t1_off"] = root / "t1_off.pt"
    merge_checkpoints(paths["smm"], paths["t1_off"], 0.5, root / "midpoint.pt")
    paths["midpoint"] = root / "midpoint.pt"
    return paths


@pytest.mark.slow
def test_base_starts_from_the_perception_checkpoint_and_trains_all_losses(chain) -> None:
    perception, base = load_checkpoint(chain["perception"]), load_checkpoint(chain["base"])
    record = base["extra"]["init"]
    assert record["stage"] == "perception" and record["loaded"] == len(perception["planner"])
    assert all(name.split(".")[0] in ("ego_instance", "planner") for name in record["fresh"])
    log = read_log(chain["base"].parent / "train_log.csv")
    for term in ("plan_reg", "agent_reg", "classification", "box", "map_points"):
        assert np.isfinite(log[term]).all() and (log[term] > 0).all(), term
    # the front end trained on (its weights moved away from the perception checkpoint)
    moved = [name for name, t in perception["planner"].items()
             if t.is_floating_point() and not torch.equal(t, base["planner"][name])]
    assert any(name.startswith("backbone.") for name in moved)
    assert any(name.startswith("map_head.") for name in moved)
    # the ResNet trains at backbone_lr_mult x the learning rate, everything else at 1 x
    cfg = _config("base", 0)
    groups = base["optimizer"]["param_groups"]
    rates = sorted({group["initial_lr"] for group in groups})
    assert rates == pytest.approx([0.5 * cfg.optim.lr, cfg.optim.lr])
    resnet = sum(len(g["params"]) for g in groups if g["initial_lr"] == rates[0])
    model = CameraPlanner(cfg.model, cfg.perception,
                          base["planner"]["planner.anchors"],
                          base["planner"]["detector.bank.anchors"],
                          base["planner"]["map_head.anchors"], load_backbone_weights=False)
    assert resnet == len(backbone_parameters(model)[0]) > 0
    # the camera planner's own layout, nothing else
    prefixes = {name.split(".")[0] for name in base["planner"]}
    assert prefixes == {"backbone", "detector", "map_head", "ego_instance", "planner"}


@pytest.mark.slow
def test_rows_carry_memory_and_perception_state_until_their_segment_ends(chain) -> None:
    import csv

    with open(chain["base"].parent / "train_samples.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 3 * 2
    # scene-0916's keyframes are 0.5 s apart: a row has memory iff it continues its segment
    assert all(row["history_valid"] == ("0" if row["reset"] == "1" else "1") for row in rows)
    assert any(row["reset"] == "0" for row in rows)
    log = read_log(chain["base"].parent / "train_log.csv")
    np.testing.assert_array_equal(log["temporal_valid"], log["history_valid"])
    data = load_checkpoint(chain["base"])["scheduler"]["data"][0]
    assert set(data) == {"sampler", "memory", "state", "map_state"}
    assert data["state"]["valid"].all() and data["map_state"]["valid"].all()


@pytest.mark.slow
def test_retire_and_midpoint_of_camera_checkpoints(chain, tmp_path) -> None:
    t0, t1 = load_checkpoint(chain["smm"]), load_checkpoint(chain["msts"])
    momentum = load_checkpoint(chain["momentum"])  # MomAD-style baseline from the camera base
    assert momentum["config"]["model"]["memory"] == "momentum"
    assert momentum["extra"]["init"]["stage"] == "base"
    t1_off, midpoint = load_checkpoint(chain["t1_off"]), load_checkpoint(chain["midpoint"])
    assert t1["scaffold"]  # T1 trained a scaffold ...
    for checkpoint in (t0, t1, t1_off, midpoint):  # ... which never enters a planner
        assert not [n for n in checkpoint["planner"] if "scaffold" in n]
    assert not t1_off.get("scaffold") and not midpoint.get("scaffold")
    shapes = [{n: (tuple(t.shape), t.dtype) for n, t in c["planner"].items()}
              for c in (t0, t1_off, midpoint)]
    assert shapes[0] == shapes[1] == shapes[2]
    assert any(n.startswith("backbone.") for n in shapes[0])
    merged_some = False
    for name, a in t0["planner"].items():
        b, c = t1_off["planner"][name], midpoint["planner"][name]
        if a.is_floating_point():
            expected = (0.5 * a.double() + 0.5 * b.double()).to(a.dtype)
            assert torch.equal(c, expected), name
            merged_some |= not torch.equal(a, b)
        else:
            assert torch.equal(c, a) and torch.equal(a, b), name
    assert merged_some
    # endpoints whose front ends are configured differently are not merged
    other = {**t1_off, "config": {**t1_off["config"], "perception": {
        **t1_off["config"]["perception"],
        "detector": {**t1_off["config"]["perception"]["detector"], "confidence_decay": 0.9}}}}
    save_checkpoint(tmp_path / "other.pt", other)
    with pytest.raises(CheckpointError, match="perception.detector.confidence_decay"):
        merge_checkpoints(chain["smm"], tmp_path / "other.pt", 0.5, tmp_path / "no.pt")
    # the midpoint loads into a camera planner of the config, strictly
    cfg = _config("smm", 0)
    p = cfg.perception
    model = CameraPlanner(cfg.model, p, midpoint["planner"]["planner.anchors"],
                          midpoint["planner"]["detector.bank.anchors"],
                          midpoint["planner"]["map_head.anchors"], load_backbone_weights=False)
    model.load_state_dict(midpoint["planner"], strict=True)


@pytest.mark.slow
def test_bad_initialisations_are_one_clear_error(chain, mini_cache, tmp_path) -> None:
    with pytest.raises(ValueError, match="a perception checkpoint starts the camera 'base'"):
        train(_config("smm-init", 1), "smm-init", mini_cache, tmp_path / "a",
              init=chain["perception"], split=SCENE, show_progress=False)
    with pytest.raises(ValueError, match="front end differs .*perception.detector.num_layers"):
        train(_config("smm-init", 1, "perception.detector.num_layers=3"), "smm-init",
              mini_cache, tmp_path / "b", init=chain["base"], split=SCENE, show_progress=False)
    oracle = train(config_for_stage(get_preset("camera-smoke"), "base",
                                    [item for item in TINY if "perception" not in item]
                                    + ["train.steps=1", "model.perception=oracle"]),
                   "base", mini_cache, tmp_path / "oracle", show_progress=False)
    with pytest.raises(ValueError, match="oracle planner checkpoint .* cannot start a camera"):
        train(_config("smm-init", 1), "smm-init", mini_cache, tmp_path / "c",
              init=oracle.checkpoint, split=SCENE, show_progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


@pytest.mark.slow
def test_resume_continues_exactly(mini_cache, tmp_path, monkeypatch) -> None:
    cfg = _config("base", 4, "train.checkpoint_every=2")
    straight = train(cfg, "base", mini_cache, tmp_path / "straight", split=SCENE,
                     show_progress=False)
    kill_after_first_checkpoint(monkeypatch, run_state, lambda: train(
        cfg, "base", mini_cache, tmp_path / "resumed", split=SCENE, show_progress=False))
    resumed = train(cfg, "base", mini_cache, tmp_path / "resumed", split=SCENE,
                    show_progress=False)
    assert resumed.resumed_from == 2 and resumed.step == 4
    a, b = load_checkpoint(straight.checkpoint), load_checkpoint(resumed.checkpoint)
    for name, tensor in a["planner"].items():
        assert torch.equal(b["planner"][name], tensor), name
    for part in ("memory", "state", "map_state"):
        for name, tensor in a["scheduler"]["data"][0][part].items():
            assert torch.equal(b["scheduler"]["data"][0][part][name], tensor), (part, name)
    assert a["scheduler"]["data"][0]["sampler"] == b["scheduler"]["data"][0]["sampler"]
    np.testing.assert_array_equal(read_log(straight.log)["loss"], read_log(resumed.log)["loss"])
    with pytest.raises(ValueError, match="another config"):
        train(_config("base", 4, "train.checkpoint_every=2", "perception.map.num_layers=3"),
              "base", mini_cache, tmp_path / "resumed", split=SCENE, show_progress=False)


@pytest.mark.slow
def test_loss_falls_at_a_tiny_budget(mini_cache, tmp_path) -> None:
    # 25 steps on the one image-bearing frame of scene-0061: the whole camera planner fits it
    # (the tiny-budget version of the 41-frame scene-0916 run of the README).
    cfg = _config("base", 25, "train.batch_size=1")
    result = train(cfg, "base", mini_cache, tmp_path / "learn", split=["scene-0061"],
                   show_progress=False)
    log = read_log(result.log)
    assert log["loss"][-5:].mean() < 0.7 * log["loss"][:5].mean()
    for term in ("plan_reg", "box", "map_points"):  # planning and both perception heads learn
        assert log[term][-5:].mean() < 0.9 * log[term][:5].mean(), term


@pytest.mark.slow
def test_bf16_autocast_trains_on_cpu(mini_cache, tmp_path, monkeypatch) -> None:
    seen = []
    real = camera_loop.camera_losses

    def spy(output, *args):
        seen.append(output.plan.logits.dtype)
        return real(output, *args)

    monkeypatch.setattr(camera_loop, "camera_losses", spy)
    cfg = _config("base", 1, "train.amp=bf16", "train.batch_size=1")
    result = train(cfg, "base", mini_cache, tmp_path / "bf16", split=SCENE, show_progress=False)
    assert seen == [torch.bfloat16]  # the forward ran under autocast ...
    assert result.first_loss is not None and np.isfinite(result.first_loss)
    checkpoint = load_checkpoint(result.checkpoint)  # ... the weights stay float32
    assert all(t.dtype != torch.bfloat16 for t in checkpoint["planner"].values())
    with pytest.raises(ValueError, match="train.amp=fp16 needs CUDA"):
        train(_config("base", 1, "train.amp=fp16", "train.batch_size=1"), "base", mini_cache,
              tmp_path / "fp16", split=SCENE, show_progress=False)
    with pytest.raises(ValueError, match="mixed precision is for the camera planner"):
        train(config_for_stage(get_preset("mini-cpu"), "base", ["train.amp=bf16"]), "base",
              mini_cache, tmp_path / "oracle", show_progress=False)


@pytest.mark.slow
def test_two_gloo_ranks_train_the_camera_planner_with_ddp(mini_cache_dir, tmp_path) -> None:
    out = tmp_path / "ddp"
    args = ["train", "--stage", "base", "--preset", "camera-smoke", "--cache",
            str(mini_cache_dir), "--split", "scene-0916", "--steps", "2", "--out", str(out),
            "--device", "cpu", "--log-samples", "--no-progress", "--set", "train.batch_size=1"]
    for item in TINY:
        if not item.startswith("train.batch_size"):
            args += ["--set", item]
    # every rank's weights after the last step, beside rank 0's checkpoint
    result = torchrun(tmp_path, "stabledrive.training.engine", args, dump=tmp_path / "weights")
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    assert result.stdout.count("train base: step 2") == 1
    checkpoint = load_checkpoint(out / "checkpoint.pt")
    weights = assert_same_weights(tmp_path / "weights", 2)  # DDP kept the ranks in step
    for name, tensor in weights.items():
        assert torch.equal(checkpoint["planner"][name], tensor), name
    assert checkpoint["extra"]["world_size"] == 2
    data = checkpoint["scheduler"]["data"]
    assert len(data) == 2 and len(checkpoint["rng"]["ranks"]) == 2
    # per-rank state: each rank carries its own rows' instances and memory
    for part in ("state", "map_state"):
        assert data[0][part]["valid"].all() and data[1][part]["valid"].all()
        assert not torch.equal(data[0][part]["features"], data[1][part]["features"])
    assert not torch.equal(data[0]["state"]["timestamps_us"], data[1]["state"]["timestamps_us"])
    import csv

    with open(out / "train_samples.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    tokens = {rank: {r["sample_token"] for r in rows if r["rank"] == rank} for rank in "01"}
    assert len(rows) == 2 * 2 and tokens["0"] and tokens["1"] and not tokens["0"] & tokens["1"]


def test_a_checkpoint_written_before_train_amp_resumes_as_float32() -> None:
    from stabledrive.training.run_state import config_differences

    old = {"train": {"steps": 3}}  # no amp field
    assert config_differences({"train": {"amp": "none", "steps": 3}}, old) == []
    assert config_differences({"train": {"amp": "bf16"}}, {"train": {}}) == [
        "train.amp: 'none' in the checkpoint, 'bf16' here"]
