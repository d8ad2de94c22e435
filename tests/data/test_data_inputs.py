"""No future leakage into planner inputs, and one-line errors for bad input data."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from stabledrive.config import DataConfig
from stabledrive.data.cache import PlanningCache, build_cache
from stabledrive.data.nuscenes import DataError, load_nuscenes

VERSION = "v1.0-mini"

#: Cache arrays that are planner inputs (per sample or per agent/polyline row).
INPUT_FIELDS = ("timestamp_us", "lidar2global", "continuous", "ego_history_xy",
                "ego_history_mask", "agent_counts", "agent_xy", "agent_yaw", "agent_size",
                "agent_velocity", "agent_velocity_mask", "agent_category", "agent_history_xy",
                "agent_history_mask", "map_counts", "map_points", "map_kind")


def _copy_root(dataroot: Path, tmp: Path, edit: dict[str, object] | None = None,
               drop: tuple[str, ...] = ()) -> Path:
    """A dataroot under ``tmp`` whose tables link to the bundled ones, except edited/dropped."""
    root = tmp / "root"
    (root / VERSION).mkdir(parents=True)
    (root / "maps").symlink_to(dataroot / "maps")
    for table in (dataroot / VERSION).glob("*.json"):
        name = table.stem
        if name in drop:
            continue
        target = root / VERSION / table.name
        if edit and name in edit:
            value = edit[name]
            target.write_text(value if isinstance(value, str) else json.dumps(value))
        else:
            target.symlink_to(table)
    return root


def _table(dataroot: Path, name: str) -> list[dict]:
    return json.loads((dataroot / VERSION / f"{name}.json").read_text())


def test_perturbing_the_future_changes_no_planner_input(dataroot, tmp_path, mini_cache):
    """Move every ego pose and annotation after sample k of each scene; inputs <= k unchanged."""
    k = 15
    samples = _table(dataroot, "sample")
    by_scene: dict[str, list[dict]] = {}
    for s in sorted(samples, key=lambda s: s["timestamp"]):
        by_scene.setdefault(s["scene_token"], []).append(s)
    future = {s["token"] for seq in by_scene.values() for s in seq[k + 1:]}
    rng = np.random.default_rng(0)
    ego = _table(dataroot, "ego_pose")
    sample_data = {sd["ego_pose_token"]: sd["sample_token"] for sd in _table(dataroot,
                                                                             "sample_data")}
    for e in ego:
        if sample_data[e["token"]] in future:
            e["translation"] = [v + rng.uniform(-5, 5) for v in e["translation"][:2]] + [0.0]
            e["rotation"] = list(np.asarray(e["rotation"]) + rng.uniform(-0.05, 0.05, 4))
    anns = _table(dataroot, "sample_annotation")
    for ann in anns:
        if ann["sample_token"] in future:
            ann["translation"] = [v + rng.uniform(-3, 3) for v in ann["translation"]]
            ann["size"] = [v * 1.5 for v in ann["size"]]
            ann["num_lidar_pts"] = 0
    root = _copy_root(dataroot, tmp_path, {"ego_pose": ego, "sample_annotation": anns})
    perturbed = PlanningCache.open(build_cache(root, VERSION, tmp_path / "cache",
                                               show_progress=False))
    a, b = mini_cache.arrays, perturbed.arrays
    past = a["index_in_scene"] <= k
    assert past.sum() == 10 * (k + 1)
    rows = {"agent_counts": mini_cache.offsets["agent_counts"],
            "map_counts": mini_cache.offsets["map_counts"]}
    for name in INPUT_FIELDS:
        if name in ("agent_counts", "map_counts") or name.startswith(("ego", "timestamp",
                                                                      "lidar", "continuous")):
            np.testing.assert_array_equal(a[name][past], b[name][past], err_msg=name)
            continue
        counts = "map_counts" if name.startswith("map") else "agent_counts"
        off_a, off_b = rows[counts], perturbed.offsets[counts]
        for i in np.nonzero(past)[0]:
            np.testing.assert_array_equal(a[name][off_a[i]:off_a[i + 1]],
                                          b[name][off_b[i]:off_b[i + 1]], err_msg=name)
    # The perturbation did reach the targets: the test can fail.
    assert not np.allclose(a["ego_future_xy"][past], b["ego_future_xy"][past])


def test_missing_dataroot_and_tables(dataroot, tmp_path):
    with pytest.raises(DataError, match="dataroot not found"):
        load_nuscenes(tmp_path / "nope", VERSION)
    with pytest.raises(DataError, match="version folder not found"):
        load_nuscenes(tmp_path, VERSION)
    root = _copy_root(dataroot, tmp_path, drop=("ego_pose",))
    with pytest.raises(DataError, match="missing table.*ego_pose.json"):
        load_nuscenes(root, VERSION)


def test_truncated_json_names_the_file(dataroot, tmp_path):
    text = (dataroot / VERSION / "scene.json").read_text()
    root = _copy_root(dataroot, tmp_path, {"scene": text[: len(text) // 2]})
    with pytest.raises(DataError, match=r"scene\.json: invalid or truncated JSON"):
        load_nuscenes(root, VERSION)


def test_sample_without_lidar_keyframe(dataroot, tmp_path):
    sample_data = _table(dataroot, "sample_data")
    victim = sample_data[7]["sample_token"]
    root = _copy_root(dataroot, tmp_path, {"sample_data": sample_data[:7] + sample_data[8:]})
    with pytest.raises(DataError, match=f"sample {victim}.*no LIDAR_TOP"):
        build_cache(root, VERSION, tmp_path / "cache", show_progress=False)
    assert not (tmp_path / "cache").exists()


def test_non_increasing_timestamps(dataroot, tmp_path):
    samples = _table(dataroot, "sample")
    by_token = {s["token"]: s for s in samples}
    first = by_token[_table(dataroot, "scene")[0]["first_sample_token"]]
    second = by_token[first["next"]]
    second["timestamp"] = first["timestamp"]
    root = _copy_root(dataroot, tmp_path, {"sample": samples})
    with pytest.raises(DataError, match=f"timestamps not increasing at sample {second['token']}"):
        build_cache(root, VERSION, tmp_path / "cache", show_progress=False)


def test_cache_with_other_settings_is_refused(mini_cache_dir, dataroot, tmp_path):
    other = DataConfig(map_radius_m=30.0)
    with pytest.raises(DataError, match="other data settings.*map_radius_m"):
        PlanningCache.open(mini_cache_dir, expected=other)
    copy = tmp_path / "cache"
    shutil.copytree(mini_cache_dir, copy)
    with pytest.raises(DataError, match="other settings.*--force"):
        build_cache(dataroot, VERSION, copy, other, show_progress=False)
    assert PlanningCache.open(copy, expected=DataConfig()).num_samples == 404


def test_interrupted_build_leaves_no_cache(dataroot, tmp_path, monkeypatch):
    def explode(*args, **kwargs):
        raise KeyboardInterrupt("simulated interruption while writing")

    monkeypatch.setattr(np, "savez", explode)
    with pytest.raises(KeyboardInterrupt):
        build_cache(dataroot, VERSION, tmp_path / "cache", show_progress=False)
    assert not (tmp_path / "cache").exists()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(DataError, match="not a planning cache"):
        PlanningCache.open(tmp_path / "cache")


def test_continuity_flags_follow_the_raw_timestamps(mini_cache, dataroot):
    """Re-derived from sample.json: same scene and 0 < dt <= 1.0 s (the exact timestamps)."""
    samples = {s["token"]: s for s in _table(dataroot, "sample")}
    expected = {}
    for scene in _table(dataroot, "scene"):
        token, previous = scene["first_sample_token"], None
        while token:
            sample = samples[token]
            gap_s = None if previous is None else (sample["timestamp"] - previous) * 1e-6
            expected[token] = gap_s is not None and 0 < gap_s <= 1.0
            previous, token = sample["timestamp"], sample["next"]
    tokens = mini_cache.arrays["sample_token"].astype(str)
    got = dict(zip(tokens, mini_cache.arrays["continuous"].tolist()))
    assert got == expected
    # The bundled keyframes are 0.40-0.60 s apart: 404 samples - 10 scene starts.
    assert sum(expected.values()) == 394


@pytest.mark.parametrize("gap_s, continuous", [(1.0, True), (1.000001, False)])
def test_a_gap_over_one_second_is_a_discontinuity(dataroot, tmp_path, gap_s, continuous):
    samples = _table(dataroot, "sample")
    by_token = {s["token"]: s for s in samples}
    token = _table(dataroot, "scene")[0]["first_sample_token"]
    chain = []
    while token:
        chain.append(by_token[token])
        token = by_token[token]["next"]
    shift = round(gap_s * 1e6) - (chain[6]["timestamp"] - chain[5]["timestamp"])
    for sample in chain[6:]:
        sample["timestamp"] += shift
    root = _copy_root(dataroot, tmp_path, {"sample": samples})
    cache = PlanningCache.open(build_cache(root, VERSION, tmp_path / "cache",
                                           show_progress=False))
    flags = dict(zip(cache.arrays["sample_token"].astype(str), cache.arrays["continuous"]))
    assert bool(flags[chain[6]["token"]]) is continuous
    assert all(flags[s["token"]] for s in chain[1:6] + chain[7:])


def test_scene_rows_are_each_scenes_samples_in_cache_order(mini_cache):
    # One pass over the samples (issue #25) must give what scene_indices gives scene by scene.
    rows = mini_cache.scene_rows()
    assert list(rows) == sorted(mini_cache.manifest["scenes"])
    for name, indices in rows.items():
        assert indices.dtype == np.int64
        np.testing.assert_array_equal(indices, mini_cache.scene_indices([name]))
    assert sorted(np.concatenate(list(rows.values())).tolist()) == \
        list(range(mini_cache.num_samples))
