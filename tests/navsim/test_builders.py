"""The NAVSIM feature/target builders on the real images of the mini log, checked against our own
nuScenes camera pipeline and planning cache (an independent path: the devkit's tables through
``data/cameras.py`` and ``data/nuscenes.py``)."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

from helpers import navsim_loader as nl
from stabledrive.camera_geometry import project_points
from stabledrive.config import CameraInputConfig
from stabledrive.data.camera_dataset import CameraDataset
from stabledrive.geometry import se3_from_translation_quaternion
from stabledrive.navsim import builders as nb
from stabledrive.navsim.agent import ego_from_lidar, navsim_to_lidar_plan
from stabledrive.navsim.mini_log import NAVSIM_FROM_NUSCENES_CAMERA
from stabledrive.nuscenes_names import CAMERA_CHANNELS

SIX_CAMERAS = nl.SensorConfig(cam_f0=True, cam_l0=True, cam_l1=True, cam_l2=False, cam_r0=True,
                              cam_r1=True, cam_r2=False, cam_b0=True, lidar_pc=False)
CFG = CameraInputConfig()


@pytest.fixture(scope="module")
def loader(mini_log):
    return nl.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                          nl.SceneFilter(has_route=False), sensor_config=SIX_CAMERAS)


@pytest.fixture(scope="module")
def token(loader):
    return loader.tokens[1]  # frames 14..27 of scene-0916, the current one frame 17


@pytest.fixture(scope="module")
def features(loader, token):
    return nb.agent_input_features(loader.get_agent_input_from_token(token), CFG)


@pytest.fixture(scope="module")
def scene(loader, token):
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(nl.Scene, "_build_map_api", classmethod(nl.no_nuplan_map))
        return loader.get_scene_from_token(token)


def _lidar_calibration(dataroot, sample_token: str) -> np.ndarray:
    """ego_from_lidar of the sample's real LIDAR_TOP, read straight from the JSON tables."""
    table = dataroot / "v1.0-mini"
    record = next(r for r in json.loads((table / "sample_data.json").read_text())
                  if r["sample_token"] == sample_token and "/LIDAR_TOP/" in r["filename"])
    calib = next(c for c in json.loads((table / "calibrated_sensor.json").read_text())
                 if c["token"] == record["calibrated_sensor_token"])
    return se3_from_translation_quaternion(calib["translation"], calib["rotation"])


def test_features_have_navsim_cameras_with_the_absent_ones_masked(features):
    assert tuple(features) == nb.FEATURE_KEYS
    F, V = 4, 8
    assert features["camera_images"].shape == (F, V, 3, CFG.image_height, CFG.image_width)
    assert features["camera_lidar2img"].shape == (F, V, 4, 4)
    present = [name != "cam_l2" and name != "cam_r2" for name in nb.CAMERA_FIELDS]
    assert features["camera_mask"].tolist() == [present] * F
    absent = [nb.CAMERA_FIELDS.index("cam_l2"), nb.CAMERA_FIELDS.index("cam_r2")]
    assert not features["camera_images"][:, absent].any()
    assert torch.equal(features["camera_lidar2img"][:, absent], torch.eye(4).expand(F, 2, 4, 4))
    # The current frame is the identity; frame k sits ~k * 0.5 s of driving behind.
    assert torch.equal(features["current_from_frame"][-1], torch.eye(4, dtype=torch.float64))
    assert (features["current_from_frame"][:-1, 1, 3] < 0).all()  # behind: -y in our frame


