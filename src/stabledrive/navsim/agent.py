"""Plug a stabledrive checkpoint into the official NAVSIM devkit as a planning agent.

Official NAVSIM PDMS / EPDMS numbers come only from the NAVSIM devkit's own evaluation
(``docs/navsim.md``); this module provides the agent it runs and the pure conversions the agent
relies on. Nothing of NAVSIM (or nuPlan) is imported until the agent class is asked for:
``from stabledrive.navsim.agent import StableDriveAgent`` (or Hydra's
``_target_: stabledrive.navsim.agent.StableDriveAgent``) imports the devkit then, and
says what to install when it is missing.

Frames:

* ours: the current LIDAR_TOP frame, x right, y forward, metres; plans are the lidar origin's
  positions at 0.5 s steps (12 x 2);
* NAVSIM's: the current ego frame, origin at the rear axle, x forward, y left; a trajectory is
  8 poses (x, y, heading) at 0.5 s (4 s), headings counter-clockwise from +x.

The lidar sits ``rear_axle_to_lidar_m`` ahead of the rear axle (nuScenes LIDAR_TOP: 0.94 m on
the Boston car, 0.99 m on the Singapore one), so a lidar point (x, y) is the ego point
(y + d, -x), and the rear axle trails the lidar by d along the heading. The planner was trained
on nuScenes; in NAVSIM it sees the scene in a virtual lidar frame placed the same way on the
nuPlan car.

Inputs: the planner's scene encoder reads agent boxes and lane centerlines (oracle perception,
SPEC §1), which NAVSIM gives only through the privileged ``Scene`` (its annotations and map),
so the agent sets ``requires_scene=True``. Such an entry uses ground-truth perception: label it
so, it is not a sensor-only leaderboard submission. The memory (SMM / momentum) is rebuilt inside
each call by running the planner over the history frames NAVSIM provides (oldest first), because
NAVSIM scores tokens in arbitrary order and a cache kept across calls would mix scenes.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray

from stabledrive.config import DataConfig
from stabledrive.data.maps import POLYLINE_KINDS, chunk_polyline
from stabledrive.data.nuscenes import (COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT,
                                       UNKNOWN_CATEGORY, scene_id_from_token)
from stabledrive.geometry import invert_se3, rotate_yaw, transform_points
from stabledrive.navsim.tracking import (NUSCENES_REAR_AXLE_TO_LIDAR_M, rear_axle_poses,
                                  reference_from_rear_axle)
from stabledrive.nuscenes_names import CATEGORIES
from stabledrive.types import SceneBatch

if TYPE_CHECKING:
    from stabledrive.models.protocol import CyclePlanner

Array = NDArray[np.float64]

#: NAVSIM's trajectory sampling: ``TrajectorySampling(time_horizon=4, interval_length=0.5)``.
NAVSIM_NUM_POSES = 8
NAVSIM_STEP_S = 0.5

#: NAVSIM box names -> our nuScenes category (the closest one; ``generic_object`` has none).
NAVSIM_CATEGORIES = {
    "vehicle": "vehicle.car",
    "pedestrian": "human.pedestrian.adult",
    "bicycle": "vehicle.bicycle",
    "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier",
    "czone_sign": "movable_object.trafficcone",
}

INSTALL_HINT = (
    "the NAVSIM agent needs the NAVSIM devkit and nuplan-devkit, which are not on the package "
    "registries: clone https://github.com/autonomousvision/navsim and follow its "
    "docs/install.md (conda env with nuplan-devkit, `pip install -e .` in the navsim checkout), "
    "then `pip install -e <stabledrive checkout>` into that environment; see docs/navsim.md")


def ego_from_lidar(rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M) -> Array:
    """(4, 4) ``ego_from_lidar``: our lidar frame (x right, y forward) in NAVSIM's ego frame
    (rear axle, x forward, y left), the lidar ``rear_axle_to_lidar_m`` ahead of the axle."""
    transform = np.eye(4)
    transform[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    transform[0, 3] = rear_axle_to_lidar_m
    return transform


def _lidar_to_ego_points(xy: Array, rear_axle_to_lidar_m: float) -> Array:
    xy = np.asarray(xy, np.float64)
    return np.stack([xy[..., 1] + rear_axle_to_lidar_m, -xy[..., 0]], axis=-1)


def _ego_to_lidar_points(xy: Array, rear_axle_to_lidar_m: float) -> Array:
    xy = np.asarray(xy, np.float64)
    return np.stack([-xy[..., 1], xy[..., 0] - rear_axle_to_lidar_m], axis=-1)


def lidar_plan_to_navsim(plan: Array, rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M,
                         num_poses: int = NAVSIM_NUM_POSES, min_speed_mps: float = 0.2) -> Array:
    """NAVSIM poses of our plan: rear-axle (x, y, heading) in the current NAVSIM ego frame.

    The heading follows the rear axle's path (``tracking.rear_axle_poses``: central
    differences over the current pose and the whole plan, held while stopped, 0 = straight
    ahead for a plan that never moves); the rear axle is placed ``rear_axle_to_lidar_m``
    behind the planned lidar point along it.

    Args:
        plan: (..., T, 2) lidar-origin positions at 0.5 s steps in our current lidar frame [m],
            T >= ``num_poses``.
        rear_axle_to_lidar_m: lidar ahead of the rear axle [m].
        num_poses: poses NAVSIM takes (8 = 4 s).
        min_speed_mps: headings are held below this speed [m/s].

    Returns:
        (..., num_poses, 3) float64 [m, m, rad].
    """
    plan = np.asarray(plan, np.float64)
    if plan.ndim < 2 or plan.shape[-1] != 2:
        raise ValueError(f"plan: expected (..., T, 2) positions, got shape {plan.shape}")
    if plan.shape[-2] < num_poses:
        raise ValueError(f"plan: NAVSIM takes {num_poses} poses at {NAVSIM_STEP_S} s "
                         f"({num_poses * NAVSIM_STEP_S:g} s); the plan has {plan.shape[-2]} "
                         "steps")
    origin = np.zeros(plan.shape[:-2] + (1, 2))
    lidar_in_ego = _lidar_to_ego_points(np.concatenate([origin, plan], axis=-2),
                                        rear_axle_to_lidar_m)  # (..., T+1, 2)
    # Sample 0 is the current pose: rear axle at the origin, heading 0.
    rear, heading = rear_axle_poses(lidar_in_ego, NAVSIM_STEP_S, rear_axle_to_lidar_m, 0.0,
                                    min_speed_mps, first_heading=0.0)
    steps = slice(1, num_poses + 1)
    return np.concatenate([rear[..., steps, :], heading[..., steps, None]], axis=-1)


def navsim_to_lidar_plan(poses: Array, rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M
                         ) -> Array:
    """Our lidar-origin positions (..., P, 2) of NAVSIM rear-axle poses (..., P, 3) (exact
    inverse of :func:`lidar_plan_to_navsim` on its poses)."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim < 2 or poses.shape[-1] != 3:
        raise ValueError(f"poses: expected (..., P, 3) (x, y, heading), got {poses.shape}")
    lidar = reference_from_rear_axle(poses[..., :2], poses[..., 2], rear_axle_to_lidar_m)
    return _ego_to_lidar_points(lidar, rear_axle_to_lidar_m)


