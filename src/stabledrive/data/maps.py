"""Map sources: lane centerlines, road lines and areas near the ego, as fixed-length chunks.

A ``MapSource`` answers, per scene, a set of global-frame polylines cut into chunks of
``chunk_length_m`` arc length and resampled to ``points_per_chunk`` points (the cache turns
them into each sample's lidar frame), plus the scene's lane and drivable-area polygons for
pdm-lite. Sources:

* ``LanesJsonMapSource``: the bundled ``maps/lanes_<scene-name>.json`` (schema
  ``nuscenes-mini-kf/lanes/v1``);
* ``NuScenesExpansionMapSource`` (:mod:`stabledrive.data.map_expansion`): the official nuScenes
  map expansion ``maps/expansion/<location>.json`` through the devkit;
* ``MapSourceChain``: the first of several that has a map for the scene (what ``data build``
  uses: the expansion where present, the bundled lanes otherwise);
* ``NoMap``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

#: Map element kinds; ``MapChunks.kind`` indexes this tuple. New kinds are appended, never
#: inserted, so stored indices keep their meaning.
#:
#: * ``lane``, ``lane_connector``: centerlines in travel direction;
#: * ``lane_divider``, ``road_divider``: painted lines (nuScenes ``lane_divider`` /
#:   ``road_divider`` layers);
#: * ``road_boundary``: the outline (outer rings and holes) of the road surface;
#: * ``ped_crossing``: the closed outline of a pedestrian crossing.
POLYLINE_KINDS: tuple[str, ...] = ("lane", "lane_connector", "lane_divider", "road_divider",
                                   "road_boundary", "ped_crossing")
#: SparseDrive's map classes, in label order, and the ``POLYLINE_KINDS`` each is made of (its
#: targets and its map AP protocol); ``UPSTREAM_CLASSES_LABEL`` / ``BUNDLED_CLASSES_LABEL`` name
#: them, or the bundled lanes' classes that stand in without the map expansion, in reports.
UPSTREAM_MAP_CLASSES: dict[str, tuple[str, ...]] = {
    "ped_crossing": ("ped_crossing",),
    "divider": ("lane_divider", "road_divider"),
    "boundary": ("road_boundary",),
}
UPSTREAM_CLASSES_LABEL = "upstream classes"
BUNDLED_CLASSES_LABEL = "bundled-lanes fallback classes"
#: The kinds the planner's scene encoder embeds (SPEC §2: lane centerlines and road lines);
#: the planning cache holds only these. A prefix of ``POLYLINE_KINDS``.
PLANNER_POLYLINE_KINDS: tuple[str, ...] = POLYLINE_KINDS[:5]

LANES_SCHEMA = "nuscenes-mini-kf/lanes/v1"


@dataclass(frozen=True)
class MapChunks:
    """Polyline chunks of one scene in the global frame.

    Attributes:
        points: (Q, N, 2) float64 resampled chunk points [m].
        kind: (Q,) int64 index into ``POLYLINE_KINDS``.
    """

    points: NDArray[np.float64]
    kind: NDArray[np.int64]

    @staticmethod
    def empty(points_per_chunk: int) -> MapChunks:
        return MapChunks(np.zeros((0, points_per_chunk, 2)), np.zeros((0,), np.int64))

    def only(self, kinds: Sequence[str]) -> MapChunks:
        """The chunks whose kind is one of ``kinds`` (names from ``POLYLINE_KINDS``)."""
        keep = np.isin(self.kind, [POLYLINE_KINDS.index(k) for k in kinds])
        return MapChunks(self.points[keep], self.kind[keep])


@dataclass(frozen=True)
class MapPolygon:
    """A polygon with holes in the global frame.

    Attributes:
        exterior: (M, 2) float64 outer ring [m].
        holes: inner rings, each (M_i, 2) float64 [m].
    """

    exterior: NDArray[np.float64]
    holes: tuple[NDArray[np.float64], ...] = ()


class MapSource(Protocol):
    """Anything that gives the map of a scene (empty sets when it has none)."""

    def map_name(self, scene_name: str) -> str | None:
        """What the scene's map comes from (e.g. ``"nuscenes-map-expansion/boston-seaport"``),
        None when the scene has no map."""
        ...

    def chunks(self, scene_name: str, chunk_length_m: float, points_per_chunk: int) -> MapChunks:
        ...

    def lane_polygons(self, scene_name: str) -> list[NDArray[np.float64]]:
        """Global-frame polygons (M_i, 2) of the scene's lanes (not lane connectors)."""
        ...

    def drivable_areas(self, scene_name: str) -> list[MapPolygon]:
        """Global-frame drivable-area polygons (empty where the map has no such layer)."""
        ...


