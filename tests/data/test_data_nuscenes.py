"""The nuScenes adapter against an independent computation from the raw tables.

The reference here reads the JSON tables directly and uses pyquaternion and the devkit's own
``get_sample_data`` boxes (the upstream convention for future boxes); it shares no code with
``stabledrive.data``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

TOL_M = 1e-6


def _pose(translation, rotation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Quaternion(rotation).rotation_matrix
    m[:3, 3] = translation
    return m


@pytest.fixture(scope="module")
def reference(dataroot: Path):
    """Per scene: sample tokens in order and lidar poses, from the raw JSON tables."""
    tables = {name: json.loads((dataroot / "v1.0-mini" / f"{name}.json").read_text())
              for name in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                           "sensor")}
    sample = {s["token"]: s for s in tables["sample"]}
    ego = {e["token"]: e for e in tables["ego_pose"]}
    calib = {c["token"]: c for c in tables["calibrated_sensor"]}
    sensor = {s["token"]: s for s in tables["sensor"]}
    lidar_sd = {}
    for sd in tables["sample_data"]:
        channel = sensor[calib[sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]
        if sd["is_key_frame"] and channel == "LIDAR_TOP":
            lidar_sd[sd["sample_token"]] = sd
    scenes = {}
    for scene in tables["scene"]:
        tokens, poses = [], []
        token = scene["first_sample_token"]
        while token:
            sd = lidar_sd[token]
            e, c = ego[sd["ego_pose_token"]], calib[sd["calibrated_sensor_token"]]
            poses.append(_pose(e["translation"], e["rotation"]) @ _pose(c["translation"],
                                                                         c["rotation"]))
            tokens.append(token)
            token = sample[token]["next"]
        scenes[scene["name"]] = (tokens, np.stack(poses), [lidar_sd[t]["token"] for t in tokens])
    return scenes


def test_counts_match_the_raw_tables(mini_cache, reference):
    assert mini_cache.num_samples == 404 == sum(len(t) for t, _, _ in reference.values())
    assert len(mini_cache.manifest["scenes"]) == 10
    complete = mini_cache.arrays["ego_future_mask"].all(axis=1)
    expected_complete = sum(max(0, len(t) - 12) for t, _, _ in reference.values())
    assert complete.sum() == expected_complete == 284


def test_ego_futures_commands_and_history_match(mini_cache, reference):
    a = mini_cache.arrays
    expected_commands = []
    for name, (tokens, poses, _) in reference.items():
        for i, token in enumerate(tokens):
            k = mini_cache.token_index[token]
            assert a["scene_name"][k] == name
            inv = np.linalg.inv(poses[i])
            future = []
            for h in range(1, 13):
                j = min(i + h, len(tokens) - 1)
                future.append((inv @ poses[j])[:2, 3])
            future = np.asarray(future)
            np.testing.assert_allclose(a["ego_future_xy"][k], future, atol=TOL_M, rtol=0)
            np.testing.assert_array_equal(a["ego_future_mask"][k],
                                          [i + h < len(tokens) for h in range(1, 13)])
            x = future[-1, 0]
            command = 0 if x >= 2.0 else (1 if x <= -2.0 else 2)
            assert a["command"][k] == command
            expected_commands.append(command)
            np.testing.assert_allclose(np.cumsum(a["ego_future_increments"][k], axis=0), future,
                                       atol=TOL_M, rtol=0)
            for back in range(1, 5):
                assert a["ego_history_mask"][k, back - 1] == (i - back >= 0)
                if i - back >= 0:
                    np.testing.assert_allclose(a["ego_history_xy"][k, back - 1],
                                               (inv @ poses[i - back])[:2, 3], atol=TOL_M,
                                               rtol=0)
    complete = a["ego_future_mask"].all(axis=1)
    counts = np.bincount(a["command"][complete].astype(int), minlength=3)
    assert counts.sum() == 284 and counts.tolist() == [32, 56, 196]


def test_future_boxes_match_devkit_boxes(mini_cache, reference, nusc):
    a = mini_cache.arrays
    offsets = mini_cache.offsets["fut_box_counts"]
    checked = 0
    for tokens, poses, sd_tokens in reference.values():
        own = []
        for sd_token in sd_tokens:
            _, boxes, _ = nusc.get_sample_data(sd_token)
            own.append([(b.center, b.wlh, b.orientation.yaw_pitch_roll[0],
                         nusc.get("sample_annotation", b.token)["num_lidar_pts"])
                        for b in boxes])
        for i, token in enumerate(tokens):
            k = mini_cache.token_index[token]
            for h in range(12):
                j = i + h + 1
                rows = slice(offsets[k * 12 + h], offsets[k * 12 + h + 1])
                got = a["fut_boxes"][rows]
                pts = a["fut_box_num_lidar_pts"][rows]
                if j >= len(tokens):
                    assert len(got) == 0
                    continue
                m = np.linalg.inv(poses[i]) @ poses[j]
                expected = []
                for center, wlh, yaw, n in own[j]:
                    c = m[:3, :3] @ center + m[:3, 3]
                    direction = m[:2, :2] @ np.array([np.cos(yaw), np.sin(yaw)])
                    expected.append([c[0], c[1], wlh[1], wlh[0],
                                     np.arctan2(direction[1], direction[0]), n])
                expected = np.asarray(expected).reshape(-1, 6)
                assert len(got) == len(expected)
                order_got = np.lexsort((got[:, 1], got[:, 0]))
                order_exp = np.lexsort((expected[:, 1], expected[:, 0]))
                np.testing.assert_allclose(got[order_got, :4], expected[order_exp, :4],
                                           atol=TOL_M, rtol=0)
                yaw_diff = np.angle(np.exp(1j * (got[order_got, 4] - expected[order_exp, 4])))
                assert np.abs(yaw_diff).max(initial=0) < 1e-9
                np.testing.assert_array_equal(pts[order_got], expected[order_exp, 5])
                checked += len(got)
    assert checked == len(a["fut_boxes"]) > 100_000


def test_agents_are_current_annotations_with_backward_velocity(mini_cache, reference, nusc):
    a = mini_cache.arrays
    offsets = mini_cache.offsets["agent_counts"]
    tokens, poses, _ = reference["scene-0103"]
    for i in (0, 5, 20):
        k = mini_cache.token_index[tokens[i]]
        rows = slice(offsets[k], offsets[k + 1])
        anns = [nusc.get("sample_annotation", t) for t in nusc.get("sample", tokens[i])["anns"]]
        assert offsets[k + 1] - offsets[k] == len(anns)
        inv = np.linalg.inv(poses[i])
        by_instance = {ann["instance_token"]: ann for ann in anns}
        for r, instance in zip(range(rows.start, rows.stop), a["agent_instance"][rows]):
            ann = by_instance[instance]
            centre = inv[:3, :3] @ np.asarray(ann["translation"]) + inv[:3, 3]
            np.testing.assert_allclose(a["agent_xy"][r], centre[:2], atol=TOL_M)
            np.testing.assert_allclose(a["agent_size"][r], [ann["size"][1], ann["size"][0],
                                                            ann["size"][2]])
            has_prev = bool(ann["prev"]) and i > 0
            assert a["agent_velocity_mask"][r] == has_prev
            if has_prev:
                prev = nusc.get("sample_annotation", ann["prev"])
                dt = (nusc.get("sample", tokens[i])["timestamp"]
                      - nusc.get("sample", tokens[i - 1])["timestamp"]) * 1e-6
                v = inv[:2, :2] @ (np.asarray(ann["translation"][:2]) -
                                   np.asarray(prev["translation"][:2])) / dt
                np.testing.assert_allclose(a["agent_velocity"][r], v, atol=1e-6)


def test_continuity_flags(mini_cache):
    a = mini_cache.arrays
    first = a["index_in_scene"] == 0
    assert not a["continuous"][first].any()
    assert a["continuous"][~first].all()  # keyframes are ~0.5 s apart inside every scene


def test_agent_futures_and_histories_follow_the_annotation_chains(mini_cache, reference, nusc):
    """Futures/histories against the raw next/prev chains, moved into the current frame."""
    a = mini_cache.arrays
    offsets = mini_cache.offsets["agent_counts"]
    T, Hh = mini_cache.data_config.horizon_steps, mini_cache.data_config.history_steps
    tokens, poses, _ = reference["scene-0103"]
    checked = 0
    for i in (3, 10, 27):
        k = mini_cache.token_index[tokens[i]]
        inv = np.linalg.inv(poses[i])
        by_instance = {nusc.get("sample_annotation", t)["instance_token"]: t
                       for t in nusc.get("sample", tokens[i])["anns"]}
        for r in range(offsets[k], offsets[k + 1]):
            start = by_instance[a["agent_instance"][r]]
            for link, steps, xy, mask, step_sign in (
                    ("next", T, a["agent_future_xy"][r], a["agent_future_mask"][r], 1),
                    ("prev", Hh, a["agent_history_xy"][r], a["agent_history_mask"][r], -1)):
                ann = nusc.get("sample_annotation", start)
                for h in range(steps):
                    token = ann[link]
                    expected_sample = tokens[i + step_sign * (h + 1)] \
                        if 0 <= i + step_sign * (h + 1) < len(tokens) else None
                    if token:
                        ann = nusc.get("sample_annotation", token)
                    if not token or ann["sample_token"] != expected_sample:
                        assert not mask[h:].any(), (r, link, h)
                        break
                    assert mask[h], (r, link, h)
                    centre = inv[:3, :3] @ np.asarray(ann["translation"]) + inv[:3, 3]
                    np.testing.assert_allclose(xy[h], centre[:2], atol=TOL_M)
                    checked += 1
    assert checked > 1000


def test_map_points_lie_on_the_scene_lanes(mini_cache, reference, dataroot):
    """Cached polyline points lie on lanes_<scene>.json moved into the lidar frame.

    The global polylines are points (x, y, 0) moved by the full 3-D inv(lidar2global), x and y
    kept (the lidar is tilted, so a 2-D transform would be off by centimetres).
    """
    from shapely.geometry import LineString, Point
    from shapely.ops import unary_union

    scene = "scene-0916"
    record = json.loads((dataroot / "maps" / f"lanes_{scene}.json").read_text())
    polylines = [np.asarray(lane["centerline"])[:, :2] for lane in record["lanes"]]
    polylines += [np.asarray(line["polyline"])[:, :2] for line in record["lines"]]
    tokens, poses, _ = reference[scene]
    offsets = mini_cache.offsets["map_counts"]
    for i in (0, 20):
        k = mini_cache.token_index[tokens[i]]
        points = mini_cache.arrays["map_points"][offsets[k]:offsets[k + 1]].reshape(-1, 2)
        assert len(points) > 0 and np.linalg.norm(points, axis=-1).min() < 10.0
        inv = np.linalg.inv(poses[i])
        local = []
        for line in polylines:
            xyz = np.concatenate([line, np.zeros((len(line), 1))], axis=1)
            moved = (inv[:3, :3] @ xyz.T).T + inv[:3, 3]
            if len(moved) >= 2:
                local.append(LineString(moved[:, :2]))
        network = unary_union(local)
        distances = [network.distance(Point(p)) for p in points.astype(np.float64)]
        assert max(distances) < 2e-3, max(distances)
