"""Model-independent NAVSIM feature and target builders: our camera inputs from an ``AgentInput``,
our planning and box targets from a ``Scene``.

They read NAVSIM's dataclasses by attribute only (``navsim/common/dataclasses.py``: ``AgentInput``
with per-history-frame ``ego_statuses`` and ``cameras``; ``Camera(image, sensor2lidar_rotation,
sensor2lidar_translation, intrinsics, distortion)``; ``Scene`` with ``scene_metadata``,
``frames`` and ``get_future_trajectory``), so the functions import nothing of NAVSIM;
``StableDriveFeatureBuilder`` / ``StableDriveTargetBuilder`` (imported from this module) are
NAVSIM's ``AbstractFeatureBuilder`` / ``AbstractTargetBuilder`` around them, NAVSIM imported only
when they are asked for, and ``sensor_config_fields`` gives the ``SensorConfig`` they need. Every
value is a tensor of a fixed shape, so NAVSIM's dataset caching and its DataLoader's default
collation stack them (a leading batch axis B).

Frames:

* NAVSIM's ego frame: origin at the rear axle, x forward, y left (poses (x, y, heading) in the
  *current* ego frame); the frame its ``sensor2lidar_*`` and boxes refer to is this ego frame
  (NAVSIM issue #71), and ``sensor2lidar`` maps camera points into it: ``p_ego = R p_cam + t``,
  so ``lidar2cam = inv([R | t])`` (NAVSIM's ``visualization/camera.py``);
* ours: a lidar frame placed on the car by ``ego_from_lidar`` (4 x 4, default
  ``agent.ego_from_lidar()``: x right, y forward, ``NUSCENES_REAR_AXLE_TO_LIDAR_M`` ahead of the
  rear axle, as the NAVSIM agent's virtual lidar). Every feature and target below is in it.

Features (``agent_input_features``) read the history frames of the ``AgentInput`` only (NAVSIM
gives an agent nothing else), F = its number of history frames, oldest first, the last the
current frame; V = NAVSIM's 8 cameras in ``NAVSIM_CAMERAS`` order:

    camera_images (F, V, 3, H, W) float32    our test-time image pipeline (``camera_dataset``:
                                             scale to cover W x H, keep the bottom rows, ImageNet
                                             normalisation); zeros for an absent camera
    camera_lidar2img (F, V, 4, 4) float32    frame k's lidar frame -> network pixels of the
                                             output image (``camera_types.CameraBatch``);
                                             identity for an absent camera
    camera_mask (F, V) bool                  the camera has an image
    current_from_frame (F, 4, 4) float64     frame k's lidar frame -> the current one (from the
                                             2-D ego poses; identity for the current frame)
    ego_velocity, ego_acceleration (F, 2) f32  NAVSIM's ego status (rear axle) in frame k's
                                             lidar axes [m/s, m/s^2]
    command (F,) int64                       our command index of the driving command

Targets (``scene_targets``) read the current frame and the ``num_poses`` frames after it:

    trajectory (P, 3) float32                NAVSIM's own target: ``Scene.get_future_trajectory``
                                             (rear-axle x, y, heading in the current ego frame)
    ego_future_xy (P, 2) float32             the lidar origin at those poses, in the current
                                             lidar frame (the planning cache's ``ego_future_xy``)
    box_center (G, 3), box_size (G, 3) (width, length, height), box_yaw (G,), box_velocity
    (G, 2), box_velocity_mask (G,), box_label (G,) int64, box_mask (G,) bool: the current
                                             frame's boxes of the ten detection classes, nearest
                                             first, padded to G = ``max_boxes`` (the
                                             ``DetectionTargets`` conventions)

``box_future_targets`` adds each box's future motion from the frames after the current one
(the SparseDrive motion head's target), for agents that train one.
"""

from __future__ import annotations

import functools
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.camera_geometry import image_transform_4x4, inference_augmentation, lidar2img
from stabledrive.camera_types import CameraBatch, DetectionTargets, detection_labels
from stabledrive.config import CameraInputConfig
from stabledrive.data.camera_dataset import apply_geometry, normalize_imagenet
from stabledrive.geometry import invert_se3, rotate_yaw, transform_points
from stabledrive.navsim.agent import (INSTALL_HINT, NAVSIM_NUM_POSES, NAVSIM_STEP_S,
                                      ego_from_lidar, navsim_category, navsim_command)
from stabledrive.navsim.mini_log import CAMERA_FIELDS

Array = NDArray[np.float64]

#: Boxes a target holds by default (the nearest ones; a fixed size, so targets stack).
DEFAULT_MAX_BOXES = 200

