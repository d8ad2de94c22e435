"""The pdm-lite scorer as it was before vectorisation (shapely per box pair, scipy Savitzky-Golay
per call, boolean unions of the scene map), frozen as the reference of the fast one.

Used only by ``tests/navsim/test_pdm_lite_reference.py`` (new scores == these on the bundled
data) and ``benchmarks/bench_pdm_lite.py`` (the speed ratio, both measured in one run). The agents
and the ego states are the versions of that time too (scipy interpolant objects, one sample at a
time); the unchanged pieces (config, aggregation, the tracker) are imported from the package.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabledrive.data.cache import PlanningCache
from stabledrive.data.maps import POLYLINE_KINDS, MapSource
from stabledrive.geometry import box_corners, rotate_yaw, transform_points, wrap_angle
from stabledrive.navsim.evaluate import (CENTERLINE_CHUNK_M, CENTERLINE_POINTS, V1_TERMS,
                                         V2_TERMS, PDMLitePerSample, _check_plans, _columns,
                                         _is_road_user, _keyframe_times, _steps_to_horizon)
from stabledrive.navsim.pdm_lite.aggregate import combine_scores
from stabledrive.navsim.pdm_lite.comfort import (JERK_ACCELERATION_WINDOW, V1_FILTERS,
                                                 V2_FILTERS, YAW_WINDOW, ComfortBounds,
                                                 ComfortFilters, ExtendedComfortThresholds)
from stabledrive.navsim.pdm_lite.map import LaneMap
from stabledrive.navsim.pdm_lite.scene import (FORWARD_HEADING, LiteAgents, footprint_centers,
                                               progress_path)
from stabledrive.navsim.pdm_lite.score import LiteTerms, PDMLiteConfig
from stabledrive.navsim.tracking import (EgoStates, TrackingConfig, rear_axle_poses,
                                         states_from_poses, track_states)

Array = NDArray[np.float64]


# --- agents and ego states (scipy interpolant objects, one sample at a time) ------------------


def agents_at_steps(xy: Array, yaw: Array, size: Array, future_xy: Array,
                    future_mask: NDArray[np.bool_], is_agent: NDArray[np.bool_],
                    keyframe_times_s: Array, step_s: float, num_steps: int,
                    min_moving_speed_mps: float = 0.5) -> LiteAgents:
    """Agents of one sample at ``num_steps`` samples every ``step_s`` from now.

    Centres are interpolated linearly in time between keyframes; the heading of a sample is the
    direction of its keyframe segment while the agent moves, else the last one (the annotated
    yaw at first), turned by pi when the agent backs up; the speed is the segment's.

    Args:
        xy: (A, 2) current centres [m]; yaw: (A,) current yaw [rad]; size: (A, >=2) length,
            width [m].
        future_xy: (A, T, 2) centres at the next T keyframes [m].
        future_mask: (A, T) bool.
        is_agent: (A,) bool (see :class:`LiteAgents`).
        keyframe_times_s: (T,) increasing times of the next T keyframes after now [s].
        step_s: sample spacing [s].
        num_steps: S; the last sample must not lie beyond the last keyframe.
        min_moving_speed_mps: below this speed the heading is held [m/s].
    """
    xy, yaw, size = (np.asarray(v, np.float64) for v in (xy, yaw, size))
    future_xy, future_mask = np.asarray(future_xy, np.float64), np.asarray(future_mask, bool)
    A, T = future_mask.shape
    knot_times = np.concatenate([[0.0], np.asarray(keyframe_times_s, np.float64)])
    if knot_times.shape != (T + 1,) or not (np.diff(knot_times) > 0).all():
        raise ValueError(f"agents_at_steps: keyframe_times_s must be ({T},) increasing and "
                         f"positive, got {np.asarray(keyframe_times_s)}")
    times = step_s * np.arange(num_steps)
    if times[-1] > knot_times[-1] + 1e-9:
        raise ValueError(f"agents_at_steps: {num_steps} samples of {step_s} s exceed the "
                         f"agent futures ({knot_times[-1]:.2f} s)")
    knots = np.concatenate([xy[:, None], future_xy], axis=1)  # (A, T+1, 2)
    knot_valid = np.concatenate([np.ones((A, 1), bool), future_mask], axis=1)
    segment = knots[:, 1:] - knots[:, :-1]  # (A, T, 2)
    segment_valid = knot_valid[:, 1:] & knot_valid[:, :-1]
    segment_speed = np.where(segment_valid, np.linalg.norm(segment, axis=-1)
                             / np.diff(knot_times)[None], 0.0)
    direction = np.arctan2(segment[..., 1], segment[..., 0])
    heading = np.empty((A, T))
    held = yaw.copy()
    for k in range(T):  # forward fill while standing; a reversing agent keeps its orientation
        moving = segment_valid[:, k] & (segment_speed[:, k] >= min_moving_speed_mps)
        flip = np.abs(wrap_angle(direction[:, k] - held)) > np.pi / 2
        candidate = np.where(flip, wrap_angle(direction[:, k] + np.pi), direction[:, k])
        held = np.where(moving, candidate, held)
        heading[:, k] = held
    seg = np.clip(np.searchsorted(knot_times, times, side="right") - 1, 0, T - 1)  # (S,)
    fraction = (times - knot_times[seg]) / (knot_times[seg + 1] - knot_times[seg])
    positions = knots[:, seg] + fraction[None, :, None] * segment[:, seg]
    at_start = np.isclose(fraction, 0.0)[None]
    at_end = np.isclose(fraction, 1.0)[None]
    valid = (segment_valid[:, seg] | (at_start & knot_valid[:, seg])
             | (at_end & knot_valid[:, seg + 1]))
    return LiteAgents(positions, heading[:, seg], segment_speed[:, seg], valid,
                      size[:, 0].copy(), size[:, 1].copy(), np.asarray(is_agent, bool))


def _geometric_path(knots: Array, knot_times: Array, times: Array) -> Array:
    """Positions at ``times`` on a path through ``knots`` (K, 2) reached at ``knot_times``.

    The shape of the path is a natural cubic spline in chord length and the distance along it
    a monotone (PCHIP) function of time: keyframe timing jitter then changes the speed profile
    but not the geometry, a stop stays a stop (no spline ringing drives the ego back and
    forth), and headings do not swing while the ego stands.
    """
    from scipy.interpolate import CubicSpline, PchipInterpolator

    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(knots, axis=0), axis=1))])
    distance = PchipInterpolator(knot_times, chord, extrapolate=True)(times)
    distinct = np.concatenate([[True], np.diff(chord) > 1e-6])
    if distinct.sum() < 2:
        return np.repeat(knots[:1], len(times), axis=0)
    if distinct.sum() == 2:  # a straight segment
        points, lengths = knots[distinct], chord[distinct]
        return points[0] + (distance / lengths[1])[:, None] * (points[1] - points[0])
    shape = CubicSpline(chord[distinct], knots[distinct], axis=0, bc_type="natural")
    return shape(distance)


def ego_states_from_plan(plan: Array, plan_times_s: Array, history_xy: Array,
                         history_times_s: Array, history_mask: NDArray[np.bool_],
                         horizon_s: float, step_s: float, rear_axle_to_lidar_m: float,
                         min_moving_speed_mps: float = 0.2,
                         tracking: TrackingConfig | None = None) -> tuple[EgoStates, int]:
    """Rear-axle states of a plan, every ``step_s`` from the earliest usable past position
    to ``horizon_s``.

    Args:
        plan: (T, 2) lidar-origin positions [m].
        plan_times_s: (T,) increasing times at which the plan reaches them [s]; the last must
            reach ``horizon_s`` (a quarter second short is extrapolated).
        history_xy: (Hh, 2) past lidar-origin positions, index 0 the latest [m].
        history_times_s: (Hh,) their (negative) times [s].
        history_mask: (Hh,) bool; the leading run of valid entries is used.
        horizon_s, step_s: scored horizon and output spacing [s].
        rear_axle_to_lidar_m: the lidar sits this far ahead of the rear axle [m].
        min_moving_speed_mps: headings are held below this speed [m/s].
        tracking: when given, the future part is what a kinematic bicycle following it does.

    Returns:
        (states on the grid ``k * step_s`` from the first one after the earliest usable past
        position to ``horizon_s``, the number of samples before t = 0).
    """
    plan = np.asarray(plan, np.float64)
    plan_times = np.asarray(plan_times_s, np.float64)
    if plan.ndim != 2 or plan.shape[1] != 2 or plan_times.shape != plan.shape[:1]:
        raise ValueError(f"plan: expected (T, 2) positions and (T,) times, got {plan.shape} "
                         f"and {plan_times.shape}")
    if not len(plan) or plan_times[-1] < horizon_s - 0.25:
        reach = plan_times[-1] if len(plan) else 0.0
        raise ValueError(f"plan: pdm-lite scores {horizon_s} s; this plan reaches {reach:.2f} s "
                         f"({len(plan)} steps)")
    mask = np.asarray(history_mask, bool)
    past = int(np.argmin(mask)) if not mask.all() else len(mask)  # leading valid run
    knots = np.concatenate([np.asarray(history_xy, np.float64)[:past][::-1], np.zeros((1, 2)),
                            plan])
    knot_times = np.concatenate([np.asarray(history_times_s, np.float64)[:past][::-1], [0.0],
                                 plan_times])
    if not (np.diff(knot_times) > 0).all():
        raise ValueError(f"ego_states_from_plan: knot times must increase, got {knot_times}")
    history_samples = int(np.floor(-knot_times[0] / step_s + 1e-9))
    times = step_s * np.arange(-history_samples, int(round(horizon_s / step_s)) + 1)
    lidar_xy = _geometric_path(knots, knot_times, times)
    # The heading is the lidar path's tangent (no rear-axle fixed point): the rear-axle
    # tangent depends on the path's curvature, whose derivative jumps at every knot of a cubic
    # spline, and its second time derivative (the yaw acceleration bound) would see spikes.
    # The heading error this leaves is atan(offset * curvature), 2.7 deg on a 20 m radius.
    rear, heading = rear_axle_poses(lidar_xy, step_s, rear_axle_to_lidar_m, FORWARD_HEADING,
                                    min_moving_speed_mps, iterations=0)
    states = states_from_poses(rear, heading, step_s)
    if tracking is None:
        return states, history_samples
    future = track_states(states.slice_steps(history_samples), tracking)
    past_states = states.slice_steps(0, history_samples)
    return EgoStates(np.concatenate([past_states.xy, future.xy], axis=-2),
                     np.concatenate([past_states.heading, future.heading], axis=-1),
                     np.concatenate([past_states.velocity, future.velocity], axis=-2),
                     np.concatenate([past_states.acceleration, future.acceleration], axis=-2),
                     step_s), history_samples


# --- comfort (scipy's savgol_filter on every call) ---------------------------------------------


def _savgol(values: NDArray[np.float64], window: int | None, polynomial: int,
            derivative: int = 0, step_s: float = 1.0) -> NDArray[np.float64]:
    from scipy.signal import savgol_filter

    n = values.shape[-1]
    length = n if window is None else min(window, n)
    if length <= polynomial:
        raise ValueError(f"comfort: need more than {polynomial} samples for the filter, "
                         f"got {n}")
    return savgol_filter(values, window_length=length, polyorder=polynomial, deriv=derivative,
                         delta=step_s, axis=-1)


def _yaw_derivative(states: EgoStates, derivative: int, polynomial: int) -> NDArray[np.float64]:
    return _savgol(np.unwrap(states.heading, axis=-1), YAW_WINDOW, polynomial, derivative,
                   states.step_s)


def _jerk(acceleration: NDArray[np.float64], window: int | None, step_s: float
          ) -> NDArray[np.float64]:
    smoothed = _savgol(acceleration, JERK_ACCELERATION_WINDOW, 2)
    return _savgol(smoothed, window, 2, 1, step_s)


def comfort_checks(states: EgoStates, filters: ComfortFilters,
                   bounds: ComfortBounds = ComfortBounds()) -> NDArray[np.bool_]:
    """Which of the six comfort checks (``COMFORT_CHECKS`` order) hold over the whole series.

    Args:
        states: (..., S) rear-axle states at a uniform step.
        filters: :data:`V1_FILTERS` or :data:`V2_FILTERS`.
        bounds: the bounds.

    Returns:
        (..., 6) bool.
    """
    dt = states.step_s
    longitudinal = states.acceleration[..., 0]
    magnitude = np.hypot(states.acceleration[..., 0], states.acceleration[..., 1])
    lon_filtered = _savgol(longitudinal, filters.acceleration_window, 2)
    lat_filtered = _savgol(states.acceleration[..., 1], filters.acceleration_window, 2)
    jerk = _jerk(magnitude, filters.jerk_window, dt)
    lon_jerk = _jerk(longitudinal, filters.jerk_window, dt)
    yaw_acceleration = _yaw_derivative(states, 2, 3)
    yaw_rate = _yaw_derivative(states, 1, 2)
    b = bounds
    checks = [
        (lon_filtered > b.min_longitudinal_acceleration_mps2)
        & (lon_filtered < b.max_longitudinal_acceleration_mps2),
        np.abs(lat_filtered) < b.max_abs_lateral_acceleration_mps2,
        np.abs(jerk) < b.max_abs_jerk_mps3,
        np.abs(lon_jerk) < b.max_abs_longitudinal_jerk_mps3,
        np.abs(yaw_acceleration) < b.max_abs_yaw_acceleration_rps2,
        np.abs(yaw_rate) < b.max_abs_yaw_rate_rps,
    ]
    return np.stack([c.all(axis=-1) for c in checks], axis=-1)


def extended_comfort_features(states: EgoStates) -> dict[str, NDArray[np.float64]]:
    """The four per-sample signals extended comfort compares, each (..., S)."""
    magnitude = np.hypot(states.acceleration[..., 0], states.acceleration[..., 1])
    return {
        "acceleration": _savgol(magnitude, JERK_ACCELERATION_WINDOW, 2),
        "jerk": _jerk(magnitude, 15, states.step_s),
        "yaw_rate": _yaw_derivative(states, 1, 2),
        "yaw_acceleration": _yaw_derivative(states, 2, 2),
    }


def extended_comfort(earlier: EgoStates, later: EgoStates, offset_steps: int,
                     thresholds: ExtendedComfortThresholds = ExtendedComfortThresholds()
                     ) -> bool:
    """Two-frame extended comfort of consecutive plans (NAVSIM v2).

    Args:
        earlier: (S,) states of the earlier cycle's plan, from its own start time.
        later: (S,) states of the later cycle's plan, from its own start time.
        offset_steps: the later cycle starts this many samples after the earlier one; the
            earlier plan's samples ``offset:`` are compared with the later plan's ``:-offset``.
        thresholds: RMS thresholds.

    Returns:
        True when all four RMS differences are within their thresholds.
    """
    S = earlier.num_steps
    if later.num_steps != S:
        raise ValueError(f"extended_comfort: plans have {S} and {later.num_steps} samples")
    if not 0 < offset_steps < S - 5:
        raise ValueError(f"extended_comfort: offset_steps must be in (0, {S - 5}), got "
                         f"{offset_steps}")
    first = extended_comfort_features(earlier.slice_steps(offset_steps))
    second = extended_comfort_features(later.slice_steps(0, S - offset_steps))
    limits = {"acceleration": thresholds.acceleration_mps2, "jerk": thresholds.jerk_mps3,
              "yaw_rate": thresholds.yaw_rate_rps,
              "yaw_acceleration": thresholds.yaw_acceleration_rps2}
    return all(float(np.sqrt(np.mean((first[k] - second[k]) ** 2))) <= limits[k]
               for k in limits)


# --- lane geometry (boolean unions, even-odd region by repeated symmetric differences) ------


class LaneGeometry:
    """Queries of a :class:`LaneMap` (drivable area, lanes, intersections, travel direction).

    Args:
        lane_map: the scene's records; at least one lane polygon.
        connector_half_width_m: half width of a buffered lane connector [m].
        direction_search_radius_m: centerlines farther than this from a point give it no
            travel direction [m].
        direction_tie_m: centerlines within this of the nearest one also count for the
            direction (overlapping connectors of an intersection) [m].
        min_road_coverage: the road area is used only if it covers this fraction of the lane
            polygons' area.

    Attributes:
        uses_road_area: whether the road-boundary rings joined the drivable area.
    """

    def __init__(self, lane_map: LaneMap, connector_half_width_m: float = 1.75,
                 direction_search_radius_m: float = 5.0, direction_tie_m: float = 1.0,
                 min_road_coverage: float = 0.95) -> None:
        import shapely

        if not lane_map.lane_polygons:
            raise ValueError("LaneGeometry: the lane map has no lane polygons")
        lanes = [shapely.make_valid(shapely.Polygon(np.asarray(p, np.float64)))
                 for p in lane_map.lane_polygons if len(p) >= 3]
        connectors = [shapely.LineString(np.asarray(c, np.float64)).buffer(
            connector_half_width_m, cap_style="flat")
            for c in lane_map.connector_centerlines if len(c) >= 2]
        self.areas = np.asarray(lanes + connectors, dtype=object)
        self.area_tree = shapely.STRtree(self.areas)
        lane_union = shapely.union_all(lanes)
        road = _even_odd_region(lane_map.road_boundaries)
        covered = shapely.intersection(road, lane_union).area
        self.uses_road_area = bool(lane_union.area > 0
                                   and covered >= min_road_coverage * lane_union.area)
        parts = list(self.areas) + ([road] if self.uses_road_area else [])
        self.drivable = shapely.union_all(parts)
        self.intersection = shapely.difference(self.drivable, lane_union)
        shapely.prepare(self.drivable)
        shapely.prepare(self.intersection)
        lines = [shapely.LineString(np.asarray(c, np.float64))
                 for c in (*lane_map.lane_centerlines, *lane_map.connector_centerlines)
                 if len(c) >= 2]
        self.centerlines = np.asarray(lines, dtype=object)
        self.centerline_tree = shapely.STRtree(self.centerlines) if lines else None
        self.direction_search_radius_m = direction_search_radius_m
        self.direction_tie_m = direction_tie_m

    def in_drivable(self, xy: Array) -> NDArray[np.bool_]:
        """(...,) bool: points (..., 2) inside the drivable area (boundary counts)."""
        import shapely

        xy = np.asarray(xy, np.float64)
        return shapely.intersects_xy(self.drivable, xy[..., 0], xy[..., 1])

    def in_intersection(self, xy: Array) -> NDArray[np.bool_]:
        """(...,) bool: points (..., 2) inside a connector buffer and outside every lane."""
        import shapely

        xy = np.asarray(xy, np.float64)
        return shapely.intersects_xy(self.intersection, xy[..., 0], xy[..., 1])

    def in_multiple_lanes(self, corners: Array) -> NDArray[np.bool_]:
        """NAVSIM's "in multiple lanes" per footprint: corners of more than one lane area, and
        no lane area holding all four.

        Args:
            corners: (S, 4, 2) float footprint corners [m].

        Returns:
            (S,) bool.
        """
        import shapely

        corners = np.asarray(corners, np.float64)
        S = corners.shape[0]
        points = shapely.points(corners.reshape(-1, 2))
        point_index, area_index = self.area_tree.query(points, predicate="intersects")
        step = point_index // 4
        # Count corners per (step, area) pair.
        pairs, counts = np.unique(np.stack([step, area_index], axis=1), axis=0,
                                  return_counts=True)
        areas_touched = np.bincount(pairs[:, 0], minlength=S) if len(pairs) else np.zeros(S, int)
        holds_all = np.zeros(S, dtype=bool)
        if len(pairs):
            holds_all[pairs[counts == 4, 0]] = True
        return (areas_touched > 1) & ~holds_all

    def _nearest_directions(self, xy: Array) -> tuple[NDArray[np.int64], Array, Array]:
        """Candidate centerlines near points (P, 2): (point index, tangent heading, distance)."""
        import shapely

        if self.centerline_tree is None:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        points = shapely.points(np.asarray(xy, np.float64))
        point_index, line_index = self.centerline_tree.query(
            points, predicate="dwithin", distance=self.direction_search_radius_m)
        lines = self.centerlines[line_index]
        located = points[point_index]
        distance = shapely.distance(lines, located)
        along = shapely.line_locate_point(lines, located)
        # Tangent from two points 0.5 m either side of the projection (clamped to the line).
        behind = shapely.line_interpolate_point(lines, np.maximum(along - 0.5, 0.0))
        ahead = shapely.line_interpolate_point(lines, along + 0.5)
        delta = shapely.get_coordinates(ahead) - shapely.get_coordinates(behind)
        return point_index, np.arctan2(delta[:, 1], delta[:, 0]), distance

    def direction_deviation(self, xy: Array, heading: Array,
                            max_angle_rad: float = np.pi / 2) -> tuple[NDArray[np.bool_], Array]:
        """Travel-direction agreement and distance to the travel-direction centerline.

        Args:
            xy: (P, 2) float points [m].
            heading: (P,) float heading at each point [rad].
            max_angle_rad: a centerline agrees if its tangent is within this of the heading.

        Returns:
            agrees (P,) bool: the nearest centerline (or one within ``direction_tie_m`` of it)
            runs within ``max_angle_rad`` of the heading; deviation (P,) float64: distance to the
            nearest agreeing centerline within the search radius, inf if none [m].
        """
        xy = np.asarray(xy, np.float64)
        P = xy.shape[0]
        point_index, tangent, distance = self._nearest_directions(xy)
        nearest = np.full(P, np.inf)
        np.minimum.at(nearest, point_index, distance)
        angle = np.abs(np.angle(np.exp(1j * (tangent - np.asarray(heading)[point_index]))))
        agreeing = angle < max_angle_rad
        tied = distance <= nearest[point_index] + self.direction_tie_m
        agrees = np.zeros(P, dtype=bool)
        agrees[point_index[agreeing & tied]] = True
        deviation = np.full(P, np.inf)
        np.minimum.at(deviation, point_index[agreeing], distance[agreeing])
        return agrees, deviation


def _even_odd_region(polylines: tuple[Array, ...]):  # noqa: ANN202 - a shapely geometry
    """The region inside an odd number of the closed rings the pieces join into."""
    import shapely

    lines = [shapely.LineString(np.asarray(p, np.float64)) for p in polylines if len(p) >= 2]
    region = shapely.Polygon()
    if not lines:
        return region
    for ring in shapely.get_parts(shapely.line_merge(shapely.multilinestrings(lines))):
        if ring.is_closed and len(ring.coords) >= 4:
            region = shapely.symmetric_difference(region,
                                                  shapely.make_valid(shapely.Polygon(ring)))
    return region


# --- terms (shapely polygons and predicates per box pair) ------------------------------------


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


def _no_at_fault_collision(states: EgoStates, geometry: _EgoGeometry, agents: LiteAgents,
                           agent_polygons: NDArray, initially_overlapping: set[int],
                           cfg: PDMLiteConfig) -> float:
    import shapely

    ego_polygons = shapely.polygons(geometry.corners)  # (S,)
    S = states.num_steps
    hits = shapely.intersects(ego_polygons[None, :], agent_polygons[:, :S]) \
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
                                agent_polygons[a, t]):
            at_fault = True  # front bumper
        else:  # lateral: the ego's fault only while straddling lanes or off the road
            at_fault = bool(geometry.multiple_lanes[t] or geometry.non_drivable[t])
        if at_fault:
            score = min(score, 0.0 if agents.is_agent[a] else cfg.static_collision_score)
        else:
            ignored.add(a)
    return score


def _time_to_collision(states: EgoStates, geometry: _EgoGeometry, agents: LiteAgents,
                       agent_polygons: NDArray, initially_overlapping: set[int], last_step: int,
                       cfg: PDMLiteConfig) -> float:
    import shapely

    ratio_steps = [int(round(p / cfg.step_s)) for p in cfg.ttc_projections_s]
    available = agent_polygons.shape[1]
    if last_step + max(ratio_steps) >= available:
        raise ValueError(f"time to collision: agents known for {available} samples, TTC needs "
                         f"{last_step + max(ratio_steps) + 1}")
    speed = states.speed
    push = np.stack([np.cos(states.heading), np.sin(states.heading)], -1) * speed[:, None]
    ignored = set(initially_overlapping)
    steps = np.arange(last_step + 1)
    for t in steps:
        if speed[t] < cfg.ttc_stopped_speed_mps:
            continue
        for projection, offset in zip(cfg.ttc_projections_s, ratio_steps):
            polygon = shapely.polygons(geometry.corners[t] + projection * push[t])
            hit = shapely.intersects(polygon, agent_polygons[:, t + offset]) \
                & agents.valid[:, t + offset]
            for a in np.nonzero(hit)[0]:
                if a in ignored:
                    continue
                angle = _relative_angle(states.xy[t], states.heading[t], agents.xy[a, t + offset])
                exposed = geometry.multiple_lanes[t] or geometry.non_drivable[t] \
                    or geometry.in_intersection[t]
                if angle < np.deg2rad(cfg.ahead_angle_deg) or (
                        exposed and angle <= np.deg2rad(cfg.behind_angle_deg)):
                    return 0.0
                ignored.add(a)
    return 1.0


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
    agent_polygons = shapely.polygons(agents.corners())  # (A, S_agents)
    overlapping_now = shapely.intersects(shapely.polygons(geometry.corners[0]),
                                         agent_polygons[:, 0]) & agents.valid[:, 0]
    initially = set(np.nonzero(overlapping_now)[0].tolist())
    nc = _no_at_fault_collision(future, geometry, agents, agent_polygons, initially, cfg)
    ttc_v1 = _time_to_collision(future, geometry, agents, agent_polygons, initially,
                                cfg.num_steps - 1, cfg)
    v2_last = cfg.num_steps - 1 - int(round(max(cfg.ttc_projections_s) / cfg.step_s))
    ttc_v2 = _time_to_collision(future, geometry, agents, agent_polygons, initially, v2_last,
                                cfg)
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


# --- the evaluation loop ----------------------------------------------------------------------


def lane_geometry(source: MapSource | None, scene_name: str, cfg: PDMLiteConfig
                  ) -> LaneGeometry | None:
    """The scene's lane geometry (global frame), None when it has no lane polygons."""
    if source is None:
        return None
    polygons = source.lane_polygons(scene_name)
    if not polygons:
        return None
    chunks = source.chunks(scene_name, CENTERLINE_CHUNK_M, CENTERLINE_POINTS)

    def of_kind(name: str) -> tuple[NDArray[np.float64], ...]:
        return tuple(chunks.points[chunks.kind == POLYLINE_KINDS.index(name)])

    boundaries = of_kind("road_boundary") if cfg.use_road_boundaries else ()
    return LaneGeometry(LaneMap(tuple(polygons), of_kind("lane"), of_kind("lane_connector"),
                                boundaries),
                        connector_half_width_m=cfg.connector_half_width_m)