def navsim_history_to_lidar(ego_poses: Array,
                            rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M
                            ) -> Array:
    """Past lidar-origin positions of NAVSIM's history poses, in our current lidar frame.

    Args:
        ego_poses: (H, 3) ``AgentInput.ego_statuses[k].ego_pose`` (rear axle x, y, heading in
            the current ego frame), oldest first, the last one the current pose.

    Returns:
        (H - 1, 2) float64, index 0 the latest past frame (our ``ego_history_xy`` order) [m].
    """
    poses = np.asarray(ego_poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) < 1:
        raise ValueError(f"ego_poses: expected (H >= 1, 3), got shape {poses.shape}")
    return navsim_to_lidar_plan(poses[:-1][::-1], rear_axle_to_lidar_m)


def navsim_command(driving_command: Sequence[float] | Array) -> int:
    """Our command index of NAVSIM's one-hot ``driving_command`` [left, straight, right,
    unknown]; unknown drives straight."""
    command = np.asarray(driving_command).reshape(-1)
    if command.shape != (4,):
        raise ValueError(f"driving_command: expected 4 entries [left, straight, right, "
                         f"unknown], got {command.tolist()}")
    ours = (COMMAND_LEFT, COMMAND_STRAIGHT, COMMAND_RIGHT, COMMAND_STRAIGHT)
    return ours[int(np.argmax(command))]


