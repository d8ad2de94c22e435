"""The perception stage on the bundled real images: optimiser, learning, checkpoint, resume, CLI."""

from __future__ import annotations

import copy

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers.killed_runs import kill_after_first_checkpoint
from stabledrive.checkpoint import Stage, load_checkpoint
from stabledrive.config import Perception, get_preset, replace, with_overrides
from stabledrive.data.camera_dataset import detection_targets
from stabledrive.models.perception.backbone import backbone_parameters
from stabledrive.models.perception.detector import CameraDetector
from stabledrive.training import run_state
from stabledrive.training.perception import loop as perception_loop
from stabledrive.models.loading import (detector_from_checkpoint, is_perception_checkpoint,
                                        perception_from_checkpoint)
from stabledrive.training.perception.loop import (PerceptionTrainResult,
                                                  build_perception_optimizer, camera_indices,
                                                  detection_training_anchors, train_perception)
from stabledrive.training.step_log import read_log

ROOT = Path(__file__).resolve().parents[3]
#: camera-smoke shrunk further so a step takes a fraction of a second on one core.
TINY = ["perception.d_model=32", "perception.detector.num_anchors=48",
        "perception.detector.num_temporal_instances=16", "perception.images.image_width=192",
        "perception.images.image_height=64", "perception.map.num_instances=16",
        "perception.map.num_temporal_instances=4", "train.checkpoint_every=2",
        "train.log_every=1"]


def _config(steps: int, *extra: str):
    return with_overrides(get_preset("camera-smoke"), [*TINY, f"train.steps={steps}", *extra])


@pytest.fixture(scope="module")
def scene_0916_frames(mini_cache):
    return camera_indices(mini_cache, ["scene-0916"])


def test_camera_indices_keep_only_samples_with_images(mini_cache, scene_0916_frames) -> None:
    assert len(scene_0916_frames) == 41
    assert len(camera_indices(mini_cache, "all")) == 42  # + scene-0061 k0
    with pytest.raises(ValueError, match="none of its .* samples has all six camera images"):
        camera_indices(mini_cache, ["scene-0103"])


def test_anchors_are_kmeans_of_the_real_boxes(mini_cache, scene_0916_frames) -> None:
    anchors = detection_training_anchors(mini_cache, scene_0916_frames, 48, seed=0)
    targets = detection_targets(mini_cache, [int(i) for i in scene_0916_frames])
    centres = targets.center[targets.mask]  # (M, 3)
    # every anchor sits inside the cloud of real centres and close to some of them
    nearest = torch.cdist(anchors[:, :3], centres).min(dim=1).values
    assert float(nearest.max()) < 10.0
    assert float(anchors[:, :2].norm(dim=-1).max()) <= float(centres[:, :2].norm(dim=-1).max())


def test_backbone_learning_rate_multiplier(mini_cache, scene_0916_frames) -> None:
    cfg = _config(1, "perception.backbone_lr_mult=0.1")
    anchors = detection_training_anchors(mini_cache, scene_0916_frames, 48, seed=0)
    model = CameraDetector(cfg.perception, anchors)
    optimizer = build_perception_optimizer(model, cfg.perception, lr=2e-4, weight_decay=1e-3)
    resnet, _ = backbone_parameters(model)
    resnet_ids = {id(p) for p in resnet}
    rates = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            rates[id(p)] = (group["lr"], group["weight_decay"])
    assert len(rates) == len(list(model.parameters()))
    for name, p in model.named_parameters():
        lr, decay = rates[id(p)]
        assert lr == pytest.approx(2e-5 if id(p) in resnet_ids else 2e-4), name
        if name.endswith("bank.anchors") or p.dim() < 2:
            assert decay == 0.0, name


