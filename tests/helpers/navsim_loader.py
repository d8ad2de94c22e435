"""A stand-in for NAVSIM's log loading, as strict as the real code (navsim is not on PyPI and
needs nuplan-devkit, which is not either).

Written from autonomousvision/navsim at tag v2.2 (v1.1 loads logs the same way): its
``navsim/common/dataloader.py`` (``filter_scenes``, ``SceneLoader``) and
``navsim/common/dataclasses.py`` (``Camera``, ``Cameras.from_camera_dict``, ``Lidar.from_paths``,
``EgoStatus``, ``AgentInput.from_scene_dict_list``, ``Annotations``, ``Trajectory``,
``SceneMetadata``, ``Frame``, ``Scene.from_scene_dict_list`` / ``get_future_trajectory`` /
``get_history_trajectory`` / ``get_agent_input``, ``SceneFilter``, ``SensorConfig``), nuPlan's
``TrajectorySampling`` and NAVSIM's ``convert_absolute_to_relative_se2_array``. Same fields, same
defaults, same key reads (a missing key raises ``KeyError`` as there), same assertions. Two
differences, both stricter or declared:

* the log pickles are read with stabledrive's restricted unpickler (no code runs), not
  ``pickle.load``;
* ``Scene._build_map_api`` asserts the map name is a nuPlan map, as NAVSIM does, then raises:
  there are no nuPlan maps here. A test that loads a ``Scene`` replaces it (``monkeypatch``),
  as one would on a NAVSIM machine for a log whose map is not a nuPlan map.
"""

from __future__ import annotations

import pickle
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
from PIL import Image
from pyquaternion import Quaternion

from stabledrive.evaluation.safe_pickle import load_restricted

NAVSIM_INTERVAL_LENGTH = 0.5
#: nuplan.database.maps_db.gpkg_mapsdb.MAP_LOCATIONS
MAP_LOCATIONS = {"sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip",
                 "us-pa-pittsburgh-hazelwood"}


@dataclass(frozen=True)
class TrajectorySampling:
    """nuPlan's sampling (a frozen dataclass): any two of (num_poses, time_horizon,
    interval_length) fix the third."""

    num_poses: Optional[int] = None
    time_horizon: Optional[float] = None
    interval_length: Optional[float] = None

    def __post_init__(self) -> None:
        num_poses, horizon, interval = self.num_poses, self.time_horizon, self.interval_length
        if num_poses is None:
            assert horizon is not None and interval is not None
            num_poses = int(horizon / interval)
        elif horizon is None:
            assert interval is not None
            horizon = num_poses * interval
        elif interval is None:
            interval = horizon / num_poses
        assert abs(num_poses * interval - horizon) < 1e-9, \
            "TrajectorySampling: num_poses * interval_length != time_horizon"
        object.__setattr__(self, "num_poses", num_poses)
        object.__setattr__(self, "time_horizon", horizon)
        object.__setattr__(self, "interval_length", interval)


@dataclass
class StateSE2:
    x: float
    y: float
    heading: float


def convert_absolute_to_relative_se2_array(origin: StateSE2, state_se2_array: np.ndarray
                                           ) -> np.ndarray:
    """Poses (N, 3) in the frame of ``origin``; headings wrapped to [-pi, pi]."""
    theta = -origin.heading
    rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    relative = state_se2_array - np.array([[origin.x, origin.y, origin.heading]])
    relative[..., :2] = relative[..., :2] @ rotation.T
    relative[:, 2] = np.arctan2(np.sin(relative[:, 2]), np.cos(relative[:, 2]))
    return relative


@dataclass
class Camera:
    image: Optional[np.ndarray] = None
    sensor2lidar_rotation: Optional[np.ndarray] = None
    sensor2lidar_translation: Optional[np.ndarray] = None
    intrinsics: Optional[np.ndarray] = None
    distortion: Optional[np.ndarray] = None
    camera_path: Optional[Path] = None


