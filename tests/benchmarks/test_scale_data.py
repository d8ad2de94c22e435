"""The trainval-scale stand-in of ``benchmarks/scale_data.py``, at x2 on the bundled data."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

from scale_data import (REPLICA_OFFSET_M, REPLICA_OFFSET_US, VERSION,  # noqa: E402
                        fresh_token, replicate_nuscenes)

FACTOR = 2


@pytest.fixture(scope="module")
def replicated(dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return replicate_nuscenes(dataroot, tmp_path_factory.mktemp("scale") / "x2", FACTOR)


@pytest.fixture(scope="module")
def nusc2(replicated: Path):
    from stabledrive.data.nuscenes import load_nuscenes

    return load_nuscenes(replicated, VERSION)


def _table(root: Path, version: str, name: str) -> list[dict]:
    return json.loads((root / version / f"{name}.json").read_text())


def test_every_replicated_table_doubles_with_unique_tokens(dataroot, replicated, nusc2):
    for name in ("scene", "sample", "sample_data", "ego_pose", "sample_annotation", "instance"):
        source = _table(dataroot, "v1.0-mini", name)
        rows = getattr(nusc2, name)
        assert len(rows) == FACTOR * len(source), name
        assert len({r["token"] for r in rows}) == len(rows), name
        assert _table(replicated, VERSION, name)[:len(source)] == source, f"{name}: copy 0"
    for name in ("calibrated_sensor", "log", "map", "sensor", "category"):
        assert len(getattr(nusc2, name)) == len(_table(dataroot, "v1.0-mini", name)), name


def test_scene_names_come_from_the_official_split_of_their_source(dataroot, nusc2):
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    names = [s["name"] for s in nusc2.scene]
    assert len(set(names)) == len(names)
    source = _table(dataroot, "v1.0-mini", "scene")
    for s, scene in enumerate(source):
        split = "val" if scene["name"] in splits["val"] else "train"
        assert names[s] == scene["name"]
        assert names[len(source) + s] in splits[split]


def test_a_copy_is_its_source_moved_in_space_and_time(nusc2):
    first, copy = nusc2.scene[0], nusc2.scene[len(nusc2.scene) // FACTOR]
    assert copy["first_sample_token"] == fresh_token(1, first["first_sample_token"])
    token, copy_token, count = first["first_sample_token"], copy["first_sample_token"], 0
    while token:  # the prev/next chains of both scenes walk in step
        sample, twin = nusc2.get("sample", token), nusc2.get("sample", copy_token)
        assert twin["timestamp"] == sample["timestamp"] + REPLICA_OFFSET_US
        pose = nusc2.get("ego_pose", nusc2.get("sample_data",
                                               sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        moved = nusc2.get("ego_pose", nusc2.get("sample_data",
                                                twin["data"]["LIDAR_TOP"])["ego_pose_token"])
        assert moved["translation"][:2] == [pose["translation"][0] + REPLICA_OFFSET_M[0],
                                            pose["translation"][1] + REPLICA_OFFSET_M[1]]
        assert moved["rotation"] == pose["rotation"]
        assert len(twin["anns"]) == len(sample["anns"])
        token, copy_token, count = sample["next"], twin["next"], count + 1
    assert copy_token == "" and count == first["nbr_samples"]


def test_planning_records_of_a_copy_equal_its_source(replicated, nusc2):
    from stabledrive.config import DataConfig
    from stabledrive.data.maps import LanesJsonMapSource
    from stabledrive.data.nuscenes import build_planning_arrays

    cameras = next(s for s in nusc2.scene if s["name"] == "scene-0916")
    copy = nusc2.scene[nusc2.scene.index(cameras) + len(nusc2.scene) // FACTOR]
    arrays = build_planning_arrays(nusc2, [cameras["name"], copy["name"]],
                                   LanesJsonMapSource(replicated / "maps"), DataConfig())
    S = cameras["nbr_samples"]
    assert len(arrays["sample_token"]) == 2 * S
    for key in ("ego_future_xy", "ego_history_xy", "agent_xy", "agent_future_xy",
                "fut_boxes", "map_points"):
        half = len(arrays[key]) // 2
        np.testing.assert_allclose(arrays[key][half:], arrays[key][:half], atol=1e-6,
                                   err_msg=key)
    for key in ("ego_future_mask", "command", "agent_counts", "map_counts", "agent_category"):
        half = len(arrays[key]) // 2
        np.testing.assert_array_equal(arrays[key][half:], arrays[key][:half], err_msg=key)
    from stabledrive.data.cameras import camera_arrays

    images = camera_arrays(nusc2, [str(t) for t in arrays["sample_token"]])
    np.testing.assert_array_equal(images["camera_image_path"][S:],
                                  images["camera_image_path"][:S])
    assert images["camera_present"].all()
    assert all((replicated / p).is_file() for p in images["camera_image_path"][S:].ravel())
