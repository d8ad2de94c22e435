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

from collections.abc import Callable, Sequence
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


def _relative_angle(origin: Array, heading: Array | float, target: Array) -> Array:
    """Angle (...,) between the heading and the direction from ``origin`` (..., 2) to targets."""
    delta = np.asarray(target) - origin
    angle = np.arctan2(delta[..., 1], delta[..., 0]) - heading
    return np.abs(np.angle(np.exp(1j * angle)))


@dataclass(frozen=True)
class _EgoGeometry:
    """The ego boxes of B trajectories at S samples and their map flags.

    Attributes:
        corners: (B, S, 4, 2) current lidar frame [m].
        centers: (B, S, 2) box centres, current lidar frame [m].
        non_drivable, multiple_lanes, in_intersection: (B, S) bool.
    """

    corners: Array
    centers: Array
    non_drivable: NDArray[np.bool_]
    multiple_lanes: NDArray[np.bool_]
    in_intersection: NDArray[np.bool_]


def _ego_geometry(states: EgoStates, lanes: LaneGeometry | None, global_from_current: Array,
                  cfg: PDMLiteConfig) -> _EgoGeometry:
    """Boxes and map flags of (B, S) states; ``global_from_current`` (B, 4, 4)."""
    centers = footprint_centers(states, cfg.rear_axle_to_center_m)
    corners = box_corners(centers, cfg.ego_length_m, cfg.ego_width_m, states.heading)
    B, S = states.heading.shape
    if lanes is None:
        none = np.zeros((B, S), dtype=bool)
        return _EgoGeometry(corners, centers, none, none, none)
    # One map query per flag for every trajectory of the scene (the map is the scene's).
    corners_global = transform_points(global_from_current, corners.reshape(B, S * 4, 2))
    rear_global = transform_points(global_from_current, states.xy)
    drivable, multiple_lanes = lanes.footprint_flags(corners_global.reshape(B * S, 4, 2))
    return _EgoGeometry(corners, centers, ~drivable.reshape(B, S), multiple_lanes.reshape(B, S),
                        lanes.in_intersection(rear_global))


def _take(array: NDArray, *index: NDArray[np.int64]) -> NDArray:
    """``array[index]`` for integer arrays indexing its leading axes (broadcast together), as
    one ``np.take`` of rows of the flattened leading axes: the same values, many times faster
    than numpy's fancy indexing when the rows are short."""
    flat = np.ravel_multi_index(index, array.shape[:len(index)])
    return np.take(array.reshape((-1,) + array.shape[len(index):]), flat, axis=0)


def _half_diagonal(cfg: PDMLiteConfig) -> float:
    return 0.5 * float(np.hypot(cfg.ego_length_m, cfg.ego_width_m))


@dataclass(frozen=True)
class _SceneAgents:
    """The agents of every sample of a batch, concatenated (A agents, S samples), and the
    (trajectory, agent of its sample) pairs the collision checks run over (Q pairs).

    Attributes:
        agents: the concatenated agents.
        radius: (A,) half diagonals (bounding-circle radii) [m].
        pair_trajectory, pair_agent: (Q,) int, trajectory-major, agents in index order.
    """

    agents: LiteAgents
    radius: Array
    pair_trajectory: NDArray[np.int64]
    pair_agent: NDArray[np.int64]

    @staticmethod
    def of(agents: Sequence[LiteAgents], sample_of: NDArray[np.int64]) -> _SceneAgents:
        fields = ("xy", "heading", "speed", "valid", "length", "width", "is_agent")
        joined = LiteAgents(*(np.concatenate([getattr(a, f) for a in agents]) for f in fields))
        counts = np.asarray([a.num_agents for a in agents], np.int64)
        offset = np.concatenate([[0], np.cumsum(counts)])
        per_trajectory = counts[sample_of]
        pair_trajectory = np.repeat(np.arange(len(sample_of)), per_trajectory)
        first_pair = np.concatenate([[0], np.cumsum(per_trajectory)])
        pair_agent = (np.arange(len(pair_trajectory)) - first_pair[pair_trajectory]
                      + offset[sample_of][pair_trajectory])
        return _SceneAgents(joined, 0.5 * np.hypot(joined.length, joined.width),
                            pair_trajectory, pair_agent)

    def corners(self, agent: NDArray[np.int64], step: NDArray[np.int64]) -> Array:
        """(K, 4, 2) boxes of agents (K,) at samples (K,) (made only where needed)."""
        a = self.agents
        return box_corners(_take(a.xy, agent, step), a.length[agent], a.width[agent],
                           _take(a.heading, agent, step))


