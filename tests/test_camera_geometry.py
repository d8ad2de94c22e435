"""Camera maths against the devkit (projection of real boxes) and against the image itself
(a 3-D point keeps its image content through every augmentation)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from stabledrive.camera_geometry import (EDGES_FROM_CENTRES, ImageAugmentation, cam_from_lidar,
                                         horizontal_flip_matrix, image_transform_4x4,
                                         project_points, random_augmentation, rotation_matrix,
                                         inference_augmentation)
from stabledrive.nuscenes_names import CAMERA_CHANNELS

pytest.importorskip("torchvision")

from stabledrive.data.camera_dataset import apply_geometry, read_image  # noqa: E402


@pytest.mark.slow
def test_lidar2img_equals_devkit_view_points_for_all_42_keyframes(nusc, mini_cache) -> None:
    """Our cached lidar2img on the devkit's lidar-frame box corners == the devkit's
    camera-frame boxes (``get_sample_data(cam_token)``) through ``view_points``."""
    from nuscenes.utils.geometry_utils import view_points

    a = mini_cache.arrays
    with_cameras = np.nonzero(a["camera_present"].all(axis=1))[0]
    assert len(with_cameras) == 42
    worst, corners_checked = 0.0, 0
    for i in with_cameras:
        sample = nusc.get("sample", str(a["sample_token"][i]))
        _, lidar_boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        lidar_corners = {box.token: box.corners().T for box in lidar_boxes}  # (8, 3) each
        for v, channel in enumerate(CAMERA_CHANNELS):
            _, camera_boxes, intrinsic = nusc.get_sample_data(sample["data"][channel])
            for box in camera_boxes:
                corners = box.corners()  # (3, 8) camera frame
                in_front = corners[2] > 0.1
                expected = view_points(corners, intrinsic, normalize=True)[:2].T
                uv, depth = project_points(a["camera_lidar2img"][i, v], lidar_corners[box.token])
                np.testing.assert_allclose(depth, corners[2], atol=1e-9)
                if in_front.any():
                    worst = max(worst, float(np.abs(uv - expected)[in_front].max()))
                    corners_checked += int(in_front.sum())
    assert corners_checked > 10_000
    assert worst <= 1e-4, f"largest pixel difference {worst}"


def test_cam_from_lidar_goes_through_both_ego_poses() -> None:
    """A hand-built case: the ego drove 5 m forward between the lidar and the camera time."""
    eye = np.eye(4)
    ego_at_lidar, ego_at_camera = eye.copy(), eye.copy()
    ego_at_camera[0, 3] = 5.0  # global x
    camera = eye.copy()
    camera[:3, 3] = [1.0, 0.0, 1.5]
    point_lidar = np.array([20.0, 2.0, 0.0, 1.0])
    # The point is at global (20, 2, 0); the camera sits at global (6, 0, 1.5).
    expected = np.array([14.0, 2.0, -1.5, 1.0])
    np.testing.assert_allclose(cam_from_lidar(ego_at_lidar, eye, ego_at_camera, camera)
                               @ point_lidar, expected, atol=1e-12)


def test_hand_built_image_maps() -> None:
    flip = horizontal_flip_matrix(10)
    np.testing.assert_allclose(flip @ [0.0, 3.0, 1.0], [10.0, 3.0, 1.0])  # left edge -> right
    quarter = rotation_matrix(90.0, 10, 10)
    # A quarter turn counter-clockwise on screen: the right-edge midpoint goes to the top.
    np.testing.assert_allclose(quarter @ [10.0, 5.0, 1.0], [5.0, 0.0, 1.0], atol=1e-12)
    test = inference_augmentation(1600, 900, 704, 256)
    assert (test.resized_width, test.resized_height, test.crop_left, test.crop_top) == \
        (704, 396, 0, 140)
    # The bottom-right corner of the original image lands on the output's.
    np.testing.assert_allclose(test.matrix() @ [1600.0, 900.0, 1.0], [704.0, 256.0, 1.0])
    np.testing.assert_allclose(EDGES_FROM_CENTRES @ [0.0, 0.0, 1.0], [0.5, 0.5, 1.0])


def _coordinate_image(width: int, height: int) -> torch.Tensor:
    """(3, H, W) float64: each pixel holds its own calibration coordinates (u, v) and a 1."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                          torch.arange(width, dtype=torch.float64), indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)])