def test_fused_optimizer_steps_equal_the_reference_loop(mini_cache, scene_0916_frames) -> None:
    cfg = _config(1, "perception.backbone_lr_mult=0.1")
    anchors = detection_training_anchors(mini_cache, scene_0916_frames, 48, seed=0)
    torch.manual_seed(0)
    model = CameraDetector(cfg.perception, anchors)
    reference, initial = copy.deepcopy(model), copy.deepcopy(model)
    fused = build_perception_optimizer(model, cfg.perception, lr=2e-3, weight_decay=1e-2)
    assert all(group["fused"] for group in fused.param_groups)  # torch >= 2.4 on CPU
    named = dict(reference.named_parameters())
    loop = torch.optim.AdamW([{**group, "params": [named[name] for name in _names(model, group)],
                               "fused": False, "foreach": False}
                              for group in fused.param_groups])
    generator = torch.Generator().manual_seed(1)
    for _ in range(2):  # the second step also uses the moment estimates of the first
        for p, q in zip(model.parameters(), reference.parameters(), strict=True):
            p.grad = torch.randn(p.shape, generator=generator)
            q.grad = p.grad.clone()
        fused.step()
        loop.step()
    for (name, p), q, p0 in zip(model.named_parameters(), reference.parameters(),
                                initial.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)
        assert not torch.equal(p, p0), name


def _names(model: torch.nn.Module, group: dict) -> list[str]:
    ids = {id(p): name for name, p in model.named_parameters()}
    return [ids[id(p)] for p in group["params"]]


def test_the_one_train_entry_runs_the_perception_stage(mini_cache, tmp_path) -> None:
    from stabledrive.training.run import train

    with pytest.raises(ValueError, match="not from an init checkpoint"):
        train(_config(1), "perception", mini_cache, tmp_path / "x", init=tmp_path / "y.pt")
    result = train(_config(1), "perception", mini_cache, tmp_path / "run",
                   split=["scene-0061"], show_progress=False)
    assert isinstance(result, PerceptionTrainResult)
    assert result.step == 1 and result.num_samples == 1
    assert read_log(result.log)["loss"].shape == (1,)


def test_an_oracle_preset_saves_a_camera_perception_checkpoint(mini_cache, tmp_path) -> None:
    from stabledrive.training.run import config_for_stage, train

    camera = _config(1)
    oracle = replace(camera, model=replace(camera.model, perception=Perception.ORACLE))
    assert config_for_stage(oracle, "perception").model.perception == Perception.CAMERA
    with pytest.raises(ValueError, match=r"model\.perception='oracle' contradicts it"):
        config_for_stage(camera, "perception", ["model.perception=oracle"])
    # The one train entry, given the oracle config as it is (the Python API's path).
    result = train(oracle, "perception", mini_cache, tmp_path / "run", split=["scene-0061"],
                   show_progress=False)
    saved = load_checkpoint(result.checkpoint)
    assert saved["stage"] == Stage.PERCEPTION.value
    assert saved["config"]["model"]["perception"] == Perception.CAMERA.value
    written = json.loads((tmp_path / "run" / "config.json").read_text())
    assert written["model"]["perception"] == Perception.CAMERA.value
    assert is_perception_checkpoint(result.checkpoint)


@pytest.mark.slow
def test_stage_learns_on_real_images_and_writes_a_loadable_checkpoint(mini_cache, tmp_path
                                                                      ) -> None:
    # The one image-bearing frame of scene-0061, 40 steps: the detector fits it (the tiny-budget
    # version of the 41-frame scene-0916 run of the README).
    cfg = _config(40, "train.checkpoint_every=40")
    result = train_perception(cfg, mini_cache, tmp_path / "run", split=["scene-0061"],
                              show_progress=False)
    log = read_log(result.log)
    assert result.step == 40 and result.num_samples == 1
    assert log["loss"][-5:].mean() < 0.6 * log["loss"][:5].mean()
    # the box regression learns too, not only the classifier's background prior
    assert log["box"][-5:].mean() < 0.8 * log["box"][:5].mean()
    checkpoint = load_checkpoint(result.checkpoint)  # weights_only, validated format
    assert checkpoint["stage"] == Stage.PERCEPTION.value
    # the names of the same parts of a camera planner
    assert {name.partition(".")[0] for name in checkpoint["planner"]} == {
        "backbone", "detector", "map_head"}
    assert log["map_points"][-5:].mean() < 0.6 * log["map_points"][:5].mean()
    model = detector_from_checkpoint(checkpoint)
    for name, tensor in model.state_dict().items():
        torch.testing.assert_close(tensor, checkpoint["planner"][name])
    front_end = perception_from_checkpoint(checkpoint)
    for name, tensor in front_end.state_dict().items():
        torch.testing.assert_close(tensor, checkpoint["planner"][name])