#: The keys ``agent_input_features`` returns.
FEATURE_KEYS: tuple[str, ...] = ("camera_images", "camera_lidar2img", "camera_mask",
                                 "current_from_frame", "ego_velocity", "ego_acceleration",
                                 "command")
#: The keys ``scene_targets`` returns.
TARGET_KEYS: tuple[str, ...] = ("trajectory", "ego_future_xy", "box_center", "box_size",
                                "box_yaw", "box_velocity", "box_velocity_mask", "box_label",
                                "box_mask")


def _default_ego_from_lidar(value: Optional[Array]) -> Array:
    transform = ego_from_lidar() if value is None else np.asarray(value, dtype=np.float64)
    if transform.shape != (4, 4):
        raise ValueError(f"ego_from_lidar: expected a 4 x 4 transform, got {transform.shape}")
    return transform


def se2_matrix(pose: Sequence[float] | Array) -> Array:
    """(4, 4) ``frame_from_pose`` of a 2-D pose (x, y, heading) [m, m, rad]."""
    x, y, heading = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
    transform = np.eye(4)
    transform[:2, :2] = [[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]]
    transform[:2, 3] = (x, y)
    return transform


def navsim_lidar2img(camera: Any, ego_from_lidar_: Optional[Array] = None) -> Array:
    """(4, 4) float64 projection of a NAVSIM ``Camera``: our lidar frame -> *calibration*
    pixels of its original image (``intrinsics_4x4(K) @ inv([R | t]) @ ego_from_lidar``).

    Raises:
        ValueError: a camera without calibration, or arrays of the wrong shape (naming them).
    """
    rotation = _array(camera.sensor2lidar_rotation, (3, 3), "sensor2lidar_rotation")
    translation = _array(camera.sensor2lidar_translation, (3,), "sensor2lidar_translation")
    intrinsics = _array(camera.intrinsics, (3, 3), "intrinsics")
    ego_from_camera = np.eye(4)
    ego_from_camera[:3, :3] = rotation
    ego_from_camera[:3, 3] = translation
    return lidar2img(intrinsics, invert_se3(ego_from_camera)
                     @ _default_ego_from_lidar(ego_from_lidar_))


def _array(value: Any, shape: tuple[int, ...], name: str) -> Array:
    if value is None:
        raise ValueError(f"Camera.{name} is None: the camera has an image but no calibration")
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"Camera.{name}: expected shape {shape}, got {array.shape}")
    return array


def camera_inputs(cameras: Any, cfg: CameraInputConfig, ego_from_lidar_: Optional[Array] = None
                  ) -> tuple[Tensor, Tensor, Tensor]:
    """One frame's NAVSIM ``Cameras`` as (images (V, 3, H, W), lidar2img (V, 4, 4), mask (V,))
    (see the module docstring); a camera whose ``image`` is None is absent."""
    transform = _default_ego_from_lidar(ego_from_lidar_)
    H, W = cfg.image_height, cfg.image_width
    V = len(CAMERA_FIELDS)
    images = torch.zeros(V, 3, H, W)
    projections = np.tile(np.eye(4), (V, 1, 1))
    mask = torch.zeros(V, dtype=torch.bool)
    for v, name in enumerate(CAMERA_FIELDS):
        camera = getattr(cameras, name)
        if camera.image is None:
            continue
        pixels = np.asarray(camera.image)
        if pixels.ndim != 3 or pixels.shape[2] != 3 or pixels.dtype != np.uint8:
            raise ValueError(f"Camera {name}.image: expected (H, W, 3) uint8 RGB, got "
                             f"{pixels.shape} {pixels.dtype}")
        height, width = pixels.shape[:2]
        augmentation = inference_augmentation(width, height, W, H)
        image = torch.from_numpy(pixels.copy()).permute(2, 0, 1).to(torch.float32)
        images[v] = normalize_imagenet(apply_geometry(image, augmentation))
        projections[v] = (image_transform_4x4(augmentation.network_matrix())
                          @ navsim_lidar2img(camera, transform))
        mask[v] = True
    return images, torch.from_numpy(projections).to(torch.float32), mask