def test_images_and_projections_equal_our_nuscenes_camera_pipeline(loader, token, features,
                                                                   mini_cache, dataroot):
    """Same frame, same camera: the builder's image is our CameraDataset's bit for bit, and its
    lidar2img puts 3-D points where our cache's calibration path does (after moving the points
    from the real LIDAR_TOP frame into the builder's virtual lidar frame)."""
    a = mini_cache.arrays
    i = int(np.nonzero(a["sample_token"] == token)[0][0])
    item = CameraDataset(mini_cache, CFG, dataroot=dataroot)[i]
    agent_input = loader.get_agent_input_from_token(token)
    real = _lidar_calibration(dataroot, token)
    virtual = ego_from_lidar()
    points = np.array([[0, 10, 0.5], [3, 20, -1], [-4, 15, 1], [10, 1, 0], [-10, -1, 0],
                       [0, -12, 0.3], [6, 6, 0], [-6, 6, 0], [6, -6, 0], [-6, -6, 0]], float)
    moved = (np.linalg.inv(virtual) @ real @ np.c_[points, np.ones(len(points))].T).T[:, :3]
    seen = 0
    for v, channel in enumerate(CAMERA_CHANNELS):
        name = NAVSIM_FROM_NUSCENES_CAMERA[channel].lower()
        w = nb.CAMERA_FIELDS.index(name)
        assert torch.equal(features["camera_images"][-1, w], item.cameras.images[0, v])
        ours, depth = project_points(a["camera_lidar2img"][i, v], points)
        theirs, their_depth = project_points(
            nb.navsim_lidar2img(getattr(agent_input.cameras[-1], name)), moved)
        visible = depth > 0.5
        seen += int(visible.sum())
        np.testing.assert_allclose(their_depth, depth, atol=1e-9)
        np.testing.assert_allclose(theirs[visible], ours[visible], rtol=0, atol=1e-3)
        # The float32 network-pixel matrices of both pipelines agree too.
        net, _ = project_points(features["camera_lidar2img"][-1, w].double().numpy(), moved)
        ref, _ = project_points(item.cameras.lidar2img[0, v].double().numpy(), points)
        np.testing.assert_allclose(net[visible], ref[visible], rtol=0, atol=1e-2)
    assert seen >= 10


def test_trajectory_target_is_the_cache_future(scene, token, mini_cache, dataroot):
    a = mini_cache.arrays
    i = int(np.nonzero(a["sample_token"] == token)[0][0])
    targets = nb.scene_targets(scene, _lidar_calibration(dataroot, token))
    assert tuple(targets) == nb.TARGET_KEYS and targets["trajectory"].shape == (8, 3)
    # NAVSIM's poses are 2-D; the cache moves the lidar (1.84 m up) with the full 3-D poses,
    # whose ~1 deg of pitch and roll move its origin by a few centimetres.
    np.testing.assert_allclose(targets["ego_future_xy"].numpy(), a["ego_future_xy"][i, :8],
                               rtol=0, atol=0.1)
    assert np.abs(targets["ego_future_xy"].numpy() - a["ego_future_xy"][i, :8]).max() > 1e-3
    # With the virtual lidar, the target is the agent's own NAVSIM -> lidar conversion.
    default = nb.scene_targets(scene)
    np.testing.assert_allclose(default["ego_future_xy"].numpy(),
                               navsim_to_lidar_plan(default["trajectory"].numpy()), atol=1e-5)