@pytest.mark.slow
def test_resume_continues_exactly(mini_cache, tmp_path, monkeypatch) -> None:
    cfg = _config(4)
    straight = train_perception(cfg, mini_cache, tmp_path / "straight", split=["scene-0916"],
                                show_progress=False)
    kill_after_first_checkpoint(monkeypatch, run_state, lambda: train_perception(
        cfg, mini_cache, tmp_path / "resumed", split=["scene-0916"], show_progress=False))
    resumed = train_perception(cfg, mini_cache, tmp_path / "resumed", split=["scene-0916"],
                               show_progress=False)
    assert resumed.resumed_from == 2 and resumed.step == 4
    a, b = load_checkpoint(straight.checkpoint), load_checkpoint(resumed.checkpoint)
    for name, tensor in a["planner"].items():
        torch.testing.assert_close(b["planner"][name], tensor, atol=0, rtol=0, msg=name)
    for part in ("state", "map_state"):  # the carried detector and map instances
        for name, tensor in a["scheduler"]["data"][0][part].items():
            assert torch.equal(b["scheduler"]["data"][0][part][name], tensor), (part, name)
    assert a["scheduler"]["data"][0]["map_state"]["valid"].all()
    np.testing.assert_array_equal(read_log(straight.log)["loss"], read_log(resumed.log)["loss"])
    with pytest.raises(ValueError, match="another config"):
        train_perception(_config(4, "perception.detector.num_layers=3"), mini_cache,
                         tmp_path / "resumed", split=["scene-0916"], show_progress=False)


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "stabledrive", *args], capture_output=True,
                          text=True, env=env, timeout=600)


def test_cli_refuses_unreachable_imagenet_weights_in_one_line(mini_cache_dir, tmp_path) -> None:
    run = _cli("train", "--stage", "perception", "--preset", "camera-smoke", "--cache",
               str(mini_cache_dir), "--split", "scene-0916", "--out", str(tmp_path / "x"),
               "--steps", "1", "--set", "perception.backbone_weights=/no/such/weights.pth",
               "--no-progress")
    assert run.returncode != 0
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "/no/such/weights.pth is not a file" in lines[0]
    assert not (tmp_path / "x" / "checkpoint.pt").exists()


@pytest.mark.slow
def test_cli_trains_and_scores_with_the_devkit(mini_cache_dir, tmp_path) -> None:
    out = tmp_path / "cli"
    run = _cli("train", "--stage", "perception", "--preset", "camera-smoke", "--cache",
               str(mini_cache_dir), "--split", "scene-0916", "--out", str(out), "--steps", "2",
               *[f"--set={item}" for item in TINY], "--eval-split", "mini_val", "--no-progress")
    assert run.returncode == 0, run.stderr
    assert "mAP" in run.stdout and (out / "detection.json").is_file()
    assert (out / "detection_results.json").is_file() and (out / "checkpoint.pt").is_file()


