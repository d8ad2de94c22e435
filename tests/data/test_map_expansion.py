"""The nuScenes map expansion as a MapSource, read by the real devkit.

The test writes ``maps/expansion/singapore-onenorth.json`` in the official v1.3 schema (the
layers, keys and record fields ``nuscenes.map_expansion.map_api.NuScenesMap`` loads and indexes)
with hand-placed records around scene-0061's first ego pose, so every expected geometry is
known in closed form: a straight lane (arcline path ``LSL`` with a straight middle segment),
its connector, dividers, a road segment, a pedestrian crossing, a drivable area with a hole,
and a far-away lane that must not be taken.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from stabledrive.data.map_expansion import NuScenesExpansionMapSource, default_map_source
from stabledrive.data.maps import POLYLINE_KINDS, MapSourceChain
from stabledrive.navsim.evaluate import lane_geometry
from stabledrive.navsim.pdm_lite.score import PDMLiteConfig

SCENE, LOCATION = "scene-0061", "singapore-onenorth"


class _Writer:
    """Records of a map-expansion file, in the devkit's schema."""

    def __init__(self) -> None:
        self.layers: dict[str, list] = {name: [] for name in (
            "polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
            "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider",
            "lane_divider", "traffic_light", "lane_connector")}
        self.arclines: dict[str, list] = {}
        self.connectivity: dict[str, dict] = {}
        self.count = 0

    def _token(self, prefix: str) -> str:
        self.count += 1
        return f"{prefix}-{self.count:04d}"

    def _nodes(self, points: np.ndarray) -> list[str]:
        tokens = []
        for x, y in np.asarray(points, float):
            tokens.append(self._token("node"))
            self.layers["node"].append({"token": tokens[-1], "x": float(x), "y": float(y)})
        return tokens

    def polygon(self, exterior: np.ndarray, holes: tuple[np.ndarray, ...] = ()) -> str:
        token = self._token("polygon")
        self.layers["polygon"].append({"token": token,
                                       "exterior_node_tokens": self._nodes(exterior),
                                       "holes": [{"node_tokens": self._nodes(h)} for h in holes]})
        return token

    def line(self, points: np.ndarray) -> str:
        token = self._token("line")
        self.layers["line"].append({"token": token, "node_tokens": self._nodes(points)})
        return token

    def lane(self, layer: str, start: np.ndarray, end: np.ndarray, half_width: float) -> str:
        token = self._token(layer)
        direction = (end - start) / np.linalg.norm(end - start)
        normal = np.array([-direction[1], direction[0]])
        outline = np.array([start + half_width * normal, end + half_width * normal,
                            end - half_width * normal, start - half_width * normal])
        record = {"token": token, "polygon_token": self.polygon(outline)}
        if layer == "lane":
            record.update(lane_type="CAR", from_edge_line_token=None, to_edge_line_token=None,
                          left_lane_divider_segments=[], right_lane_divider_segments=[])
        self.layers[layer].append(record)
        yaw = float(np.arctan2(direction[1], direction[0]))
        self.arclines[token] = [{"start_pose": [*map(float, start), yaw],
                                 "end_pose": [*map(float, end), yaw], "shape": "LSL",
                                 "radius": 999.0,
                                 "segment_length": [0.0, float(np.linalg.norm(end - start)),
                                                    0.0]}]
        self.connectivity[token] = {"incoming": [], "outgoing": []}
        return token

    def write(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {"version": "1.3", "canvas_edge": [3000.0, 3000.0], **self.layers,
                  "arcline_path_3": self.arclines, "connectivity": self.connectivity}
        path.write_text(json.dumps(record))


def _rectangle(centre: np.ndarray, along: np.ndarray, length: float, width: float) -> np.ndarray:
    normal = np.array([-along[1], along[0]])
    return np.array([centre + s * length / 2 * along + t * width / 2 * normal
                     for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


@pytest.fixture(scope="module")
def expansion(nusc, tmp_path_factory):
    """A dataroot whose maps/ has the expansion file (and nothing else), and the geometry."""
    scene = next(s for s in nusc.scene if s["name"] == SCENE)
    sample = nusc.get("sample", scene["first_sample_token"])
    pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])[
        "ego_pose_token"])
    origin = np.asarray(pose["translation"][:2])
    along = np.array([1.0, 0.0])
    left = np.array([0.0, 1.0])
    g = {"lane": (origin - 20 * along, origin + 20 * along),
         "connector": (origin + 20 * along, origin + 30 * along),
         "road": _rectangle(origin + 5 * along, along, 60.0, 14.0),
         "crossing": _rectangle(origin + 10 * along, along, 4.0, 6.0),
         "drivable": _rectangle(origin + 5 * along, along, 70.0, 30.0),
         "hole": _rectangle(origin + 11 * left, along, 3.0, 3.0),
         "divider": np.array([origin - 20 * along + 1.75 * left, origin + 20 * along
                              + 1.75 * left])}
    writer = _Writer()
    writer.lane("lane", *g["lane"], 1.75)
    writer.lane("lane_connector", *g["connector"], 1.75)
    writer.lane("lane", origin + 5000 * along, origin + 5040 * along, 1.75)  # far away
    writer.layers["road_segment"].append({"token": "segment", "polygon_token":
                                          writer.polygon(g["road"]), "is_intersection": False,
                                          "drivable_area_token": "area"})
    writer.layers["ped_crossing"].append({"token": "crossing", "polygon_token":
                                          writer.polygon(g["crossing"]),
                                          "road_segment_token": "segment"})
    writer.layers["drivable_area"].append({"token": "area", "polygon_tokens": [
        writer.polygon(g["drivable"], (g["hole"],))]})
    writer.layers["lane_divider"].append({"token": "ld", "line_token": writer.line(g["divider"]),
                                          "lane_divider_segments": []})
    writer.layers["road_divider"].append({"token": "rd", "road_segment_token": "segment",
                                          "line_token": writer.line(g["divider"] + 5 * left)})
    root = tmp_path_factory.mktemp("expansion")
    writer.write(root / "maps" / "expansion" / f"{LOCATION}.json")
    return root, g