def agent_input_features(agent_input: Any, cfg: CameraInputConfig,
                         ego_from_lidar_: Optional[Array] = None) -> Dict[str, Tensor]:
    """Our camera-planner features of a NAVSIM ``AgentInput`` (its history frames only; keys and
    shapes in the module docstring)."""
    transform = _default_ego_from_lidar(ego_from_lidar_)
    lidar_from_ego = invert_se3(transform)
    statuses = list(agent_input.ego_statuses)
    if not statuses or len(agent_input.cameras) != len(statuses):
        raise ValueError(f"AgentInput: {len(statuses)} ego statuses and "
                         f"{len(agent_input.cameras)} camera frames (expected the same, >= 1)")
    images, projections, masks, current_from_frame = [], [], [], []
    velocity, acceleration, command = [], [], []
    for status, cameras in zip(statuses, agent_input.cameras):
        frame_images, frame_projections, frame_mask = camera_inputs(cameras, cfg, transform)
        images.append(frame_images)
        projections.append(frame_projections)
        masks.append(frame_mask)
        current_from_frame.append(lidar_from_ego @ se2_matrix(status.ego_pose) @ transform)
        rotation = lidar_from_ego[:3, :3]
        velocity.append((rotation @ np.r_[np.asarray(status.ego_velocity, float), 0.0])[:2])
        acceleration.append((rotation @ np.r_[np.asarray(status.ego_acceleration, float),
                                              0.0])[:2])
        command.append(navsim_command(status.driving_command))
    return {
        "camera_images": torch.stack(images),
        "camera_lidar2img": torch.stack(projections),
        "camera_mask": torch.stack(masks),
        "current_from_frame": torch.from_numpy(np.stack(current_from_frame)),
        "ego_velocity": torch.from_numpy(np.stack(velocity)).to(torch.float32),
        "ego_acceleration": torch.from_numpy(np.stack(acceleration)).to(torch.float32),
        "command": torch.tensor(command, dtype=torch.int64),
    }


def camera_batch(features: Dict[str, Tensor], frame: int, sample_tokens: Sequence[str],
                 scene_ids: Tensor) -> CameraBatch:
    """The ``CameraBatch`` of history frame ``frame`` of batched features (B leading).

    Its "global" frame is the current lidar frame (``lidar2global = current_from_frame``), which
    is all ego-motion compensation between the cycles of one call needs; timestamps are the
    frame's offset on NAVSIM's 0.5 s grid [µs] (negative before the current frame); ``reset``
    is set at the oldest frame, where the memory starts.
    """
    images = features["camera_images"]
    B, F = int(images.shape[0]), int(images.shape[1])
    if not 0 <= frame < F:
        raise ValueError(f"frame {frame} outside the {F} history frames")
    offset_us = int(round((frame - (F - 1)) * NAVSIM_STEP_S * 1e6))
    batch = CameraBatch(
        sample_tokens=tuple(sample_tokens), images=images[:, frame],
        lidar2img=features["camera_lidar2img"][:, frame],
        camera_mask=features["camera_mask"][:, frame], scene_ids=scene_ids.to(torch.int64),
        timestamps_us=torch.full((B,), offset_us, dtype=torch.int64),
        lidar2global=features["current_from_frame"][:, frame].to(torch.float64),
        reset=torch.full((B,), frame == 0, dtype=torch.bool))
    batch.validate()
    return batch


def lidar_positions(poses: Array, ego_from_lidar_: Optional[Array] = None) -> Array:
    """(P, 2) our lidar origin at NAVSIM poses (P, 3) (rear axle x, y, heading in the current
    ego frame), in the current lidar frame [m]."""
    transform = _default_ego_from_lidar(ego_from_lidar_)
    lidar_from_ego = invert_se3(transform)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    moved = [(lidar_from_ego @ se2_matrix(pose) @ transform)[:2, 3] for pose in poses]
    return np.asarray(moved, dtype=np.float64).reshape(-1, 2)


def scene_targets(scene: Any, ego_from_lidar_: Optional[Array] = None,
                  num_poses: int = NAVSIM_NUM_POSES, max_boxes: int = DEFAULT_MAX_BOXES
                  ) -> Dict[str, Tensor]:
    """Our targets of a NAVSIM ``Scene`` (keys and shapes in the module docstring).

    Raises:
        ValueError: the scene has fewer than ``num_poses`` future frames.
    """
    transform = _default_ego_from_lidar(ego_from_lidar_)
    metadata = scene.scene_metadata
    if metadata.num_future_frames < num_poses:
        raise ValueError(f"scene {metadata.initial_token}: {metadata.num_future_frames} future "
                         f"frames, the trajectory target needs {num_poses}")
    poses = np.asarray(scene.get_future_trajectory(num_poses).poses, dtype=np.float64)
    current = scene.frames[metadata.num_history_frames - 1]
    targets = box_targets(current.annotations, transform, max_boxes)
    return {
        "trajectory": torch.from_numpy(poses).to(torch.float32),
        "ego_future_xy": torch.from_numpy(lidar_positions(poses, transform)).to(torch.float32),
        **targets,
    }


