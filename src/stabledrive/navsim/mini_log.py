"""A NAVSIM / OpenScene-format mini log built from the bundled nuScenes keyframes.

NAVSIM's ``SceneLoader`` reads a folder of log pickles (one per log: a list of per-frame dicts,
oldest first) and a sensor folder that the frames' ``data_path`` values are relative to. This
module writes that layout for one nuScenes scene that has camera images (scene-0916 of the
bundled data: 41 keyframes at 2 Hz, six cameras each)::

    OUT/navsim_logs/mini/<log_name>.pkl                      the log pickle (stdlib pickle)
    OUT/sensor_blobs/mini/<log_name>/CAM_F0/<nuScenes name>.jpg  -> symlink to the real JPEG

so ``SceneLoader(data_path=OUT/navsim_logs/mini, original_sensor_path=OUT/sensor_blobs/mini,
...)`` loads it. The images are never copied (they are CC BY-NC-SA nuScenes files).

The keys of a frame, and where each value comes from (OpenScene's
``create_openscene_metadata.py`` defines the keys; NAVSIM's ``navsim/common/dataclasses.py``
reads ``token``, ``timestamp``, ``log_name``, ``scene_token``, ``map_location``,
``roadblock_ids``, ``traffic_lights``, ``ego2global_translation/rotation``,
``ego_dynamic_state``, ``driving_command``, ``cams``, ``lidar_path`` and ``anns``):

* ``token`` the nuScenes sample token; ``frame_idx`` its index in the scene; ``timestamp`` the
  sample (LIDAR_TOP) time [µs]; ``log_name`` / ``log_token`` / ``vehicle_name`` the nuScenes log
  (``logfile``); ``scene_name`` / ``scene_token`` the nuScenes scene; ``sample_prev`` /
  ``sample_next`` the neighbouring tokens (None at the ends);
* ``map_location`` the nuScenes location (``singapore-queenstown``): not a nuPlan map, so
  NAVSIM's ``Scene`` loader (which builds a nuPlan map API) refuses it, as it should;
  ``AgentInput`` loading needs no map;
* ``roadblock_ids`` ``[]`` and ``traffic_lights`` ``[]``: nuScenes has no nuPlan route or
  traffic-light data, so a ``SceneFilter`` must set ``has_route=False``; ``can_bus`` None (the
  bundled data has no CAN bus);
* the NAVSIM ego frame is nuScenes' ego frame (origin at the rear axle, x forward, y left, z up),
  at the LIDAR_TOP timestamp: ``ego2global_translation`` / ``ego2global_rotation`` (w, x, y, z)
  / ``ego2global`` (4 x 4) are the sample's LIDAR_TOP ego pose;
* the frame NAVSIM calls *lidar* (of ``sensor2lidar_*``, the boxes and the merged point cloud)
  is the ego frame (NAVSIM issue #71: "the point cloud is in ego frame, origin at the rear
  axle"), so ``lidar2ego`` is the identity and ``lidar2global`` = ``ego2global``;
  ``lidar_path`` is the nuScenes LIDAR_TOP file name, which the bundled data does not hold
  (a ``SensorConfig`` must leave ``lidar_pc`` off);
* ``ego_dynamic_state`` [vx, vy, ax, ay] in the ego frame [m/s, m/s^2]: backward differences of
  the keyframe ego poses (never the next frame), 0 where there is no earlier frame (velocity at
  frame 0, acceleration at frames 0 and 1);
* ``driving_command`` one-hot (left, straight, right, unknown), int: our nuScenes command
  (``stabledrive.data.nuscenes.command_from_future``: the x of the lidar origin 6 s ahead,
  threshold 2 m, as the planning cache), not OpenScene's route-based one (no route here);
* ``cams``: the six nuScenes cameras under NAVSIM names (:data:`NAVSIM_FROM_NUSCENES_CAMERA`),
  each {``data_path`` (relative to the sensor folder), ``sensor2lidar_rotation`` (3 x 3),
  ``sensor2lidar_translation`` (3,), ``cam_intrinsic`` (3 x 3), ``distortion`` (5,) zeros: the
  nuScenes images are rectified}; sensor2lidar maps camera points into the ego frame at the
  LIDAR_TOP time through both ego poses (``p_ego = R p_cam + t``, NAVSIM's convention:
  ``lidar2cam = inv([R | t])``, its ``visualization/camera.py``). NAVSIM's other two cameras
  (``CAM_L2``, ``CAM_R2``) are ``{}``, the value NAVSIM itself writes for a camera without an
  image (``Scene.save_to_disk``): a ``SensorConfig`` must leave them off (the loader reads
  ``data_path`` of every camera it is asked for);
* ``anns``: the sample's annotations: ``gt_boxes`` (N, 7) [x, y, z, length, width, height,
  yaw] in the ego frame (centre by the full 3-D transform and yaw = box yaw - ego yaw, as
  OpenScene), ``gt_names`` NAVSIM class names (:func:`navsim_box_name`), ``gt_velocity_3d``
  (N, 3) the devkit's ``box_velocity`` (a centred difference: an annotation, never an input)
  rotated into the ego frame, NaN where the devkit has none; ``instance_tokens`` the
  sample_annotation tokens (one per box, as nuPlan's lidar_box tokens) and ``track_tokens`` the
  nuScenes instance tokens (one per object across frames).
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabledrive.config import DataConfig
from stabledrive.data.nuscenes import (COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT, DataError,
                                       command_from_future, load_nuscenes)
from stabledrive.evaluation.safe_pickle import load_restricted
from stabledrive.geometry import (devkit_yaw, invert_se3, se3_from_translation_quaternion,
                                  transform_points, wrap_angle)
from stabledrive.outputs import make_folder, make_symlink, open_output

Array = NDArray[np.float64]

#: NAVSIM's eight cameras, in the order of the fields of its ``Cameras`` dataclass.
NAVSIM_CAMERAS: tuple[str, ...] = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1",
                                   "CAM_R2", "CAM_B0")
#: The ``Cameras`` dataclass field of each (``NAVSIM_CAMERAS`` order): the agent's camera names.
CAMERA_FIELDS: tuple[str, ...] = tuple(name.lower() for name in NAVSIM_CAMERAS)

#: nuScenes camera -> the NAVSIM camera looking the same way (nuScenes yaws from the scene-0916
#: calibration: FRONT 0 deg, FRONT_LEFT +55, FRONT_RIGHT -55, BACK_LEFT +110, BACK_RIGHT -110,
#: BACK 180; nuPlan's F0 looks forward, L0 / R0 front-left / front-right, L1 / R1 left / right,
#: L2 / R2 rear-left / rear-right, B0 back). nuScenes has no camera for ``CAM_L2`` / ``CAM_R2``.
NAVSIM_FROM_NUSCENES_CAMERA: dict[str, str] = {
    "CAM_FRONT": "CAM_F0", "CAM_FRONT_LEFT": "CAM_L0", "CAM_FRONT_RIGHT": "CAM_R0",
    "CAM_BACK_LEFT": "CAM_L1", "CAM_BACK_RIGHT": "CAM_R1", "CAM_BACK": "CAM_B0",
}

#: The scene of the bundled data whose 41 keyframes all have their six camera images.
DEFAULT_SCENE = "scene-0916"
#: OpenScene's split folder name the layout uses.
SPLIT = "mini"

#: Our command index -> NAVSIM's one-hot position (left, straight, right, unknown).
_ONE_HOT_INDEX = {COMMAND_LEFT: 0, COMMAND_STRAIGHT: 1, COMMAND_RIGHT: 2}

#: The frame keys NAVSIM's loaders read (a log without one fails in NAVSIM).
NAVSIM_FRAME_KEYS: tuple[str, ...] = (
    "token", "timestamp", "log_name", "scene_token", "map_location", "roadblock_ids",
    "traffic_lights", "ego2global_translation", "ego2global_rotation", "ego_dynamic_state",
    "driving_command", "cams", "lidar_path", "anns",
)
#: The annotation keys NAVSIM's ``Annotations`` reads.
NAVSIM_ANNOTATION_KEYS: tuple[str, ...] = ("gt_boxes", "gt_names", "gt_velocity_3d",
                                           "instance_tokens", "track_tokens")
#: The keys of a present camera.
NAVSIM_CAMERA_KEYS: tuple[str, ...] = ("data_path", "sensor2lidar_rotation",
                                       "sensor2lidar_translation", "cam_intrinsic", "distortion")


def navsim_heading(quaternion: Any) -> float:
    """The ego heading NAVSIM reads from an ``ego2global_rotation`` (w, x, y, z) [rad]:
    pyquaternion's ``yaw_pitch_roll[0]``, ``atan2(2 (w z - x y), 1 - 2 (y^2 + z^2))`` of the
    normalised quaternion (it differs from the devkit's yaw, ``2 (w z + x y)``, by ~1e-5 rad at
    the bundled poses' ~0.5 deg of pitch and roll)."""
    w, x, y, z = np.asarray(quaternion, dtype=np.float64) / np.linalg.norm(quaternion)
    return float(np.arctan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z)))


