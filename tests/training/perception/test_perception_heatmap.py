"""The training-only centre-heatmap head: targets against the devkit's own projection of the
real boxes, the CenterNet loss on hand-built cases, and its place in the perception stage."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stabledrive.camera_types import DETECTION_CLASSES, DetectionTargets
from stabledrive.nuscenes_names import CAMERA_CHANNELS
from stabledrive.training.perception.heatmap import (box_corners_3d, heatmap_loss,
                                                     heatmap_targets)

pytest.importorskip("torchvision")

from stabledrive.config import get_preset, with_overrides  # noqa: E402
from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items  # noqa: E402
from stabledrive.training.perception.loop import camera_indices  # noqa: E402

WIDTH, HEIGHT, STRIDE = 192, 64, 8


def _images_config():
    return with_overrides(get_preset("camera-smoke"), [
        f"perception.images.image_width={WIDTH}", f"perception.images.image_height={HEIGHT}"])


def _devkit_peaks(nusc, sample_token: str
                  ) -> tuple[set[tuple[int, int, int, int]], set[tuple[int, int, int, int]]]:  # noqa: ANN001
    """(camera, class, row, column) of every detection-class box with points whose centre the
    devkit projects in front of a camera and inside its image, mapped by hand to the network
    input: calibration pixels have their centres at integers, network pixels their edges (+0.5
    px), then resize 1600 x 900 by WIDTH / 1600 and drop the top rows down to HEIGHT. Centres
    within 0.01 px of a cell border (either cell is right up to float rounding) come apart."""
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.utils.geometry_utils import view_points

    scale = WIDTH / 1600
    crop_top = 900 * scale - HEIGHT
    sample = nusc.get("sample", sample_token)
    peaks, borderline = set(), set()
    for v, channel in enumerate(CAMERA_CHANNELS):
        _, boxes, intrinsic = nusc.get_sample_data(sample["data"][channel])
        for box in boxes:
            annotation = nusc.get("sample_annotation", box.token)
            name = category_to_detection_name(annotation["category_name"])
            if name is None or annotation["num_lidar_pts"] + annotation["num_radar_pts"] == 0:
                continue
            if box.center[2] <= 0.1:
                continue
            u, v_px = view_points(box.center[:, None], intrinsic, normalize=True)[:2, 0]
            u, v_px = (u + 0.5) * scale, (v_px + 0.5) * scale - crop_top
            if 0 <= u < WIDTH and 0 <= v_px < HEIGHT:
                peak = (v, DETECTION_CLASSES.index(name), int(v_px // STRIDE), int(u // STRIDE))
                near_border = min(abs(x / STRIDE - round(x / STRIDE)) for x in (u, v_px))
                (borderline if near_border * STRIDE < 0.01 else peaks).add(peak)
    return peaks, borderline


@pytest.mark.slow
def test_peaks_are_where_the_devkit_projects_the_real_boxes(nusc, mini_cache) -> None:
    cfg = _images_config()
    dataset = CameraDataset(mini_cache, cfg.perception.images, train=False)
    checked = 0
    for index in camera_indices(mini_cache, ["scene-0916"])[::10]:
        cameras, targets = collate_camera_items([dataset[int(index)]])
        heat = heatmap_targets(targets, cameras.lidar2img, cameras.image_size,
                               (HEIGHT // STRIDE, WIDTH // STRIDE), STRIDE,
                               len(DETECTION_CLASSES), cameras.camera_mask)
        ours = {tuple(int(x) for x in peak) for peak in (heat[0] == 1).nonzero()}
        expected, borderline = _devkit_peaks(nusc, str(mini_cache.arrays["sample_token"][index]))
        assert expected <= ours and len(ours - expected) <= len(borderline)
        checked += len(expected)
        # everything else is a Gaussian mark below 1, peaked on the centre cells
        assert float(heat.max()) == 1.0 and float(heat[heat < 1].max()) < 1.0
    assert checked > 100


def _one_box(x: float, y: float, label: int = 0) -> DetectionTargets:
    return DetectionTargets(
        center=torch.tensor([[[x, y, 0.0]]]), size=torch.tensor([[[2.0, 4.0, 1.5]]]),
        yaw=torch.zeros(1, 1), velocity=torch.zeros(1, 1, 2),
        velocity_mask=torch.ones(1, 1, dtype=torch.bool), label=torch.tensor([[label]]),
        mask=torch.ones(1, 1, dtype=torch.bool))


def _pinhole(cameras: int = 2) -> torch.Tensor:
    """(1, V, 4, 4) cameras looking along +x of the lidar frame (image u = -y, v = -z),
    focal 100 px, principal point (96, 32)."""
    camera_from_lidar = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0],
                                      [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    intrinsics = torch.tensor([[100.0, 0.0, 96.0, 0.0], [0.0, 100.0, 32.0, 0.0],
                               [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return (intrinsics @ camera_from_lidar).expand(1, cameras, 4, 4).clone()


def test_hand_built_box_marks_its_cell_and_its_class_only() -> None:
    # 20 m ahead, 2 m left: u = 96 - 100 * 2 / 20 = 86, v = 32 -> cell (4, 10) at stride 8
    heat = heatmap_targets(_one_box(20.0, 2.0, label=3), _pinhole(), (HEIGHT, WIDTH),
                           (HEIGHT // STRIDE, WIDTH // STRIDE), STRIDE, 10,
                           camera_mask=torch.tensor([[True, False]]))
    assert [tuple(p) for p in (heat == 1).nonzero().tolist()] == [(0, 0, 3, 4, 10)]
    assert float(heat[0, 1].abs().sum()) == 0.0  # the missing camera stays empty
    assert float(heat[0, 0, [c for c in range(10) if c != 3]].abs().sum()) == 0.0
    # behind the camera: no mark
    behind = heatmap_targets(_one_box(-20.0, 2.0), _pinhole(), (HEIGHT, WIDTH),
                             (HEIGHT // STRIDE, WIDTH // STRIDE), STRIDE, 10)
    assert float(behind.sum()) == 0.0


def test_corners_span_the_box() -> None:
    corners = box_corners_3d(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([2.0, 4.0, 1.0]),
                             torch.tensor(np.pi / 2))
    # length 4 along the heading (+y after the quarter turn), width 2 across it (x)
    assert torch.allclose(corners.amin(0), torch.tensor([0.0, 0.0, 2.5]), atol=1e-6)
    assert torch.allclose(corners.amax(0), torch.tensor([2.0, 4.0, 3.5]), atol=1e-6)


def test_loss_is_zero_for_the_target_and_grows_when_shifted() -> None:
    heat = heatmap_targets(_one_box(20.0, 2.0), _pinhole(), (HEIGHT, WIDTH),
                           (HEIGHT // STRIDE, WIDTH // STRIDE), STRIDE, 10)
    perfect = torch.where(heat == 1, 30.0, -30.0)
    assert float(heatmap_loss(perfect, heat)) < 1e-3
    shifted = torch.roll(perfect, shifts=3, dims=-1)
    assert float(heatmap_loss(shifted, heat)) > 5.0
    # a camera the sample lacks does not count, whatever its logits
    mask = torch.tensor([[True, False]])
    garbage = perfect.clone()
    garbage[0, 1] = 30.0
    assert float(heatmap_loss(garbage, heat, mask)) == pytest.approx(
        float(heatmap_loss(perfect, heat, mask)), abs=1e-6)
    assert float(heatmap_loss(garbage, heat)) > 100.0


def test_the_stage_trains_and_restores_the_head_but_a_planner_never_loads_it(
        mini_cache, tmp_path) -> None:
    from stabledrive.checkpoint import load_checkpoint
    from stabledrive.models.loading import front_end_tensors, perception_from_checkpoint
    from stabledrive.training.perception.loop import train_perception
    from stabledrive.training.step_log import read_log

    cfg = with_overrides(get_preset("camera-smoke"), [
        "perception.d_model=32", "perception.detector.num_anchors=48",
        "perception.detector.num_temporal_instances=16", "perception.images.image_width=192",
        "perception.images.image_height=64", "perception.map.num_instances=16",
        "perception.map.num_temporal_instances=4", "train.steps=2", "train.log_every=1",
        "perception.loss.heatmap_weight=1.0"])
    result = train_perception(cfg, mini_cache, tmp_path / "run", split=["scene-0916"],
                              show_progress=False)
    log = read_log(result.log)
    assert np.isfinite(log["heatmap"]).all() and (log["heatmap"] > 0).all()
    checkpoint = load_checkpoint(result.checkpoint)
    stored = {k: v for k, v in checkpoint["planner"].items() if k.startswith("heatmap.")}
    assert stored  # trained with the rest ...
    restored = perception_from_checkpoint(checkpoint)
    assert restored.heatmap is not None
    for name, tensor in restored.heatmap.state_dict().items():
        assert torch.equal(tensor, stored[f"heatmap.{name}"])
    # ... but not part of the front end a camera planner starts from
    assert not any(name.startswith("heatmap.") for name in front_end_tensors(checkpoint))
