"""The NAVSIM adapter: frame conversions, planner inputs from NAVSIM frames, the lazy agent."""

from __future__ import annotations

import abc
import dataclasses
import sys
import types

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from stabledrive.config import MINI_CPU
from stabledrive.data.maps import POLYLINE_KINDS
from stabledrive.data.nuscenes import COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT
from stabledrive.integrations import navsim as nv
from stabledrive.models.planner import OracleCyclePlanner, Planner
from stabledrive.nuscenes_names import CATEGORIES

D = nv.NUSCENES_REAR_AXLE_TO_LIDAR_M


def _rear_axle_circle(radius_m: float, speed_mps: float, steps: int = 12):
    """A rear axle driving a left circle in NAVSIM's ego frame, and its lidar path in ours."""
    t = 0.5 * np.arange(1, steps + 1)
    phi = speed_mps * t / radius_m
    rear = np.stack([radius_m * np.sin(phi), radius_m * (1 - np.cos(phi))], -1)
    lidar_ego = rear + D * np.stack([np.cos(phi), np.sin(phi)], -1)
    ours = np.stack([-lidar_ego[:, 1], lidar_ego[:, 0] - D], -1)  # x right, y forward
    return rear, phi, ours


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (3, 12, 2), elements=st.floats(-60, 60)),
       st.floats(0.0, 2.0))
def test_plan_round_trip_to_navsim_and_back(plan, offset_m):
    poses = nv.lidar_plan_to_navsim(plan, offset_m)
    assert poses.shape == (3, 8, 3)
    np.testing.assert_allclose(nv.navsim_to_lidar_plan(poses, offset_m), plan[:, :8],
                               rtol=0, atol=1e-9)


def test_straight_plan_faces_forward_and_trails_the_lidar():
    plan = np.stack([np.zeros(12), 5.0 * np.arange(1, 13)], -1)  # 10 m/s straight ahead
    poses = nv.lidar_plan_to_navsim(plan)
    np.testing.assert_allclose(poses[:, 2], 0.0, atol=1e-12)
    # The rear axle is D behind the lidar, and the lidar starts D ahead of it: x = travel.
    np.testing.assert_allclose(poses[:, 0], plan[:8, 1], atol=1e-12)
    np.testing.assert_allclose(poses[:, 1], 0.0, atol=1e-12)


def test_headings_follow_the_rear_axle_path_on_a_circle():
    rear, phi, ours = _rear_axle_circle(radius_m=15.0, speed_mps=6.0)
    poses = nv.lidar_plan_to_navsim(ours)
    np.testing.assert_allclose(poses[:, 2], phi[:8], atol=1e-4)
    np.testing.assert_allclose(poses[:, :2], rear[:8], atol=1e-4)
    # ...and the headings are the direction of the output path itself.
    path = np.concatenate([np.zeros((1, 2)), poses[:, :2], rear[8:9]])
    chord = path[2:] - path[:-2]
    np.testing.assert_allclose(np.arctan2(chord[:, 1], chord[:, 0]), poses[:, 2], atol=1e-4)


def test_right_turn_in_our_frame_is_negative_y_and_heading_in_navsim():
    _, _, ours_left = _rear_axle_circle(radius_m=20.0, speed_mps=5.0)
    ours_right = ours_left * np.array([-1.0, 1.0])  # mirror: x right is positive
    poses = nv.lidar_plan_to_navsim(ours_right)
    assert (poses[1:, 1] < 0).all() and (poses[:, 2] < 0).all()


def test_stationary_plan_stays_at_the_rear_axle_facing_forward():
    poses = nv.lidar_plan_to_navsim(np.zeros((12, 2)))
    np.testing.assert_allclose(poses, 0.0, atol=1e-12)


def test_plans_shorter_than_four_seconds_are_an_error():
    with pytest.raises(ValueError, match="8 poses"):
        nv.lidar_plan_to_navsim(np.zeros((7, 2)))
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 2\)"):
        nv.lidar_plan_to_navsim(np.zeros((12, 3)))