def evaluate_pdm_lite_reference(cache: PlanningCache, indices: NDArray[np.int64], plans: NDArray,
                      lane_source: MapSource | None, cfg: PDMLiteConfig = PDMLiteConfig()
                      ) -> tuple[PDMLitePerSample, dict[str, Any]]:
    """pdm-lite of plans (N, T >= 8, 2) of the samples ``indices`` (time-ordered in scenes).

    Args:
        cache: the planning cache.
        indices: (N,) evaluated sample indices (each needs 4 s of GT future and agent futures
            to 4.9 s, e.g. ``evaluation.evaluated_indices``).
        plans: (N, T, 2) selected plans in each sample's current lidar frame [m].
        lane_source: the lanes of each scene (``LanesJsonMapSource(dataroot / "maps")``), or
            None: the map terms (DAC, DDC, LK) are then unavailable.
        cfg: pdm-lite settings.

    Returns:
        (per-sample values, summary dict for ``pdm_lite_metrics.json``).
    """
    idx = np.asarray(indices, dtype=np.int64)
    plans = _check_plans(plans, idx, cfg)
    a = cache.arrays
    eval_arrays = cache.eval_arrays(idx)
    ttc_steps = int(round(max(cfg.ttc_projections_s) / cfg.step_s))
    agent_steps = cfg.num_steps + ttc_steps
    needed_future = int(np.ceil((agent_steps - 1) * cfg.step_s / cfg.plan_step_s - 1e-9))
    short = ~a["ego_future_mask"][idx, :needed_future].all(axis=1)
    if short.any():
        raise ValueError(f"indices: {int(short.sum())} sample(s) lack the {needed_future} "
                         f"future keyframes pdm-lite needs, e.g. "
                         f"{a['sample_token'][idx][short][:3].tolist()}")
    lanes_of: dict[str, LaneGeometry | None] = {}
    plan_rows: list[LiteTerms] = []
    expert_rows: list[LiteTerms] = []
    futures: list[EgoStates] = []
    for k, i in enumerate(idx):
        scene = str(a["scene_name"][i])
        if scene not in lanes_of:
            lanes_of[scene] = lane_geometry(lane_source, scene, cfg)
        plan_terms, expert_terms, future = _sample_terms(cache, int(i), plans[k],
                                                         lanes_of[scene], agent_steps, cfg)
        plan_rows.append(plan_terms)
        expert_rows.append(expert_terms)
        futures.append(future)
    timestamps = a["timestamp_us"][idx]
    v1: dict[str, list[float]] = {name: [] for name in V1_TERMS}
    v2: dict[str, list[float]] = {name: [] for name in V2_TERMS}
    for k in range(len(idx)):
        gap_s = (timestamps[k] - timestamps[k - 1]) * 1e-6 if k else np.inf
        ec = float("nan")
        if k and eval_arrays.continuous[k] and gap_s <= cfg.extended_comfort_max_gap_s:
            ec = float(extended_comfort(futures[k - 1], futures[k],
                                        int(round(gap_s / cfg.step_s))))
        scores = combine_scores(plan_rows[k], expert_rows[k], ec, cfg)
        for name in V1_TERMS:
            v1[name].append(scores["v1"][name])
        for name in V2_TERMS:
            v2[name].append(scores["v2"][name])
    per = PDMLitePerSample(
        sample_tokens=a["sample_token"][idx].astype(str),
        scene_names=a["scene_name"][idx].astype(str),
        v1_lite={n: np.asarray(v, np.float64) for n, v in v1.items()},
        v2_lite={n: np.asarray(v, np.float64) for n, v in v2.items()},
        plan_terms_lite=_columns(plan_rows),
        expert_terms_lite=_columns(expert_rows))
    return per, lanes_of