def box_targets(annotations: Any, ego_from_lidar_: Optional[Array] = None,
                max_boxes: int = DEFAULT_MAX_BOXES) -> Dict[str, Tensor]:
    """The ``box_*`` targets of one frame's NAVSIM ``Annotations`` (boxes (N, 7) [x, y, z,
    length, width, height, yaw] and velocities (N, 3) in its ego frame, NaN = unknown)."""
    lidar_from_ego = invert_se3(_default_ego_from_lidar(ego_from_lidar_))
    boxes = np.asarray(annotations.boxes, dtype=np.float64).reshape(-1, 7)
    velocity_ego = np.asarray(annotations.velocity_3d, dtype=np.float64).reshape(-1, 3)
    keep, labels = target_box_rows(annotations, lidar_from_ego, max_boxes)
    centre = transform_points(lidar_from_ego, boxes[:, :3])
    n = len(keep)
    velocity = velocity_ego[keep] @ lidar_from_ego[:3, :3].T
    known = np.isfinite(velocity[:, :2]).all(axis=-1)

    def padded(values: NDArray[Any], dtype: torch.dtype) -> Tensor:
        out = np.zeros((max_boxes,) + values.shape[1:], dtype=values.dtype)
        out[:n] = values
        return torch.from_numpy(out).to(dtype)

    length, width, height = boxes[keep, 3], boxes[keep, 4], boxes[keep, 5]
    f32 = torch.float32
    return {
        "box_center": padded(centre[keep], f32),
        "box_size": padded(np.stack([width, length, height], axis=-1), f32),
        "box_yaw": padded(rotate_yaw(lidar_from_ego, boxes[keep, 6]), f32),
        "box_velocity": padded(np.where(known[:, None], velocity[:, :2], 0.0), f32),
        "box_velocity_mask": padded(known, torch.bool),
        "box_label": padded(labels[keep], torch.int64),
        "box_mask": padded(np.ones(n, dtype=bool), torch.bool),
    }