def test_history_poses_become_past_lidar_positions_latest_first():
    ego_poses = np.array([[-7.5, 0.0, 0.0], [-5.0, 0.0, 0.0], [-2.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    history = nv.navsim_history_to_lidar(ego_poses)
    np.testing.assert_allclose(history, [[0.0, -2.5], [0.0, -5.0], [0.0, -7.5]], atol=1e-12)


def test_ego_from_lidar_matches_the_point_conversion():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(5, 2)) * 10
    moved = (nv.ego_from_lidar(D) @ np.c_[points, np.zeros(5), np.ones(5)].T).T[:, :2]
    back = nv.navsim_to_lidar_plan(np.c_[moved - [D, 0.0], np.zeros(5)])
    np.testing.assert_allclose(back, points, atol=1e-12)


def test_driving_command_mapping():
    assert nv.navsim_command([1, 0, 0, 0]) == COMMAND_LEFT
    assert nv.navsim_command([0, 1, 0, 0]) == COMMAND_STRAIGHT
    assert nv.navsim_command([0, 0, 1, 0]) == COMMAND_RIGHT
    assert nv.navsim_command([0, 0, 0, 1]) == COMMAND_STRAIGHT
    with pytest.raises(ValueError, match="driving_command"):
        nv.navsim_command([0, 1, 0])


def _frames(num: int = 4) -> list[nv.NavsimFrame]:
    """The ego drives +x in the global frame at 5 m/s; a car 10 m ahead at 5 m/s; a cone."""
    frames = []
    for k in range(num):
        ego_x = 100.0 + 2.5 * k
        car_global_x = 112.0 + 2.5 * k
        boxes = np.array([[car_global_x - ego_x, 0.0, 0.0, 4.5, 1.9, 1.6, 0.0],
                          [30.0 - 2.5 * k, 3.0, 0.0, 0.5, 0.5, 1.0, 0.3]])
        frames.append(nv.NavsimFrame(token=f"t{k}", timestamp_us=1_000_000 + 500_000 * k,
                                     global_ego_pose=np.array([ego_x, 50.0, 0.0]), boxes=boxes,
                                     track_tokens=("car", "cone"),
                                     names=("vehicle", "traffic_cone"),
                                     command=COMMAND_STRAIGHT))
    return frames


def _lanes() -> tuple[list[np.ndarray], list[int]]:
    line = np.stack([np.linspace(50, 250, 201), np.full(201, 50.0)], -1)
    return [line], [POLYLINE_KINDS.index("lane")]


def test_scene_batch_from_frames_matches_the_cache_semantics():
    frames = _frames()
    lines, kinds = _lanes()
    batch = nv.scene_batch_from_frames(frames, 3, lines, kinds, MINI_CPU.data, 8, 4, "scene")
    assert batch.agent_xy.shape == (1, 8, 2) and batch.map_points.shape == (1, 4, 10, 2)
    np.testing.assert_allclose(batch.ego_history_xy[0].numpy(),
                               [[0, -2.5], [0, -5.0], [0, -7.5], [0, 0]], atol=1e-5)
    assert batch.ego_history_mask[0].tolist() == [True, True, True, False]
    car = 0  # nearest first: the car at 12 m ego-x, i.e. 12 - D ahead of the lidar
    np.testing.assert_allclose(batch.agent_xy[0, car].numpy(), [0.0, 12.0 - D], atol=1e-5)
    np.testing.assert_allclose(batch.agent_yaw[0, car].item(), np.pi / 2, atol=1e-6)
    np.testing.assert_allclose(batch.agent_velocity[0, car].numpy(), [0.0, 5.0], atol=1e-4)
    np.testing.assert_allclose(batch.agent_history_xy[0, car, 0].numpy(), [0.0, 9.5 - D],
                               atol=1e-5)
    assert batch.agent_category[0, car].item() == CATEGORIES.index("vehicle.car")
    assert batch.agent_mask[0].tolist() == [True, True] + [False] * 6
    assert batch.map_mask[0].all()
    # The map is in the lidar frame: the lane runs along +y through x = 0.
    np.testing.assert_allclose(batch.map_points[0, ..., 0].numpy(), 0.0, atol=1e-4)
    first = nv.scene_batch_from_frames(frames, 0, lines, kinds, MINI_CPU.data, 8, 4, "scene")
    assert not first.ego_history_mask.any() and not first.agent_velocity_mask.any()
    assert bool(first.reset[0])


def _tiny_planner() -> Planner:
    torch.manual_seed(0)
    cfg = MINI_CPU.model
    anchors = torch.cumsum(torch.full((3, 6, 12, 2), 0.5), dim=2)
    return Planner(cfg, anchors).eval()


def test_memory_is_rebuilt_from_the_history_frames():
    planner = _tiny_planner()
    lines, kinds = _lanes()
    seen = []

    class Recorder(OracleCyclePlanner):
        def step(self, inputs, state):
            output, state = super().step(inputs, state)
            seen.append(bool(output.plan.history_valid[0]))
            return output, state

    plan = nv.plan_from_frames(Recorder(planner), _frames(), lines, kinds, MINI_CPU.data,
                               "scene")
    assert plan.shape == (12, 2) and np.isfinite(plan).all()
    assert seen == [False, True, True, True]
    # The same call again gives the same plan: no state survives between calls.
    again = nv.plan_from_frames(OracleCyclePlanner(planner), _frames(), lines, kinds,
                                MINI_CPU.data, "scene")
    np.testing.assert_array_equal(plan, again)


def test_missing_navsim_names_what_to_install(monkeypatch):
    nv._agent_class.cache_clear()
    monkeypatch.setitem(sys.modules, "navsim", None)
    with pytest.raises(ImportError, match="NAVSIM devkit.*nuplan-devkit"):
        nv.StableDriveAgent  # noqa: B018 - the attribute access is the import
    nv._agent_class.cache_clear()


def _fake_devkit(monkeypatch, version: str) -> dict:
    """navsim + nuplan as strict as the real API of NAVSIM ``version`` (v1.1 or v2.2, read in
    autonomousvision/navsim ``navsim/agents/abstract_agent.py`` and
    ``navsim/common/dataclasses.py`` at those tags): ``AbstractAgent`` is an ABC with abstract
    ``name`` / ``get_sensor_config`` / ``initialize`` and the version's constructor, and
    ``Trajectory`` checks its shape against its sampling."""
    def module(name: str, **attrs) -> None:
        mod = types.ModuleType(name)
        mod.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, mod)

    class TrajectorySampling:
        def __init__(self, time_horizon, interval_length):
            self.num_poses = int(round(time_horizon / interval_length))

    class Base(torch.nn.Module, abc.ABC):
        @abc.abstractmethod
        def name(self) -> str: ...

        @abc.abstractmethod
        def get_sensor_config(self): ...

        @abc.abstractmethod
        def initialize(self) -> None: ...

    if version == "v1.1":
        class AbstractAgent(Base):
            def __init__(self, requires_scene: bool = False):
                super().__init__()
                self.requires_scene = requires_scene
    else:
        class AbstractAgent(Base):  # type: ignore[no-redef]
            def __init__(self, trajectory_sampling, requires_scene: bool = False):
                super().__init__()
                self.requires_scene = requires_scene
                self._trajectory_sampling = trajectory_sampling

    @dataclasses.dataclass
    class Trajectory:
        poses: np.ndarray
        trajectory_sampling: TrajectorySampling = TrajectorySampling(4, 0.5)

        def __post_init__(self):
            assert self.poses.ndim == 2, "Trajectory poses should have two dimensions"
            assert self.poses.shape[0] == self.trajectory_sampling.num_poses, \
                "Trajectory poses and sampling have unequal number of poses."
            assert self.poses.shape[1] == 3, "Trajectory requires (x, y, heading)"

    class SensorConfig:
        @classmethod
        def build_no_sensors(cls):
            return "no sensors"

    class SemanticMapLayer:
        LANE, LANE_CONNECTOR = "lane", "lane_connector"

    class Point2D:
        def __init__(self, x, y):
            self.x, self.y = x, y

    for name in ("navsim", "navsim.agents", "navsim.common", "nuplan", "nuplan.planning",
                 "nuplan.planning.simulation", "nuplan.planning.simulation.trajectory",
                 "nuplan.common", "nuplan.common.actor_state", "nuplan.common.maps"):
        module(name)
    module("navsim.agents.abstract_agent", AbstractAgent=AbstractAgent)
    module("navsim.common.dataclasses", SensorConfig=SensorConfig, Trajectory=Trajectory)
    module("nuplan.planning.simulation.trajectory.trajectory_sampling",
           TrajectorySampling=TrajectorySampling)
    module("nuplan.common.actor_state.state_representation", Point2D=Point2D)
    module("nuplan.common.maps.maps_datatypes", SemanticMapLayer=SemanticMapLayer)
    return {"AbstractAgent": AbstractAgent, "Trajectory": Trajectory,
            "TrajectorySampling": TrajectorySampling}


class _FutureFrame:
    """A frame after the current one: NAVSIM's ``Scene.frames`` holds them (history, then
    ``num_future_frames`` more), and a planner must never read them."""

    def __init__(self, index: int) -> None:
        self.index = index

    def __getattr__(self, name: str):
        raise AssertionError(f"the agent read {name!r} of future frame {self.index}")


@pytest.mark.parametrize("version", ["v1.1", "v2.2"])
def test_the_stand_in_is_as_strict_as_navsim(monkeypatch, version):
    api = _fake_devkit(monkeypatch, version)
    with pytest.raises(TypeError, match="abstract"):
        api["AbstractAgent"]() if version == "v1.1" else api["AbstractAgent"](None)
    sampling = api["TrajectorySampling"](4, 0.5)
    with pytest.raises(AssertionError, match="unequal number of poses"):
        api["Trajectory"](np.zeros((7, 3), np.float32), sampling)
    with pytest.raises(AssertionError, match="x, y, heading"):
        api["Trajectory"](np.zeros((8, 2), np.float32), sampling)


@pytest.mark.parametrize("version", ["v1.1", "v2.2"])
def test_agent_runs_a_checkpoint_on_a_navsim_scene(monkeypatch, version):
    api = _fake_devkit(monkeypatch, version)
    nv._agent_class.cache_clear()
    planner = _tiny_planner()
    checkpoint = {"config": MINI_CPU.to_dict(), "planner": planner.state_dict()}
    frames = _frames()
    ns = types.SimpleNamespace
    lane = ns(baseline_path=ns(discrete_path=[ns(x=x, y=50.0) for x in range(50, 250)]))
    history = [ns(token=f.token, timestamp=f.timestamp_us,
                  ego_status=ns(ego_pose=f.global_ego_pose),
                  annotations=ns(boxes=f.boxes, track_tokens=list(f.track_tokens),
                                 names=list(f.names))) for f in frames]
    scene = ns(
        scene_metadata=ns(num_history_frames=4, num_future_frames=10, scene_token="scene"),
        map_api=ns(get_proximal_map_objects=lambda point, radius, layers: {"lane": [lane]}),
        frames=history + [_FutureFrame(4 + k) for k in range(10)])
    agent_input = ns(ego_statuses=[ns(driving_command=np.array([0, 1, 0, 0]))] * 4)
    agent = nv.StableDriveAgent(checkpoint)
    assert isinstance(agent, api["AbstractAgent"])
    assert agent.requires_scene and agent.name() == "stabledrive"
    if version == "v2.2":
        assert agent._trajectory_sampling.num_poses == 8
    assert agent.get_sensor_config() == "no sensors"
    agent.initialize()
    trajectory = agent.compute_trajectory(agent_input, scene)
    assert isinstance(trajectory, api["Trajectory"])
    assert trajectory.poses.shape == (8, 3) and trajectory.poses.dtype == np.float32
    expected = nv.lidar_plan_to_navsim(nv.plan_from_frames(
        OracleCyclePlanner(planner), frames,
        [np.stack([np.arange(50.0, 250.0), np.full(200, 50.0)], -1)],
        [POLYLINE_KINDS.index("lane")], MINI_CPU.data, "scene"))
    np.testing.assert_allclose(trajectory.poses, expected, atol=1e-5)
    with pytest.raises(ValueError, match="requires_scene"):
        agent.compute_trajectory(agent_input)
    nv._agent_class.cache_clear()