def _distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    import shapely

    return shapely.distance(shapely.LineString(line), shapely.points(points))


def test_expansion_source_reads_every_layer_through_the_devkit(nusc, expansion):
    root, g = expansion
    source = NuScenesExpansionMapSource.from_nuscenes(nusc, root)
    assert source.map_name(SCENE) == f"nuscenes-map-expansion/{LOCATION}"
    assert source.map_name("scene-0103") is None  # boston-seaport: no file
    chunks = source.chunks(SCENE, 10.0, 11)
    kinds = {name: chunks.points[chunks.kind == POLYLINE_KINDS.index(name)]
             for name in POLYLINE_KINDS}
    assert all(len(kinds[name]) for name in POLYLINE_KINDS), {k: len(v) for k, v in kinds.items()}
    # The lane: 4 chunks of 10 m on its centerline (the far lane 5 km away is not taken).
    lane = kinds["lane"].reshape(-1, 2)
    assert len(kinds["lane"]) == 4
    assert _distance_to_polyline(lane, np.stack(g["lane"])).max() < 1e-6
    np.testing.assert_allclose(lane[[0, -1]], np.stack(g["lane"]), atol=1e-6)
    assert _distance_to_polyline(kinds["lane_connector"].reshape(-1, 2),
                                 np.stack(g["connector"])).max() < 1e-6
    assert _distance_to_polyline(kinds["lane_divider"].reshape(-1, 2), g["divider"]).max() < 1e-9
    closed = lambda ring: np.concatenate([ring, ring[:1]])  # noqa: E731
    # Road boundary: the outline of road segment U lanes (the lanes lie inside the segment).
    assert _distance_to_polyline(kinds["road_boundary"].reshape(-1, 2),
                                 closed(g["road"])).max() < 1e-6
    assert kinds["road_boundary"].reshape(-1, 2)[:, 0].ptp() == pytest.approx(60.0)
    assert _distance_to_polyline(kinds["ped_crossing"].reshape(-1, 2),
                                 closed(g["crossing"])).max() < 1e-6
    assert len(source.lane_polygons(SCENE)) == 1
    (area,) = source.drivable_areas(SCENE)
    assert len(area.holes) == 1 and len(area.exterior) == 5


def test_pdm_lite_uses_the_drivable_area_layer(nusc, expansion):
    root, g = expansion
    source = NuScenesExpansionMapSource.from_nuscenes(nusc, root)
    geometry = lane_geometry(source, SCENE, PDMLiteConfig())
    assert geometry is not None and geometry.uses_road_area
    origin = g["lane"][0] + [20.0, 0.0]
    left = np.array([0.0, 1.0])
    points = np.stack([origin,                       # on the lane
                       origin + 11 * left,           # in the drivable area's hole
                       origin + 13.5 * left,         # drivable area only (outside the road)
                       origin + 20 * left])          # outside everything
    assert geometry.in_drivable(points).tolist() == [True, False, True, False]