class NoMap:
    """A map source with no map: the planner must still work."""

    def map_name(self, scene_name: str) -> str | None:
        return None

    def chunks(self, scene_name: str, chunk_length_m: float, points_per_chunk: int) -> MapChunks:
        return MapChunks.empty(points_per_chunk)

    def lane_polygons(self, scene_name: str) -> list[NDArray[np.float64]]:
        return []

    def drivable_areas(self, scene_name: str) -> list[MapPolygon]:
        return []


def chunks_of(polylines: Sequence[tuple[int, NDArray[np.float64]]], chunk_length_m: float,
              points_per_chunk: int) -> MapChunks:
    """Every polyline ``(kind index, (M, 2) points)`` cut by :func:`chunk_polyline`.

    The polylines are cut together on padded arrays (a map has thousands), in groups of
    similar length so a few long ones do not pad the rest; the arithmetic is
    :func:`chunk_polyline`'s, numpy's ``linspace`` and ``interp`` written out, so the chunks are
    the same bit for bit (``tests/data/test_map_chunks.py`` checks it on the bundled maps).
    """
    lines = [(kind, np.asarray(line, np.float64)[:, :2]) for kind, line in polylines
             if len(line) >= 2]
    if not lines:
        return MapChunks.empty(points_per_chunk)
    group = np.floor(np.log2([len(line) for _, line in lines])).astype(np.int64)
    owners, pieces = [], []
    for g in np.unique(group):
        members = np.nonzero(group == g)[0]
        owner, points = _cut_polylines([lines[m][1] for m in members], chunk_length_m,
                                       points_per_chunk)
        owners.append(members[owner])
        pieces.append(points)
    owner = np.concatenate(owners)
    order = np.argsort(owner, kind="stable")  # polyline order, chunks in order within each
    if not len(order):
        return MapChunks.empty(points_per_chunk)
    kinds = np.asarray([kind for kind, _ in lines], np.int64)
    return MapChunks(np.concatenate(pieces)[order], kinds[owner[order]])