def target_box_rows(annotations: Any, lidar_from_ego: Array, max_boxes: int
                    ) -> Tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The rows of ``annotations`` that are box targets, in target order (the ten detection
    classes, nearest to the lidar origin first, at most ``max_boxes``), and every row's
    detection label (``detection_labels``)."""
    boxes = np.asarray(annotations.boxes, dtype=np.float64).reshape(-1, 7)
    labels, is_class = detection_labels(
        np.asarray([navsim_category(str(name)) for name in annotations.names], dtype=np.int64))
    centre = transform_points(lidar_from_ego, boxes[:, :3])
    keep = np.nonzero(is_class)[0]
    keep = keep[np.argsort(np.linalg.norm(centre[keep, :2], axis=-1), kind="stable")]
    return keep[:max_boxes], labels


def box_future_targets(scene: Any, num_steps: int, ego_from_lidar_: Optional[Array] = None,
                       max_boxes: int = DEFAULT_MAX_BOXES) -> Dict[str, Tensor]:
    """Each box target's future motion (the rows of :func:`box_targets`), from the scene's
    future frames: the same track's centre at the next ``num_steps`` frames (0.5 s apart), in
    the current lidar frame.

    Returns:
        ``box_future_increments`` (G, num_steps, 2) float32 per-step displacements [m] (step 0
        from the current centre; 0 where unknown) and ``box_future_mask`` (G, num_steps) bool:
        a step is known while the track is seen in every frame up to it and the scene has
        the frame (NAVSIM's scenes hold ``num_future_frames``, 10 by default: 5 s).
    """
    transform = _default_ego_from_lidar(ego_from_lidar_)
    lidar_from_ego = invert_se3(transform)
    history = scene.scene_metadata.num_history_frames
    current = scene.frames[history - 1]
    keep, _ = target_box_rows(current.annotations, lidar_from_ego, max_boxes)
    tokens = [str(current.annotations.track_tokens[row]) for row in keep]
    boxes = np.asarray(current.annotations.boxes, dtype=np.float64).reshape(-1, 7)
    current_from_global = lidar_from_ego @ invert_se3(se2_matrix(current.ego_status.ego_pose))
    positions = np.zeros((len(keep), num_steps + 1, 2))
    seen = np.zeros((len(keep), num_steps + 1), dtype=bool)
    positions[:, 0] = transform_points(lidar_from_ego, boxes[keep, :3])[:, :2]  # box_center's
    seen[:, 0] = True
    for step in range(1, min(num_steps, len(scene.frames) - history) + 1):
        frame = scene.frames[history - 1 + step]
        rows = {str(token): row for row, token in enumerate(frame.annotations.track_tokens)}
        current_from_frame = current_from_global @ se2_matrix(frame.ego_status.ego_pose)
        frame_boxes = np.asarray(frame.annotations.boxes, dtype=np.float64).reshape(-1, 7)
        for index, token in enumerate(tokens):
            if token in rows:
                positions[index, step] = transform_points(
                    current_from_frame, frame_boxes[rows[token], None, :3])[0, :2]
                seen[index, step] = True
    known = np.cumprod(seen, axis=1).astype(bool)[:, 1:]  # (n, num_steps)
    increments = np.where(known[..., None], np.diff(positions, axis=1), 0.0)
    out_increments = np.zeros((max_boxes, num_steps, 2), dtype=np.float32)
    out_mask = np.zeros((max_boxes, num_steps), dtype=bool)
    out_increments[: len(keep)] = increments
    out_mask[: len(keep)] = known
    return {"box_future_increments": torch.from_numpy(out_increments),
            "box_future_mask": torch.from_numpy(out_mask)}


def detection_targets(targets: Dict[str, Tensor]) -> DetectionTargets:
    """``DetectionTargets`` of batched ``box_*`` targets (B leading)."""
    result = DetectionTargets(
        center=targets["box_center"], size=targets["box_size"], yaw=targets["box_yaw"],
        velocity=targets["box_velocity"], velocity_mask=targets["box_velocity_mask"],
        label=targets["box_label"], mask=targets["box_mask"])
    result.validate()
    return result


def sensor_config_fields(num_history_frames: int = 4, cameras: Sequence[str] = CAMERA_FIELDS
                         ) -> Dict[str, Union[bool, List[int]]]:
    """``SensorConfig(**fields)`` of the features: ``cameras`` at every history frame (NAVSIM
    loads a sensor at iteration k when k is in its list), no point cloud. On the mini log, leave
    out ``cam_l2`` and ``cam_r2`` (absent there: NAVSIM's loader fails on an absent camera it is
    asked for)."""
    unknown = [name for name in cameras if name not in CAMERA_FIELDS]
    if unknown or num_history_frames < 1:
        raise ValueError(f"sensor_config_fields: cameras must be among {CAMERA_FIELDS} and "
                         f"num_history_frames >= 1 (got {list(cameras)}, {num_history_frames})")
    frames = list(range(num_history_frames))
    fields: Dict[str, Union[bool, List[int]]] = {
        name: (list(frames) if name in cameras else False) for name in CAMERA_FIELDS}
    fields["lidar_pc"] = False
    return fields


@functools.lru_cache(maxsize=None)
def _builder_classes() -> tuple:
    try:
        from navsim.planning.training.abstract_feature_target_builder import (
            AbstractFeatureBuilder, AbstractTargetBuilder)
    except ImportError as error:
        raise ImportError(f"{INSTALL_HINT} (import failed: {error})") from None

    class StableDriveFeatureBuilder(AbstractFeatureBuilder):
        """NAVSIM feature builder of :func:`agent_input_features`."""

        def __init__(self, cfg: Optional[CameraInputConfig] = None,
                     ego_from_lidar_: Optional[Array] = None) -> None:
            super().__init__()
            self._cfg = cfg or CameraInputConfig()
            self._ego_from_lidar = _default_ego_from_lidar(ego_from_lidar_)

        def get_unique_name(self) -> str:
            return "stabledrive_camera_features"

        def compute_features(self, agent_input: Any) -> Dict[str, Tensor]:
            return agent_input_features(agent_input, self._cfg, self._ego_from_lidar)

    class StableDriveTargetBuilder(AbstractTargetBuilder):
        """NAVSIM target builder of :func:`scene_targets`."""

        def __init__(self, ego_from_lidar_: Optional[Array] = None,
                     num_poses: int = NAVSIM_NUM_POSES,
                     max_boxes: int = DEFAULT_MAX_BOXES) -> None:
            super().__init__()
            self._ego_from_lidar = _default_ego_from_lidar(ego_from_lidar_)
            self._num_poses = num_poses
            self._max_boxes = max_boxes

        def get_unique_name(self) -> str:
            return "stabledrive_targets"

        def compute_targets(self, scene: Any) -> Dict[str, Tensor]:
            return scene_targets(scene, self._ego_from_lidar, self._num_poses, self._max_boxes)

    return StableDriveFeatureBuilder, StableDriveTargetBuilder


def __getattr__(name: str) -> Any:
    if name == "StableDriveFeatureBuilder":
        return _builder_classes()[0]
    if name == "StableDriveTargetBuilder":
        return _builder_classes()[1]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