def test_trajectory_target_from_2d_poses_of_the_tables(scene, token, dataroot):
    """The 2-D check that explains the few centimetres above: the lidar origin moved by the
    nuScenes ego poses reduced to (x, y, yaw) is the builder's target to float precision."""
    frames = json.loads((dataroot / "v1.0-mini" / "sample_data.json").read_text())
    poses = {p["token"]: p for p in json.loads((dataroot / "v1.0-mini" / "ego_pose.json")
                                               .read_text())}
    lidar = {r["sample_token"]: r for r in frames if "/LIDAR_TOP/" in r["filename"]}
    real = _lidar_calibration(dataroot, token)
    tokens = [f.token for f in scene.frames[3:12]]

    def planar(sample: str) -> np.ndarray:
        pose = poses[lidar[sample]["ego_pose_token"]]
        yaw = Quaternion(*pose["rotation"]).yaw_pitch_roll[0]  # how NAVSIM reads a heading
        return nb.se2_matrix([pose["translation"][0], pose["translation"][1], yaw])

    current = np.linalg.inv(planar(tokens[0]) @ real)
    expected = np.array([(current @ planar(t) @ real)[:2, 3] for t in tokens[1:]])
    got = nb.scene_targets(scene, real)["ego_future_xy"].numpy()
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_box_targets_are_the_cache_agents_of_the_detection_classes(scene, token, mini_cache,
                                                                   dataroot):
    from stabledrive.navsim.agent import navsim_category
    from stabledrive.navsim.mini_log import navsim_box_name
    from stabledrive.nuscenes_names import CATEGORIES
    from stabledrive.camera_types import detection_labels

    a, offsets = mini_cache.arrays, mini_cache.offsets["agent_counts"]
    i = int(np.nonzero(a["sample_token"] == token)[0][0])
    rows = np.arange(int(offsets[i]), int(offsets[i + 1]))
    names = [navsim_box_name(CATEGORIES[c]) if c < len(CATEGORIES) else "generic_object"
             for c in a["agent_category"][rows]]
    _, is_class = detection_labels(np.array([navsim_category(n) for n in names]))
    rows = rows[is_class]
    rows = rows[np.argsort(np.linalg.norm(a["agent_xy"][rows], axis=-1), kind="stable")]
    targets = nb.scene_targets(scene, _lidar_calibration(dataroot, token), max_boxes=64)
    n = min(len(rows), 64)
    assert int(targets["box_mask"].sum()) == n and n > 20
    np.testing.assert_allclose(targets["box_center"][:n, :2].numpy(), a["agent_xy"][rows[:n]],
                               atol=1e-4)
    np.testing.assert_allclose(targets["box_center"][:n, 2].numpy(), a["agent_z"][rows[:n]],
                               atol=1e-4)
    length, width, height = a["agent_size"][rows[:n]].T
    np.testing.assert_allclose(targets["box_size"][:n].numpy(),
                               np.stack([width, length, height], -1), atol=1e-5)
    yaw_error = np.angle(np.exp(1j * (targets["box_yaw"][:n].numpy() - a["agent_yaw"][rows[:n]])))
    assert np.abs(yaw_error).max() < 2e-3  # the lidar's ~1 deg tilt, as the log test says
    known = targets["box_velocity_mask"][:n].numpy()
    assert known.all()
    # The log keeps the devkit's full (vx, vy, vz) (OpenScene's gt_velocity_3d), the cache
    # rotates (vx, vy, 0): the annotations' vertical jitter leaks through the ~1 deg tilt.
    error = np.abs(targets["box_velocity"][:n].numpy() - a["agent_box_velocity"][rows[:n]])
    assert error.max() < 0.05 and np.median(error) < 5e-3
    batched = {k: v[None] for k, v in targets.items() if k.startswith("box_")}
    assert nb.detection_targets(batched).mask.shape == (1, 64)


class _FutureFrame:
    """A frame after the current one; features must never read it."""

    def __init__(self, index: int) -> None:
        self.index = index

    def __getattr__(self, name: str):
        raise AssertionError(f"the features read {name!r} of future frame {self.index}")


def test_features_read_no_future_frame(scene, features, mini_log, tmp_path, token,
                                      monkeypatch):
    # 1. The Scene's own AgentInput with every future frame poisoned gives the same features
    # (as the Scene's unpoisoned one; NAVSIM keeps its poses float64 there, float32 in the
    # loader's AgentInput).
    history = scene.scene_metadata.num_history_frames
    poisoned = dataclasses.replace(
        scene, frames=scene.frames[:history] + [_FutureFrame(k) for k in
                                                range(history, len(scene.frames))])
    again = nb.agent_input_features(poisoned.get_agent_input(), CFG)
    reference = nb.agent_input_features(scene.get_agent_input(), CFG)
    for key in nb.FEATURE_KEYS:
        assert torch.equal(again[key], reference[key]), key
    # 2. A log whose future frames have other images, poses and commands: the same features,
    # other targets (the poisoning bites).
    logs = nl.poisoned_future_log(mini_log.log_path, token, tmp_path, command=3)
    changed = nl.SceneLoader(logs, mini_log.sensor_folder, nl.SceneFilter(has_route=False),
                             sensor_config=SIX_CAMERAS)
    after = nb.agent_input_features(changed.get_agent_input_from_token(token), CFG)
    for key in nb.FEATURE_KEYS:
        assert torch.equal(after[key], features[key]), key
    monkeypatch.setattr(nl.Scene, "_build_map_api", classmethod(nl.no_nuplan_map))
    future_scene = changed.get_scene_from_token(token)
    assert not torch.equal(nb.scene_targets(future_scene)["trajectory"],
                           nb.scene_targets(scene)["trajectory"])


