"""The NAVSIM-format mini log of scene-0916: OpenScene's layout, loaded by (a strict stand-in of)
NAVSIM's ``SceneLoader``, its values checked against the nuScenes tables and the planning cache."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from helpers import navsim_loader as nl
from stabledrive.data.nuscenes import DataError
from stabledrive.geometry import se3_from_translation_quaternion, transform_points, wrap_angle
from stabledrive.navsim.mini_log import (NAVSIM_ANNOTATION_KEYS, NAVSIM_CAMERA_KEYS,
                                         NAVSIM_CAMERAS, NAVSIM_FRAME_KEYS,
                                         NAVSIM_FROM_NUSCENES_CAMERA, build_mini_log, read_log)

#: The six nuScenes cameras, as NAVSIM's SensorConfig names them; CAM_L2 / CAM_R2 stay off.
SIX_CAMERAS = dict(cam_f0=True, cam_l0=True, cam_l1=True, cam_l2=False, cam_r0=True,
                   cam_r1=True, cam_r2=False, cam_b0=True, lidar_pc=False)


@pytest.fixture(scope="module")
def frames(mini_log):
    return read_log(mini_log.log_path)


def _table(dataroot: Path, name: str) -> dict:
    return {r["token"]: r for r in json.loads((dataroot / "v1.0-mini" / f"{name}.json")
                                              .read_text())}


def test_the_log_has_openscene_layout_and_navsim_keys(mini_log, frames, dataroot):
    assert mini_log.log_path == mini_log.logs_folder / f"{mini_log.log_name}.pkl"
    assert mini_log.log_name == "n015-2018-10-08-15-36-50+0800" and len(frames) == 41
    assert [f["frame_idx"] for f in frames] == list(range(41))
    assert frames[0]["sample_prev"] is None and frames[-1]["sample_next"] is None
    for frame in frames:
        assert set(NAVSIM_FRAME_KEYS) <= set(frame)
        assert set(NAVSIM_ANNOTATION_KEYS) <= set(frame["anns"])
        assert list(frame["cams"]) == list(NAVSIM_CAMERAS)
        assert frame["cams"]["CAM_L2"] == {} and frame["cams"]["CAM_R2"] == {}  # absent
        for name in NAVSIM_FROM_NUSCENES_CAMERA.values():
            camera = frame["cams"][name]
            assert set(camera) == set(NAVSIM_CAMERA_KEYS)
            blob = mini_log.sensor_folder / camera["data_path"]
            # A link to the real JPEG of the dataroot, never a copy of it.
            assert blob.is_symlink() and blob.resolve().parent.parent == \
                (dataroot / "samples").resolve()
            assert camera["data_path"].startswith(f"{mini_log.log_name}/{name}/")
        assert frame["roadblock_ids"] == [] and frame["traffic_lights"] == []
        assert np.asarray(frame["driving_command"]).sum() == 1
    assert not any(p.is_file() and not p.is_symlink()
                   for p in mini_log.sensor_folder.rglob("*.jpg"))


def test_the_log_is_read_without_running_code(mini_log, tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ("ran",))

    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps([Payload()]))
    with pytest.raises(Exception, match="not allowed|forbidden|global"):
        read_log(bad)
    broken = tmp_path / "broken.pkl"
    frames = read_log(mini_log.log_path)
    del frames[2]["anns"]["track_tokens"]
    broken.write_bytes(pickle.dumps(frames))
    with pytest.raises(DataError, match=r"frame 2 .*anns\.track_tokens"):
        read_log(broken)


def test_poses_cameras_and_commands_match_the_nuscenes_tables_and_the_cache(
        frames, mini_cache, dataroot):
    samples, sample_data = _table(dataroot, "sample"), _table(dataroot, "sample_data")
    ego_poses, calibrations = _table(dataroot, "ego_pose"), _table(dataroot, "calibrated_sensor")
    by_sample: dict[str, dict[str, dict]] = {}
    for record in sample_data.values():
        channel = record["filename"].split("/")[1]
        by_sample.setdefault(record["sample_token"], {})[channel] = record
    a = mini_cache.arrays
    row = {str(t): i for i, t in enumerate(a["sample_token"])}
    for frame in frames[::8]:
        token = frame["token"]
        assert frame["timestamp"] == samples[token]["timestamp"]
        lidar = by_sample[token]["LIDAR_TOP"]
        pose = ego_poses[lidar["ego_pose_token"]]
        np.testing.assert_array_equal(frame["ego2global_translation"], pose["translation"])
        np.testing.assert_array_equal(frame["ego2global_rotation"], pose["rotation"])
        # The command: the cache's (our nuScenes rule), one-hot (left, straight, right, unknown).
        ours = int(a["command"][row[token]])
        assert int(np.argmax(frame["driving_command"])) == {1: 0, 2: 1, 0: 2}[ours]
        # sensor2lidar: camera -> ego at the lidar time, recomposed here from the tables.
        global_from_ego = se3_from_translation_quaternion(pose["translation"], pose["rotation"])
        for channel, name in NAVSIM_FROM_NUSCENES_CAMERA.items():
            record = by_sample[token][channel]
            calib = calibrations[record["calibrated_sensor_token"]]
            camera_pose = ego_poses[record["ego_pose_token"]]
            expected = (np.linalg.inv(global_from_ego)
                        @ se3_from_translation_quaternion(camera_pose["translation"],
                                                          camera_pose["rotation"])
                        @ se3_from_translation_quaternion(calib["translation"],
                                                          calib["rotation"]))
            camera = frame["cams"][name]
            np.testing.assert_allclose(camera["sensor2lidar_rotation"], expected[:3, :3],
                                       atol=1e-12)
            np.testing.assert_allclose(camera["sensor2lidar_translation"], expected[:3, 3],
                                       atol=1e-9)
            np.testing.assert_array_equal(camera["cam_intrinsic"], calib["camera_intrinsic"])
            assert camera["data_path"].endswith(Path(record["filename"]).name)


def test_boxes_are_the_cache_agents_in_the_ego_frame(frames, mini_cache, dataroot):
    """gt_boxes (ego frame) moved into the real LIDAR_TOP frame are the cache's agents."""
    a, offsets = mini_cache.arrays, mini_cache.offsets["agent_counts"]
    row = {str(t): i for i, t in enumerate(a["sample_token"])}
    sample_data, calibrations = _table(dataroot, "sample_data"), _table(dataroot,
                                                                         "calibrated_sensor")
    lidar_of = {r["sample_token"]: r for r in sample_data.values() if "LIDAR_TOP" in r["filename"]}
    checked = 0
    for frame in frames[::10]:
        calib = calibrations[lidar_of[frame["token"]]["calibrated_sensor_token"]]
        ego_from_lidar = se3_from_translation_quaternion(calib["translation"], calib["rotation"])
        lidar_from_ego = np.linalg.inv(ego_from_lidar)
        lidar_heading = np.arctan2(ego_from_lidar[1, 0], ego_from_lidar[0, 0])
        i = row[frame["token"]]
        rows = range(int(offsets[i]), int(offsets[i + 1]))
        cache_row = {str(a["agent_instance"][r]): r for r in rows}
        anns = frame["anns"]
        assert len(anns["track_tokens"]) == len(cache_row) == len(anns["gt_boxes"])
        for box, track in zip(anns["gt_boxes"], anns["track_tokens"]):
            r = cache_row[track]
            centre = transform_points(lidar_from_ego, box[None, :3])[0]
            np.testing.assert_allclose(centre[:2], a["agent_xy"][r], atol=1e-9)
            np.testing.assert_allclose(centre[2], a["agent_z"][r], atol=1e-9)
            np.testing.assert_allclose(box[3:6], a["agent_size"][r], atol=0)  # l, w, h
            # The lidar is tilted by ~1 deg: yaws agree to the tilt's effect on a heading.
            assert abs(wrap_angle(box[6] - lidar_heading - a["agent_yaw"][r])) < 2e-3
            checked += 1
    assert checked > 100