def _cut_polylines(lines: list[NDArray[np.float64]], chunk_length_m: float, N: int
                   ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """:func:`chunk_polyline` of each polyline (M_i >= 2, 2): (polyline of each chunk (K,),
    chunk points (K, N, 2)), chunks in polyline order."""
    sizes = np.asarray([len(line) for line in lines])
    L, M = len(lines), int(sizes.max())
    # Points padded with their last one (zero-length segments leave the arc length as it is).
    flat = np.concatenate(lines)
    start = np.cumsum(sizes) - sizes
    points = flat[np.minimum(np.arange(M)[None], sizes[:, None] - 1) + start[:, None]]
    segment = np.linalg.norm(np.diff(points, axis=1), axis=2)
    arc = np.concatenate([np.zeros((L, 1)), np.cumsum(segment, axis=1)], axis=1)  # (L, M)
    total = arc[:, -1]
    count = np.where(total > 0, np.maximum(1, np.ceil(total / chunk_length_m)), 0
                     ).astype(np.int64)
    if not count.any():
        return np.zeros(0, np.int64), np.zeros((0, N, 2))
    # np.linspace(0, total, count + 1): j * (total / count), the last exactly total.
    with np.errstate(divide="ignore", invalid="ignore"):
        edges = np.arange(count.max() + 1)[None] * (total / count)[:, None] + 0.0
    edges[np.arange(L), count] = total
    step = (edges[:, 1:] - edges[:, :-1]) / (N - 1)
    s = np.arange(N)[None, None] * step[..., None] + edges[:, :-1, None]  # (L, C, N)
    s[..., -1] = edges[:, 1:]
    line, chunk = np.nonzero(np.arange(count.max())[None] < count[:, None])  # real chunks
    x = s[line, chunk]  # (K, N) arc lengths to sample
    # np.interp: j = the last knot <= x (searchsorted right - 1), found by sorting knots and
    # queries together per polyline (knots first on ties).
    query_line = np.repeat(line, N)
    is_query = np.concatenate([np.zeros(L * M, bool), np.ones(x.size, bool)])
    order = np.lexsort((is_query, np.concatenate([arc.reshape(-1), x.reshape(-1)]),
                        np.concatenate([np.repeat(np.arange(L), M), query_line])))
    knots_up_to = np.cumsum(~is_query[order])
    queries = order[is_query[order]] - L * M
    j = np.empty(x.size, np.int64)
    j[queries] = knots_up_to[is_query[order]] - 1 - query_line[queries] * M
    j = np.minimum(j, sizes[query_line] - 1).reshape(x.shape)
    rows = line[:, None]
    at_knot = (j == (sizes[line] - 1)[:, None]) | (arc[rows, j] == x)
    upper = np.minimum(j + 1, M - 1)
    dx = arc[rows, upper] - arc[rows, j]
    out = np.empty(x.shape + (2,))
    for axis in range(2):
        dy = points[rows, upper, axis] - points[rows, j, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            value = dy / dx * (x - arc[rows, j]) + points[rows, j, axis]
        out[..., axis] = np.where(at_knot, points[rows, j, axis], value)
    return line, out


@dataclass(frozen=True)
class _LanesFile:
    """One parsed ``lanes_<scene-name>.json`` (global frame, metres; read-only arrays).

    Attributes:
        polylines: (kind name, (M, 2) float64 points) of every lane centerline, then of every
            line, in file order.
        lane_polygons: the lanes' boundary polygons, each (M_i, 2) float64.
    """

    polylines: tuple[tuple[str, NDArray[np.float64]], ...]
    lane_polygons: tuple[NDArray[np.float64], ...]


def _read_only(points: Any, columns: slice = slice(None)) -> NDArray[np.float64]:
    """The (M, >=2) JSON point list as a read-only float64 array of the given columns."""
    array = np.asarray(points, dtype=np.float64)[:, columns]
    array.setflags(write=False)
    return array


class LanesJsonMapSource:
    """The bundled per-scene ``lanes_<scene-name>.json`` files under ``maps_dir``.

    A scene without a file has no map (an empty chunk set). Each file is parsed once, into
    arrays: the JSON's nested lists are not kept (hundreds of thousands of small objects per
    scene that every garbage collection would walk).
    """

    def __init__(self, maps_dir: str | Path) -> None:
        self.maps_dir = Path(maps_dir)
        self._files: dict[str, _LanesFile | None] = {}

    def path(self, scene_name: str) -> Path:
        return self.maps_dir / f"lanes_{scene_name}.json"

    def has_map(self, scene_name: str) -> bool:
        return self.path(scene_name).is_file()

    def map_name(self, scene_name: str) -> str | None:
        return "lanes-json" if self.has_map(scene_name) else None

    def _load(self, scene_name: str) -> _LanesFile | None:
        if scene_name not in self._files:
            self._files[scene_name] = self._read(scene_name)
        return self._files[scene_name]

    def _read(self, scene_name: str) -> _LanesFile | None:
        path = self.path(scene_name)
        if not path.is_file():
            return None
        try:
            record = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: invalid JSON ({error})") from None
        if record.get("schema") != LANES_SCHEMA:
            raise ValueError(f"{path}: expected schema {LANES_SCHEMA!r}, "
                             f"got {record.get('schema')!r}")
        lanes, lines = record.get("lanes", []), record.get("lines", [])
        return _LanesFile(
            polylines=tuple((lane["kind"], _read_only(lane["centerline"], slice(2)))
                            for lane in lanes)
            + tuple((line["kind"], _read_only(line["polyline"], slice(2))) for line in lines),
            lane_polygons=tuple(_read_only(lane["boundary_polygon"]) for lane in lanes
                                if lane.get("boundary_polygon")))

    def chunks(self, scene_name: str, chunk_length_m: float, points_per_chunk: int) -> MapChunks:
        lanes_file = self._load(scene_name)
        if lanes_file is None:
            return MapChunks.empty(points_per_chunk)
        return chunks_of([(POLYLINE_KINDS.index(kind), points)
                          for kind, points in lanes_file.polylines],
                         chunk_length_m, points_per_chunk)

    def lane_polygons(self, scene_name: str) -> list[NDArray[np.float64]]:
        """Global-frame lane polygons (M_i, 2) of the scene's ``lane`` records (read-only)."""
        lanes_file = self._load(scene_name)
        return [] if lanes_file is None else list(lanes_file.lane_polygons)

    def drivable_areas(self, scene_name: str) -> list[MapPolygon]:
        return []  # the bundled files have no drivable-area layer


class MapSourceChain:
    """Per scene, the first of ``sources`` that has a map for it (none: no map)."""

    def __init__(self, sources: Sequence[MapSource]) -> None:
        self.sources = tuple(sources)

    def _source(self, scene_name: str) -> MapSource | None:
        return next((s for s in self.sources if s.map_name(scene_name) is not None), None)

    def map_name(self, scene_name: str) -> str | None:
        source = self._source(scene_name)
        return None if source is None else source.map_name(scene_name)

    def has_map(self, scene_name: str) -> bool:
        return self._source(scene_name) is not None

    def chunks(self, scene_name: str, chunk_length_m: float, points_per_chunk: int) -> MapChunks:
        source = self._source(scene_name)
        if source is None:
            return MapChunks.empty(points_per_chunk)
        return source.chunks(scene_name, chunk_length_m, points_per_chunk)

    def lane_polygons(self, scene_name: str) -> list[NDArray[np.float64]]:
        source = self._source(scene_name)
        return [] if source is None else source.lane_polygons(scene_name)

    def drivable_areas(self, scene_name: str) -> list[MapPolygon]:
        source = self._source(scene_name)
        return [] if source is None else source.drivable_areas(scene_name)


def chunk_polyline(points: NDArray[np.float64], chunk_length_m: float,
                   points_per_chunk: int) -> list[NDArray[np.float64]]:
    """Cut a polyline (M, 2) into pieces of at most ``chunk_length_m`` arc length.

    Each piece is resampled to ``points_per_chunk`` points evenly spaced in arc length. A polyline
    with fewer than two distinct points yields nothing.
    """
    if len(points) < 2:
        return []
    segment = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(segment)])
    total = arc[-1]
    if total <= 0:
        return []
    count = max(1, int(np.ceil(total / chunk_length_m)))
    edges = np.linspace(0.0, total, count + 1)
    # np.linspace(start, stop, n) of every chunk at once, bit for bit: start + i * step, the
    # last point exactly stop.
    step = (edges[1:] - edges[:-1]) / (points_per_chunk - 1)
    s = np.arange(points_per_chunk)[None, :] * step[:, None] + edges[:-1, None]  # (count, N)
    s[:, -1] = edges[1:]
    out = np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=-1)
    return list(out)