@dataclass
class Cameras:
    cam_f0: Camera
    cam_l0: Camera
    cam_l1: Camera
    cam_l2: Camera
    cam_r0: Camera
    cam_r1: Camera
    cam_r2: Camera
    cam_b0: Camera

    @classmethod
    def from_camera_dict(cls, sensor_blobs_path: Path, camera_dict: Dict[str, Any],
                         sensor_names: List[str]) -> "Cameras":
        data_dict: Dict[str, Camera] = {}
        for camera_name in camera_dict.keys():
            camera_identifier = camera_name.lower()
            if camera_identifier in sensor_names:
                image_path = sensor_blobs_path / camera_dict[camera_name]["data_path"]
                data_dict[camera_identifier] = Camera(
                    image=np.array(Image.open(image_path)),
                    sensor2lidar_rotation=camera_dict[camera_name]["sensor2lidar_rotation"],
                    sensor2lidar_translation=camera_dict[camera_name]["sensor2lidar_translation"],
                    intrinsics=camera_dict[camera_name]["cam_intrinsic"],
                    distortion=camera_dict[camera_name]["distortion"],
                    camera_path=camera_dict[camera_name]["data_path"],
                )
            else:
                data_dict[camera_identifier] = Camera()
        return Cameras(cam_f0=data_dict["cam_f0"], cam_l0=data_dict["cam_l0"],
                       cam_l1=data_dict["cam_l1"], cam_l2=data_dict["cam_l2"],
                       cam_r0=data_dict["cam_r0"], cam_r1=data_dict["cam_r1"],
                       cam_r2=data_dict["cam_r2"], cam_b0=data_dict["cam_b0"])


@dataclass
class Lidar:
    lidar_pc: Optional[np.ndarray] = None
    lidar_path: Optional[Path] = None

    @classmethod
    def from_paths(cls, sensor_blobs_path: Path, lidar_path: Optional[Path],
                   sensor_names: List[str]) -> "Lidar":
        if "lidar_pc" in sensor_names:
            assert lidar_path is not None
            # NAVSIM parses the merged point cloud with nuPlan's LidarPointCloud (pcd); opening
            # the file is what fails first when it is absent.
            with open(sensor_blobs_path / lidar_path, "rb"):
                raise NotImplementedError("the stand-in does not parse point clouds")
        return Lidar()


@dataclass
class EgoStatus:
    ego_pose: np.ndarray
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    driving_command: np.ndarray
    in_global_frame: bool = False


@dataclass
class SensorConfig:
    cam_f0: Union[bool, List[int]]
    cam_l0: Union[bool, List[int]]
    cam_l1: Union[bool, List[int]]
    cam_l2: Union[bool, List[int]]
    cam_r0: Union[bool, List[int]]
    cam_r1: Union[bool, List[int]]
    cam_r2: Union[bool, List[int]]
    cam_b0: Union[bool, List[int]]
    lidar_pc: Union[bool, List[int]]

    def get_sensors_at_iteration(self, iteration: int) -> List[str]:
        sensors: List[str] = []
        for name, include in asdict(self).items():
            if isinstance(include, bool) and include:
                sensors.append(name)
            elif isinstance(include, list) and iteration in include:
                sensors.append(name)
        return sensors

    @classmethod
    def build_all_sensors(cls, include: Union[bool, List[int]] = True) -> "SensorConfig":
        return SensorConfig(cam_f0=include, cam_l0=include, cam_l1=include, cam_l2=include,
                            cam_r0=include, cam_r1=include, cam_r2=include, cam_b0=include,
                            lidar_pc=include)

    @classmethod
    def build_no_sensors(cls) -> "SensorConfig":
        return cls.build_all_sensors(include=False)


def _global_pose(frame: Dict[str, Any]) -> np.ndarray:
    translation = frame["ego2global_translation"]
    quaternion = Quaternion(*frame["ego2global_rotation"])
    return np.array([translation[0], translation[1], quaternion.yaw_pitch_roll[0]],
                    dtype=np.float64)


