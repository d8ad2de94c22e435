"""Map sources: lane centerlines and road lines near the ego, as fixed-length chunks.

A ``MapSource`` answers, per scene, a set of global-frame polylines cut into chunks of
``chunk_length_m`` arc length and resampled to ``points_per_chunk`` points. The bundled data
carries ``maps/lanes_<scene-name>.json`` (schema ``nuscenes-mini-kf/lanes/v1``); a source for the
nuScenes map expansion can implement the same protocol later.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

#: Polyline kinds, the index stored in the cache and fed to the encoder.
POLYLINE_KINDS: tuple[str, ...] = ("lane", "lane_connector", "lane_divider", "road_divider",
                                   "road_boundary")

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
    def empty(points_per_chunk: int) -> "MapChunks":
        return MapChunks(np.zeros((0, points_per_chunk, 2)), np.zeros((0,), np.int64))


class MapSource(Protocol):
    """Anything that gives the polyline chunks of a scene (an empty set when it has none)."""

    def chunks(self, scene_name: str, chunk_length_m: float, points_per_chunk: int) -> MapChunks:
        ...

    def lane_polygons(self, scene_name: str) -> list[NDArray[np.float64]]:
        ...


class NoMap:
    """A map source with no map: the planner must still work."""

    def chunks(self, scene_name: str, chunk_length_m: float, points_per_chunk: int) -> MapChunks:
        return MapChunks.empty(points_per_chunk)

    def lane_polygons(self, scene_name: str) -> list[NDArray[np.float64]]:
        return []


class LanesJsonMapSource:
    """The bundled per-scene ``lanes_<scene-name>.json`` files under ``maps_dir``.

    A scene without a file has no map (an empty chunk set), which is reported by ``has_map``.
    """

    def __init__(self, maps_dir: str | Path) -> None:
        self.maps_dir = Path(maps_dir)

    def path(self, scene_name: str) -> Path:
        return self.maps_dir / f"lanes_{scene_name}.json"

    def has_map(self, scene_name: str) -> bool:
        return self.path(scene_name).is_file()

    def _load(self, scene_name: str) -> dict | None:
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
        return record

    def chunks(self, scene_name: str, chunk_length_m: float, points_per_chunk: int) -> MapChunks:
        record = self._load(scene_name)
        if record is None:
            return MapChunks.empty(points_per_chunk)
        polylines: list[tuple[int, NDArray[np.float64]]] = []
        for lane in record.get("lanes", []):
            polylines.append((POLYLINE_KINDS.index(lane["kind"]),
                              np.asarray(lane["centerline"], dtype=np.float64)[:, :2]))
        for line in record.get("lines", []):
            polylines.append((POLYLINE_KINDS.index(line["kind"]),
                              np.asarray(line["polyline"], dtype=np.float64)[:, :2]))
        points, kinds = [], []
        for kind, line in polylines:
            for chunk in chunk_polyline(line, chunk_length_m, points_per_chunk):
                points.append(chunk)
                kinds.append(kind)
        if not points:
            return MapChunks.empty(points_per_chunk)
        return MapChunks(np.stack(points), np.asarray(kinds, dtype=np.int64))

    def lane_polygons(self, scene_name: str) -> list[NDArray[np.float64]]:
        """Global-frame lane polygons (M_i, 2) of the scene's ``lane`` records."""
        record = self._load(scene_name)
        if record is None:
            return []
        return [np.asarray(lane["boundary_polygon"], dtype=np.float64)
                for lane in record.get("lanes", []) if lane.get("boundary_polygon")]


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
    out = []
    for start, stop in zip(edges[:-1], edges[1:]):
        s = np.linspace(start, stop, points_per_chunk)
        out.append(np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])],
                            axis=-1))
    return out
