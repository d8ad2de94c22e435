"""Camera maths in one place: intrinsics, lidar -> camera -> image, and image-augmentation updates.

Pure numpy (float64) functions over any leading batch shape. Transforms follow ``geometry.py``:
4x4 matrices named ``a_from_b`` with ``a_from_b @ p_b = p_a``.

Two pixel conventions meet here, both with u to the right and v down:

* **calibration pixels**: the calibrated intrinsics K (and the devkit's ``view_points``) put pixel
  *centres* at integers (OpenCV's convention), so a W-pixel row spans [-0.5, W - 0.5];
* **network-input pixels** (every ``lidar2img`` a model sees, ``CameraBatch``,
  ``models/perception/aggregation.py``): u = 0 is the image's left *edge* and u = W its right
  edge, so an image and every feature map of it (any stride) span the same rectangle and
  ``grid_sample(align_corners=False)`` reads pixel (u, v) at ``(2 u / W - 1, 2 v / H - 1)``.
  ``EDGES_FROM_CENTRES`` (+0.5 px) goes from the first to the second.

In edge pixels every image operation of the pipeline is an exact affine map: a resize by s is
u -> s u (pixel-area resampling: ``interpolate(align_corners=False)``, PIL), a crop a shift, a
mirror u -> W - u, a rotation one about (W / 2, H / 2).

``lidar2img`` (4 x 4) maps a homogeneous point of the current LIDAR_TOP frame to
``(u d, v d, d, 1)`` with ``d`` the depth along the optical axis [m]: ``intrinsics_4x4(K) @
cam_from_lidar``, where ``cam_from_lidar`` goes through *both* ego poses, the one at the lidar
timestamp and the one at the camera timestamp (nuScenes requires it: the vehicle moves ~0.5 m
between the two at 10 m/s).

An image operation is a 3 x 3 affine map ``augmented_from_original`` on homogeneous pixels
(u, v, 1); its last row is (0, 0, 1), so it also maps (u d, v d, d) to (u' d, v' d, d) and the
updated projection is ``image_transform_4x4(A) @ lidar2img``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stabledrive.geometry import invert_se3

Array = NDArray[np.float64]


def intrinsics_4x4(intrinsics: ArrayLike) -> Array:
    """``(..., 4, 4)`` homogeneous form of camera matrices ``(..., 3, 3)`` (K in the top left)."""
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must have shape (..., 3, 3), got {k.shape}")
    out = np.zeros(k.shape[:-2] + (4, 4))
    out[..., :3, :3] = k
    out[..., 3, 3] = 1.0
    return out


def cam_from_lidar(global_from_ego_at_lidar: ArrayLike, ego_from_lidar: ArrayLike,
                   global_from_ego_at_camera: ArrayLike, ego_from_camera: ArrayLike) -> Array:
    """Lidar -> camera transforms ``(..., 4, 4)`` through each sensor's own ego pose.

    ``cam_from_lidar = inv(ego_from_camera) @ inv(global_from_ego_at_camera)
    @ global_from_ego_at_lidar @ ego_from_lidar``: lidar -> ego (lidar time) -> global ->
    ego (camera time) -> camera.
    """
    return (invert_se3(ego_from_camera) @ invert_se3(global_from_ego_at_camera)
            @ np.asarray(global_from_ego_at_lidar, dtype=np.float64)
            @ np.asarray(ego_from_lidar, dtype=np.float64))


def lidar2img(intrinsics: ArrayLike, cam_from_lidar_: ArrayLike) -> Array:
    """Projection matrices ``(..., 4, 4)``: ``intrinsics_4x4(K) @ cam_from_lidar``."""
    return intrinsics_4x4(intrinsics) @ np.asarray(cam_from_lidar_, dtype=np.float64)


def project_points(lidar2img_: ArrayLike, points: ArrayLike) -> tuple[Array, Array]:
    """Pixels and depths of lidar-frame points.

    Args:
        lidar2img_: (..., 4, 4) projection matrices.
        points: (..., M, 3) points in the lidar frame [m], broadcast against the matrices'
            leading shape.

    Returns:
        uv: (..., M, 2) pixel coordinates (undefined where depth <= 0: check ``depth``).
        depth: (..., M) depth along the optical axis [m]; <= 0 behind the camera.
    """
    m = np.asarray(lidar2img_, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    projected = np.einsum("...ij,...mj->...mi", m[..., :3, :3], p) + m[..., None, :3, 3]
    depth = projected[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = projected[..., :2] / depth[..., None]
    return uv, depth


def image_transform_4x4(augmented_from_original: ArrayLike) -> Array:
    """The 4 x 4 that updates a ``lidar2img`` for a 3 x 3 affine image transform (..., 3, 3)."""
    a = np.asarray(augmented_from_original, dtype=np.float64)
    if a.shape[-2:] != (3, 3):
        raise ValueError(f"image transform must have shape (..., 3, 3), got {a.shape}")
    out = np.zeros(a.shape[:-2] + (4, 4))
    out[..., :3, :3] = a
    out[..., 3, 3] = 1.0
    return out


#: Calibration pixels (centres at integers) -> network-input pixels (edges at integers).
EDGES_FROM_CENTRES = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])


def resize_matrix(scale_x: float, scale_y: float) -> Array:
    """Edge-pixel map of a resize by (scale_x, scale_y): u -> scale_x u, v -> scale_y v."""
    return np.diag([scale_x, scale_y, 1.0])


def crop_matrix(left: int, top: int) -> Array:
    """Edge-pixel map of cropping a window whose top-left corner is at (left, top)."""
    return np.array([[1.0, 0.0, -float(left)], [0.0, 1.0, -float(top)], [0.0, 0.0, 1.0]])


def horizontal_flip_matrix(width: int) -> Array:
    """Edge-pixel map of mirroring a ``width``-pixel-wide image left to right: u -> W - u."""
    return np.array([[-1.0, 0.0, float(width)], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def rotation_matrix(angle_deg: float, width: int, height: int) -> Array:
    """Edge-pixel map of rotating the image content by ``angle_deg`` about the image centre.

    Positive angles turn the content counter-clockwise as seen on screen (v points down), like
    ``PIL.Image.rotate``; the centre (W / 2, H / 2) stays in place.
    """
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    centre = np.array([width / 2.0, height / 2.0])
    r = np.array([[c, s], [-s, c]])
    out = np.eye(3)
    out[:2, :2] = r
    out[:2, 2] = centre - r @ centre
    return out


@dataclass(frozen=True)
class ImageAugmentation:
    """One camera image's geometric pipeline: resize, crop (zero padding outside), flip, rotate.

    Attributes:
        resized_width, resized_height: size after the resize [px]; the scales are
            ``resized_width / source_width`` and ``resized_height / source_height``, so the
            matrix is exact for the integer size actually produced.
        crop_left, crop_top: top-left corner of the output window in the resized image [px]
            (it may start before or run past the border: those pixels are zero).
        output_width, output_height: output size [px].
        flip: mirror left to right after the crop.
        rotation_deg: rotate the content about the output centre after the flip [deg]
            (counter-clockwise on screen; 0 = none).

    ``matrix()`` is in edge pixels; ``network_matrix()`` starts from calibration pixels.
    """

    source_width: int
    source_height: int
    resized_width: int
    resized_height: int
    crop_left: int
    crop_top: int
    output_width: int
    output_height: int
    flip: bool = False
    rotation_deg: float = 0.0

    def matrix(self) -> Array:
        """``augmented_from_original`` (3 x 3) on homogeneous *edge* pixels (u, v, 1)."""
        m = resize_matrix(self.resized_width / self.source_width,
                          self.resized_height / self.source_height)
        m = crop_matrix(self.crop_left, self.crop_top) @ m
        if self.flip:
            m = horizontal_flip_matrix(self.output_width) @ m
        if self.rotation_deg:
            m = rotation_matrix(self.rotation_deg, self.output_width, self.output_height) @ m
        return m

    def network_matrix(self) -> Array:
        """Calibration pixels of the original image -> edge pixels of the output image."""
        return self.matrix() @ EDGES_FROM_CENTRES


def inference_augmentation(source_width: int, source_height: int, output_width: int,
                           output_height: int) -> ImageAugmentation:
    """The deterministic evaluation pipeline (SparseDrive's test mode): scale so the image covers
    the output (``max(out_w / w, out_h / h)``), keep the horizontal centre and the *bottom* rows
    (crop the sky at the top). 1600 x 900 -> 704 x 396, rows 140..395 -> 704 x 256."""
    scale = max(output_width / source_width, output_height / source_height)
    resized_w, resized_h = int(source_width * scale), int(source_height * scale)
    return ImageAugmentation(source_width, source_height, resized_w, resized_h,
                             crop_left=max(0, resized_w - output_width) // 2,
                             crop_top=resized_h - output_height,
                             output_width=output_width, output_height=output_height)


def random_augmentation(rng: np.random.Generator, source_width: int, source_height: int,
                        output_width: int, output_height: int,
                        resize_range: tuple[float, float], rotation_range_deg: tuple[float, float],
                        flip: bool) -> ImageAugmentation:
    """A training-time draw (SparseDrive's ``data_aug_conf`` semantics, scale made relative).

    The resize factor is the test-time one times a factor uniform in ``resize_range``
    ((0.40 / 0.44, 0.47 / 0.44) gives SparseDrive's absolute 0.40-0.47 at 704 x 256, and keeps
    its meaning at other output sizes); the crop keeps the bottom ``output_height`` rows at a
    horizontal offset uniform over the slack; a fair-coin flip (if ``flip``); a rotation
    uniform in ``rotation_range_deg``.
    """
    base = max(output_width / source_width, output_height / source_height)
    scale = base * rng.uniform(*resize_range)
    resized_w, resized_h = int(source_width * scale), int(source_height * scale)
    left = int(rng.uniform(0.0, max(0, resized_w - output_width)))
    do_flip = bool(flip and rng.integers(0, 2))
    rotation = float(rng.uniform(*rotation_range_deg))
    return ImageAugmentation(source_width, source_height, resized_w, resized_h,
                             crop_left=left, crop_top=resized_h - output_height,
                             output_width=output_width, output_height=output_height,
                             flip=do_flip, rotation_deg=rotation)