def test_camera_batch_of_a_history_frame(features, token):
    batched = {k: v[None] for k, v in features.items()}
    first = nb.camera_batch(batched, 0, (token,), torch.tensor([7]))
    last = nb.camera_batch(batched, 3, (token,), torch.tensor([7]))
    assert bool(first.reset[0]) and not bool(last.reset[0])
    assert first.timestamps_us.tolist() == [-1_500_000] and last.timestamps_us.tolist() == [0]
    assert torch.equal(last.lidar2global[0], torch.eye(4, dtype=torch.float64))
    assert last.images.shape == (1, 8, 3, CFG.image_height, CFG.image_width)
    with pytest.raises(ValueError, match="frame 4 outside the 4 history frames"):
        nb.camera_batch(batched, 4, (token,), torch.tensor([7]))


def test_a_camera_with_an_image_but_no_calibration_is_named(loader, token):
    agent_input = loader.get_agent_input_from_token(token)
    cameras = agent_input.cameras[-1]
    broken = dataclasses.replace(cameras, cam_b0=dataclasses.replace(cameras.cam_b0,
                                                                     intrinsics=None))
    with pytest.raises(ValueError, match="Camera.intrinsics is None"):
        nb.camera_inputs(broken, CFG)
    wrong = dataclasses.replace(cameras, cam_f0=dataclasses.replace(
        cameras.cam_f0, sensor2lidar_translation=np.zeros(4)))
    with pytest.raises(ValueError, match=r"sensor2lidar_translation: expected shape \(3,\)"):
        nb.camera_inputs(wrong, CFG)


def _fake_training_builders(monkeypatch) -> tuple[Any, Any]:
    """NAVSIM's ``navsim/planning/training/abstract_feature_target_builder.py`` (v1.1 = v2.2):
    plain classes (not ABCs) with abstract ``get_unique_name`` and ``compute_features`` /
    ``compute_targets``."""
    import abc
    import sys
    import types

    class AbstractFeatureBuilder:
        def __init__(self):
            pass

        @abc.abstractmethod
        def get_unique_name(self) -> str: ...

        @abc.abstractmethod
        def compute_features(self, agent_input): ...

    class AbstractTargetBuilder:
        def __init__(self):
            pass

        @abc.abstractmethod
        def get_unique_name(self) -> str: ...

        @abc.abstractmethod
        def compute_targets(self, scene): ...

    for name in ("navsim", "navsim.planning", "navsim.planning.training"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    module = types.ModuleType("navsim.planning.training.abstract_feature_target_builder")
    module.__dict__.update(AbstractFeatureBuilder=AbstractFeatureBuilder,
                           AbstractTargetBuilder=AbstractTargetBuilder)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    return AbstractFeatureBuilder, AbstractTargetBuilder


def test_navsim_builder_classes_wrap_the_functions(monkeypatch, loader, token, features, scene):
    feature_base, target_base = _fake_training_builders(monkeypatch)
    nb._builder_classes.cache_clear()
    try:
        feature_builder, target_builder = nb.StableDriveFeatureBuilder(), \
            nb.StableDriveTargetBuilder()
        assert isinstance(feature_builder, feature_base)
        assert isinstance(target_builder, target_base)
        assert feature_builder.get_unique_name() != target_builder.get_unique_name()
        built = feature_builder.compute_features(loader.get_agent_input_from_token(token))
        assert all(torch.equal(built[k], features[k]) for k in nb.FEATURE_KEYS)
        targets = target_builder.compute_targets(scene)
        assert all(torch.equal(targets[k], v) for k, v in nb.scene_targets(scene).items())
    finally:
        nb._builder_classes.cache_clear()


def test_missing_navsim_for_the_builder_classes_names_what_to_install(monkeypatch):
    import sys

    nb._builder_classes.cache_clear()
    monkeypatch.setitem(sys.modules, "navsim", None)
    with pytest.raises(ImportError, match="NAVSIM devkit"):
        nb.StableDriveFeatureBuilder  # noqa: B018 - the attribute access is the import
    nb._builder_classes.cache_clear()


def test_sensor_config_fields_load_the_history_cameras(mini_log):
    fields = nb.sensor_config_fields(4, [c for c in nb.CAMERA_FIELDS
                                         if c not in ("cam_l2", "cam_r2")])
    config = nl.SensorConfig(**fields)
    assert [config.get_sensors_at_iteration(k) for k in range(5)] == \
        [["cam_f0", "cam_l0", "cam_l1", "cam_r0", "cam_r1", "cam_b0"]] * 4 + [[]]
    assert nb.sensor_config_fields()["cam_l2"] == [0, 1, 2, 3]
    loader = nl.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                            nl.SceneFilter(has_route=False), sensor_config=config)
    assert loader.get_agent_input_from_token(loader.tokens[0]).cameras[0].cam_b0.image is not None
    with pytest.raises(ValueError, match="cameras must be among"):
        nb.sensor_config_fields(4, ["CAM_F0"])