def _linked_dataroot(dataroot: Path, root: Path, expansion_root: Path | None) -> Path:
    """A dataroot of links to the bundled tables, lanes files and, optionally, the expansion."""
    (root / "maps").mkdir(parents=True)
    (root / "v1.0-mini").symlink_to(dataroot / "v1.0-mini")
    for path in (dataroot / "maps").iterdir():
        if path.suffix == ".png" or (expansion_root is not None and path.suffix == ".json"):
            (root / "maps" / path.name).symlink_to(path)
    if expansion_root is not None:
        (root / "maps" / "expansion").symlink_to(expansion_root / "maps" / "expansion")
    return root


@pytest.mark.slow
def test_data_build_prefers_the_expansion_and_warns_without_a_map(dataroot, expansion, tmp_path,
                                                                  caplog, capsys):
    from stabledrive.cli import main
    from stabledrive.data.cache import PlanningCache, build_cache

    root = _linked_dataroot(dataroot, tmp_path / "root", expansion[0])
    cache = PlanningCache.open(build_cache(root, "v1.0-mini", tmp_path / "cache",
                                           show_progress=False))
    sources = cache.manifest["map_sources"]
    assert sources[SCENE] == f"nuscenes-map-expansion/{LOCATION}"
    assert sources["scene-0103"] == "lanes-json"
    assert cache.manifest["scene_locations"][SCENE] == LOCATION
    rows = cache.scene_indices([SCENE])
    a = cache.arrays
    offsets = cache.offsets["map_counts"]
    i = rows[0]
    kinds = a["map_kind"][offsets[i]:offsets[i + 1]]
    assert POLYLINE_KINDS.index("ped_crossing") not in kinds  # the planner does not embed them
    lane = a["map_points"][offsets[i]:offsets[i + 1]][kinds == POLYLINE_KINDS.index("lane")]
    # The cache is in the lidar frame: the map line (z = 0 in the global frame) moved there.
    ends = np.concatenate([np.stack(expansion[1]["lane"]), [[0.0, 1.0]] * 2], axis=1)
    expected = (np.linalg.inv(a["lidar2global"][i]) @ ends.T).T[:, :2]
    assert len(lane) and _distance_to_polyline(lane.reshape(-1, 2), expected).max() < 1e-3
    bare = _linked_dataroot(dataroot, tmp_path / "bare", None)
    with caplog.at_level(logging.WARNING, logger="stabledrive"):
        build_cache(bare, "v1.0-mini", tmp_path / "bare-cache", show_progress=False)
    assert "10 of 10 scenes have no map" in caplog.text
    assert main(["data", "info", "--cache", str(tmp_path / "bare-cache")]) == 0
    out = capsys.readouterr().out
    assert "scenes with a map: 0/10" in out and "NO MAP: 10 scene(s)" in out


def test_default_source_falls_back_to_the_bundled_lanes(nusc, dataroot):
    source = default_map_source(nusc, dataroot)
    assert isinstance(source, MapSourceChain)
    assert source.map_name(SCENE) == "lanes-json"  # the bundled data has no expansion
    assert source.drivable_areas(SCENE) == [] and len(source.lane_polygons(SCENE)) > 0


def test_an_outdated_expansion_file_is_one_clear_error(nusc, tmp_path):
    path = tmp_path / "maps" / "expansion" / f"{LOCATION}.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"version": "1.2", "canvas_edge": [1.0, 1.0]}))
    source = NuScenesExpansionMapSource.from_nuscenes(nusc, tmp_path)
    with pytest.raises(ValueError, match=r"singapore-onenorth\.json: not a usable nuScenes map "
                                         r"expansion file: .*outdated map version"):
        source.chunks(SCENE, 10.0, 11)


def test_map_source_for_cache_gives_each_scene_its_own_ego_positions(mini_cache):
    # The positions are grouped in one pass (issue #25); each scene's must be its samples'
    # lidar origins in cache order.
    from stabledrive.data.map_expansion import map_source_for_cache

    expansion = map_source_for_cache(mini_cache).sources[0]
    names = mini_cache.arrays["scene_name"]
    assert sorted(expansion.scene_positions) == sorted(set(names.tolist()))
    for name, positions in expansion.scene_positions.items():
        rows = [i for i, n in enumerate(names.tolist()) if n == name]
        np.testing.assert_array_equal(positions, mini_cache.arrays["lidar2global"][rows, :2, 3])