def _contacts(ego_xy: Array, ego_corners: Callable[[tuple[NDArray[np.int64], ...]], Array],
              agent_xy: Array, agent_corners: Callable[[tuple[NDArray[np.int64], ...]], Array],
              agent_radius: Array, cfg: PDMLiteConfig) -> NDArray[np.bool_]:
    """Whether pairs of ego and agent boxes overlap or touch (shapely's ``intersects``).

    Args:
        ego_xy, agent_xy: (Q, *X, 2) box centres [m].
        ego_corners, agent_corners: the (K, 4, 2) corners of the boxes at K index tuples
            (q, *x) (so only the candidates' corners are made).
        agent_radius: (Q,) half diagonals [m].

    Returns:
        (Q, *X) bool. The separating-axis test runs only on pairs whose bounding circles meet.
    """
    extra = (1,) * (ego_xy.ndim - 2)
    dx, dy = ego_xy[..., 0] - agent_xy[..., 0], ego_xy[..., 1] - agent_xy[..., 1]
    # Centres at most both radii + 1e-6 m apart (compared squared): a margin far above the
    # rounding of the radii, and far below the gap of boxes the test would call touching.
    reach = _half_diagonal(cfg) + agent_radius.reshape((-1,) + extra) + 1e-6
    candidate = dx * dx + dy * dy <= reach * reach
    out = np.zeros(candidate.shape, dtype=bool)
    where = np.nonzero(candidate)
    if len(where[0]):
        out[where] = boxes_overlap(ego_corners(where), agent_corners(where))
    return out


def _no_at_fault_collision(xy: Array, heading: Array, speed: Array, corners: Array,
                           multiple_lanes: NDArray[np.bool_], non_drivable: NDArray[np.bool_],
                           hits: NDArray[np.bool_], agent_ids: NDArray[np.int64],
                           scene: _SceneAgents, cfg: PDMLiteConfig) -> float:
    """NC of one trajectory (rear-axle ``xy`` (S, 2), ``heading``, ``speed`` (S,), box
    ``corners`` (S, 4, 2), map flags (S,)) from its contacts ``hits`` (R, S) with the agents
    ``agent_ids`` (R,) of ``scene`` (in index order)."""
    import shapely

    agents = scene.agents
    score = 1.0
    ignored = set(np.nonzero(hits[:, 0])[0].tolist())  # overlapping the ego already now
    for t, row in zip(*np.nonzero(hits.T)):  # time-major, as NAVSIM
        if row in ignored:
            continue
        a = agent_ids[row]
        if speed[t] <= cfg.stopped_speed_mps:
            at_fault = False  # the ego stood still
        elif agents.speed[a, t] <= cfg.stopped_speed_mps:
            at_fault = True  # the ego ran into a stopped track
        elif _relative_angle(xy[t], heading[t], agents.xy[a, t]) \
                > np.deg2rad(cfg.behind_angle_deg):
            at_fault = False  # hit from behind
        elif shapely.intersects(shapely.LineString(corners[t, [0, 3]]),
                                shapely.polygons(scene.corners(np.array([a]),
                                                               np.array([t]))[0])):
            at_fault = True  # front bumper
        else:  # lateral: the ego's fault only while straddling lanes or off the road
            at_fault = bool(multiple_lanes[t] or non_drivable[t])
        if at_fault:
            score = min(score, 0.0 if agents.is_agent[a] else cfg.static_collision_score)
        else:
            ignored.add(row)
    return score