def navsim_box_name(category: str) -> str:
    """NAVSIM's box class of a nuScenes category: the closest of nuPlan's ``vehicle``,
    ``bicycle`` (cycles, motorcycles included), ``pedestrian``, ``traffic_cone``, ``barrier``,
    ``generic_object`` (everything else)."""
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "bicycle"
    if category.startswith("vehicle."):
        return "vehicle"
    if category.startswith("human.pedestrian."):
        return "pedestrian"
    if category == "movable_object.trafficcone":
        return "traffic_cone"
    if category == "movable_object.barrier":
        return "barrier"
    return "generic_object"


@dataclass(frozen=True)
class MiniLog:
    """Where a written mini log is.

    Attributes:
        log_path: the log pickle.
        logs_folder: the folder NAVSIM's ``SceneLoader`` takes as ``data_path``.
        sensor_folder: the folder it takes as ``original_sensor_path`` (``data_path`` values
            are relative to it).
        log_name: the log's name (the pickle's stem).
        num_frames: frames in the log.
    """

    log_path: Path
    logs_folder: Path
    sensor_folder: Path
    log_name: str
    num_frames: int


def _pose(nusc: Any, table: str, token: str) -> Array:
    record = nusc.get(table, token)
    return se3_from_translation_quaternion(record["translation"], record["rotation"])


