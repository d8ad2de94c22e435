"""Camera records of nuScenes samples (through the devkit), stored in the planning cache.

For every sample and each of the six cameras (``CAMERA_CHANNELS`` order) the cache keeps, never
pixels, only what the image pipeline and the projections need:

    camera_present (Ns, V) bool           the sample has this camera's keyframe sample_data
    camera_image_path (Ns, V) str         image file relative to the dataroot ('' if absent)
    camera_image_size (Ns, V, 2) int64    (width, height) [px] of the stored image
    camera_timestamp_us (Ns, V) int64     capture time [µs]
    camera_intrinsics (Ns, V, 3, 3) f64   the calibrated camera matrix K
    camera_lidar2cam (Ns, V, 4, 4) f64    current LIDAR_TOP -> camera, through the lidar's and the
                                          camera's own ego poses (``cam_from_lidar``)
    camera_lidar2img (Ns, V, 4, 4) f64    ``intrinsics_4x4(K) @ lidar2cam``: calibration pixels of
                                          the original image (the devkit's ``view_points``)

Absent cameras hold zeros (identity for the 4 x 4s) and ``camera_present`` False; asking the
camera dataset for such a sample is an error naming the sample and the channel.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from stabledrive.camera_geometry import cam_from_lidar, lidar2img
from stabledrive.data.nuscenes import DataError
from stabledrive.geometry import invert_se3, se3_from_translation_quaternion, transform_points
from stabledrive.nuscenes_names import CAMERA_CHANNELS

#: The cache arrays this module adds (one row per sample).
CAMERA_FIELDS: tuple[str, ...] = (
    "camera_present", "camera_image_path", "camera_image_size", "camera_timestamp_us",
    "camera_intrinsics", "camera_lidar2cam", "camera_lidar2img",
)


def _pose(record: dict, what: str, token: str) -> NDArray[np.float64]:
    translation = np.asarray(record.get("translation"), dtype=np.float64)
    rotation = np.asarray(record.get("rotation"), dtype=np.float64)
    if translation.shape != (3,) or rotation.shape != (4,):
        raise DataError(f"{what} {token}: translation must have 3 values and rotation 4 "
                        f"(w, x, y, z), got shapes {translation.shape} and {rotation.shape}")
    return se3_from_translation_quaternion(translation, rotation)


def _get(nusc: Any, table: str, token: str, context: str) -> dict:
    try:
        return nusc.get(table, token)
    except KeyError:
        raise DataError(f"{context}: {table} record {token} not found in {table}.json") from None


def camera_arrays(nusc: Any, sample_tokens: Sequence[str]) -> dict[str, NDArray]:
    """The camera cache fields (see the module docstring) of the given samples, in order.

    Raises:
        DataError: a camera record that exists but is broken (missing calibration or pose row,
            a camera_intrinsic that is not 3 x 3, a pose without 3 + 4 values), naming the
            sample, the channel and the record.
    """
    S, V = len(sample_tokens), len(CAMERA_CHANNELS)
    present = np.zeros((S, V), dtype=bool)
    paths = np.full((S, V), "", dtype=object)
    sizes = np.zeros((S, V, 2), dtype=np.int64)
    stamps = np.zeros((S, V), dtype=np.int64)
    intrinsics = np.zeros((S, V, 3, 3))
    lidar2cam = np.tile(np.eye(4), (S, V, 1, 1))
    projection = np.tile(np.eye(4), (S, V, 1, 1))
    for i, token in enumerate(sample_tokens):
        sample = _get(nusc, "sample", token, f"sample {token}")
        lidar_sd = _get(nusc, "sample_data", sample["data"]["LIDAR_TOP"], f"sample {token}")
        global_from_ego_lidar = _pose(
            _get(nusc, "ego_pose", lidar_sd["ego_pose_token"], f"sample {token} LIDAR_TOP"),
            "ego_pose", lidar_sd["ego_pose_token"])
        ego_from_lidar = _pose(
            _get(nusc, "calibrated_sensor", lidar_sd["calibrated_sensor_token"],
                 f"sample {token} LIDAR_TOP"),
            "calibrated_sensor", lidar_sd["calibrated_sensor_token"])
        for v, channel in enumerate(CAMERA_CHANNELS):
            sd_token = sample["data"].get(channel)
            if not sd_token:
                continue
            context = f"sample {token} {channel}"
            sd = _get(nusc, "sample_data", sd_token, context)
            calib = _get(nusc, "calibrated_sensor", sd["calibrated_sensor_token"], context)
            k = np.asarray(calib.get("camera_intrinsic"), dtype=np.float64)
            if k.shape != (3, 3):
                raise DataError(f"{context}: calibrated_sensor {calib['token']} camera_intrinsic "
                                f"must be 3 x 3, got shape {k.shape}")
            ego_cam = _pose(_get(nusc, "ego_pose", sd["ego_pose_token"], context), "ego_pose",
                            sd["ego_pose_token"])
            cam_calib = _pose(calib, "calibrated_sensor", calib["token"])
            present[i, v] = True
            paths[i, v] = sd["filename"]
            sizes[i, v] = (int(sd["width"]), int(sd["height"]))
            stamps[i, v] = int(sd["timestamp"])
            intrinsics[i, v] = k
            lidar2cam[i, v] = cam_from_lidar(global_from_ego_lidar, ego_from_lidar, ego_cam,
                                             cam_calib)
            projection[i, v] = lidar2img(k, lidar2cam[i, v])
    return {"camera_present": present, "camera_image_path": paths.astype(str),
            "camera_image_size": sizes, "camera_timestamp_us": stamps,
            "camera_intrinsics": intrinsics, "camera_lidar2cam": lidar2cam,
            "camera_lidar2img": projection}


#: Per-annotation cache arrays this module adds, aligned with the ``agent_*`` rows (the order of
#: ``sample["anns"]``).
BOX_FIELDS: tuple[str, ...] = (
    "agent_z", "agent_box_velocity", "agent_box_velocity_mask", "agent_num_points",
)


def detection_box_arrays(nusc: Any, sample_tokens: Sequence[str],
                         lidar2global: NDArray[np.float64]) -> dict[str, NDArray]:
    """What 3-D detection needs beyond the planning records, per annotation of each sample.

    Returns (Na = all annotations of the samples, in ``sample["anns"]`` order):
        agent_z (Na,) float64: box centre height in the sample's LIDAR_TOP frame [m].
        agent_box_velocity (Na, 2) float64: the devkit's ``box_velocity`` (centred difference
            over the previous and next annotation: a detection *target*, never an input),
            rotated into the lidar frame [m/s]; zeros where the devkit has none.
        agent_box_velocity_mask (Na,) bool: the devkit estimated a velocity.
        agent_num_points (Na,) int64: lidar + radar points (the devkit evaluator drops boxes
            with none).
    """
    z, velocity, velocity_mask, points = [], [], [], []
    lidar_from_global = invert_se3(lidar2global)
    for i, token in enumerate(sample_tokens):
        for ann_token in nusc.get("sample", token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            centre = transform_points(lidar_from_global[i], np.asarray([ann["translation"]]))[0]
            v_global = np.asarray(nusc.box_velocity(ann_token), dtype=np.float64)
            known = bool(np.isfinite(v_global[:2]).all())
            # A velocity is a direction: rotate (vx, vy, 0), no translation.
            v_lidar = lidar_from_global[i, :3, :3] @ np.array([v_global[0], v_global[1], 0.0])
            z.append(centre[2])
            velocity.append(v_lidar[:2] if known else np.zeros(2))
            velocity_mask.append(known)
            points.append(int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"]))
    return {"agent_z": np.asarray(z, dtype=np.float64).reshape(-1),
            "agent_box_velocity": np.asarray(velocity, dtype=np.float64).reshape(-1, 2),
            "agent_box_velocity_mask": np.asarray(velocity_mask, dtype=bool).reshape(-1),
            "agent_num_points": np.asarray(points, dtype=np.int64).reshape(-1)}