def test_navsim_scene_loader_reads_the_log(mini_log, monkeypatch):
    # NAVSIM's default filter wants a route; nuScenes has none, so every scene is filtered out.
    assert len(nl.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                              nl.SceneFilter())) == 0
    cameras = nl.SensorConfig(**SIX_CAMERAS)
    loader = nl.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                            nl.SceneFilter(has_route=False), sensor_config=cameras)
    # 41 frames cut into windows of 4 + 10 every 14 frames: two scenes, named by frame 3 / 17.
    frames = read_log(mini_log.log_path)
    assert loader.tokens == [frames[3]["token"], frames[17]["token"]]
    agent_input = loader.get_agent_input_from_token(loader.tokens[1])
    assert len(agent_input.ego_statuses) == 4
    np.testing.assert_allclose(agent_input.ego_statuses[-1].ego_pose, 0.0, atol=0)
    current = agent_input.cameras[-1]
    assert current.cam_f0.image is not None and current.cam_l2.image is None
    assert current.cam_f0.image.shape == (900, 1600, 3)
    assert current.cam_f0.camera_path == frames[17]["cams"]["CAM_F0"]["data_path"]
    # The map is nuScenes', not a nuPlan map: NAVSIM's Scene loader refuses it...
    with pytest.raises(AssertionError, match="map name singapore-queenstown is invalid"):
        loader.get_scene_from_token(loader.tokens[0])
    # ...and with a map API supplied the Scene loads, its frames in the global frame.
    monkeypatch.setattr(nl.Scene, "_build_map_api", classmethod(lambda cls, name: None))
    scene = loader.get_scene_from_token(loader.tokens[0])
    assert len(scene.frames) == 14 and scene.frames[0].ego_status.in_global_frame
    assert scene.get_future_trajectory(8).poses.shape == (8, 3)