def _collisions(states: EgoStates, geometry: _EgoGeometry, scene: _SceneAgents,
                cfg: PDMLiteConfig) -> tuple[Array, list[int | None]]:
    """NC (B,) and the first TTC failure of each of the (B, S) trajectories (see
    :func:`_first_failure`), every (trajectory, agent) pair checked in one pass."""
    S = cfg.num_steps
    agents = scene.agents
    if agents.xy.shape[1] < S:
        raise ValueError(f"collisions: agents known for {agents.xy.shape[1]} samples, "
                         f"NC needs {S}")
    ego_xy, ego, steps = _ttc_boxes(states, geometry, agents.xy.shape[1], S - 1, cfg)
    B = len(states.heading)
    # Pairs whose bounding boxes over the whole horizon (ego: every box centre, pushed ahead
    # or not; agent: every sample) stay apart by more than both radii never touch.
    pt, pa = scene.pair_trajectory, scene.pair_agent
    ego_all = np.concatenate([geometry.centers, ego_xy.reshape(B, -1, 2)], axis=1)
    # np.nanmin / np.nanmax over the samples (fmin / fmax skip NaN), reduced over the leading
    # axis of a (samples, A, 2) copy: row by row, not along a strided middle axis.
    by_sample = np.ascontiguousarray(agents.xy.transpose(1, 0, 2))
    agent_low, agent_high = np.fmin.reduce(by_sample), np.fmax.reduce(by_sample)
    reach = (_half_diagonal(cfg) + scene.radius[pa] + 1e-3)[:, None]
    near = ((agent_low[pa] - reach <= ego_all.max(axis=1)[pt])
            & (ego_all.min(axis=1)[pt] <= agent_high[pa] + reach)).all(axis=1)
    pt, pa = pt[near], pa[near]
    agent_xy, agent_valid = _take(agents.xy, pa), _take(agents.valid, pa)
    hits = _contacts(_take(geometry.centers, pt), lambda w: _take(geometry.corners, pt[w[0]], w[1]),
                     agent_xy[:, :S], lambda w: scene.corners(pa[w[0]], w[1]),
                     scene.radius[pa], cfg) & agent_valid[:, :S]  # (Q', S)
    ttc_hits = _contacts(_take(ego_xy, pt), lambda w: _take(ego, pt[w[0]], w[1], w[2]),
                         np.take(agent_xy, steps, axis=1),
                         lambda w: scene.corners(pa[w[0]], steps[w[1], w[2]]),
                         scene.radius[pa], cfg) & np.take(agent_valid, steps, axis=1)
    ttc_hits &= _take(states.speed[:, :S] >= cfg.ttc_stopped_speed_mps, pt)[:, :, None]
    speed = states.speed
    bounds = np.searchsorted(pt, np.arange(B + 1))  # the pairs of b: bounds[b]:bounds[b + 1]
    nc = np.empty(B)
    failures: list[int | None] = []
    ahead, behind = np.deg2rad(cfg.ahead_angle_deg), np.deg2rad(cfg.behind_angle_deg)
    for b in range(B):
        mine = slice(bounds[b], bounds[b + 1])
        nc[b] = _no_at_fault_collision(states.xy[b], states.heading[b], speed[b],
                                       geometry.corners[b], geometry.multiple_lanes[b],
                                       geometry.non_drivable[b], hits[mine], pa[mine], scene,
                                       cfg)
        exposed = geometry.multiple_lanes[b] | geometry.non_drivable[b] \
            | geometry.in_intersection[b]
        failures.append(_first_failure(states.xy[b], states.heading[b], exposed, ttc_hits[mine],
                                       set(np.nonzero(hits[mine, 0])[0].tolist()), agents,
                                       pa[mine], steps, ahead, behind))
    return nc, failures


def _ttc_boxes(states: EgoStates, geometry: _EgoGeometry, available: int, last_step: int,
               cfg: PDMLiteConfig) -> tuple[Array, Array, NDArray[np.int64]]:
    """The ego boxes pushed ahead at their speed by each TTC projection at samples
    0 .. ``last_step``: centres (B, T, P, 2), corners (B, T, P, 4, 2) [m], and the agent
    sample (T, P) each check uses (agents known for ``available`` samples)."""
    offsets = np.asarray([int(round(p / cfg.step_s)) for p in cfg.ttc_projections_s])
    if last_step + offsets.max() >= available:
        raise ValueError(f"time to collision: agents known for {available} samples, TTC needs "
                         f"{last_step + offsets.max() + 1}")
    T = last_step + 1
    speed = states.speed[:, :T]  # (B, T)
    push = np.stack([np.cos(states.heading[:, :T]), np.sin(states.heading[:, :T])], -1) \
        * speed[..., None]  # (B, T, 2) [m/s]
    projections = np.asarray(cfg.ttc_projections_s)
    shift = projections[None, None, :, None] * push[:, :, None]  # (B, T, P, 2) [m]
    steps = np.arange(T)[:, None] + offsets[None, :]
    return (geometry.centers[:, :T, None] + shift,
            geometry.corners[:, :T, None] + shift[..., None, :], steps)