def test_a_navsim_size_image_and_its_projection_stay_together():
    """NAVSIM's 1920 x 1080: a bright square painted where a 3-D point projects lands, after the
    image pipeline, where the builder's lidar2img puts that point."""
    intrinsics = np.array([[1000.0, 0.0, 959.5], [0.0, 1000.0, 539.5], [0.0, 0.0, 1.0]])
    # Camera axes (x right, y down, z forward) in the ego frame (x forward, y left, z up).
    rotation = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    translation = np.array([1.5, 0.0, 1.5])
    u, v = 700, 650  # the point that projects onto this pixel's centre, 20 m deep
    point_ego = rotation @ (20.0 * np.linalg.inv(intrinsics) @ [u, v, 1.0]) + translation
    image = np.zeros((1080, 1920, 3), dtype=np.uint8)
    image[v - 6:v + 7, u - 6:u + 7] = 255
    camera = nl.Camera(image=image, sensor2lidar_rotation=rotation,
                       sensor2lidar_translation=translation, intrinsics=intrinsics,
                       distortion=np.zeros(5))
    cameras = nl.Cameras(**{name: (camera if name == "cam_f0" else nl.Camera())
                            for name in nb.CAMERA_FIELDS})
    images, projections, mask = nb.camera_inputs(cameras, CFG)
    assert mask.tolist() == [True] + [False] * 7
    point_lidar = np.linalg.inv(ego_from_lidar()) @ np.r_[point_ego, 1.0]
    (expected,), _ = project_points(projections[0].double().numpy(), point_lidar[None, :3])
    # The centroid of the square's light (pixel centres at k + 0.5 in edge pixels): the
    # symmetric resampling filter keeps a centroid where the affine map sends it.
    weights = images[0].sum(0).double().numpy()
    weights = weights - weights.min()  # the black background weighs nothing
    rows, cols = np.indices(weights.shape)
    centre = np.array([np.average(cols + 0.5, weights=weights),
                       np.average(rows + 0.5, weights=weights)])
    np.testing.assert_allclose(centre, expected, atol=0.02)
    assert 0 < expected[0] < CFG.image_width and 0 < expected[1] < CFG.image_height