def _dynamic_states(global_from_ego: Array, timestamps_us: NDArray[np.int64]) -> Array:
    """(S, 4) [vx, vy, ax, ay] in each frame's ego frame from backward differences."""
    S = len(global_from_ego)
    velocity_global = np.zeros((S, 2))
    acceleration_global = np.zeros((S, 2))
    dt = np.diff(timestamps_us) * 1e-6
    velocity_global[1:] = np.diff(global_from_ego[:, :2, 3], axis=0) / dt[:, None]
    acceleration_global[2:] = np.diff(velocity_global[1:], axis=0) / dt[1:, None]
    ego_from_global = np.swapaxes(global_from_ego[:, :2, :2], -1, -2)
    velocity = np.einsum("sij,sj->si", ego_from_global, velocity_global)
    acceleration = np.einsum("sij,sj->si", ego_from_global, acceleration_global)
    return np.concatenate([velocity, acceleration], axis=-1)


def _commands(global_from_lidar: Array, cfg: DataConfig) -> NDArray[np.int64]:
    """(S, 4) one-hot NAVSIM commands from our nuScenes command (the planning cache's rule)."""
    S = len(global_from_lidar)
    lidar_from_global = invert_se3(global_from_lidar)
    last = np.minimum(np.arange(S) + cfg.horizon_steps, S - 1)  # the padded last future pose
    last_x = np.einsum("sij,sj->si", lidar_from_global[:, :3],
                       global_from_lidar[last, :, 3])[:, 0]
    ours = command_from_future(last_x, cfg.command_threshold_m)
    one_hot = np.zeros((S, 4), dtype=np.int64)
    one_hot[np.arange(S), [_ONE_HOT_INDEX[int(c)] for c in ours]] = 1
    return one_hot