def _first_failure(xy: Array, heading: Array, exposed: NDArray[np.bool_],
                   hits: NDArray[np.bool_], ignored: set[int], agents: LiteAgents,
                   agent_ids: NDArray[np.int64], steps: NDArray[np.int64], ahead: float,
                   behind: float) -> int | None:
    """The first sample at which TTC fails for one trajectory (contacts ``hits`` (R, T, P)
    with the agents ``agent_ids`` (R,), in index order; ``ignored``: rows of agents that
    overlap the ego now; ``exposed`` (S,): straddling lanes, off the road or in an
    intersection), None if it never does.

    Samples are visited in time order, projections in order, agents by index (NAVSIM's order),
    so TTC up to any earlier last sample fails iff this sample is at most that one.
    """
    for t in np.nonzero(hits.any(axis=(0, 2)))[0]:
        for p in range(steps.shape[1]):
            for row in np.nonzero(hits[:, t, p])[0]:
                if row in ignored:
                    continue
                angle = _relative_angle(xy[t], heading[t], agents.xy[agent_ids[row], steps[t, p]])
                if angle < ahead or (exposed[t] and angle <= behind):
                    return int(t)
                ignored.add(row)
    return None


def _driving_direction(states: EgoStates, geometry: _EgoGeometry, lanes: LaneGeometry,
                       global_from_current: Array, cfg: PDMLiteConfig
                       ) -> tuple[Array, Array, NDArray[np.bool_]]:
    """DDC (B,), the centre's deviation from the travel-direction centerline (B, S), and the
    intersection flags of the centre (B, S, for LK) of (B, S) states."""
    B, S = states.heading.shape
    centers_global = transform_points(global_from_current, geometry.centers).reshape(-1, 2)
    heading_global = rotate_yaw(global_from_current[:, None], states.heading).reshape(-1)
    agrees, deviation = lanes.direction_deviation(centers_global, heading_global)
    drivable, in_intersection = lanes.drivable_and_intersection(centers_global)
    with_traffic = (agrees & drivable).reshape(B, S)
    travel = np.zeros((B, S))
    travel[:, 1:] = np.linalg.norm(np.diff(geometry.centers, axis=1), axis=-1)
    travel[with_traffic] = 0.0
    window = int(round(cfg.driving_direction_window_s / cfg.step_s))
    cumulative = np.concatenate([np.zeros((B, 1)), np.cumsum(travel, axis=1)], axis=1)
    t = np.arange(S)
    worst = (cumulative[:, t + 1] - cumulative[:, np.maximum(0, t - window)]).max(axis=1)
    ddc = np.where(worst < cfg.driving_direction_compliance_m, 1.0,
                   np.where(worst < cfg.driving_direction_violation_m, 0.5, 0.0))
    return ddc, deviation.reshape(B, S), in_intersection.reshape(B, S)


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


def _stack(states: Sequence[EgoStates]) -> EgoStates:
    """(B, S) states of B equally long (S,) ones."""
    return EgoStates(np.stack([s.xy for s in states]), np.stack([s.heading for s in states]),
                     np.stack([s.velocity for s in states]),
                     np.stack([s.acceleration for s in states]), states[0].step_s)


def _history_comfort(states: Sequence[EgoStates]) -> Array:
    """HC (B,) of trajectories of any lengths, filtered in groups of equal length."""
    out = np.empty(len(states))
    lengths = np.asarray([s.num_steps for s in states])
    for length in np.unique(lengths):
        rows = np.nonzero(lengths == length)[0]
        out[rows] = comfort_checks(_stack([states[r] for r in rows]), V2_FILTERS).all(axis=-1)
    return out


