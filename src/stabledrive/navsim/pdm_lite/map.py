"""Lane geometry of one scene for the pdm-lite score (unofficial NAVSIM-like terms).

NAVSIM reads drivable area, lanes, lane connectors and intersections from the nuPlan map. The
bundled nuScenes lanes files carry lane polygons (kind ``lane``) but no polygons for lane
connectors, no intersections and no drivable-area layer (the nuScenes map expansion has one),
so pdm-lite builds its stand-ins:

* **lane areas**: every lane polygon, plus every lane-connector centerline buffered by
  ``connector_half_width_m`` (flat caps) — without the buffers an intersection would look
  non-drivable;
* **road area** (optional): the region inside the road-boundary rings (the files' outline of the
  union of nuScenes road segments and road blocks, intersections included), filled by the
  even-odd rule so inner rings are holes; used only when it covers the lane polygons (at least
  ``min_road_coverage`` of their area), since rings cut off by the file's query radius would
  invert it;
* **drivable area**: the union of the lane areas, the road area and the map's drivable-area
  polygons where it has them (NAVSIM: roadblocks, intersections, drivable area and car parks;
  car parks we do not have), queried part by part (a point is in a union iff it is in a part);
* **intersection**: drivable area outside every lane polygon (connectors, junction interiors,
  and also road shoulders — NAVSIM has an intersection layer, we do not);
* **travel direction**: the local tangent of the nearest lane / connector centerline.

Everything is in one planar frame (the global frame of the lanes file); shapely is imported
lazily.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stabledrive.data.maps import MapPolygon

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LaneMap:
    """The raw lane records of one scene (one planar frame, metres).

    Attributes:
        lane_polygons: lane boundary polygons, each (M_i, 2) float64.
        lane_centerlines: lane centerlines in travel direction, each (M_i, 2) float64.
        connector_centerlines: lane-connector centerlines in travel direction, each (M_i, 2).
        road_boundaries: road-boundary polylines, each (M_i, 2); pieces that join end to end
            into closed rings outline the road area (other pieces are ignored).
        drivable_areas: drivable-area polygons (with holes), always drivable.
    """

    lane_polygons: tuple[Array, ...]
    lane_centerlines: tuple[Array, ...] = ()
    connector_centerlines: tuple[Array, ...] = ()
    road_boundaries: tuple[Array, ...] = ()
    drivable_areas: tuple[MapPolygon, ...] = ()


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
        road = _even_odd_parts(lane_map.road_boundaries)
        covered = sum(shapely.intersection(part, lane_union).area for part in road)
        self.uses_road_area = bool(lane_union.area > 0
                                   and covered >= min_road_coverage * lane_union.area)
        drivable = [shapely.make_valid(shapely.Polygon(area.exterior, area.holes))
                    for area in lane_map.drivable_areas if len(area.exterior) >= 3]
        # Point queries against the parts (a point is in a union iff it is in one part), which
        # spares building the union of hundreds of polygons.
        self.drivable_parts = np.asarray(list(self.areas) + (road if self.uses_road_area else [])
                                         + drivable, dtype=object)
        self.drivable_tree = shapely.STRtree(self.drivable_parts)
        self.lane_parts = np.asarray(lanes, dtype=object)
        self.lane_tree = shapely.STRtree(self.lane_parts)
        shapely.prepare(self.drivable_parts)  # the lanes and connectors are among them
        lines = [shapely.LineString(np.asarray(c, np.float64))
                 for c in (*lane_map.lane_centerlines, *lane_map.connector_centerlines)
                 if len(c) >= 2]
        self.centerlines = np.asarray(lines, dtype=object)
        self.centerline_tree = shapely.STRtree(self.centerlines) if lines else None
        self.direction_search_radius_m = direction_search_radius_m
        self.direction_tie_m = direction_tie_m

    def in_drivable(self, xy: Array) -> NDArray[np.bool_]:
        """(...,) bool: points (..., 2) inside the drivable area (boundary counts)."""
        return _in_any(self.drivable_tree, self.drivable_parts, xy)

    def in_intersection(self, xy: Array) -> NDArray[np.bool_]:
        """(...,) bool: points (..., 2) of the drivable area outside every lane polygon."""
        return _in_any(self.drivable_tree, self.drivable_parts, xy) \
            & ~_in_any(self.lane_tree, self.lane_parts, xy)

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


def _in_any(tree, parts: NDArray, xy: Array) -> NDArray[np.bool_]:  # noqa: ANN001 - STRtree
    """(...,) bool: points (..., 2) in (or on) at least one of the prepared ``parts`` (the
    geometries of ``tree``, in its order): bounding boxes from the tree, then the exact test."""
    import shapely

    xy = np.asarray(xy, np.float64)
    points = shapely.points(xy.reshape(-1, 2))
    inside = np.zeros(len(points), dtype=bool)
    if len(points):
        point_index, part_index = tree.query(points)
        hit = shapely.intersects(parts[part_index], points[point_index])
        inside[point_index[hit]] = True
    return inside.reshape(xy.shape[:-1])


def _even_odd_parts(polylines: tuple[Array, ...]) -> list:
    """The region inside an odd number of the closed rings the pieces join into, as disjoint
    polygons.

    Road-boundary rings outline a union, so they never cross: a ring at even nesting depth
    (inside an even number of others) is an outer boundary and the rings one level deeper
    inside it are its holes.
    """
    import shapely

    lines = [shapely.LineString(np.asarray(p, np.float64)) for p in polylines if len(p) >= 2]
    if not lines:
        return []
    rings = [ring for ring in shapely.get_parts(shapely.line_merge(shapely.multilinestrings(lines)))
             if ring.is_closed and len(ring.coords) >= 4]
    if not rings:
        return []
    shells = [shapely.make_valid(shapely.Polygon(ring)) for ring in rings]
    tree = shapely.STRtree(shells)
    # A vertex of ring i lies within shell j (not on it) iff ring i is nested inside ring j.
    vertex, container = tree.query(shapely.points([ring.coords[0] for ring in rings]),
                                   predicate="within")
    depth = np.bincount(vertex, minlength=len(rings))
    parts = []
    for i in np.nonzero(depth % 2 == 0)[0]:
        holes = vertex[(container == i) & (depth[vertex] == depth[i] + 1)]
        part = shells[i]
        if len(holes):
            part = shapely.difference(part, shapely.union_all([shells[h] for h in holes]))
        parts.append(part)
    return parts