def _annotations(nusc: Any, sample: dict, global_from_ego: Array, ego_yaw: float
                 ) -> dict[str, Any]:
    ego_from_global = invert_se3(global_from_ego)
    boxes, names, velocities, instance_tokens, track_tokens = [], [], [], [], []
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        category = nusc.get("category", nusc.get("instance", ann["instance_token"])
                            ["category_token"])["name"]
        centre = transform_points(ego_from_global, np.asarray([ann["translation"]], float))[0]
        width, length, height = ann["size"]  # nuScenes size is (w, l, h)
        yaw = float(wrap_angle(devkit_yaw(np.asarray(ann["rotation"], float)) - ego_yaw))
        velocity = np.asarray(nusc.box_velocity(token), dtype=np.float64)  # NaN if unknown
        boxes.append([*centre, length, width, height, yaw])
        names.append(navsim_box_name(category))
        velocities.append(ego_from_global[:3, :3] @ velocity)
        instance_tokens.append(token)
        track_tokens.append(ann["instance_token"])
    return {
        "gt_boxes": np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
        "gt_names": np.asarray(names, dtype=str),
        "gt_velocity_3d": np.asarray(velocities, dtype=np.float64).reshape(-1, 3),
        "instance_tokens": instance_tokens,
        "track_tokens": track_tokens,
    }


def _cameras(nusc: Any, sample: dict, ego_from_global_at_lidar: Array, log_name: str,
             dataroot: Path, sensor_folder: Path) -> dict[str, dict[str, Any]]:
    cams: dict[str, dict[str, Any]] = {name: {} for name in NAVSIM_CAMERAS}
    for channel, navsim_name in NAVSIM_FROM_NUSCENES_CAMERA.items():
        token = sample["data"].get(channel)
        if not token:
            raise DataError(f"sample {sample['token']}: no {channel} keyframe; the mini log "
                            "needs a scene whose keyframes all have the six cameras")
        record = nusc.get("sample_data", token)
        calib = nusc.get("calibrated_sensor", record["calibrated_sensor_token"])
        ego_from_camera = se3_from_translation_quaternion(calib["translation"],
                                                          calib["rotation"])
        global_from_ego_at_camera = _pose(nusc, "ego_pose", record["ego_pose_token"])
        # camera -> ego (camera time) -> global -> ego (LIDAR_TOP time): NAVSIM's "lidar" frame.
        sensor2lidar = ego_from_global_at_lidar @ global_from_ego_at_camera @ ego_from_camera
        image = dataroot / record["filename"]
        if not image.is_file():
            raise DataError(f"sample {sample['token']} {channel}: image not found: {image}")
        data_path = f"{log_name}/{navsim_name}/{Path(record['filename']).name}"
        make_symlink(sensor_folder / data_path, image.resolve())
        cams[navsim_name] = {
            "data_path": data_path,
            "sensor2lidar_rotation": sensor2lidar[:3, :3].copy(),
            "sensor2lidar_translation": sensor2lidar[:3, 3].copy(),
            "cam_intrinsic": np.asarray(calib["camera_intrinsic"], dtype=np.float64),
            "distortion": np.zeros(5),
        }
    return cams