@dataclass
class AgentInput:
    ego_statuses: List[EgoStatus]
    cameras: List[Cameras]
    lidars: List[Lidar]

    @classmethod
    def from_scene_dict_list(cls, scene_dict_list: List[Dict], sensor_blobs_path: Path,
                             num_history_frames: int, sensor_config: SensorConfig
                             ) -> "AgentInput":
        assert len(scene_dict_list) > 0, "Scene list is empty!"
        global_ego_poses = [_global_pose(scene_dict_list[k]) for k in range(num_history_frames)]
        local_ego_poses = convert_absolute_to_relative_se2_array(
            StateSE2(*global_ego_poses[-1]), np.array(global_ego_poses, dtype=np.float64))
        ego_statuses, cameras, lidars = [], [], []
        for k in range(num_history_frames):
            dynamic = scene_dict_list[k]["ego_dynamic_state"]
            ego_statuses.append(EgoStatus(
                ego_pose=np.array(local_ego_poses[k], dtype=np.float32),
                ego_velocity=np.array(dynamic[:2], dtype=np.float32),
                ego_acceleration=np.array(dynamic[2:], dtype=np.float32),
                driving_command=scene_dict_list[k]["driving_command"]))
            sensor_names = sensor_config.get_sensors_at_iteration(k)
            cameras.append(Cameras.from_camera_dict(sensor_blobs_path,
                                                    scene_dict_list[k]["cams"], sensor_names))
            lidar_path = scene_dict_list[k]["lidar_path"]
            lidars.append(Lidar.from_paths(sensor_blobs_path,
                                           Path(lidar_path) if lidar_path is not None else None,
                                           sensor_names))
        return AgentInput(ego_statuses, cameras, lidars)


@dataclass
class Annotations:
    boxes: np.ndarray
    names: List[str]
    velocity_3d: np.ndarray
    instance_tokens: List[str]
    track_tokens: List[str]

    def __post_init__(self) -> None:
        lengths = {name: len(value) for name, value in vars(self).items()}
        assert len(set(lengths.values())) == 1, \
            f"Annotations expects all attributes to have equal length, but got {lengths}"


@dataclass
class Trajectory:
    poses: np.ndarray
    trajectory_sampling: TrajectorySampling = TrajectorySampling(time_horizon=4,
                                                                 interval_length=0.5)

    def __post_init__(self) -> None:
        assert self.poses.ndim == 2, "Trajectory poses should have two dimensions"
        assert self.poses.shape[0] == self.trajectory_sampling.num_poses, \
            "Trajectory poses and sampling have unequal number of poses."
        assert self.poses.shape[1] == 3, "Trajectory requires (x, y, heading) at last dim."


@dataclass
class SceneMetadata:
    log_name: str
    scene_token: str
    map_name: str
    initial_token: str
    num_history_frames: int
    num_future_frames: int
    corresponding_original_scene: Optional[str] = None
    corresponding_original_initial_token: Optional[str] = None


@dataclass
class Frame:
    token: str
    timestamp: int
    roadblock_ids: List[str]
    traffic_lights: List[Tuple[str, bool]]
    annotations: Annotations
    ego_status: EgoStatus
    lidar: Lidar
    cameras: Cameras