def test_box_future_targets_are_the_cache_agent_futures(scene, token, mini_cache, dataroot):
    """Each box target's future motion (the same rows as box_targets) is the cache's future of
    that agent while the track is seen, through the scene's 10 future frames (5 s) only."""
    real = _lidar_calibration(dataroot, token)
    targets = nb.scene_targets(scene, real, max_boxes=64)
    future = nb.box_future_targets(scene, 12, real, max_boxes=64)
    assert future["box_future_increments"].shape == (64, 12, 2)
    a = mini_cache.arrays
    n = int(targets["box_mask"].sum())
    rows_by_centre = {tuple(np.round(xy, 3)): r for r, xy in enumerate(a["agent_xy"])}
    rows = [rows_by_centre[tuple(np.round(xy, 3))]
            for xy in targets["box_center"][:n, :2].double().numpy()]
    known = future["box_future_mask"][:n].numpy()
    assert not known[:, 10:].any() and not future["box_future_mask"][n:].any()
    seen = a["agent_future_mask"][rows][:, :10].astype(bool)
    np.testing.assert_array_equal(known[:, :10], np.cumprod(seen, axis=1).astype(bool))
    assert known.sum() > 5 * n  # most boxes are followed for several steps
    positions = (targets["box_center"][:n, None, :2].double().numpy()
                 + np.cumsum(future["box_future_increments"][:n].double().numpy(), axis=1))
    error = np.linalg.norm(positions - a["agent_future_xy"][rows], axis=-1)[known]
    # The cache moves the boxes with the frames' 3-D poses, NAVSIM with 2-D ones (no pitch or
    # roll): tenths of a degree over tens of metres (measured: max 0.118 m, median 0.040 m).
    assert error.max() < 0.15 and np.median(error) < 0.05
    assert not future["box_future_increments"][:n].numpy()[~known].any()


def test_a_box_future_step_is_known_only_while_the_track_is_seen():
    """A hand-built scene (current frame 1, three future frames): the ego drives 5 m per frame
    along +x (NAVSIM's ego frame); car "a" stands still and is missed in the second future
    frame; pedestrian "b" walks 1 m per frame to the left for two future frames; cone "c",
    nearest (row 0), is never seen again."""
    from types import SimpleNamespace

    def frame(x_m: float, tracks: dict) -> SimpleNamespace:
        names = {"a": "vehicle", "b": "pedestrian", "c": "traffic_cone"}
        boxes = [[gx - x_m, gy, 0.5, 4.0, 2.0, 1.5, 0.0] for gx, gy in tracks.values()]
        annotations = SimpleNamespace(boxes=np.array(boxes).reshape(-1, 7),
                                      names=[names[t] for t in tracks],
                                      velocity_3d=np.zeros((len(tracks), 3)),
                                      track_tokens=list(tracks))
        return SimpleNamespace(annotations=annotations,
                               ego_status=SimpleNamespace(ego_pose=np.array([x_m, 0.0, 0.0])))

    frames = [frame(0.0, {"a": (20.0, 0.0)}),
              frame(5.0, {"a": (20.0, 0.0), "b": (10.0, 2.0), "c": (8.0, 0.0)}),  # current
              frame(10.0, {"a": (20.0, 0.0), "b": (10.0, 3.0)}),
              frame(15.0, {"b": (10.0, 4.0)}),
              frame(20.0, {"a": (20.0, 0.0)})]
    scene = SimpleNamespace(scene_metadata=SimpleNamespace(num_history_frames=2), frames=frames)
    future = nb.box_future_targets(scene, 4, max_boxes=4)
    # Rows nearest first: c (3 m), b (~5.4 m), a (15 m); then padding.
    assert future["box_future_mask"].tolist() == [
        [False] * 4, [True, True, False, False], [True, False, False, False], [False] * 4]
    # Our lidar frame: x right, y forward; the box moves 1 m left per frame = -1 m in x.
    np.testing.assert_allclose(future["box_future_increments"][1, :2].numpy(),
                               [[-1.0, 0.0], [-1.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(future["box_future_increments"][2, 0].numpy(), [0.0, 0.0],
                               atol=1e-6)  # standing still in the world
    assert not future["box_future_increments"][~future["box_future_mask"]].any()