def navsim_category(name: str) -> int:
    """Our category index of a NAVSIM box name (``UNKNOWN_CATEGORY`` when there is none)."""
    category = NAVSIM_CATEGORIES.get(name)
    return CATEGORIES.index(category) if category else UNKNOWN_CATEGORY


def _global_from_ego(pose: Array) -> Array:
    x, y, heading = np.asarray(pose, np.float64)
    transform = np.eye(4)
    transform[:2, :2] = [[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]]
    transform[:2, 3] = (x, y)
    return transform


@dataclass(frozen=True)
class NavsimFrame:
    """One NAVSIM history frame in plain arrays (what the planner inputs are built from).

    Attributes:
        token: the frame token.
        timestamp_us: frame time [µs].
        global_ego_pose: (3,) rear-axle x, y, heading in the nuPlan global frame [m, rad].
        boxes: (A, 7) [x, y, z, length, width, height, heading] in this frame's ego frame.
        track_tokens: A track ids (the same object keeps its id across frames).
        names: A NAVSIM box names (``NAVSIM_CATEGORIES`` keys).
        command: our command index of this frame's driving command.
    """

    token: str
    timestamp_us: int
    global_ego_pose: Array
    boxes: Array
    track_tokens: tuple[str, ...]
    names: tuple[str, ...]
    command: int