def _sample_terms(cache: PlanningCache, i: int, plan: NDArray[np.float64],
                  lanes: LaneGeometry | None, agent_steps: int, cfg: PDMLiteConfig
                  ) -> tuple[LiteTerms, LiteTerms, EgoStates]:
    """The plan's and the logged expert's terms on sample ``i``, and the plan's future states
    (for extended comfort)."""
    a = cache.arrays
    future_times, history_times = _keyframe_times(cache, i, cfg)
    rows = slice(cache.offsets["agent_counts"][i], cache.offsets["agent_counts"][i + 1])
    keep = a["agent_num_lidar_pts"][rows] >= cfg.min_agent_lidar_points
    agents = agents_at_steps(
        a["agent_xy"][rows][keep], a["agent_yaw"][rows][keep], a["agent_size"][rows][keep],
        a["agent_future_xy"][rows][keep], a["agent_future_mask"][rows][keep],
        _is_road_user(a["agent_category"][rows][keep]), future_times, cfg.step_s, agent_steps)
    expert_plan = a["ego_future_xy"][i][a["ego_future_mask"][i]]
    line = progress_path(expert_plan, cfg.lidar_to_center_m)
    tracking = cfg.tracking if cfg.track else None
    out = []
    for positions in (plan, expert_plan):
        steps = _steps_to_horizon(future_times[:len(positions)], cfg.horizon_s)
        states, past = ego_states_from_plan(
            positions[:steps], future_times[:steps], a["ego_history_xy"][i], history_times,
            a["ego_history_mask"][i], cfg.horizon_s, cfg.step_s, cfg.rear_axle_to_lidar_m,
            cfg.min_moving_speed_mps, tracking)
        out.append((score_trajectory(states, past, agents, lanes, a["lidar2global"][i], line,
                                     cfg), states.slice_steps(past)))
    return out[0][0], out[1][0], out[0][1]
