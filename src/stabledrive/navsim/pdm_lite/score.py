"""pdm-lite: an unofficial, local approximation of the NAVSIM v1 PDMS / v2 EPDMS structure.

Official NAVSIM scores come only from the NAVSIM devkit on OpenScene / nuPlan data (see
``docs/navsim.md``). This module re-creates the *structure* of the PDM score on our nuScenes
data so plans can be compared locally; its numbers are not NAVSIM numbers and every key it
writes says "lite".

Terms, each per plan (rules verified in autonomousvision/navsim,
``navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py`` and
``pdm_scorer_utils.py``; nuPlan's ``is_agent_ahead`` / ``is_agent_behind`` angles):

* **NC** no at-fault collision (multiplier {0, 0.5, 1}): at every 0.1 s sample the ego box
  against every agent box; a collision is the ego's fault when the other is stopped, or hit by
  the ego's front bumper, or hit laterally while the ego straddles lanes / leaves the drivable
  area; never when the ego is stopped or the other comes from behind (> 150 deg from the ego's
  heading). At fault: 0 for vehicles / pedestrians / cyclists, 0.5 for static objects. A track
  collided with without fault is ignored afterwards; tracks overlapping the ego at t = 0 too.
* **DAC** drivable-area compliance (multiplier {0, 1}): every footprint corner inside the
  drivable area at every sample; *unavailable* (NaN) without lane polygons.
* **DDC** driving-direction compliance (v2 multiplier {0, 0.5, 1}): the distance the box centre
  travels outside travel-direction lanes within any 1 s window: < 2 m -> 1, < 6 m -> 0.5, else 0.
* **EP** ego progress (weight 5): progress of the box centre along a path, divided by the best
  of {expert, plan} progress times its multipliers; 1 when that best is below 5 m (0 for a plan
  whose multipliers are 0). NAVSIM compares with the PDM-Closed planner along the route
  centerline; pdm-lite compares with the logged expert along the expert's path.
* **TTC** time to collision within bound (weight 5): the ego box pushed ahead at its speed by
  0, 0.3, 0.6, 0.9 s meets an agent ahead (< 30 deg), or one not behind while the ego straddles
  lanes / leaves the drivable area / is in an intersection -> 0. v1 checks samples 0 .. 4 s,
  v2 samples up to 4 s - 0.9 s, as NAVSIM.
* **C** comfort (v1, weight 2), **HC** history comfort (v2, weight 2: comfort over the ego's
  past and the plan), **EC** two-frame extended comfort (v2, weight 2: the plan against the
  previous cycle's plan; left out of the weights where there is none), see
  :mod:`stabledrive.navsim.pdm_lite.comfort`.
* **LK** lane keeping (v2, weight 2): 0 when the box centre stays more than 0.5 m from the
  travel-direction centerline for 2 s in a row (samples in intersections neither count nor
  break the run).
* not supported: traffic-light compliance (TLC; no traffic lights in the data).

v1 score = NC * DAC * (5 EP + 5 TTC + 2 C) / 12; v2 score = NC * DAC * DDC * (5 EP + 5 TTC +
2 LK + 2 HC + 2 EC) / 16, each v2 term first passed through NAVSIM's human filter (a term the
expert fails does not count against the plan); see
:mod:`stabledrive.navsim.pdm_lite.aggregate`. A score whose terms are unavailable is NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from stabledrive.geometry import box_corners, rotate_yaw, transform_points
from stabledrive.metrics.boxes import boxes_overlap
from stabledrive.navsim.pdm_lite.comfort import V1_FILTERS, V2_FILTERS, comfort_checks
from stabledrive.navsim.pdm_lite.map import LaneGeometry
from stabledrive.navsim.pdm_lite.scene import LiteAgents, footprint_centers
from stabledrive.navsim.tracking import NUSCENES_REAR_AXLE_TO_LIDAR_M, EgoStates, TrackingConfig

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PDMLiteConfig:
    """Settings of the pdm-lite score (NAVSIM's values where NAVSIM has one).

    Attributes:
        plan_step_s: nominal spacing of plan positions [s].
        keyframe_times: plan step h is reached at the real time of the keyframe h ahead (the
            6 s protocol's steps are nuScenes keyframes, 0.4-0.6 s apart), as are the ego's
            past positions and the agents' futures; False: a uniform ``plan_step_s`` grid.
        horizon_s: scored horizon (NAVSIM: 8 poses at 0.5 s = 4 s) [s].
        step_s: scoring sample spacing (NAVSIM: 0.1 s) [s].
        ego_length_m, ego_width_m: ego box (the 6 s protocol's nuScenes box) [m].
        lidar_to_center_m: box centre ahead of the lidar origin (the 6 s protocol's shift) [m].
        rear_axle_to_lidar_m: lidar ahead of the rear axle (nuScenes LIDAR_TOP) [m].
        track: score what a kinematic bicycle following the plan does, not the plan itself.
        tracking: bicycle and controller settings when ``track``.
        min_moving_speed_mps: ego headings are held below this speed [m/s].
        connector_half_width_m: half width of buffered lane connectors [m].
        use_road_boundaries: add the region inside the road-boundary rings to the drivable
            area (see :mod:`stabledrive.navsim.pdm_lite.map`).
        min_agent_lidar_points: agents with fewer lidar points now are left out.
        stopped_speed_mps: ego / track "stopped" for collision classes (nuPlan) [m/s].
        ttc_stopped_speed_mps: the ego skips TTC below this speed (NAVSIM) [m/s].
        ttc_projections_s: look-ahead times of TTC [s].
        ahead_angle_deg, behind_angle_deg: nuPlan's agent-ahead / agent-behind angles [deg].
        static_collision_score: NC of an at-fault collision with a static object.
        progress_distance_threshold_m: EP is 1 when the best progress is below this [m].
        driving_direction_window_s, driving_direction_compliance_m,
        driving_direction_violation_m: DDC window and thresholds [s, m, m].
        lane_keeping_deviation_m, lane_keeping_window_s: LK threshold and duration [m, s].
        extended_comfort_max_gap_s: consecutive cycles further apart have no EC [s].
        human_penalty_filter: v2 terms the expert fails do not count against the plan.
        weights_v1: EP, TTC, C weights; weights_v2: EP, TTC, LK, HC, EC weights.
    """

    plan_step_s: float = 0.5
    keyframe_times: bool = True
    horizon_s: float = 4.0
    step_s: float = 0.1
    ego_length_m: float = 4.084
    ego_width_m: float = 1.85
    lidar_to_center_m: float = 0.5
    rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M
    track: bool = False
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    min_moving_speed_mps: float = 0.2
    connector_half_width_m: float = 1.75
    use_road_boundaries: bool = True
    min_agent_lidar_points: int = 0
    stopped_speed_mps: float = 5e-2
    ttc_stopped_speed_mps: float = 5e-3
    ttc_projections_s: tuple[float, ...] = (0.0, 0.3, 0.6, 0.9)
    ahead_angle_deg: float = 30.0
    behind_angle_deg: float = 150.0
    static_collision_score: float = 0.5
    progress_distance_threshold_m: float = 5.0
    driving_direction_window_s: float = 1.0
    driving_direction_compliance_m: float = 2.0
    driving_direction_violation_m: float = 6.0
    lane_keeping_deviation_m: float = 0.5
    lane_keeping_window_s: float = 2.0
    extended_comfort_max_gap_s: float = 0.55
    human_penalty_filter: bool = True
    weights_v1: tuple[float, float, float] = (5.0, 5.0, 2.0)
    weights_v2: tuple[float, float, float, float, float] = (5.0, 5.0, 2.0, 2.0, 2.0)

    def __post_init__(self) -> None:
        ratio = self.plan_step_s / self.step_s
        if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
            raise ValueError(f"PDMLiteConfig: plan_step_s ({self.plan_step_s}) must be a "
                             f"multiple of step_s ({self.step_s})")
        if self.horizon_s <= 0 or self.ego_length_m <= 0 or self.ego_width_m <= 0:
            raise ValueError("PDMLiteConfig: horizon_s, ego_length_m and ego_width_m must be "
                             "positive")

    @property
    def num_steps(self) -> int:
        """Scored samples 0 .. horizon (41 for 4 s at 0.1 s)."""
        return int(round(self.horizon_s / self.step_s)) + 1

    @property
    def plan_steps(self) -> int:
        """Plan positions the horizon needs (8 for 4 s at 0.5 s)."""
        return int(round(self.horizon_s / self.plan_step_s))

    @property
    def rear_axle_to_center_m(self) -> float:
        return self.rear_axle_to_lidar_m + self.lidar_to_center_m


@dataclass(frozen=True)
class LiteTerms:
    """The per-plan terms before aggregation (NaN: unavailable).

    Attributes:
        no_at_fault_collision: NC.
        drivable_area_compliance: DAC.
        driving_direction_compliance: DDC.
        progress_m: raw progress along the progress path [m] (EP before normalisation).
        time_to_collision_v1, time_to_collision_v2: TTC over v1's and v2's samples.
        lane_keeping: LK.
        comfort: C (v1 filters, the plan's 4 s).
        history_comfort: HC (v2 filters, the ego's past and the plan).
    """

    no_at_fault_collision: float
    drivable_area_compliance: float
    driving_direction_compliance: float
    progress_m: float
    time_to_collision_v1: float
    time_to_collision_v2: float
    lane_keeping: float
    comfort: float
    history_comfort: float


def _relative_angle(origin: Array, heading: float, target: Array) -> Array:
    """Angle (...,) between the heading and the direction from ``origin`` (2,) to targets."""
    delta = np.asarray(target) - origin
    angle = np.arctan2(delta[..., 1], delta[..., 0]) - heading
    return np.abs(np.angle(np.exp(1j * angle)))


@dataclass(frozen=True)
class _EgoGeometry:
    corners: Array  # (S, 4, 2) current lidar frame
    centers: Array  # (S, 2)
    non_drivable: NDArray[np.bool_]  # (S,)
    multiple_lanes: NDArray[np.bool_]
    in_intersection: NDArray[np.bool_]


def _ego_geometry(states: EgoStates, lanes: LaneGeometry | None,
                  global_from_current: Array, cfg: PDMLiteConfig) -> _EgoGeometry:
    centers = footprint_centers(states, cfg.rear_axle_to_center_m)
    corners = box_corners(centers, cfg.ego_length_m, cfg.ego_width_m, states.heading)
    S = states.num_steps
    if lanes is None:
        none = np.zeros(S, dtype=bool)
        return _EgoGeometry(corners, centers, none, none, none)
    corners_global = transform_points(global_from_current, corners.reshape(-1, 2))
    rear_global = transform_points(global_from_current, states.xy)
    non_drivable = ~lanes.in_drivable(corners_global).reshape(S, 4).all(axis=-1)
    return _EgoGeometry(corners, centers, non_drivable,
                        lanes.in_multiple_lanes(corners_global.reshape(S, 4, 2)),
                        lanes.in_intersection(rear_global))


def _boxes_touch(xy_a: Array, radius_a: Array | float, corners_a: Array, xy_b: Array,
                 radius_b: Array | float, corners_b: Array) -> NDArray[np.bool_]:
    """Whether broadcast pairs of boxes overlap or touch (shapely's ``intersects``).

    Args:
        xy_a, xy_b: (..., 2) box centres [m]; radius_a, radius_b: (...) half diagonals [m];
        corners_a, corners_b: (..., 4, 2) their corners [m]; leading shapes broadcast.

    Returns:
        (...) bool. The separating-axis test runs only on pairs whose bounding circles meet.
    """
    gap = np.linalg.norm(xy_a - xy_b, axis=-1) - radius_a - radius_b
    candidate = gap <= 1e-6  # (...,) a margin far above the rounding of the radii
    out = np.zeros(candidate.shape, dtype=bool)
    if candidate.any():
        shape = candidate.shape + (4, 2)
        out[candidate] = boxes_overlap(np.broadcast_to(corners_a, shape)[candidate],
                                       np.broadcast_to(corners_b, shape)[candidate])
    return out


def _half_diagonal(cfg: PDMLiteConfig) -> float:
    return 0.5 * float(np.hypot(cfg.ego_length_m, cfg.ego_width_m))


@dataclass(frozen=True)
class _AgentBoxes:
    """The agents' boxes at the scoring samples (A agents, S samples), current lidar frame.

    Attributes:
        corners: (A, S, 4, 2) float64 [m].
        radius: (A,) float64 half diagonals (bounding-circle radii) [m].
    """

    corners: Array
    radius: Array

    @staticmethod
    def of(agents: LiteAgents) -> _AgentBoxes:
        return _AgentBoxes(agents.corners(), 0.5 * np.hypot(agents.length, agents.width))


def _no_at_fault_collision(states: EgoStates, geometry: _EgoGeometry, agents: LiteAgents,
                           boxes: _AgentBoxes, initially_overlapping: set[int],
                           cfg: PDMLiteConfig) -> float:
    import shapely

    S = states.num_steps
    hits = _boxes_touch(geometry.centers[None], _half_diagonal(cfg), geometry.corners[None],
                        agents.xy[:, :S], boxes.radius[:, None], boxes.corners[:, :S]) \
        & agents.valid[:, :S]  # (A, S)
    score = 1.0
    ignored = set(initially_overlapping)
    speed = states.speed
    for t, a in zip(*np.nonzero(hits.T)):  # time-major, as NAVSIM
        if a in ignored:
            continue
        if speed[t] <= cfg.stopped_speed_mps:
            at_fault = False  # the ego stood still
        elif agents.speed[a, t] <= cfg.stopped_speed_mps:
            at_fault = True  # the ego ran into a stopped track
        elif _relative_angle(states.xy[t], states.heading[t], agents.xy[a, t]) \
                > np.deg2rad(cfg.behind_angle_deg):
            at_fault = False  # hit from behind
        elif shapely.intersects(shapely.LineString(geometry.corners[t, [0, 3]]),
                                shapely.polygons(boxes.corners[a, t])):
            at_fault = True  # front bumper
        else:  # lateral: the ego's fault only while straddling lanes or off the road
            at_fault = bool(geometry.multiple_lanes[t] or geometry.non_drivable[t])
        if at_fault:
            score = min(score, 0.0 if agents.is_agent[a] else cfg.static_collision_score)
        else:
            ignored.add(a)
    return score


def _first_time_to_collision_failure(states: EgoStates, geometry: _EgoGeometry,
                                     agents: LiteAgents, boxes: _AgentBoxes,
                                     initially_overlapping: set[int], last_step: int,
                                     cfg: PDMLiteConfig) -> int | None:
    """The first sample <= ``last_step`` at which TTC fails, None if it never does.

    Samples are visited in time order, projections in order, agents by index (NAVSIM's order),
    so TTC up to any earlier last sample fails iff this sample is at most that one.
    """
    offsets = np.asarray([int(round(p / cfg.step_s)) for p in cfg.ttc_projections_s])
    available = boxes.corners.shape[1]
    if last_step + offsets.max() >= available:
        raise ValueError(f"time to collision: agents known for {available} samples, TTC needs "
                         f"{last_step + offsets.max() + 1}")
    T = last_step + 1
    speed = states.speed[:T]
    push = np.stack([np.cos(states.heading[:T]), np.sin(states.heading[:T])], -1) \
        * speed[:, None]  # (T, 2) [m/s]
    projections = np.asarray(cfg.ttc_projections_s)
    shift = projections[None, :, None] * push[:, None]  # (T, P, 2) [m]
    ego_xy = geometry.centers[:T, None] + shift
    ego = geometry.corners[:T, None] + shift[:, :, None]  # (T, P, 4, 2)
    steps = np.arange(T)[:, None] + offsets[None, :]  # (T, P): agent sample of each check
    hits = _boxes_touch(ego_xy[None], _half_diagonal(cfg), ego[None], agents.xy[:, steps],
                        boxes.radius[:, None, None], boxes.corners[:, steps]) \
        & agents.valid[:, steps]
    hits &= (speed >= cfg.ttc_stopped_speed_mps)[None, :, None]  # (A, T, P)
    ignored = set(initially_overlapping)
    ahead, behind = np.deg2rad(cfg.ahead_angle_deg), np.deg2rad(cfg.behind_angle_deg)
    for t in np.nonzero(hits.any(axis=(0, 2)))[0]:
        exposed = geometry.multiple_lanes[t] or geometry.non_drivable[t] \
            or geometry.in_intersection[t]
        for p in range(len(offsets)):
            for a in np.nonzero(hits[:, t, p])[0]:
                if a in ignored:
                    continue
                angle = _relative_angle(states.xy[t], states.heading[t], agents.xy[a, steps[t, p]])
                if angle < ahead or (exposed and angle <= behind):
                    return int(t)
                ignored.add(a)
    return None


def _driving_direction(states: EgoStates, geometry: _EgoGeometry, lanes: LaneGeometry,
                       global_from_current: Array, cfg: PDMLiteConfig
                       ) -> tuple[float, Array, NDArray[np.bool_]]:
    """DDC, the centre's deviation from the travel-direction centerline, and the intersection
    flags of the centre (for LK)."""
    centers_global = transform_points(global_from_current, geometry.centers)
    heading_global = rotate_yaw(global_from_current, states.heading)
    agrees, deviation = lanes.direction_deviation(centers_global, heading_global)
    with_traffic = agrees & lanes.in_drivable(centers_global)
    travel = np.zeros(states.num_steps)
    travel[1:] = np.linalg.norm(np.diff(geometry.centers, axis=0), axis=-1)
    travel[with_traffic] = 0.0
    window = int(round(cfg.driving_direction_window_s / cfg.step_s))
    cumulative = np.concatenate([[0.0], np.cumsum(travel)])
    worst = max(cumulative[t + 1] - cumulative[max(0, t - window)]
                for t in range(states.num_steps))
    if worst < cfg.driving_direction_compliance_m:
        ddc = 1.0
    elif worst < cfg.driving_direction_violation_m:
        ddc = 0.5
    else:
        ddc = 0.0
    return ddc, deviation, lanes.in_intersection(centers_global)


def _lane_keeping(deviation: Array, in_intersection: NDArray[np.bool_],
                  cfg: PDMLiteConfig) -> float:
    required = int(np.ceil(cfg.lane_keeping_window_s / cfg.step_s - 1e-9))
    run = 0
    for value, skipped in zip(deviation, in_intersection):
        if skipped:
            continue  # intersections neither count nor break the run (NAVSIM)
        run = run + 1 if value > cfg.lane_keeping_deviation_m else 0
        if run >= required:
            return 0.0
    return 1.0


def score_trajectory(states: EgoStates, history_samples: int, agents: LiteAgents,
                     lanes: LaneGeometry | None, global_from_current: Array,
                     progress_line: Array, cfg: PDMLiteConfig) -> LiteTerms:
    """All pdm-lite terms of one ego trajectory.

    Args:
        states: rear-axle states from ``history_samples`` before now to the horizon, every
            ``cfg.step_s`` (:func:`~stabledrive.navsim.pdm_lite.scene.ego_states_from_plan`).
        history_samples: samples before t = 0 in ``states``.
        agents: the agents, sample 0 = now, at least ``num_steps`` + the TTC look-ahead.
        lanes: the scene's lane geometry (global frame), or None (map terms unavailable).
        global_from_current: (4, 4) pose of the current lidar frame.
        progress_line: (M, 2) polyline progress is measured along (current lidar frame).
        cfg: settings.
    """
    import shapely

    future = states.slice_steps(history_samples)
    if future.num_steps != cfg.num_steps:
        raise ValueError(f"score_trajectory: expected {cfg.num_steps} future samples, got "
                         f"{future.num_steps}")
    geometry = _ego_geometry(future, lanes, global_from_current, cfg)
    boxes = _AgentBoxes.of(agents)
    overlapping_now = _boxes_touch(geometry.centers[0], _half_diagonal(cfg), geometry.corners[0],
                                   agents.xy[:, 0], boxes.radius, boxes.corners[:, 0]) \
        & agents.valid[:, 0]
    initially = set(np.nonzero(overlapping_now)[0].tolist())
    nc = _no_at_fault_collision(future, geometry, agents, boxes, initially, cfg)
    # One pass serves both versions: v2 checks a prefix of v1's samples in the same order.
    v2_last = cfg.num_steps - 1 - int(round(max(cfg.ttc_projections_s) / cfg.step_s))
    failure = _first_time_to_collision_failure(future, geometry, agents, boxes, initially,
                                               cfg.num_steps - 1, cfg)
    ttc_v1 = 1.0 if failure is None else 0.0
    ttc_v2 = 1.0 if failure is None or failure > v2_last else 0.0
    if lanes is None:
        dac = ddc = lk = float("nan")
    else:
        dac = 0.0 if geometry.non_drivable.any() else 1.0
        ddc, deviation, centre_in_intersection = _driving_direction(
            future, geometry, lanes, global_from_current, cfg)
        lk = _lane_keeping(deviation, centre_in_intersection, cfg)
    line = shapely.LineString(progress_line)
    start, end = shapely.line_locate_point(line, shapely.points(geometry.centers[[0, -1]]))
    comfort = float(comfort_checks(future, V1_FILTERS).all())
    history_comfort = float(comfort_checks(states, V2_FILTERS).all())
    return LiteTerms(nc, dac, ddc, max(float(end - start), 0.0), ttc_v1, ttc_v2, lk, comfort,
                     history_comfort)
