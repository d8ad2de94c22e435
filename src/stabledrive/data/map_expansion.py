"""The official nuScenes map expansion as a ``MapSource``, read by the devkit's ``NuScenesMap``.

Files: ``<dataroot>/maps/expansion/<location>.json`` (map version >= 1.3, the devkit refuses
older ones). Each scene takes the records whose geometry comes within ``margin_m`` of the
bounding box of its ego positions, in the nuScenes global (map) frame; the planning cache turns
the chunks into each sample's lidar frame. What each ``POLYLINE_KINDS`` entry is made of:

* ``lane``, ``lane_connector``: the centerline of each record of that layer, discretised from
  its arcline path by the devkit's ``discretize_lanes`` every ``resolution_m``;
* ``lane_divider``, ``road_divider``: the lines of those layers;
* ``road_boundary``: the outer rings and holes of the union of the ``road_segment`` and ``lane``
  polygons (the outline of the road surface, closed rings);
* ``ped_crossing``: the closed outer ring of each pedestrian-crossing polygon.

``lane_polygons`` are the ``lane`` layer's polygons (outer rings) and ``drivable_areas`` the
``drivable_area`` layer's polygons with their holes, both for pdm-lite. The devkit is imported
only when a location's map is first needed; each map is loaded once.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabledrive.data.maps import (POLYLINE_KINDS, LanesJsonMapSource, MapChunks, MapPolygon,
                                  MapSourceChain, chunks_of)

Array = NDArray[np.float64]

MAP_NAME_PREFIX = "nuscenes-map-expansion/"


def expansion_path(dataroot: str | Path, location: str) -> Path:
    """Where the devkit reads the expansion map of ``location``."""
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


class _LocationMap:
    """One location's map with a spatial index over the record geometries it is queried by."""

    def __init__(self, dataroot: Path, location: str) -> None:
        import shapely
        from nuscenes.map_expansion.map_api import NuScenesMap

        path = expansion_path(dataroot, location)
        try:
            self.api = NuScenesMap(dataroot=str(dataroot), map_name=location)
        except Exception as error:  # the devkit raises bare Exceptions (e.g. an old version)
            raise ValueError(f"{path}: not a usable nuScenes map expansion file: "
                             f"{str(error).splitlines()[0] if str(error) else error!r}") from None
        self.layers: dict[str, tuple[list[dict[str, Any]], Any, Any]] = {}
        for layer in ("lane", "lane_connector", "road_segment", "ped_crossing", "lane_divider",
                      "road_divider", "drivable_area"):
            records = list(getattr(self.api, layer))
            geometries = [self._geometry(layer, r) for r in records]
            tree = shapely.STRtree(geometries) if geometries else None
            self.layers[layer] = (records, np.asarray(geometries, dtype=object), tree)

    def _geometry(self, layer: str, record: dict[str, Any]) -> Any:
        import shapely

        if layer in ("lane_divider", "road_divider"):
            return self.api.extract_line(record["line_token"])
        if layer == "drivable_area":
            return shapely.union_all([self.api.extract_polygon(t)
                                      for t in record["polygon_tokens"]])
        return self.api.extract_polygon(record["polygon_token"])

    def near(self, layer: str, box: Any) -> tuple[list[dict[str, Any]], list[Any]]:
        """The records of ``layer`` whose geometry intersects ``box``, and those geometries."""
        records, geometries, tree = self.layers[layer]
        if tree is None:
            return [], []
        index = np.sort(tree.query(box, predicate="intersects"))
        return [records[i] for i in index], list(geometries[index])


def _rings(geometry: Any) -> list[Array]:
    """Outer rings and holes (each (M, 2), closed) of a polygonal geometry."""
    import shapely

    rings = []
    for polygon in shapely.get_parts(geometry):
        if polygon.geom_type != "Polygon" or polygon.is_empty:
            continue
        rings.append(np.asarray(polygon.exterior.coords, np.float64)[:, :2])
        rings += [np.asarray(hole.coords, np.float64)[:, :2] for hole in polygon.interiors]
    return rings


