"""A trainval-sized stand-in for nuScenes: the bundled scenes replicated in the official format.

``replicate_nuscenes(source, out, factor)`` writes a dataroot ``out`` whose
``v1.0-trainval/*.json`` hold ``factor`` copies of every scene of ``source`` (the bundled
``v1.0-mini`` keyframes). Copy 0 is the source itself (same tokens, poses and times); copy r >= 1
has:

* fresh tokens for every scene, sample, sample_data, ego_pose, sample_annotation and instance
  row (md5 of ``stabledrive-scale/<r>/<source token>``; every reference is rewritten the same
  way, so ``prev``/``next`` chains, ``first_*``/``last_*`` and ``ego_pose_token`` stay linked);
* every global x/y (ego poses, annotations, the scene's lanes file) moved by ``r *
  REPLICA_OFFSET_M``, and every timestamp by ``r * REPLICA_OFFSET_US`` (replicas never overlap
  in space or time); rotations, sizes, point counts, calibrations and logs as in the source;
* a scene name from the official trainval split lists: a copy of a scene takes the next unused
  name of the split its source scene belongs to (``train`` or ``val``), the other split's when
  that one is used up; copy 0 keeps its real name. At factor 85 that uses all 850 names, so the
  cache's ``val`` split has the official 150 scenes (~6,000 samples) and ``train`` 700.

Camera ``sample_data`` rows keep their relative file names; ``out/samples`` is a symlink to the
source's images and ``out/maps/<token>.png`` to its placeholder map masks, so no image is copied.
Each copy's ``maps/lanes_<scene>.json`` is the source scene's, moved by the same offset.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Callable, Iterator

from stabledrive.outputs import make_folder, open_output

SOURCE_VERSION = "v1.0-mini"
VERSION = "v1.0-trainval"
#: Global x/y shift of copy r: r times this [m] (nuScenes maps span < 4 km).
REPLICA_OFFSET_M = (10_000.0, 5_000.0)
#: Timestamp shift of copy r: r times this [µs] (about 1.2 days; a scene lasts ~20 s).
REPLICA_OFFSET_US = 100_000_000_000
#: Tables whose rows are copied per replica with fresh tokens; the others are shared as they are.
REPLICATED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "sample_annotation",
                     "instance")
SHARED_TABLES = ("category", "attribute", "visibility", "sensor", "calibrated_sensor", "log",
                 "map")
#: Fields that hold a token of a replicated table (rewritten per copy; '' stays '').
TOKEN_FIELDS = ("token", "scene_token", "sample_token", "sample_data_token", "ego_pose_token",
                "instance_token", "first_sample_token", "last_sample_token",
                "first_annotation_token", "last_annotation_token", "prev", "next")


def fresh_token(replica: int, token: str) -> str:
    """The token of ``token``'s row in copy ``replica`` (copy 0 keeps it)."""
    if replica == 0 or not token:
        return token
    return hashlib.md5(f"stabledrive-scale/{replica}/{token}".encode()).hexdigest()


def scene_names(source_scenes: list[dict[str, Any]], factor: int) -> list[list[str]]:
    """Names [replica][scene] of every copy, drawn from the official trainval split lists."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    pools = {"train": list(splits["train"]), "val": list(splits["val"])}
    if factor * len(source_scenes) > len(pools["train"]) + len(pools["val"]):
        raise ValueError(f"factor {factor}: {factor * len(source_scenes)} scenes need more than "
                         f"the {len(pools['train']) + len(pools['val'])} trainval scene names")
    home = {}
    for scene in source_scenes:
        home[scene["name"]] = "val" if scene["name"] in pools["val"] else "train"
        if scene["name"] in pools[home[scene["name"]]]:
            pools[home[scene["name"]]].remove(scene["name"])
    names = [[scene["name"] for scene in source_scenes]]
    for _ in range(1, factor):
        row = []
        for scene in source_scenes:
            split = home[scene["name"]]
            pool = pools[split] or pools["train" if split == "val" else "val"]
            row.append(pool.pop(0))
        names.append(row)
    return names


def _retoken(row: dict[str, Any], replica: int) -> dict[str, Any]:
    out = dict(row)
    for field in TOKEN_FIELDS:
        if field in out:
            out[field] = fresh_token(replica, out[field])
    return out


def _shift_xy(point: list[float], replica: int) -> list[float]:
    """[x, y, ...] moved by copy ``replica``'s offset (other entries as they are)."""
    dx, dy = REPLICA_OFFSET_M
    return [point[0] + replica * dx, point[1] + replica * dy, *point[2:]]