def score_trajectories(states: Sequence[EgoStates], history_samples: Sequence[int],
                       sample_of: NDArray[np.int64], agents: Sequence[LiteAgents],
                       lanes: LaneGeometry | None, global_from_current: Array,
                       progress_lines: Sequence[Array], cfg: PDMLiteConfig) -> list[LiteTerms]:
    """All pdm-lite terms of B ego trajectories on N samples of one scene (one map).

    Map queries, box geometry, comfort filters and progress run once over all B trajectories;
    collisions once per sample over its trajectories (they share the agents).

    Args:
        states: per trajectory, rear-axle states from ``history_samples`` before now to the
            horizon, every ``cfg.step_s`` (:func:`~stabledrive.navsim.pdm_lite.scene.
            ego_states_from_plan`).
        history_samples: (B,) samples before t = 0 in each of ``states``.
        sample_of: (B,) int, the sample (index into the per-sample arguments) of each.
        agents: per sample, the agents, sample 0 = now, at least ``num_steps`` + the TTC
            look-ahead.
        lanes: the scene's lane geometry (global frame), or None (map terms unavailable).
        global_from_current: (N, 4, 4) pose of each sample's current lidar frame.
        progress_lines: per sample, the (M, 2) polyline progress is measured along (its
            current lidar frame).
        cfg: settings.

    Returns:
        B terms, in the order of ``states``.
    """
    import shapely

    sample_of = np.asarray(sample_of, np.int64)
    futures = [s.slice_steps(h) for s, h in zip(states, history_samples)]
    for future in futures:
        if future.num_steps != cfg.num_steps:
            raise ValueError(f"score_trajectory: expected {cfg.num_steps} future samples, got "
                             f"{future.num_steps}")
    future = _stack(futures)  # (B, S)
    poses = np.asarray(global_from_current, np.float64)[sample_of]  # (B, 4, 4)
    geometry = _ego_geometry(future, lanes, poses, cfg)
    B = future.heading.shape[0]
    # One pass serves both TTC versions: v2 checks a prefix of v1's samples in the same order.
    v2_last = cfg.num_steps - 1 - int(round(max(cfg.ttc_projections_s) / cfg.step_s))
    nc, failures = _collisions(future, geometry, _SceneAgents.of(agents, sample_of), cfg)
    ttc_v1 = np.asarray([1.0 if f is None else 0.0 for f in failures])
    ttc_v2 = np.asarray([1.0 if f is None or f > v2_last else 0.0 for f in failures])
    if lanes is None:
        dac = ddc = lk = np.full(B, np.nan)
    else:
        dac = np.where(geometry.non_drivable.any(axis=1), 0.0, 1.0)
        ddc, deviation, centre_in_intersection = _driving_direction(future, geometry, lanes,
                                                                    poses, cfg)
        lk = np.asarray([_lane_keeping(deviation[b], centre_in_intersection[b], cfg)
                         for b in range(B)])
    lines = np.asarray([shapely.LineString(np.asarray(line, np.float64))
                        for line in progress_lines], dtype=object)
    start, end = shapely.line_locate_point(lines[sample_of][:, None],
                                           shapely.points(geometry.centers[:, [0, -1]])).T
    progress = np.maximum(end - start, 0.0)
    comfort = comfort_checks(future, V1_FILTERS).all(axis=-1)
    history_comfort = _history_comfort(states)
    return [LiteTerms(float(nc[b]), float(dac[b]), float(ddc[b]), float(progress[b]),
                      float(ttc_v1[b]), float(ttc_v2[b]), float(lk[b]), float(comfort[b]),
                      float(history_comfort[b])) for b in range(B)]


def score_trajectory(states: EgoStates, history_samples: int, agents: LiteAgents,
                     lanes: LaneGeometry | None, global_from_current: Array,
                     progress_line: Array, cfg: PDMLiteConfig) -> LiteTerms:
    """All pdm-lite terms of one ego trajectory (:func:`score_trajectories` of one).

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
    return score_trajectories([states], [history_samples], np.zeros(1, np.int64), [agents],
                              lanes, np.asarray(global_from_current)[None], [progress_line],
                              cfg)[0]