class NuScenesExpansionMapSource:
    """The map-expansion records near each scene (see the module docstring).

    Args:
        dataroot: nuScenes dataroot holding ``maps/expansion/<location>.json``.
        scene_locations: scene name -> map location (``log.location``).
        scene_positions: scene name -> (M, 2) its ego positions, global frame [m].
        margin_m: records within this of the positions' bounding box are taken [m].
        resolution_m: centerline spacing of the devkit's discretisation [m].
    """

    def __init__(self, dataroot: str | Path, scene_locations: Mapping[str, str],
                 scene_positions: Mapping[str, Array], margin_m: float = 100.0,
                 resolution_m: float = 1.0) -> None:
        self.dataroot = Path(dataroot)
        self.scene_locations = dict(scene_locations)
        self.scene_positions = {k: np.asarray(v, np.float64).reshape(-1, 2)
                                for k, v in scene_positions.items()}
        self.margin_m = margin_m
        self.resolution_m = resolution_m
        self._maps: dict[str, _LocationMap] = {}

    @classmethod
    def from_nuscenes(cls, nusc: Any, dataroot: str | Path, **kwargs: Any
                      ) -> NuScenesExpansionMapSource:
        """Locations of every scene of a devkit ``NuScenes`` object, and the ego positions
        (LIDAR_TOP keyframes) of the scenes whose location has an expansion file."""
        locations, positions = {}, {}
        for scene in nusc.scene:
            location = nusc.get("log", scene["log_token"])["location"]
            locations[scene["name"]] = location
            if not expansion_path(dataroot, location).is_file():
                continue
            xy, token = [], scene["first_sample_token"]
            while token:
                sample = nusc.get("sample", token)
                if "LIDAR_TOP" in sample["data"]:  # the build itself reports a missing one
                    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
                    xy.append(nusc.get("ego_pose", lidar["ego_pose_token"])["translation"][:2])
                token = sample["next"]
            positions[scene["name"]] = np.asarray(xy, np.float64)
        return cls(dataroot, locations, positions, **kwargs)

    def location(self, scene_name: str) -> str | None:
        return self.scene_locations.get(scene_name)

    def map_name(self, scene_name: str) -> str | None:
        location = self.location(scene_name)
        if location is None or len(self.scene_positions.get(scene_name, ())) == 0 \
                or not expansion_path(self.dataroot, location).is_file():
            return None
        return MAP_NAME_PREFIX + location

    def has_map(self, scene_name: str) -> bool:
        return self.map_name(scene_name) is not None

    def _map(self, scene_name: str) -> _LocationMap | None:
        if self.map_name(scene_name) is None:
            return None
        location = self.scene_locations[scene_name]
        if location not in self._maps:
            self._maps[location] = _LocationMap(self.dataroot, location)
        return self._maps[location]

    def _box(self, scene_name: str) -> Any:
        import shapely

        xy = self.scene_positions[scene_name]
        low, high = xy.min(axis=0) - self.margin_m, xy.max(axis=0) + self.margin_m
        return shapely.box(low[0], low[1], high[0], high[1])

    def chunks(self, scene_name: str, chunk_length_m: float, points_per_chunk: int) -> MapChunks:
        import shapely

        location_map = self._map(scene_name)
        if location_map is None:
            return MapChunks.empty(points_per_chunk)
        box = self._box(scene_name)
        polylines: list[tuple[int, Array]] = []
        for layer in ("lane", "lane_connector"):
            records, _ = location_map.near(layer, box)
            poses = location_map.api.discretize_lanes([r["token"] for r in records],
                                                      self.resolution_m)
            for record in records:
                path = np.asarray(poses[record["token"]], np.float64).reshape(-1, 3)
                polylines.append((POLYLINE_KINDS.index(layer), path[:, :2]))
        for layer in ("lane_divider", "road_divider"):
            for line in location_map.near(layer, box)[1]:
                polylines.append((POLYLINE_KINDS.index(layer),
                                  np.asarray(line.coords, np.float64)[:, :2]))
        road = location_map.near("road_segment", box)[1] + location_map.near("lane", box)[1]
        if road:
            for ring in _rings(shapely.union_all(road)):
                polylines.append((POLYLINE_KINDS.index("road_boundary"), ring))
        for polygon in location_map.near("ped_crossing", box)[1]:
            polylines.append((POLYLINE_KINDS.index("ped_crossing"),
                              np.asarray(polygon.exterior.coords, np.float64)[:, :2]))
        return chunks_of(polylines, chunk_length_m, points_per_chunk)

    def lane_polygons(self, scene_name: str) -> list[Array]:
        location_map = self._map(scene_name)
        if location_map is None:
            return []
        return [np.asarray(p.exterior.coords, np.float64)[:, :2]
                for p in location_map.near("lane", self._box(scene_name))[1]]

    def drivable_areas(self, scene_name: str) -> list[MapPolygon]:
        import shapely

        location_map = self._map(scene_name)
        if location_map is None:
            return []
        out = []
        for area in location_map.near("drivable_area", self._box(scene_name))[1]:
            for polygon in shapely.get_parts(area):
                if polygon.geom_type == "Polygon" and not polygon.is_empty:
                    out.append(MapPolygon(
                        np.asarray(polygon.exterior.coords, np.float64)[:, :2],
                        tuple(np.asarray(h.coords, np.float64)[:, :2]
                              for h in polygon.interiors)))
        return out


def default_map_source(nusc: Any, dataroot: str | Path) -> MapSourceChain:
    """What ``data build`` reads: per scene the map expansion where ``maps/expansion/
    <location>.json`` exists, else the bundled ``maps/lanes_<scene>.json``, else no map."""
    return MapSourceChain([NuScenesExpansionMapSource.from_nuscenes(nusc, dataroot),
                           LanesJsonMapSource(Path(dataroot) / "maps")])


def map_source_for_cache(cache: Any, dataroot: str | Path | None = None) -> MapSourceChain:
    """The map source a planning cache was built from (its manifest's dataroot, or
    ``dataroot`` where given, and scene locations; the scenes' ego positions from its
    samples), for pdm-lite and the map training targets."""
    dataroot = Path(cache.manifest["dataroot"] if dataroot is None else dataroot)
    xy = np.asarray(cache.arrays["lidar2global"])[:, :2, 3]
    positions = {name: xy[rows] for name, rows in cache.scene_rows().items()}
    return MapSourceChain([
        NuScenesExpansionMapSource(dataroot, cache.manifest.get("scene_locations", {}),
                                   positions),
        LanesJsonMapSource(dataroot / "maps")])