def _copy_row(table: str, row: dict[str, Any], replica: int, name: str | None
              ) -> dict[str, Any]:
    """Row ``row`` of ``table`` in copy ``replica`` (``name``: the scene name, scene rows)."""
    out = _retoken(row, replica)
    if "timestamp" in out:
        out["timestamp"] = int(out["timestamp"]) + replica * REPLICA_OFFSET_US
    if table in ("ego_pose", "sample_annotation"):
        out["translation"] = _shift_xy(out["translation"], replica)
    if table == "scene":
        assert name is not None
        out["name"] = name
    return out


def _write_json_rows(path: Path, rows: Iterator[dict[str, Any]]) -> int:
    """Write a JSON list row by row (compact, like the bundled tables); returns the count."""
    count = 0
    with open_output(path) as handle:
        handle.write("[")
        for row in rows:
            handle.write(("," if count else "") + json.dumps(row, separators=(",", ":")))
            count += 1
        handle.write("]")
    return count


def _shifted_lanes(record: dict[str, Any], replica: int, name: str, token: str
                   ) -> dict[str, Any]:
    def points(values: list[list[float]] | None) -> list[list[float]] | None:
        return None if values is None else [_shift_xy(p, replica) for p in values]

    out = dict(record, scene_name=name, scene_token=token,
               query_center_xy=_shift_xy(record["query_center_xy"], replica))
    out["lanes"] = [dict(lane, centerline=points(lane["centerline"]),
                         boundary_polygon=points(lane.get("boundary_polygon")))
                    for lane in record.get("lanes", [])]
    out["lines"] = [dict(line, polyline=points(line["polyline"]))
                    for line in record.get("lines", [])]
    return out


def replicate_nuscenes(source: str | Path, out: str | Path, factor: int,
                       progress: Callable[[str], None] | None = None) -> Path:
    """Write the ``factor``-times dataroot described in the module docstring into ``out``.

    Args:
        source: a dataroot with ``v1.0-mini`` tables (the bundled one).
        out: the dataroot to write (created; its tables are replaced if present).
        factor: copies of every source scene, >= 1.
        progress: called with one line per table written.

    Returns:
        ``out``; open it with ``NuScenes(version="v1.0-trainval", dataroot=out)``.
    """
    if factor < 1:
        raise ValueError(f"factor must be >= 1 (got {factor})")
    source, out = Path(source), Path(out)
    tables = {t: json.loads((source / SOURCE_VERSION / f"{t}.json").read_text())
              for t in REPLICATED_TABLES + SHARED_TABLES}
    names = scene_names(tables["scene"], factor)
    table_dir = make_folder(out / VERSION)
    for table in SHARED_TABLES:
        _write_json_rows(table_dir / f"{table}.json", iter(tables[table]))
    for table in REPLICATED_TABLES:
        def rows(table: str = table) -> Iterator[dict[str, Any]]:
            for replica in range(factor):
                for s, row in enumerate(tables[table]):
                    name = names[replica][s] if table == "scene" else None
                    yield _copy_row(table, row, replica, name)

        count = _write_json_rows(table_dir / f"{table}.json", rows())
        if progress:
            progress(f"{table}.json: {count} rows")
    maps = make_folder(out / "maps")
    for record in tables["map"]:
        _link(source / record["filename"], out / record["filename"])
    _link(source / "samples", out / "samples")
    for s, scene in enumerate(tables["scene"]):
        lanes_path = source / "maps" / f"lanes_{scene['name']}.json"
        if not lanes_path.is_file():
            continue
        record = json.loads(lanes_path.read_text())
        for replica in range(factor):
            name = names[replica][s]
            with open_output(maps / f"lanes_{name}.json") as handle:
                handle.write(json.dumps(_shifted_lanes(record, replica, name,
                                                       fresh_token(replica, scene["token"])),
                                        separators=(",", ":")))
    if progress:
        progress(f"maps: {factor} lanes file(s) per source scene")
    return out


def _link(target: Path, link: Path) -> None:
    """``link`` -> ``target`` (absolute), replacing an old link; images are never copied."""
    if link.is_symlink():
        link.unlink()
    os.symlink(target.resolve(), link)
