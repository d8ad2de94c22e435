"""CUDA-only checks of the camera front end (run by scripts/gpu_check.sh; skipped on a CPU)."""

from __future__ import annotations

import pytest
import torch

from stabledrive.camera_types import DetectionTargets
from stabledrive.config import BackboneKind, DetectorConfig, PerceptionConfig
from stabledrive.models.perception.aggregation import deformable_aggregation_reference
from stabledrive.models.perception.detector import CameraDetector
from stabledrive.models.perception.instance_bank import kmeans_anchors
from stabledrive.training.perception.loop import build_perception_optimizer
from stabledrive.training.perception.losses import detection_loss
from stabledrive.training.perception.matcher import HungarianMatcher
from test_perception_aggregation import H, W, _case
from test_perception_detector import _batch, _training_boxes

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
CUDA = torch.device("cuda")
CFG = PerceptionConfig(
    backbone=BackboneKind.RESNET18, backbone_weights="none", d_model=64,
    detector=DetectorConfig(num_anchors=64, num_temporal_instances=16, num_layers=2,
                            num_heads=4, num_groups=4, dropout=0.0))


@pytest.mark.parametrize("sparse", [None, True], ids=["default-dense", "sparse"])
def test_cuda_aggregation_equals_the_naive_loop(sparse: bool | None) -> None:
    module, instance, keypoints, features, lidar2img, camera_mask = _case(torch.float64)
    module.sparse = sparse
    reference = deformable_aggregation_reference(module, instance, keypoints, features,
                                                 lidar2img, (H, W), camera_mask)
    moved = [t.detach().to(CUDA).requires_grad_() for t in (instance, keypoints, *features)]
    out = module.to(CUDA)(moved[0], moved[1], moved[2:], lidar2img.to(CUDA), (H, W),
                          camera_mask.to(CUDA))
    torch.testing.assert_close(out.cpu(), reference, atol=1e-10, rtol=0)
    upstream = torch.randn(out.shape, dtype=out.dtype, generator=torch.Generator().manual_seed(1))
    grads = torch.autograd.grad((out * upstream.to(CUDA)).sum(), moved)
    expected = torch.autograd.grad((reference * upstream).sum(),
                                   [instance, keypoints, *features])
    for got, want in zip(grads, expected):
        torch.testing.assert_close(got.cpu(), want, atol=1e-9, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_autocast_forward_is_close_to_fp32_and_state_stays_fp32(dtype: torch.dtype) -> None:
    torch.manual_seed(0)
    model = CameraDetector(CFG, kmeans_anchors(_training_boxes(), 64, seed=0)).to(CUDA).eval()
    batch = _batch().to(CUDA)
    with torch.no_grad():
        full, _ = model(batch, model.initial_state(1, CUDA))
        with torch.autocast("cuda", dtype=dtype):
            half, state = model(batch, model.initial_state(1, CUDA))
    assert bool(torch.isfinite(half.final.boxes).all())
    torch.testing.assert_close(half.final.boxes.float(), full.final.boxes, atol=0.15, rtol=0.05)
    state.validate()  # float32 features/boxes/confidence, float64 pose


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_training_step_under_autocast(dtype: torch.dtype) -> None:
    torch.manual_seed(0)
    model = CameraDetector(CFG, kmeans_anchors(_training_boxes(), 64, seed=0)).to(CUDA).train()
    optimizer = build_perception_optimizer(model, CFG, lr=1e-4, weight_decay=1e-3)
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)
    boxes = _training_boxes(12)
    targets = DetectionTargets(
        center=boxes[None, :, :3], size=boxes[None, :, 3:6].exp(),
        yaw=torch.atan2(boxes[None, :, 6], boxes[None, :, 7]), velocity=torch.zeros(1, 12, 2),
        velocity_mask=torch.ones(1, 12, dtype=torch.bool),
        label=torch.arange(12)[None] % 10, mask=torch.ones(1, 12, dtype=torch.bool)).to(CUDA)
    before = [p.detach().clone() for p in model.parameters()]
    with torch.autocast("cuda", dtype=dtype):
        output, _ = model(_batch().to(CUDA), model.initial_state(1, CUDA))
        loss = detection_loss(output, targets, HungarianMatcher(CFG.loss), CFG.loss).total
    assert loss.dtype == torch.float32 and bool(torch.isfinite(loss))
    scaler.scale(loss).backward()
    scaler.step(optimizer)
    scaler.update()
    changed = sum(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
    assert changed > 0.9 * len(before)


@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_perception_stage_trains_under_autocast_on_cuda(amp: str, mini_cache, tmp_path) -> None:
    # the stage itself (stream, autocast forward, float32 matching and losses, fp16 through the
    # GradScaler, checkpoint) on the bundled scene-0916 images at the tiny test sizes
    from stabledrive.checkpoint import load_checkpoint
    from stabledrive.config import get_preset, with_overrides
    from stabledrive.training.step_log import read_log
    from stabledrive.training.perception.loop import train_perception

    cfg = with_overrides(get_preset("camera-smoke"), [
        "perception.d_model=32", "perception.detector.num_anchors=48",
        "perception.detector.num_temporal_instances=16", "perception.images.image_width=192",
        "perception.images.image_height=64", "perception.map.num_instances=16",
        "perception.map.num_temporal_instances=4", "train.steps=3", "train.batch_size=2",
        f"train.amp={amp}"])
    result = train_perception(cfg, mini_cache, tmp_path / amp, split=["scene-0916"],
                              device="cuda", show_progress=False)
    log = read_log(result.log)
    assert len(log["loss"]) == 3 and bool(torch.isfinite(torch.from_numpy(log["loss"])).all())
    checkpoint = load_checkpoint(result.checkpoint)
    assert {t.dtype for t in checkpoint["planner"].values() if t.is_floating_point()} == {
        torch.float32}
