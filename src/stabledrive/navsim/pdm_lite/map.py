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

# (point, line) pairs projected at a time: their (pairs, segments) temporaries (~2 MB for
# lines of 10 segments) stay in a core's L2 cache, twice as fast as all pairs at once.
_PROJECT_CHUNK = 2048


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
        # Geometries are made by shapely's array functions (one call per layer, not one
        # Python object construction per record).
        lanes = shapely.make_valid(shapely.polygons(_rings(
            [p for p in lane_map.lane_polygons if len(p) >= 3])))
        connectors = shapely.buffer(_linestrings(lane_map.connector_centerlines),
                                    connector_half_width_m, cap_style="flat")
        self.areas = np.concatenate([lanes, connectors])
        self.area_index = _BoxIndex(shapely.bounds(self.areas))
        road = _even_odd_parts(lane_map.road_boundaries)
        self.uses_road_area = _road_covers_lanes(road, lanes, min_road_coverage)
        drivable = [shapely.make_valid(shapely.Polygon(area.exterior, area.holes))
                    for area in lane_map.drivable_areas if len(area.exterior) >= 3]
        # The road area (when used) answers most drivable-area queries in one prepared test;
        # the points outside it go to the other parts (a point is in a union iff it is in one
        # part, which spares building the union of hundreds of polygons).
        self.road_parts = np.asarray(road if self.uses_road_area else [], dtype=object)
        self.road_bounds = shapely.bounds(self.road_parts).reshape(-1, 4)
        self.drivable_parts = np.asarray(list(self.areas) + drivable, dtype=object)
        self.drivable_index = _BoxIndex(shapely.bounds(self.drivable_parts))
        self.lane_parts = lanes
        self.lane_index = _BoxIndex(shapely.bounds(self.lane_parts))
        shapely.prepare(self.drivable_parts)  # the lanes and connectors are among them
        shapely.prepare(self.road_parts)
        self.centerlines = _Polylines(
            [np.asarray(c, np.float64) for c in (*lane_map.lane_centerlines,
                                                 *lane_map.connector_centerlines)
             if len(c) >= 2])
        self.direction_search_radius_m = direction_search_radius_m
        self.direction_tie_m = direction_tie_m

    def in_drivable(self, xy: Array) -> NDArray[np.bool_]:
        """(...,) bool: points (..., 2) inside the drivable area (boundary counts)."""
        xy = np.asarray(xy, np.float64)
        return self._in_drivable(xy.reshape(-1, 2)).reshape(xy.shape[:-1])

    def _in_drivable(self, xy: Array) -> NDArray[np.bool_]:
        import shapely

        inside = np.zeros(len(xy), dtype=bool)
        for part, (x0, y0, x1, y1) in zip(self.road_parts, self.road_bounds):
            # Only points not yet inside and within the part's bounding box are tested.
            test = np.nonzero(~inside & (xy[:, 0] >= x0) & (xy[:, 0] <= x1)
                              & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))[0]
            inside[test] = shapely.intersects_xy(part, xy[test, 0], xy[test, 1])
        rest = np.nonzero(~inside)[0]
        if len(rest):
            inside[rest] = _in_any(self.drivable_index, self.drivable_parts, xy[rest])
        return inside

    def in_intersection(self, xy: Array) -> NDArray[np.bool_]:
        """(...,) bool: points (..., 2) of the drivable area outside every lane polygon."""
        return self.drivable_and_intersection(xy)[1]

    def drivable_and_intersection(self, xy: Array
                                  ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """(:meth:`in_drivable`, :meth:`in_intersection`) of points (..., 2), the drivable
        test made once."""
        xy = np.asarray(xy, np.float64)
        flat = xy.reshape(-1, 2)
        drivable = self._in_drivable(flat)
        out = drivable & ~_in_any(self.lane_index, self.lane_parts, flat)
        return drivable.reshape(xy.shape[:-1]), out.reshape(xy.shape[:-1])

    def footprint_flags(self, corners: Array) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """Per footprint (S, 4, 2): (every corner in the drivable area, NAVSIM's "in multiple
        lanes"; see :meth:`in_multiple_lanes`), each (S,) bool."""
        flat = np.asarray(corners, np.float64).reshape(-1, 2)
        drivable = self._in_drivable(flat).reshape(-1, 4).all(axis=-1)
        return drivable, self._in_multiple_lanes(flat)

    def in_multiple_lanes(self, corners: Array) -> NDArray[np.bool_]:
        """NAVSIM's "in multiple lanes" per footprint: corners of more than one lane area, and
        no lane area holding all four.

        Args:
            corners: (S, 4, 2) float footprint corners [m].

        Returns:
            (S,) bool.
        """
        return self._in_multiple_lanes(np.asarray(corners, np.float64).reshape(-1, 2))

    def _in_multiple_lanes(self, xy: Array) -> NDArray[np.bool_]:
        """:meth:`in_multiple_lanes` of footprints given as their corners (4 S, 2)."""
        import shapely

        S = len(xy) // 4
        point_index, area_index = self.area_index.candidates(xy)
        hit = shapely.intersects_xy(self.areas[area_index], xy[point_index, 0],
                                    xy[point_index, 1])
        point_index, area_index = point_index[hit], area_index[hit]
        step = point_index // 4
        # Count corners per (step, area) pair (one integer key per pair: a 1-d unique).
        keys, counts = np.unique(step * len(self.areas) + area_index, return_counts=True)
        pair_step = keys // len(self.areas)
        areas_touched = np.bincount(pair_step, minlength=S)
        holds_all = np.zeros(S, dtype=bool)
        holds_all[pair_step[counts == 4]] = True
        return (areas_touched > 1) & ~holds_all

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
        point_index, tangent, distance = self.centerlines.near(
            xy, self.direction_search_radius_m)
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


class _BoxIndex:
    """Which of Q bounding boxes (xmin, ymin, xmax, ymax) contain query points, in numpy.

    A uniform grid of ``cell_m`` cells lists the boxes overlapping each cell; a point's
    candidates are the boxes of its cell, kept where the point lies in the box (grown by
    ``margin_m``). It answers what an STRtree bounding-box query of points would, without
    making a shapely point per query point.
    """

    def __init__(self, bounds: Array, margin_m: float = 0.0, cell_m: float = 10.0) -> None:
        bounds = np.asarray(bounds, np.float64).reshape(-1, 4)
        self.bounds = bounds + np.array([-margin_m, -margin_m, margin_m, margin_m])
        # Each bound apart (contiguous (Q,) arrays: the per-candidate gathers are 1-d).
        self.low_x, self.low_y, self.high_x, self.high_y = (self.bounds[:, k].copy()
                                                            for k in range(4))
        self.cell_m = cell_m
        self.origin = self.bounds[:, :2].min(axis=0) if len(bounds) else np.zeros(2)
        low = np.floor((self.bounds[:, :2] - self.origin) / cell_m).astype(np.int64)
        high = np.floor((self.bounds[:, 2:] - self.origin) / cell_m).astype(np.int64)
        self.cells_y = int(high[:, 1].max()) + 1 if len(bounds) else 1
        self.cells_x = int(high[:, 0].max()) + 1 if len(bounds) else 1
        span = high - low + 1  # (Q, 2) cells per box along x, y
        count = span[:, 0] * span[:, 1]
        box = np.repeat(np.arange(len(bounds)), count)
        within = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        cell_x = low[box, 0] + within % span[box, 0]
        cell_y = low[box, 1] + within // span[box, 0]
        cell = cell_x * self.cells_y + cell_y
        order = np.argsort(cell, kind="stable")
        self.cell_sorted, self.box_of = cell[order], box[order]

    def candidates(self, xy: Array) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(point index, box index) of every box holding one of the points (P, 2)."""
        cell_xy = np.floor((xy - self.origin) / self.cell_m).astype(np.int64)
        on_grid = ((cell_xy >= 0) & (cell_xy < [self.cells_x, self.cells_y])).all(axis=1)
        cell = np.where(on_grid, cell_xy[:, 0] * self.cells_y + cell_xy[:, 1], -1)
        first = np.searchsorted(self.cell_sorted, cell, side="left")
        count = np.searchsorted(self.cell_sorted, cell, side="right") - first
        point = np.repeat(np.arange(len(xy)), count)
        position = np.repeat(first - np.cumsum(count) + count, count) + np.arange(count.sum())
        box = self.box_of[position]
        x, y = xy[:, 0][point], xy[:, 1][point]
        keep = ((x >= self.low_x[box]) & (x <= self.high_x[box]) & (y >= self.low_y[box])
                & (y <= self.high_y[box]))
        return point[keep], box[keep]


class _Polylines:
    """Polylines (in travel direction) with the distance to, and the tangent at the nearest
    point of, each one near a query point, in numpy.

    GEOS's ``line_locate_point`` / ``line_interpolate_point`` would create two point objects
    per (point, line) pair; here the pairs come from one STRtree query and the projections
    are computed on the padded vertex arrays: the first segment at the smallest distance
    (GEOS's rule), the arc length of the projection, and the tangent from the positions
    0.5 m behind and ahead of it (clamped to the line).
    """

    def __init__(self, lines: list[Array]) -> None:
        import shapely

        self.geometries = _linestrings(lines)
        self.bounds = shapely.bounds(self.geometries)
        self.indices: dict[float, _BoxIndex] = {}  # by search radius
        sizes = np.asarray([len(line) for line in lines], np.int64)
        width = int(sizes.max()) if len(lines) else 2
        # Each line padded with its last point (zero-length padding segments), in one gather.
        flat = np.concatenate(lines) if lines else np.zeros((0, 2))
        first = np.cumsum(sizes) - sizes
        padded = flat[np.minimum(np.arange(width)[None], sizes[:, None] - 1) + first[:, None]] \
            if lines else np.zeros((0, width, 2))
        valid = np.arange(width - 1)[None] < (sizes - 1)[:, None]
        self.start = padded[:, :-1]  # (Q, M-1, 2) segment starts
        self.delta = padded[:, 1:] - padded[:, :-1]
        self.length_sq = (self.delta ** 2).sum(axis=-1)  # (Q, M-1)
        self.start_x, self.start_y = (np.ascontiguousarray(self.start[..., k]) for k in (0, 1))
        self.delta_x, self.delta_y = (np.ascontiguousarray(self.delta[..., k]) for k in (0, 1))
        self.length = np.sqrt(self.length_sq)
        self.valid = valid
        # Arc length at each segment start, accumulated segment by segment as GEOS does.
        self.measure = np.concatenate([np.zeros((len(lines), 1)),
                                       np.cumsum(self.length, axis=1)], axis=1)  # (Q, M)

    def near(self, xy: Array, radius_m: float) -> tuple[NDArray[np.int64], Array, Array]:
        """Lines within ``radius_m`` of points (P, 2): (point index, tangent heading [rad],
        distance [m]) per pair."""
        if not len(self.geometries):
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        if radius_m not in self.indices:
            self.indices[radius_m] = _BoxIndex(self.bounds, margin_m=radius_m)
        point_index, line_index = self.indices[radius_m].candidates(xy)
        distance, along = np.empty(len(point_index)), np.empty(len(point_index))
        for start in range(0, len(point_index), _PROJECT_CHUNK):
            part = slice(start, start + _PROJECT_CHUNK)
            distance[part], along[part] = self._project(xy[point_index[part]], line_index[part])
        near = distance <= radius_m
        point_index, line_index, distance, along = (point_index[near], line_index[near],
                                                    distance[near], along[near])
        behind = self._position(line_index, np.maximum(along - 0.5, 0.0))
        ahead = self._position(line_index, along + 0.5)
        delta = ahead - behind
        return point_index, np.arctan2(delta[:, 1], delta[:, 0]), distance

    def _project(self, xy: Array, line: NDArray[np.int64]) -> tuple[Array, Array]:
        """Distance from points (K, 2) to lines (K,) and the arc length of the projection."""
        # x and y apart (contiguous (K, M-1) arrays): the same sums as over a last axis of 2,
        # with half the temporaries; rows gathered by np.take (faster than fancy indexing).
        dx, dy, length_sq = (np.take(a, line, axis=0)
                             for a in (self.delta_x, self.delta_y, self.length_sq))
        ox = xy[:, 0, None] - np.take(self.start_x, line, axis=0)  # (K, M-1)
        oy = xy[:, 1, None] - np.take(self.start_y, line, axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            fraction = np.where(length_sq > 0, (ox * dx + oy * dy) / length_sq, 0.0)
        np.clip(fraction, 0.0, 1.0, out=fraction)
        gx, gy = ox - fraction * dx, oy - fraction * dy
        distance_sq = np.where(np.take(self.valid, line, axis=0), gx * gx + gy * gy, np.inf)
        segment = np.argmin(distance_sq, axis=1)  # the first of equal minima
        rows = np.arange(len(line))
        along = self.measure[line, segment] + fraction[rows, segment] * self.length[line, segment]
        return np.sqrt(distance_sq[rows, segment]), along

    def _position(self, line: NDArray[np.int64], along: Array) -> Array:
        """Points (K, 2) at arc lengths ``along`` (K,) on lines (K,), clamped to the ends."""
        measure = np.take(self.measure, line, axis=0)  # (K, M)
        along = np.minimum(along, measure[:, -1])
        segment = (measure[:, 1:-1] <= along[:, None]).sum(axis=1)  # last start <= along
        rows = np.arange(len(line))
        length = self.length[line, segment]
        with np.errstate(invalid="ignore", divide="ignore"):
            fraction = np.where(length > 0, (along - measure[rows, segment]) / length, 0.0)
        fraction = np.clip(fraction, 0.0, 1.0)
        return self.start[line, segment] + fraction[:, None] * self.delta[line, segment]


def _rings(polygons: list[Array]) -> NDArray:
    """Linear rings (closed where open) of polygon outlines (M_i, 2), one array call."""
    import shapely

    if not polygons:
        return np.zeros(0, dtype=object)
    coords = np.concatenate([np.asarray(p, np.float64) for p in polygons])
    return shapely.linearrings(coords, indices=np.repeat(np.arange(len(polygons)),
                                                          [len(p) for p in polygons]))


def _linestrings(lines: tuple[Array, ...] | list[Array]) -> NDArray:
    """Line strings of polylines (M_i >= 2, 2), one array call (shorter ones are left out)."""
    import shapely

    lines = [np.asarray(line, np.float64) for line in lines if len(line) >= 2]
    if not lines:
        return np.zeros(0, dtype=object)
    coords = np.concatenate(lines)
    return shapely.linestrings(coords, indices=np.repeat(np.arange(len(lines)),
                                                          [len(line) for line in lines]))


def _road_covers_lanes(road: list, lanes: NDArray, min_coverage: float) -> bool:
    """Whether the road parts cover at least ``min_coverage`` of the union of the lanes.

    Where every lane polygon lies inside one road part the union is covered whole (one
    prepared test per lane); otherwise the covered area is computed exactly.
    """
    import shapely

    if not road or not len(lanes):
        return False
    parts = np.asarray(road, dtype=object)
    shapely.prepare(parts)
    _, covered_lane = shapely.STRtree(lanes).query(parts, predicate="covers")
    if len(np.unique(covered_lane)) == len(lanes):
        return bool(shapely.area(lanes).max() > 0)
    lane_union = shapely.union_all(lanes)
    covered = sum(shapely.intersection(part, lane_union).area for part in road)
    return bool(lane_union.area > 0 and covered >= min_coverage * lane_union.area)


def _in_any(index: _BoxIndex, parts: NDArray, xy: Array) -> NDArray[np.bool_]:
    """(P,) bool: points (P, 2) in (or on) at least one of the prepared ``parts`` (whose
    bounding boxes ``index`` holds, in their order): bounding boxes first, then the exact
    test."""
    import shapely

    inside = np.zeros(len(xy), dtype=bool)
    if len(xy):
        point_index, part_index = index.candidates(xy)
        hit = shapely.intersects_xy(parts[part_index], xy[point_index, 0], xy[point_index, 1])
        inside[point_index[hit]] = True
    return inside


def _even_odd_parts(polylines: tuple[Array, ...]) -> list:
    """The region inside an odd number of the closed rings the pieces join into, as disjoint
    polygons.

    Road-boundary rings outline a union, so they never cross: a ring at even nesting depth
    (inside an even number of others) is an outer boundary and the rings one level deeper
    inside it are its holes.
    """
    import shapely

    lines = _linestrings(polylines)
    if not len(lines):
        return []
    merged = shapely.get_parts(shapely.line_merge(shapely.multilinestrings(lines)))
    rings = merged[shapely.is_closed(merged) & (shapely.get_num_coordinates(merged) >= 4)]
    if not len(rings):
        return []
    coords, ring_index = shapely.get_coordinates(rings, return_index=True)
    linear_rings = shapely.linearrings(coords, indices=ring_index)
    shells = shapely.make_valid(shapely.polygons(linear_rings))
    shapely.prepare(shells)
    first = np.searchsorted(ring_index, np.arange(len(rings)))  # each ring's first vertex
    first_vertices = shapely.points(coords[first])
    # A vertex of ring i lies inside shell j (not on it) iff ring i is nested inside ring j;
    # the shells are the (prepared) query side.
    container, vertex = shapely.STRtree(first_vertices).query(shells,
                                                              predicate="contains_properly")
    order = np.lexsort((container, vertex))
    vertex, container = vertex[order], container[order]
    depth = np.bincount(vertex, minlength=len(rings))
    parts = []
    for i in np.nonzero(depth % 2 == 0)[0]:
        holes = vertex[(container == i) & (depth[vertex] == depth[i] + 1)]
        part = shells[i]
        if len(holes):
            # Nested rings of a union's outline neither cross nor overlap: the shell with its
            # holes is the difference, made without an overlay (which only a touching ring
            # still needs).
            part = shapely.polygons(linear_rings[i], holes=linear_rings[holes])
            if not part.is_valid:
                part = shapely.difference(shells[i], shapely.union_all(shells[holes]))
        parts.append(part)
    return parts