def test_evaluation_loss_is_the_mean_over_the_played_sequence(mini_cache) -> None:
    """`predict_results`' loss equals a hand-played sequence: state carried within a scene,
    reset at the scene change, the training objective averaged over samples."""
    import dataclasses

    from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items
    from stabledrive.evaluation.detector import predict_results
    from stabledrive.training.perception.losses import detection_loss
    from stabledrive.training.perception.matcher import HungarianMatcher

    cfg = _config(1)
    # three scene-0916 frames, then scene-0061 k0 (a new scene: its state must restart)
    indices = np.concatenate([camera_indices(mini_cache, ["scene-0916"])[:3],
                              camera_indices(mini_cache, ["scene-0061"])])
    torch.manual_seed(0)
    anchors = detection_training_anchors(mini_cache, indices, 48, 0)
    model = CameraDetector(cfg.perception, anchors).eval()
    predictions = predict_results(model, mini_cache, indices, cfg.perception.images,
                                  cfg.perception.loss)
    dataset = CameraDataset(mini_cache, cfg.perception.images, train=False)
    matcher = HungarianMatcher(cfg.perception.loss)
    state, totals, boxes = model.initial_state(1), [], []
    with torch.no_grad():
        for position, index in enumerate(indices):
            cameras, targets = collate_camera_items([dataset[int(index)]])
            new_scene = position in (0, 3)
            output, state = model(dataclasses.replace(cameras, reset=torch.tensor([new_scene])),
                                  state)
            assert bool(output.temporal_valid[0]) == (not new_scene)
            losses = detection_loss(output, targets, matcher, cfg.perception.loss)
            totals.append(float(losses.total))
            boxes.append(float(losses.terms["box"]))
    assert len(predictions.results) == 4
    assert predictions.loss["total"] == pytest.approx(np.mean(totals), rel=1e-5)
    assert predictions.loss["box"] == pytest.approx(np.mean(boxes), rel=1e-5)
    assert set(predictions.loss) == {"total", "classification", "box", "centerness", "yawness"}


@pytest.mark.slow
def test_bf16_autocast_on_cpu_with_matching_and_losses_in_float32(mini_cache, tmp_path,
                                                                  monkeypatch) -> None:
    forward, matched, scored = [], [], []
    real_losses = perception_loop.perception_losses
    real_detection, real_map = perception_loop.detection_loss, perception_loop.map_loss

    def spy_losses(detections, polylines, *args):
        forward.append((detections.final.class_logits.dtype, polylines.final.points.dtype))
        return real_losses(detections, polylines, *args)

    def spy_detection(output, *args):
        matched.append({layer.class_logits.dtype for layer in output.layers}
                       | {layer.boxes.dtype for layer in output.layers})
        return real_detection(output, *args)

    def spy_map(output, *args):
        scored.append({layer.class_logits.dtype for layer in output.layers}
                      | {layer.points.dtype for layer in output.layers})
        return real_map(output, *args)

    monkeypatch.setattr(perception_loop, "perception_losses", spy_losses)
    monkeypatch.setattr(perception_loop, "detection_loss", spy_detection)
    monkeypatch.setattr(perception_loop, "map_loss", spy_map)
    steps = 2  # the first step from an empty state, the second with carried instances
    cfg = _config(steps, "train.amp=bf16", "train.batch_size=1", f"train.checkpoint_every={steps}")
    result = train_perception(cfg, mini_cache, tmp_path / "bf16", split=["scene-0916"],
                              show_progress=False)
    # the forward ran under bfloat16 autocast (the class logits come out of a Linear) ...
    assert [dtype for dtype, _ in forward] == [torch.bfloat16] * steps
    # ... matching and both heads' losses saw float32 predictions
    assert matched == scored == [{torch.float32}] * steps
    log = read_log(result.log)
    assert len(log["loss"]) == steps and np.isfinite(log["loss"]).all()
    assert np.isfinite(log["grad_norm"]).all()
    checkpoint = load_checkpoint(result.checkpoint)  # weights and carried state stay float32
    assert {t.dtype for t in checkpoint["planner"].values() if t.is_floating_point()} == {
        torch.float32}
    for part in ("state", "map_state"):
        assert checkpoint["scheduler"]["data"][0][part]["features"].dtype == torch.float32
    # bf16 computes the same loss as float32, to bf16's precision
    fp32 = train_perception(_config(1, "train.batch_size=1"), mini_cache, tmp_path / "fp32",
                            split=["scene-0916"], show_progress=False)
    assert result.first_loss == pytest.approx(fp32.first_loss, rel=0.05)
    assert result.first_loss != fp32.first_loss


def test_fp16_on_a_cpu_is_refused_before_anything_is_written(mini_cache, tmp_path) -> None:
    with pytest.raises(ValueError, match=r"train.amp=fp16 needs CUDA .* use train.amp=bf16"):
        train_perception(_config(1, "train.amp=fp16"), mini_cache, tmp_path / "fp16",
                         split=["scene-0916"], show_progress=False)
    assert not (tmp_path / "fp16").exists()