@dataclass
class Scene:
    scene_metadata: SceneMetadata
    map_api: Any
    frames: List[Frame]
    extended_traffic_light_data: Optional[List[Any]] = None
    extended_detections_tracks: Optional[List[Any]] = None

    def get_future_trajectory(self, num_trajectory_frames: Optional[int] = None) -> Trajectory:
        if num_trajectory_frames is None:
            num_trajectory_frames = self.scene_metadata.num_future_frames
        start = self.scene_metadata.num_history_frames - 1
        poses = [self.frames[k].ego_status.ego_pose
                 for k in range(start, start + num_trajectory_frames + 1)]
        local = convert_absolute_to_relative_se2_array(StateSE2(*poses[0]),
                                                       np.array(poses[1:], dtype=np.float64))
        return Trajectory(local, TrajectorySampling(num_poses=len(local),
                                                    interval_length=NAVSIM_INTERVAL_LENGTH))

    def get_history_trajectory(self, num_trajectory_frames: Optional[int] = None) -> Trajectory:
        if num_trajectory_frames is None:
            num_trajectory_frames = self.scene_metadata.num_history_frames
        poses = [self.frames[k].ego_status.ego_pose for k in range(num_trajectory_frames)]
        local = convert_absolute_to_relative_se2_array(StateSE2(*poses[-1]),
                                                       np.array(poses, dtype=np.float64))
        return Trajectory(local, TrajectorySampling(num_poses=len(local),
                                                    interval_length=NAVSIM_INTERVAL_LENGTH))

    def get_agent_input(self) -> AgentInput:
        local = self.get_history_trajectory().poses
        ego_statuses, cameras, lidars = [], [], []
        for k in range(self.scene_metadata.num_history_frames):
            status = self.frames[k].ego_status
            ego_statuses.append(EgoStatus(ego_pose=local[k], ego_velocity=status.ego_velocity,
                                          ego_acceleration=status.ego_acceleration,
                                          driving_command=status.driving_command))
            cameras.append(self.frames[k].cameras)
            lidars.append(self.frames[k].lidar)
        return AgentInput(ego_statuses, cameras, lidars)

    @classmethod
    def _build_map_api(cls, map_name: str) -> Any:
        assert map_name in MAP_LOCATIONS, \
            f"The map name {map_name} is invalid, must be in {MAP_LOCATIONS}"
        raise NotImplementedError("the stand-in has no nuPlan maps")

    @classmethod
    def _build_annotations(cls, scene_frame: Dict) -> Annotations:
        anns = scene_frame["anns"]
        return Annotations(boxes=anns["gt_boxes"], names=anns["gt_names"],
                           velocity_3d=anns["gt_velocity_3d"],
                           instance_tokens=anns["instance_tokens"],
                           track_tokens=anns["track_tokens"])

    @classmethod
    def _build_ego_status(cls, scene_frame: Dict) -> EgoStatus:
        dynamic = scene_frame["ego_dynamic_state"]
        return EgoStatus(ego_pose=_global_pose(scene_frame),
                         ego_velocity=np.array(dynamic[:2], dtype=np.float32),
                         ego_acceleration=np.array(dynamic[2:], dtype=np.float32),
                         driving_command=scene_frame["driving_command"], in_global_frame=True)

    @classmethod
    def from_scene_dict_list(cls, scene_dict_list: List[Dict], sensor_blobs_path: Path,
                             num_history_frames: int, num_future_frames: int,
                             sensor_config: SensorConfig) -> "Scene":
        current = scene_dict_list[num_history_frames - 1]
        metadata = SceneMetadata(log_name=current["log_name"],
                                 scene_token=current["scene_token"],
                                 map_name=current["map_location"],
                                 initial_token=current["token"],
                                 num_history_frames=num_history_frames,
                                 num_future_frames=num_future_frames)
        map_api = cls._build_map_api(metadata.map_name)
        frames = []
        for k, frame in enumerate(scene_dict_list):
            sensor_names = sensor_config.get_sensors_at_iteration(k)
            frames.append(Frame(
                token=frame["token"], timestamp=frame["timestamp"],
                roadblock_ids=frame["roadblock_ids"], traffic_lights=frame["traffic_lights"],
                annotations=cls._build_annotations(frame),
                ego_status=cls._build_ego_status(frame),
                lidar=Lidar.from_paths(sensor_blobs_path, Path(frame["lidar_path"]),
                                       sensor_names),
                cameras=Cameras.from_camera_dict(sensor_blobs_path, frame["cams"],
                                                 sensor_names)))
        return Scene(scene_metadata=metadata, map_api=map_api, frames=frames)


@dataclass
class SceneFilter:
    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: Optional[int] = None
    has_route: bool = True
    max_scenes: Optional[int] = None
    log_names: Optional[List[str]] = None
    tokens: Optional[List[str]] = None
    include_synthetic_scenes: bool = False
    all_mapping: Optional[Dict[Tuple[str, str], List[Tuple[str, str]]]] = None
    synthetic_scene_tokens: Optional[List[str]] = None
    reactive_synthetic_initial_tokens: Optional[List[str]] = None
    non_reactive_synthetic_initial_tokens: Optional[List[str]] = None

    def __post_init__(self) -> None:
        if self.frame_interval is None:
            self.frame_interval = self.num_frames
        assert self.num_history_frames >= 1, \
            "SceneFilter: num_history_frames must greater equal one."
        assert self.num_future_frames >= 0, \
            "SceneFilter: num_future_frames must greater equal zero."
        assert self.frame_interval >= 1, "SceneFilter: frame_interval must greater equal one."
        if not self.include_synthetic_scenes and self.synthetic_scene_tokens:
            warnings.warn("SceneFilter: synthetic_scene_tokens are provided but "
                          "include_synthetic_scenes is False.", stacklevel=2)

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames


def filter_scenes(data_path: Path, scene_filter: SceneFilter
                  ) -> Tuple[Dict[str, List[Dict[str, Any]]], List[str]]:
    """NAVSIM's scene cutting: windows of ``num_frames`` every ``frame_interval`` frames of each
    log, keyed by the token of the window's current (last history) frame."""
    scenes: Dict[str, List[Dict[str, Any]]] = {}
    final_frame_tokens: List[str] = []
    log_files = list(Path(data_path).iterdir())
    if scene_filter.log_names is not None:
        log_files = [f for f in log_files if f.name.replace(".pkl", "") in scene_filter.log_names]
    tokens = set(scene_filter.tokens) if scene_filter.tokens is not None else None
    assert scene_filter.frame_interval is not None
    for log_file in log_files:
        frames = load_restricted(log_file)
        for start in range(0, len(frames), scene_filter.frame_interval):
            window = frames[start:start + scene_filter.num_frames]
            if len(window) < scene_filter.num_frames:
                continue
            current = window[scene_filter.num_history_frames - 1]
            if scene_filter.has_route and len(current["roadblock_ids"]) == 0:
                continue
            if tokens is not None and current["token"] not in tokens:
                continue
            scenes[current["token"]] = window
            final_frame_tokens.append(window[scene_filter.num_frames - 1]["token"])
            if scene_filter.max_scenes is not None and len(scenes) >= scene_filter.max_scenes:
                return scenes, final_frame_tokens
    return scenes, final_frame_tokens


class SceneLoader:
    """NAVSIM's ``SceneLoader`` for original (non-synthetic) scenes."""

    def __init__(self, data_path: Path, original_sensor_path: Path, scene_filter: SceneFilter,
                 synthetic_sensor_path: Optional[Path] = None,
                 synthetic_scenes_path: Optional[Path] = None,
                 sensor_config: SensorConfig = SensorConfig.build_no_sensors()) -> None:
        assert not scene_filter.include_synthetic_scenes, \
            "the stand-in loads original scenes only"
        self.scene_frames_dicts, _ = filter_scenes(data_path, scene_filter)
        self._original_sensor_path = Path(original_sensor_path)
        self._scene_filter = scene_filter
        self._sensor_config = sensor_config

    @property
    def tokens(self) -> List[str]:
        return list(self.scene_frames_dicts.keys())

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, index: int) -> str:
        return self.tokens[index]

    def get_scene_from_token(self, token: str) -> Scene:
        assert token in self.tokens
        return Scene.from_scene_dict_list(
            self.scene_frames_dicts[token], self._original_sensor_path,
            num_history_frames=self._scene_filter.num_history_frames,
            num_future_frames=self._scene_filter.num_future_frames,
            sensor_config=self._sensor_config)

    def get_agent_input_from_token(self, token: str) -> AgentInput:
        assert token in self.tokens
        return AgentInput.from_scene_dict_list(
            self.scene_frames_dicts[token], self._original_sensor_path,
            num_history_frames=self._scene_filter.num_history_frames,
            sensor_config=self._sensor_config)

    def get_tokens_list_per_log(self) -> Dict[str, List[str]]:
        per_log: Dict[str, List[str]] = {}
        for token, frames in self.scene_frames_dicts.items():
            per_log.setdefault(frames[0]["log_name"], []).append(token)
        return per_log


def poisoned_future_log(log_path: Path, token: str, out: Path, command: int = 3) -> Path:
    """A copy of the log at ``log_path`` under ``out/logs`` whose frames after ``token`` have
    other poses (+50 m), command (one-hot index ``command``), dynamics and images (the first
    frame's CAM_B0): a no-future-leakage test reads the same features from it. Returns the
    logs folder."""
    from stabledrive.navsim.mini_log import read_log

    frames = read_log(log_path)
    current = next(k for k, f in enumerate(frames) if f["token"] == token)
    for frame in frames[current + 1:]:
        frame["ego2global_translation"] = frame["ego2global_translation"] + 50.0
        frame["driving_command"] = np.eye(4, dtype=int)[command]
        frame["ego_dynamic_state"] = [99.0, 99.0, 99.0, 99.0]
        for camera in frame["cams"].values():
            if camera:
                camera["data_path"] = frames[0]["cams"]["CAM_B0"]["data_path"]
    logs = out / "logs"
    logs.mkdir()
    (logs / log_path.name).write_bytes(pickle.dumps(frames))
    return logs


def no_nuplan_map(cls: type, name: str) -> None:
    """A `Scene._build_map_api` for the mini log, whose map is nuScenes', not a nuPlan map
    (``monkeypatch.setattr(Scene, "_build_map_api", classmethod(no_nuplan_map))``)."""
    return None