def build_mini_log(dataroot: str | Path, out: str | Path, scene_name: str = DEFAULT_SCENE,
                   version: str = "v1.0-mini", data_cfg: DataConfig | None = None,
                   nusc: Any = None) -> MiniLog:
    """Write the NAVSIM-format log of one nuScenes scene (see the module docstring) under
    ``out``: ``navsim_logs/mini/<log>.pkl`` and symlinks under ``sensor_blobs/mini/<log>/``.

    Args:
        dataroot: the nuScenes dataroot (the bundled ``nuscenes-mini-kf``).
        out: output folder (created; existing links to the same images are kept).
        scene_name: the scene; all its keyframes must have the six camera images.
        version: the nuScenes version folder.
        data_cfg: the command rule's horizon and threshold (default ``DataConfig()``, as the
            planning cache).
        nusc: the dataroot already opened with the devkit (default: open it here).

    Raises:
        DataError: unknown scene, or a keyframe without a camera or its image.
    """
    dataroot, out = Path(dataroot), Path(out)
    cfg = data_cfg or DataConfig()
    if nusc is None:
        nusc = load_nuscenes(dataroot, version)
    scenes = {s["name"]: s for s in nusc.scene}
    if scene_name not in scenes:
        raise DataError(f"{dataroot}: scene {scene_name!r} not found (scenes: "
                        f"{', '.join(sorted(scenes))})")
    scene = scenes[scene_name]
    log = nusc.get("log", scene["log_token"])
    log_name = str(log["logfile"])
    logs_folder = make_folder(out / "navsim_logs" / SPLIT)
    sensor_folder = make_folder(out / "sensor_blobs" / SPLIT)

    samples = []
    token = scene["first_sample_token"]
    while token:
        samples.append(nusc.get("sample", token))
        token = samples[-1]["next"]
    lidar_records = [nusc.get("sample_data", s["data"]["LIDAR_TOP"]) for s in samples]
    global_from_ego = np.stack([_pose(nusc, "ego_pose", r["ego_pose_token"])
                                for r in lidar_records])
    ego_from_lidar = np.stack([_pose(nusc, "calibrated_sensor", r["calibrated_sensor_token"])
                               for r in lidar_records])
    timestamps = np.asarray([int(s["timestamp"]) for s in samples], dtype=np.int64)
    dynamic = _dynamic_states(global_from_ego, timestamps)
    commands = _commands(global_from_ego @ ego_from_lidar, cfg)

    frames = []
    for k, sample in enumerate(samples):
        ego_pose = nusc.get("ego_pose", lidar_records[k]["ego_pose_token"])
        frames.append({
            "token": sample["token"],
            "frame_idx": k,
            "timestamp": int(sample["timestamp"]),
            "log_name": log_name,
            "log_token": log["token"],
            "vehicle_name": log["vehicle"],
            "scene_name": scene_name,
            "scene_token": scene["token"],
            "map_location": log["location"],
            "roadblock_ids": [],
            "traffic_lights": [],
            "can_bus": None,
            "lidar_path": lidar_records[k]["filename"],
            "lidar2ego_translation": np.zeros(3),
            "lidar2ego_rotation": np.array([1.0, 0.0, 0.0, 0.0]),
            "lidar2ego": np.eye(4),
            "ego2global_translation": np.asarray(ego_pose["translation"], dtype=np.float64),
            "ego2global_rotation": np.asarray(ego_pose["rotation"], dtype=np.float64),
            "ego2global": global_from_ego[k].copy(),
            "lidar2global": global_from_ego[k].copy(),
            "ego_dynamic_state": [float(v) for v in dynamic[k]],
            "driving_command": commands[k],
            "sample_prev": sample["prev"] or None,
            "sample_next": sample["next"] or None,
            "cams": _cameras(nusc, sample, invert_se3(global_from_ego[k]), log_name, dataroot,
                             sensor_folder),
            "anns": _annotations(nusc, sample, global_from_ego[k],
                                 navsim_heading(ego_pose["rotation"])),
        })
    log_path = logs_folder / f"{log_name}.pkl"
    with open_output(log_path, "wb") as handle:
        pickle.dump(frames, handle, protocol=pickle.HIGHEST_PROTOCOL)
    return MiniLog(log_path, logs_folder, sensor_folder, log_name, len(frames))


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """The frames of a NAVSIM log pickle, read with the restricted unpickler (no code runs).

    Raises:
        DataError: not a list of frame dicts with NAVSIM's keys (naming the file, the frame and
            the key).
    """
    frames = load_restricted(path)
    if not isinstance(frames, list) or not frames:
        raise DataError(f"{path}: expected a non-empty list of frame dicts, got "
                        f"{type(frames).__name__}")
    for index, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise DataError(f"{path}: frame {index} is a {type(frame).__name__}, not a dict")
        missing = [key for key in NAVSIM_FRAME_KEYS if key not in frame]
        missing += [f"anns.{key}" for key in NAVSIM_ANNOTATION_KEYS
                    if key not in frame.get("anns", {})]
        if missing:
            raise DataError(f"{path}: frame {index} ({frame.get('token')}) lacks "
                            f"{', '.join(missing)}")
    return frames