def test_absent_sensors_fail_as_in_navsim(mini_log):
    token = read_log(mini_log.log_path)[3]["token"]
    for missing, error in (("cam_l2", KeyError), ("lidar_pc", FileNotFoundError)):
        config = nl.SensorConfig(**{**SIX_CAMERAS, missing: True})
        loader = nl.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                                nl.SceneFilter(has_route=False), sensor_config=config)
        with pytest.raises(error):
            loader.get_agent_input_from_token(token)


def test_unknown_scene_is_a_clear_error(dataroot, nusc, tmp_path):
    with pytest.raises(DataError, match="scene 'scene-9999' not found"):
        build_mini_log(dataroot, tmp_path, scene_name="scene-9999", nusc=nusc)
    with pytest.raises(DataError, match="no CAM_FRONT keyframe"):
        build_mini_log(dataroot, tmp_path, scene_name="scene-0103", nusc=nusc)


def test_ego_dynamic_state_reads_no_later_frame(frames):
    """Velocity and acceleration from backward differences of the poses (never the next frame),
    0 where no earlier frame exists."""
    xy = np.array([f["ego2global_translation"][:2] for f in frames])
    heading = np.array([Quaternion(*f["ego2global_rotation"]).yaw_pitch_roll[0] for f in frames])
    dt = np.diff([f["timestamp"] for f in frames]) * 1e-6
    velocity_global = np.zeros_like(xy)
    velocity_global[1:] = np.diff(xy, axis=0) / dt[:, None]
    acceleration_global = np.zeros_like(xy)
    acceleration_global[2:] = np.diff(velocity_global[1:], axis=0) / dt[1:, None]
    for k, frame in enumerate(frames):
        c, s = np.cos(heading[k]), np.sin(heading[k])
        to_ego = np.array([[c, s], [-s, c]])
        state = np.asarray(frame["ego_dynamic_state"])
        # The log rotates by the 3-D pose (~0.5 deg of pitch and roll), this check by the heading.
        np.testing.assert_allclose(state[:2], to_ego @ velocity_global[k], rtol=1e-2, atol=1e-2)
        np.testing.assert_allclose(state[2:], to_ego @ acceleration_global[k], rtol=1e-2,
                                   atol=1e-2)
    assert frames[0]["ego_dynamic_state"] == [0.0, 0.0, 0.0, 0.0]
    assert frames[1]["ego_dynamic_state"][2:] == [0.0, 0.0]
