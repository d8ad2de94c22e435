"""Typed containers of the camera front end, and the nuScenes detection classes.

On the lowest floor beside ``stabledrive.types``: ``stabledrive.data`` builds these containers and
``stabledrive.models`` reads them, so neither imports the other for them.

Dimensions (beside the glossary of ``stabledrive.types``):

    V   cameras, in the order of ``stabledrive.nuscenes_names.CAMERA_CHANNELS``
    H   image height [px] (256 for the paper's 704 x 256 input)
    W   image width [px]
    G   ground-truth boxes of a sample, padded, with ``DetectionTargets.mask``

Frames and units: 3-D quantities are in the row's *current LIDAR_TOP frame* (x right, y forward,
z up; metres; yaw counter-clockwise from +x). Pixels are the network-input pixels of
``stabledrive.camera_geometry``: u right, v down, u = 0 the image's left edge and u = W its right
edge, so ``grid_sample(align_corners=False)`` reads (u, v) at ``(2 u / W - 1, 2 v / H - 1)`` on
the image or on any feature map of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.nuscenes_names import CATEGORIES
from stabledrive.types import TensorContainer

__all__ = ["DETECTION_CLASSES", "DETECTION_CLASS_OF_CATEGORY", "CameraBatch", "DetectionTargets",
           "detection_labels"]


#: The nuScenes detection-challenge classes, in SparseDrive's (mmdet3d's) label order.
DETECTION_CLASSES: tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle",
    "bicycle", "pedestrian", "traffic_cone",
)

#: nuScenes category -> detection class (the devkit's ``category_to_detection_name``); the
#: categories not listed (animal, personal mobility, stroller, wheelchair, debris,
#: pushable/pullable, bicycle rack, emergency vehicles) are not detection targets.
DETECTION_CLASS_OF_CATEGORY: dict[str, str] = {
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.barrier": "barrier",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}


def detection_labels(category: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Detection labels of category indices (into ``stabledrive.nuscenes_names.CATEGORIES``).

    Returns:
        labels: (...) int64 index into ``DETECTION_CLASSES`` (0 where not a detection class).
        is_detection_class: (...) bool.
    """
    table = np.zeros(len(CATEGORIES) + 1, dtype=np.int64)  # + the "unknown" category
    valid = np.zeros(len(CATEGORIES) + 1, dtype=bool)
    for index, name in enumerate(CATEGORIES):
        if name in DETECTION_CLASS_OF_CATEGORY:
            table[index] = DETECTION_CLASSES.index(DETECTION_CLASS_OF_CATEGORY[name])
            valid[index] = True
    category = np.asarray(category, dtype=np.int64)
    return table[category], valid[category]


@dataclass(frozen=True)
class CameraBatch(TensorContainer):
    """Camera inputs of one cycle: the current sample's six images, never a future one.

    Attributes:
        sample_tokens: B nuScenes sample tokens.
        images: (B, V, 3, H, W) float32 RGB after the image pipeline (resize, crop, optional
            train-time augmentation), ImageNet-normalised ((x / 255 - mean) / std per channel).
        lidar2img: (B, V, 4, 4) float32 current LIDAR_TOP frame -> pixel of the *augmented*
            image: ``lidar2img @ (x, y, z, 1) = (u d, v d, d, 1)`` with d the depth [m]
            (visible iff d > 0 and 0 <= u <= W, 0 <= v <= H; pixel edges at integers).
        camera_mask: (B, V) bool the camera's image is real (False: zeros, ignore it).
        scene_ids: (B,) int64 stable scene id (``scene_id_from_token``), for temporal resets.
        timestamps_us: (B,) int64 sample (LIDAR_TOP) timestamp [µs].
        lidar2global: (B, 4, 4) float64 pose of the current LIDAR_TOP frame in the global
            frame, for ego-motion compensation between cycles.
        reset: (B,) bool caller's request to drop this row's temporal state before the cycle.
    """

    sample_tokens: tuple[str, ...]
    images: Tensor
    lidar2img: Tensor
    camera_mask: Tensor
    scene_ids: Tensor
    timestamps_us: Tensor
    lidar2global: Tensor
    reset: Tensor

    _shapes = {
        "images": ("B", "V", 3, "H", "W"), "lidar2img": ("B", "V", 4, 4),
        "camera_mask": ("B", "V"), "scene_ids": ("B",), "timestamps_us": ("B",),
        "lidar2global": ("B", 4, 4), "reset": ("B",),
    }
    _dtypes = {
        "images": torch.float32, "lidar2img": torch.float32, "camera_mask": torch.bool,
        "scene_ids": torch.int64, "timestamps_us": torch.int64, "lidar2global": torch.float64,
        "reset": torch.bool,
    }

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of every image [px]."""
        return int(self.images.shape[-2]), int(self.images.shape[-1])


@dataclass(frozen=True)
class DetectionTargets(TensorContainer):
    """Ground-truth 3-D boxes of the current sample (losses and evaluation only).

    Boxes are the sample's annotations of the ten detection classes with at least one lidar or
    radar point (the devkit evaluator drops empty boxes too), in the current LIDAR_TOP frame.

    Attributes:
        center: (B, G, 3) float32 box centre (the middle of the box, not its bottom) [m].
        size: (B, G, 3) float32 width, length, height [m] (nuScenes ``size`` order; length is
            along the heading, width across it).
        yaw: (B, G) float32 heading of the length axis, counter-clockwise from +x [rad]
            (the devkit box's ``yaw_pitch_roll[0]`` in the lidar frame).
        velocity: (B, G, 2) float32 (vx, vy) [m/s]: the devkit's ``box_velocity`` (a centred
            difference over the previous and *next* annotation: a target, never an input),
            rotated into the lidar frame; zeros where ``velocity_mask`` is False.
        velocity_mask: (B, G) bool the devkit could estimate the velocity.
        label: (B, G) int64 index into ``DETECTION_CLASSES``.
        mask: (B, G) bool real box (False = padding).
    """

    center: Tensor
    size: Tensor
    yaw: Tensor
    velocity: Tensor
    velocity_mask: Tensor
    label: Tensor
    mask: Tensor

    _shapes = {
        "center": ("B", "G", 3), "size": ("B", "G", 3), "yaw": ("B", "G"),
        "velocity": ("B", "G", 2), "velocity_mask": ("B", "G"), "label": ("B", "G"),
        "mask": ("B", "G"),
    }
    _dtypes = {
        "center": torch.float32, "size": torch.float32, "yaw": torch.float32,
        "velocity": torch.float32, "velocity_mask": torch.bool, "label": torch.int64,
        "mask": torch.bool,
    }
