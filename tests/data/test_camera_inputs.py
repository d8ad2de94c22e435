"""Camera inputs on the bundled real images: the dataset, DataLoader workers, targets, no
future leakage, and one clear error for every kind of bad input."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("torchvision")

from stabledrive.camera_geometry import image_transform_4x4, inference_augmentation  # noqa: E402
from stabledrive.camera_types import DETECTION_CLASSES  # noqa: E402
from stabledrive.config import CameraInputConfig  # noqa: E402
from stabledrive.data.cache import PlanningCache, build_cache  # noqa: E402
from stabledrive.data.camera_dataset import (CameraDataset, collate_camera_items,  # noqa: E402
                                             detection_targets, normalize_imagenet, read_image)
from stabledrive.data.nuscenes import DataError  # noqa: E402
from stabledrive.nuscenes_names import CAMERA_CHANNELS  # noqa: E402

SMALL = CameraInputConfig(image_width=352, image_height=128)


def scene_index(cache: PlanningCache, scene: str, k: int) -> int:
    return int(cache.scene_indices([scene])[k])


def copy_dataroot(source: Path, target: Path) -> Path:
    """A writable copy of the bundled dataroot: tables copied, images linked file by file."""
    (target / "v1.0-mini").mkdir(parents=True)
    for table in (source / "v1.0-mini").glob("*.json"):
        (target / "v1.0-mini" / table.name).write_bytes(table.read_bytes())
    os.symlink(source / "maps", target / "maps")
    for channel in CAMERA_CHANNELS:
        (target / "samples" / channel).mkdir(parents=True)
        for image in (source / "samples" / channel).iterdir():
            os.symlink(image, target / "samples" / channel / image.name)
    return target


def edit_table(root: Path, table: str, edit) -> None:  # noqa: ANN001 - a row-list callback
    path = root / "v1.0-mini" / f"{table}.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "src")}
    return subprocess.run([sys.executable, "-m", "stabledrive", *args], capture_output=True,
                          text=True, env=env, timeout=300)


# -- the dataset on real images -------------------------------------------------------------


def test_inference_item_matches_pil_and_the_cached_calibration(mini_cache, dataroot) -> None:
    dataset = CameraDataset(mini_cache, CameraInputConfig())
    i = scene_index(mini_cache, "scene-0916", 0)
    item = dataset[i]
    sizes = item.cameras.validate()
    assert sizes == {"B": 1, "V": 6, "H": 256, "W": 704}
    assert item.cameras.sample_tokens == (str(mini_cache.arrays["sample_token"][i]),)
    assert bool(item.cameras.camera_mask.all())
    a = mini_cache.arrays
    # An independent resize: Pillow's antialiased bilinear to 704 x 396, then rows 140..395.
    from PIL import Image

    for v in (0, 3):
        with Image.open(dataroot / str(a["camera_image_path"][i, v])) as image:
            reference = np.asarray(image.convert("RGB").resize((704, 396), Image.BILINEAR))
        reference = torch.from_numpy(reference[140:].copy()).permute(2, 0, 1).float()
        ours = item.cameras.images[0, v]
        difference = (ours - normalize_imagenet(reference)).abs() * 58.0  # back to ~0-255 levels
        assert float(difference.mean()) < 1.0 and float(difference.max()) < 12.0
    expected = image_transform_4x4(inference_augmentation(1600, 900, 704, 256).network_matrix()) \
        @ a["camera_lidar2img"][i]
    torch.testing.assert_close(item.cameras.lidar2img[0].double(), torch.from_numpy(expected),
                               rtol=1e-6, atol=1e-3)


def test_dataloader_workers_decode_the_same_batch(mini_cache) -> None:
    dataset = CameraDataset(mini_cache, SMALL, train=True, seed=3)
    keys = [(scene_index(mini_cache, "scene-0916", k), 7) for k in (4, 5)]
    loader = torch.utils.data.DataLoader(keys, batch_size=2, num_workers=2,
                                         collate_fn=lambda ks: collate_camera_items(
                                             [dataset[k] for k in ks]))
    cameras, targets = next(iter(loader))
    local, local_targets = collate_camera_items([dataset[k] for k in keys])
    torch.testing.assert_close(cameras.images, local.images, rtol=0, atol=0)
    torch.testing.assert_close(cameras.lidar2img, local.lidar2img, rtol=0, atol=0)
    assert cameras.validate()["B"] == 2 and targets.validate()["B"] == 2
    assert torch.equal(targets.mask, local_targets.mask)


def test_training_draws_are_reproducible_and_photometric_leaves_geometry(mini_cache) -> None:
    i = scene_index(mini_cache, "scene-0916", 10)
    dataset = CameraDataset(mini_cache, SMALL, train=True, seed=0)
    first, again, other = dataset[(i, 0)], dataset[(i, 0)], dataset[(i, 1)]
    assert torch.equal(first.cameras.images, again.cameras.images)
    assert first.augmentations != other.augmentations
    assert not torch.equal(first.cameras.lidar2img, other.cameras.lidar2img)
    geometric_only = CameraDataset(mini_cache, CameraInputConfig(
        image_width=352, image_height=128, photometric=False), train=True, seed=0)[(i, 0)]
    assert geometric_only.augmentations == first.augmentations
    assert torch.equal(geometric_only.cameras.lidar2img, first.cameras.lidar2img)
    assert not torch.equal(geometric_only.cameras.images, first.cameras.images)
    # One geometric draw for the six cameras, as SparseDrive; the photometric ones differ.
    assert len(set(first.augmentations)) == 1
    assert not torch.equal(first.cameras.images[0, 0], first.cameras.images[0, 1])
    # The geometric draw depends on (seed, draw) only: another sample with the same draw
    # shares it (SparseDrive's one draw per sequence when the trainer passes a segment id).
    j = scene_index(mini_cache, "scene-0916", 11)
    assert dataset[(j, 0)].augmentations == first.augmentations


def test_detection_targets_equal_the_devkit_lidar_boxes(nusc, mini_cache) -> None:
    from nuscenes.eval.detection.utils import category_to_detection_name
    from pyquaternion import Quaternion

    for scene, k in (("scene-0916", 12), ("scene-0061", 0), ("scene-0103", 5)):
        i = scene_index(mini_cache, scene, k)
        targets = detection_targets(mini_cache, [i])
        targets.validate()
        keep = targets.mask[0].numpy()
        sample = nusc.get("sample", str(mini_cache.arrays["sample_token"][i]))
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        ego = nusc.get("ego_pose", lidar["ego_pose_token"])
        calib = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
        _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        rows = []
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue
            # The global (vx, vy, 0) into the lidar frame (mmdet3d's convention; the devkit
            # scores only the horizontal velocity).
            velocity = np.nan_to_num(nusc.box_velocity(box.token)) * [1.0, 1.0, 0.0]
            velocity = Quaternion(calib["rotation"]).inverse.rotate(
                Quaternion(ego["rotation"]).inverse.rotate(velocity))
            rows.append((*box.center, *box.wlh, box.orientation.yaw_pitch_roll[0],
                         *velocity[:2], DETECTION_CLASSES.index(name)))
        expected = np.asarray(rows)
        assert keep.sum() == len(expected) > 0
        np.testing.assert_allclose(targets.center[0, keep].double(), expected[:, :3], atol=1e-4)
        np.testing.assert_allclose(targets.size[0, keep].double(), expected[:, 3:6], atol=1e-5)
        np.testing.assert_allclose(targets.yaw[0, keep].double(), expected[:, 6], atol=1e-5)
        np.testing.assert_allclose(targets.velocity[0, keep].double(), expected[:, 7:9],
                                   atol=1e-4)
        np.testing.assert_array_equal(targets.label[0, keep].numpy(), expected[:, 9])


def test_data_info_reports_samples_with_all_cameras(mini_cache_dir, capsys) -> None:
    from stabledrive.cli import main

    assert main(["data", "info", "--cache", str(mini_cache_dir)]) == 0
    out = capsys.readouterr().out
    assert "samples with all six camera images: 42/404" in out
    assert main(["data", "info", "--cache", str(mini_cache_dir), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["splits"]["mini_val"]["all_six_cameras"] == 41
    assert summary["scenes"]["scene-0061"]["all_six_cameras"] == 1


# -- no future leakage ------------------------------------------------------------------------


@pytest.mark.slow
def test_future_images_and_annotations_change_no_past_camera_input(mini_cache, dataroot,
                                                                   tmp_path) -> None:
    """Replace the annotations and camera poses of scene-0916 from k20 on, and the images of
    k20..k25; the camera inputs of k0..k19 stay bit-identical (and those of k25 do change)."""
    from PIL import Image

    root = copy_dataroot(dataroot, tmp_path / "root")
    scene_tokens = [str(t) for t in mini_cache.arrays["sample_token"][
        mini_cache.scene_indices(["scene-0916"])]]
    future = set(scene_tokens[20:])
    camera_rows = [r for r in json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
                   if r["sample_token"] in future and "CAM_" in r["filename"]]
    for row in camera_rows:  # a different, valid image under the same name
        if row["sample_token"] not in scene_tokens[20:26]:
            continue
        path = root / row["filename"]
        with Image.open(path) as image:
            flipped = image.transpose(Image.FLIP_TOP_BOTTOM)
        path.unlink()
        flipped.save(path, quality=90)
    future_poses = {r["ego_pose_token"] for r in camera_rows}

    def shift_annotations(rows: list) -> list:
        for r in rows:
            if r["sample_token"] in future:
                r["translation"][0] += 3.0
        return rows

    def shift_poses(rows: list) -> list:
        for r in rows:
            if r["token"] in future_poses:
                r["translation"][1] += 0.7
        return rows

    edit_table(root, "sample_annotation", shift_annotations)
    edit_table(root, "ego_pose", shift_poses)
    perturbed = PlanningCache.open(build_cache(root, "v1.0-mini", tmp_path / "cache",
                                               show_progress=False))
    for train in (False, True):
        clean = CameraDataset(mini_cache, SMALL, train=train, seed=1)
        changed = CameraDataset(perturbed, SMALL, train=train, seed=1)
        for k in (0, 19):
            i = scene_index(mini_cache, "scene-0916", k)
            assert perturbed.arrays["sample_token"][i] == mini_cache.arrays["sample_token"][i]
            a, b = clean[(i, 2)].cameras, changed[(i, 2)].cameras
            assert torch.equal(a.images, b.images) and torch.equal(a.lidar2img, b.lidar2img)
            assert torch.equal(a.lidar2global, b.lidar2global)
        i = scene_index(mini_cache, "scene-0916", 25)
        assert not torch.equal(clean[(i, 2)].cameras.images, changed[(i, 2)].cameras.images)
        assert not torch.equal(clean[(i, 2)].cameras.lidar2img,
                               changed[(i, 2)].cameras.lidar2img)
    # Targets of the past keep their boxes (their velocity may read the next annotation: it is
    # a target, never an input).
    i = scene_index(mini_cache, "scene-0916", 10)
    t_clean, t_changed = detection_targets(mini_cache, [i]), detection_targets(perturbed, [i])
    assert torch.equal(t_clean.center, t_changed.center)


# -- bad input: one clear error, nothing half-written -----------------------------------------


def test_sample_without_cameras_names_sample_and_channel(mini_cache) -> None:
    dataset = CameraDataset(mini_cache, SMALL)
    i = scene_index(mini_cache, "scene-0061", 1)
    token = str(mini_cache.arrays["sample_token"][i])
    with pytest.raises(DataError, match=f"sample {token} \\(scene-0061 k1\\): no CAM_FRONT "
                                        "image"):
        dataset[i]


@pytest.mark.slow
def test_a_camera_missing_from_one_sample(dataroot, tmp_path) -> None:
    root = copy_dataroot(dataroot, tmp_path / "root")
    rows = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    dropped = next(r for r in rows if "CAM_BACK_LEFT" in r["filename"])
    edit_table(root, "sample_data", lambda rs: [r for r in rs if r["token"] != dropped["token"]])
    cache = PlanningCache.open(build_cache(root, "v1.0-mini", tmp_path / "cache",
                                           show_progress=False))
    assert int(cache.arrays["camera_present"].all(axis=1).sum()) == 41
    i = int(cache.indices_of_tokens([dropped["sample_token"]])[0])
    assert list(cache.arrays["camera_present"][i]) == [c != "CAM_BACK_LEFT"
                                                       for c in CAMERA_CHANNELS]
    with pytest.raises(DataError, match=f"sample {dropped['sample_token']} .*: no CAM_BACK_LEFT "
                                        "image \\(missing: CAM_BACK_LEFT\\)"):
        CameraDataset(cache, SMALL)[i]


def test_missing_and_truncated_images(mini_cache, dataroot, tmp_path) -> None:
    i = scene_index(mini_cache, "scene-0916", 3)
    source = dataroot / str(mini_cache.arrays["camera_image_path"][i, 2])
    root = tmp_path / "root"
    for channel in CAMERA_CHANNELS:
        (root / "samples" / channel).mkdir(parents=True)
    for v in range(len(CAMERA_CHANNELS)):
        relative = str(mini_cache.arrays["camera_image_path"][i, v])
        if v != 2:
            os.symlink(dataroot / relative, root / relative)
    dataset = CameraDataset(mini_cache, SMALL, dataroot=root)
    missing = root / str(mini_cache.arrays["camera_image_path"][i, 2])
    with pytest.raises(DataError, match=re.escape(f"(scene-0916 k3) CAM_FRONT_LEFT: image file "
                                                  f"not found: {missing}")):
        dataset[i]
    missing.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    with pytest.raises(DataError, match="CAM_FRONT_LEFT: cannot decode image .*truncated"):
        dataset[i]
    missing.write_bytes(b"not a jpeg")
    with pytest.raises(DataError, match="CAM_FRONT_LEFT: cannot decode image"):
        dataset[i]
    with pytest.raises(DataError, match="is 1600 x 900 px, its sample_data record says 800 x "):
        read_image(source, (800, 450), "test")


@pytest.mark.slow
def test_wrong_calibration_shape_fails_the_build_in_one_line(dataroot, tmp_path) -> None:
    root = copy_dataroot(dataroot, tmp_path / "root")
    bad: dict = {}

    def break_intrinsic(rows: list) -> list:
        for r in rows:
            if r["camera_intrinsic"] and not bad:
                r["camera_intrinsic"] = [row[:2] for row in r["camera_intrinsic"]]  # 3 x 2
                bad["token"] = r["token"]
        return rows

    edit_table(root, "calibrated_sensor", break_intrinsic)
    out = tmp_path / "cache"
    result = run_cli("data", "build", "--dataroot", str(root), "--out", str(out))
    assert result.returncode == 2
    # Beside the progress bar (carriage-return updates), exactly one line: the error.
    lines = [line for line in result.stderr.strip().splitlines()
             if "data build (scenes)" not in line]
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert lines[0].startswith("stabledrive data: error: ")
    assert f"calibrated_sensor {bad['token']} camera_intrinsic must be 3 x 3, got shape (3, 2)" \
        in lines[0] and "sample " in lines[0]
    assert not out.exists() and not list(tmp_path.glob(".cache.building-*"))


def test_broken_camera_pose_and_container_shapes(mini_cache, dataroot, tmp_path) -> None:
    from stabledrive.data.cameras import camera_arrays
    from stabledrive.data.nuscenes import load_nuscenes

    root = copy_dataroot(dataroot, tmp_path / "root")
    i = scene_index(mini_cache, "scene-0916", 0)
    token = str(mini_cache.arrays["sample_token"][i])
    rows = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    camera = next(r for r in rows if r["sample_token"] == token and "CAM_BACK/" in r["filename"])

    def drop_rotation_value(poses: list) -> list:
        for r in poses:
            if r["token"] == camera["ego_pose_token"]:
                r["rotation"] = r["rotation"][:3]
        return poses

    edit_table(root, "ego_pose", drop_rotation_value)
    nusc = load_nuscenes(root, "v1.0-mini")
    with pytest.raises(DataError, match=f"ego_pose {camera['ego_pose_token']}: .*rotation 4"):
        camera_arrays(nusc, [token])
    item = CameraDataset(mini_cache, SMALL)[i]
    bad = item.cameras.__class__(**{**item.cameras.__dict__,
                                    "lidar2img": item.cameras.lidar2img[..., :3, :]})
    with pytest.raises(ValueError, match=r"CameraBatch.lidar2img: expected shape \(B, V, 4, 4\)"):
        bad.validate()


@pytest.mark.slow
def test_missing_image_in_the_eval_cli_is_one_line_and_writes_nothing(mini_cache_dir, dataroot,
                                                                        tmp_path) -> None:
    """``eval --detections --detection-figure`` over a dataroot that lost an image."""
    from stabledrive.evaluation.detection import detections_to_results, results_file

    root = copy_dataroot(dataroot, tmp_path / "root")
    # The session cache, pointed at the copy (the manifest's dataroot is where images are read).
    cache_dir = tmp_path / "cache"
    cache_dir.mkdir()
    (cache_dir / "samples.npz").symlink_to(mini_cache_dir / "samples.npz")
    manifest = json.loads((mini_cache_dir / "manifest.json").read_text())
    (cache_dir / "manifest.json").write_text(json.dumps({**manifest, "dataroot": str(root)}))
    cache = PlanningCache.open(cache_dir)
    val = cache.split_indices("mini_val")
    t = detection_targets(cache, val)
    results = detections_to_results([str(x) for x in cache.arrays["sample_token"][val]],
                                    cache.arrays["lidar2global"][val], t.center.numpy(),
                                    t.size.numpy(), t.yaw.numpy(), t.velocity.numpy(),
                                    t.label.numpy(), np.full(t.mask.shape, 0.5), t.mask.numpy())
    results_file(results, tmp_path / "results.json")
    first = int(val[cache.arrays["camera_present"][val].all(axis=1)][0])
    (root / str(cache.arrays["camera_image_path"][first, 4])).unlink()
    out = tmp_path / "eval"
    result = run_cli("eval", "--cache", str(cache_dir), "--detections",
                     str(tmp_path / "results.json"), "--detection-figure", "--out", str(out))
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "CAM_BACK_LEFT: image file not found" in lines[0]
    assert not (out / "detection.json").exists() and not list(out.glob("*.png"))


def test_a_bad_jpeg_in_a_dataloader_worker_is_one_line(mini_cache, dataroot, tmp_path) -> None:
    """--workers >= 1: torch re-raises a worker's error with its whole traceback as the
    message; the camera dataset's error keeps the one line that names the file."""
    from torch.utils.data import DataLoader

    i = scene_index(mini_cache, "scene-0916", 3)
    root = tmp_path / "root"
    for v, channel in enumerate(CAMERA_CHANNELS):
        (root / "samples" / channel).mkdir(parents=True)
        relative = str(mini_cache.arrays["camera_image_path"][i, v])
        if v == 2:
            (root / relative).write_bytes(b"not a jpeg")
        else:
            os.symlink(dataroot / relative, root / relative)
    dataset = CameraDataset(mini_cache, SMALL, dataroot=root)
    loader = DataLoader(dataset, batch_size=None, sampler=[i], num_workers=1,
                        collate_fn=lambda item: item)
    with pytest.raises(DataError) as error:
        next(iter(loader))
    message = str(error.value)
    assert "\n" not in message and "Traceback" not in message, message
    assert message.startswith(f"sample {mini_cache.arrays['sample_token'][i]} (scene-0916 k3) "
                              f"CAM_FRONT_LEFT: cannot decode image {root}")
    assert message.endswith("(in DataLoader worker process 0)")