def scene_batch_from_frames(frames: Sequence[NavsimFrame], index: int,
                            map_polylines: Sequence[Array], map_kinds: Sequence[int],
                            data_cfg: DataConfig, max_agents: int, max_polylines: int,
                            scene_token: str,
                            rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M
                            ) -> SceneBatch:
    """Planner inputs (one row) of ``frames[index]`` from it and the frames before it only.

    Mirrors the planning cache's semantics in the virtual lidar frame: ego history = past lidar
    origins (index 0 one frame back); agents = this frame's boxes, velocity by backward
    difference to the same track in the previous frame, past centres from earlier frames;
    map = the polylines cut into chunks, the nearest within ``data_cfg.map_radius_m``.

    Args:
        frames: history frames, oldest first.
        index: the frame to build.
        map_polylines: lane / connector centerlines, each (M, 2) in the global frame [m].
        map_kinds: their ``POLYLINE_KINDS`` indices.
        data_cfg: the checkpoint's data settings (history steps, map chunking).
        max_agents, max_polylines: padding sizes (the model's).
        scene_token: NAVSIM scene token (memory continuity id).
        rear_axle_to_lidar_m: virtual lidar ahead of the rear axle [m].
    """
    if not 0 <= index < len(frames):
        raise ValueError(f"index {index} outside the {len(frames)} frames")
    ego_from_lidar_m = ego_from_lidar(rear_axle_to_lidar_m)
    global_from_lidar = [_global_from_ego(f.global_ego_pose) @ ego_from_lidar_m
                         for f in frames[: index + 1]]
    current_from_global = invert_se3(global_from_lidar[index])
    frame = frames[index]
    Hh, N = data_cfg.history_steps, data_cfg.map_points_per_polyline

    history_xy = np.zeros((Hh, 2))
    history_mask = np.zeros(Hh, bool)
    for k in range(min(Hh, index)):
        history_xy[k] = (current_from_global @ global_from_lidar[index - 1 - k])[:2, 3]
        history_mask[k] = True

    def global_centres(f: NavsimFrame) -> Array:
        boxes = np.asarray(f.boxes, np.float64).reshape(-1, 7)
        return transform_points(_global_from_ego(f.global_ego_pose), boxes[:, :2])

    boxes = np.asarray(frame.boxes, np.float64).reshape(-1, 7)
    centres_now = global_centres(frame)
    current_from_ego = current_from_global @ _global_from_ego(frame.global_ego_pose)
    agent_xy = transform_points(current_from_ego, boxes[:, :2])
    agent_yaw = rotate_yaw(current_from_ego, boxes[:, 6])
    A_all = len(boxes)
    agent_history = np.zeros((A_all, Hh, 2))
    agent_history_mask = np.zeros((A_all, Hh), bool)
    velocity = np.zeros((A_all, 2))
    velocity_mask = np.zeros(A_all, bool)
    for k in range(min(Hh, index)):
        past = frames[index - 1 - k]
        where = {t: r for r, t in enumerate(past.track_tokens)}
        past_centres = global_centres(past)
        for a, token in enumerate(frame.track_tokens):
            if token in where:
                agent_history[a, k] = transform_points(current_from_global,
                                                       past_centres[where[token]][None])[0]
                agent_history_mask[a, k] = True
                if k == 0:
                    dt = (frame.timestamp_us - past.timestamp_us) * 1e-6
                    step = centres_now[a] - past_centres[where[token]]
                    velocity[a] = current_from_global[:2, :2] @ step / dt
                    velocity_mask[a] = dt > 0
    order = np.argsort(np.linalg.norm(agent_xy, axis=-1), kind="stable")[:max_agents]

    chunks, kinds = [], []
    for line, kind in zip(map_polylines, map_kinds):
        local = transform_points(current_from_global, np.asarray(line, np.float64)[:, :2])
        for chunk in chunk_polyline(local, data_cfg.map_chunk_length_m, N):
            chunks.append(chunk)
            kinds.append(kind)
    map_points = np.zeros((max_polylines, N, 2))
    map_kind = np.zeros(max_polylines, np.int64)
    map_mask = np.zeros(max_polylines, bool)
    if chunks:
        stacked = np.stack(chunks)
        distance = np.linalg.norm(stacked, axis=-1).min(axis=-1)
        near = np.nonzero(distance <= data_cfg.map_radius_m)[0]
        near = near[np.argsort(distance[near], kind="stable")][:max_polylines]
        map_points[: len(near)] = stacked[near]
        map_kind[: len(near)] = np.asarray(kinds)[near]
        map_mask[: len(near)] = True

    def padded(values: NDArray[Any], shape: tuple[int, ...]) -> NDArray[Any]:
        out = np.zeros((max_agents,) + shape, values.dtype)
        out[: len(order)] = values[order]
        return out

    agent_mask = np.zeros(max_agents, bool)
    agent_mask[: len(order)] = True
    sizes = boxes[:, 3:6]
    categories = np.asarray([navsim_category(n) for n in frame.names], np.int64)

    def tensor(value: Any, dtype: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(np.asarray(value)[None]).to(dtype)

    f32 = torch.float32
    batch = SceneBatch(
        sample_tokens=(frame.token,),
        scene_ids=torch.tensor([scene_id_from_token(scene_token)], dtype=torch.int64),
        timestamps_us=torch.tensor([int(frame.timestamp_us)], dtype=torch.int64),
        lidar2global=torch.as_tensor(global_from_lidar[index][None], dtype=torch.float64),
        reset=torch.tensor([index == 0]),
        ego_history_xy=tensor(history_xy, f32),
        ego_history_mask=tensor(history_mask, torch.bool),
        agent_xy=tensor(padded(agent_xy, (2,)), f32),
        agent_yaw=tensor(padded(agent_yaw, ()), f32),
        agent_size=tensor(padded(sizes, (3,)), f32),
        agent_velocity=tensor(padded(velocity, (2,)), f32),
        agent_velocity_mask=tensor(padded(velocity_mask, ()), torch.bool),
        agent_category=tensor(padded(categories, ()), torch.int64),
        agent_history_xy=tensor(padded(agent_history, (Hh, 2)), f32),
        agent_history_mask=tensor(padded(agent_history_mask, (Hh,)), torch.bool),
        agent_mask=tensor(agent_mask, torch.bool),
        map_points=tensor(map_points, f32),
        map_kind=tensor(map_kind, torch.int64),
        map_mask=tensor(map_mask, torch.bool),
    )
    batch.validate()
    return batch


def plan_from_frames(planner: CyclePlanner[Any], frames: Sequence[NavsimFrame],
                     map_polylines: Sequence[Array], map_kinds: Sequence[int],
                     data_cfg: DataConfig, scene_token: str,
                     rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M,
                     device: str | torch.device = "cpu") -> Array:
    """The planner's selected plan (T, 2) for the last frame, in its virtual lidar frame.

    The memory starts empty and is carried through every frame, oldest first, so the last
    cycle reads its real predecessors (what the planner saw online) whatever order NAVSIM asks
    for tokens in.

    Args:
        planner: an oracle planner behind the planning-cycle protocol
            (``stabledrive.models.protocol``; ``models.loading.load_planner``), in eval mode.
        frames: the history frames, oldest first (the last one is scored).
        map_polylines, map_kinds, data_cfg, scene_token, rear_axle_to_lidar_m: as
            :func:`scene_batch_from_frames`.
        device: where the planner runs.
    """
    if not frames:
        raise ValueError("plan_from_frames: no frames")
    from stabledrive.models.protocol import CycleInputs

    cfg = planner.model_config
    state = planner.initial_state(1, device=device)
    selected = None
    with torch.no_grad():
        for index, frame in enumerate(frames):
            batch = scene_batch_from_frames(frames, index, map_polylines, map_kinds, data_cfg,
                                            cfg.max_agents, cfg.max_polylines, scene_token,
                                            rear_axle_to_lidar_m).to(device)
            command = torch.zeros(1, cfg.num_commands, device=device)
            command[0, frame.command] = 1.0
            output, state = planner.step(CycleInputs(batch, command), state)
            selected = output.plan.selected
    assert selected is not None
    return selected[0].double().cpu().numpy()


def _require_navsim() -> None:
    """Import the NAVSIM devkit or fail with a message naming what to install."""
    try:
        import navsim  # noqa: F401
        import nuplan  # noqa: F401
    except ImportError as error:
        raise ImportError(f"{INSTALL_HINT} (import failed: {error})") from None


def frames_from_navsim(agent_input: Any, scene: Any) -> list[NavsimFrame]:
    """The history frames of a NAVSIM ``Scene`` (privileged: its annotations) as
    :class:`NavsimFrame`, oldest first; commands from ``agent_input``'s ego statuses."""
    count = len(agent_input.ego_statuses)
    frames = []
    for k in range(count):
        frame = scene.frames[k]
        annotations = frame.annotations
        frames.append(NavsimFrame(
            token=str(frame.token), timestamp_us=int(frame.timestamp),
            global_ego_pose=np.asarray(frame.ego_status.ego_pose, np.float64),
            boxes=np.asarray(annotations.boxes, np.float64).reshape(-1, 7),
            track_tokens=tuple(str(t) for t in annotations.track_tokens),
            names=tuple(str(n) for n in annotations.names),
            command=navsim_command(agent_input.ego_statuses[k].driving_command)))
    return frames


def lane_polylines_from_navsim(scene: Any, radius_m: float) -> tuple[list[Array], list[int]]:
    """Lane and lane-connector centerlines (global frame) within ``radius_m`` of the current
    ego pose, from the scene's nuPlan map."""
    from nuplan.common.actor_state.state_representation import Point2D
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer

    current = scene.frames[scene.scene_metadata.num_history_frames - 1]
    x, y = (float(v) for v in np.asarray(current.ego_status.ego_pose)[:2])
    layers = {SemanticMapLayer.LANE: POLYLINE_KINDS.index("lane"),
              SemanticMapLayer.LANE_CONNECTOR: POLYLINE_KINDS.index("lane_connector")}
    found = scene.map_api.get_proximal_map_objects(Point2D(x, y), radius_m, list(layers))
    lines, kinds = [], []
    for layer, kind in layers.items():
        for lane in found.get(layer, []):
            path = lane.baseline_path.discrete_path
            lines.append(np.asarray([[p.x, p.y] for p in path], np.float64))
            kinds.append(kind)
    return lines, kinds


@functools.cache
def _agent_class() -> type:
    _require_navsim()
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import SensorConfig, Trajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    class StableDriveAgent(AbstractAgent):
        """NAVSIM agent of a stabledrive checkpoint (oracle perception: ``requires_scene``).

        Args:
            checkpoint_path: a stabledrive checkpoint (loaded with ``weights_only=True``).
            rear_axle_to_lidar_m: where the virtual lidar sits ahead of the rear axle [m].
            map_radius_m: lanes queried around the ego (default: the checkpoint's data
                ``map_radius_m`` plus one chunk) [m].
            device: where the planner runs.
        """

        def __init__(self, checkpoint_path: str,
                     rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M,
                     map_radius_m: float | None = None, device: str = "cpu") -> None:
            sampling = TrajectorySampling(time_horizon=NAVSIM_NUM_POSES * NAVSIM_STEP_S,
                                          interval_length=NAVSIM_STEP_S)
            if "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters:
                # NAVSIM v2.x: AbstractAgent(trajectory_sampling, requires_scene=False)
                super().__init__(trajectory_sampling=sampling, requires_scene=True)
            else:  # NAVSIM v1.x: AbstractAgent(requires_scene=False)
                super().__init__(requires_scene=True)
            self._sampling = sampling
            self._checkpoint_path = checkpoint_path
            self._rear_axle_to_lidar_m = rear_axle_to_lidar_m
            self._map_radius_m = map_radius_m
            self._device = device
            self._planner: CyclePlanner[Any] | None = None
            self._data_cfg: DataConfig | None = None

        def name(self) -> str:
            return "stabledrive"

        def initialize(self) -> None:
            from stabledrive.config import Perception
            from stabledrive.models.loading import load_planner

            planner, cfg, _ = load_planner(self._checkpoint_path, map_location=self._device,
                                           perception=Perception.ORACLE)
            horizon_s = cfg.model.horizon_steps * cfg.data.step_s
            if horizon_s < NAVSIM_NUM_POSES * NAVSIM_STEP_S:
                raise ValueError(f"{self._checkpoint_path}: plans {horizon_s:g} s ahead; "
                                 f"NAVSIM needs {NAVSIM_NUM_POSES * NAVSIM_STEP_S:g} s")
            planner.model.to(self._device).eval()
            self._planner = planner
            self._data_cfg = cfg.data

        def get_sensor_config(self) -> Any:
            return SensorConfig.build_no_sensors()

        def compute_trajectory(self, agent_input: Any, scene: Any = None) -> Any:
            if scene is None:
                raise ValueError("StableDriveAgent needs the NAVSIM Scene (requires_scene=True):"
                                 " its planner reads agent boxes and lanes (oracle perception)")
            if self._planner is None:
                self.initialize()
            planner, data_cfg = self._planner, self._data_cfg
            assert planner is not None and data_cfg is not None
            radius = self._map_radius_m or data_cfg.map_radius_m + data_cfg.map_chunk_length_m
            frames = frames_from_navsim(agent_input, scene)
            lines, kinds = lane_polylines_from_navsim(scene, radius)
            plan = plan_from_frames(planner, frames, lines, kinds, data_cfg,
                                    str(scene.scene_metadata.scene_token),
                                    self._rear_axle_to_lidar_m, self._device)
            poses = lidar_plan_to_navsim(plan, self._rear_axle_to_lidar_m)
            return Trajectory(poses.astype(np.float32), self._sampling)

    return StableDriveAgent


def __getattr__(name: str) -> Any:
    if name == "StableDriveAgent":
        return _agent_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