def _sample_bilinear(image: torch.Tensor, uv_edges: np.ndarray) -> np.ndarray:
    """Bilinear values (M, C) of a (C, H, W) image at edge-pixel positions (M, 2)."""
    _, H, W = image.shape
    grid = torch.from_numpy(np.stack([2 * uv_edges[:, 0] / W - 1, 2 * uv_edges[:, 1] / H - 1],
                                     axis=-1))[None, None]  # (1, 1, M, 2)
    return F.grid_sample(image[None], grid.to(image.dtype), mode="bilinear",
                         align_corners=False)[0, :, 0].T.numpy()


AUGMENTATIONS = [inference_augmentation(1600, 900, 704, 256)] + [
    random_augmentation(np.random.default_rng(seed), 1600, 900, 704, 256,
                        (0.40 / 0.44, 0.47 / 0.44), (-5.4, 5.4), flip=True)
    for seed in range(6)
] + [ImageAugmentation(1600, 900, 800, 450, crop_left=-20, crop_top=150, output_width=704,
                       output_height=256, flip=True, rotation_deg=-4.0)]


@pytest.mark.parametrize("augmentation", AUGMENTATIONS, ids=lambda a: (
    f"{a.resized_width}x{a.resized_height}+{a.crop_left}+{a.crop_top}"
    f"{'-flip' if a.flip else ''}-rot{a.rotation_deg:.1f}"))
def test_a_point_keeps_its_image_content_through_augmentation(mini_cache, augmentation) -> None:
    """Project 3-D points with the original and the updated lidar2img; the augmented image
    at the new pixel holds the content of the original image at the old one."""
    a = mini_cache.arrays
    i = int(np.nonzero(a["camera_present"].all(axis=1))[0][1])  # scene-0916 k0
    original = a["camera_lidar2img"][i, 0]
    updated = image_transform_4x4(augmentation.network_matrix()) @ original
    rng = np.random.default_rng(1)
    # Random points in front of CAM_FRONT (lidar y forward), 4-60 m away.
    points = np.column_stack([rng.uniform(-30, 30, 4000), rng.uniform(4, 60, 4000),
                              rng.uniform(-2, 4, 4000)])
    old_uv, old_depth = project_points(original, points)
    new_uv, new_depth = project_points(updated, points)
    np.testing.assert_allclose(new_depth, old_depth)
    augmented = apply_geometry(_coordinate_image(1600, 900), augmentation)  # (3, 256, 704)
    inside_old = (old_depth > 0) & (old_uv[:, 0] > 4) & (old_uv[:, 0] < 1595) \
        & (old_uv[:, 1] > 4) & (old_uv[:, 1] < 895)
    inside_new = (new_uv[:, 0] > 2) & (new_uv[:, 0] < 702) & (new_uv[:, 1] > 2) \
        & (new_uv[:, 1] < 254)
    keep = inside_old & inside_new
    assert keep.sum() > 300
    read = _sample_bilinear(augmented, new_uv[keep])
    fully_inside = read[:, 2] > 1 - 1e-9  # away from the zero padding of crop / rotation
    assert fully_inside.mean() > 0.9
    error = np.abs(read[fully_inside, :2] - old_uv[keep][fully_inside])
    # The map is exact; antialiased resampling truncates its filter to whole pixels, which
    # moves content by < 0.05 source px (0.02 output px).
    assert error.max() < 0.06, error.max()


def test_crop_and_flip_keep_real_pixels_exactly(mini_cache, dataroot) -> None:
    """Without resampling (scale 1, no rotation) every output pixel is exactly the original
    pixel the map points at, on a real JPEG."""
    a = mini_cache.arrays
    i = int(np.nonzero(a["camera_present"].all(axis=1))[0][1])
    image = read_image(dataroot / str(a["camera_image_path"][i, 3]), (1600, 900), "test")
    augmentation = ImageAugmentation(1600, 900, 1600, 900, crop_left=333, crop_top=401,
                                     output_width=704, output_height=256, flip=True)
    out = apply_geometry(image, augmentation)
    source_from_output = np.linalg.inv(augmentation.network_matrix())
    v, u = np.meshgrid(np.arange(256), np.arange(704), indexing="ij")
    centres = np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(u.size)])  # edge pixels
    source = source_from_output @ centres  # calibration pixels: integers
    np.testing.assert_allclose(source[:2], np.round(source[:2]), atol=1e-9)
    su, sv = np.round(source[:2]).astype(int)
    torch.testing.assert_close(out.reshape(3, -1), image[:, sv, su], rtol=0, atol=0)
