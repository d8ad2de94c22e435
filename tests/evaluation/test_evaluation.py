"""``stabledrive eval`` end to end on the bundled data: references, predictions, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stabledrive.config import EvalConfig
from stabledrive.evaluation.evaluate import (PredictionError, evaluate, evaluated_indices,
                                    load_predictions, reference_plans)


def _eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stabledrive", "eval", *args],
                          capture_output=True, text=True)


def test_gt_planner_has_zero_l2_and_collision(mini_cache_dir, tmp_path):
    run = _eval("--cache", str(mini_cache_dir), "--split", "mini_val", "--planner", "gt",
                "--out", str(tmp_path / "gt"))
    assert run.returncode == 0, run.stderr
    metrics = json.loads((tmp_path / "gt" / "metrics.json").read_text())
    assert metrics["num_samples"] == 57
    per_step = metrics["per_step"]
    assert [len(per_step[k]) for k in ("l2_m", "collision_rate", "tpc_momad_m",
                                       "tpc_aligned_m")] == [12, 12, 12, 11]
    assert max(per_step["l2_m"]) == 0.0 and max(per_step["collision_rate"]) == 0.0
    # GT plans of consecutive keyframes agree once aligned (to lidar tilt): a few mm.
    assert max(per_step["tpc_aligned_m"]) < 0.02
    for name in ("metrics.md", "per_sample.csv", "curves.png"):
        assert (tmp_path / "gt" / name).stat().st_size > 0
    rows = (tmp_path / "gt" / "per_sample.csv").read_text().splitlines()
    assert len(rows) == 58


def test_constant_velocity_is_the_last_displacement(mini_cache):
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("all"))
    plans = reference_plans(mini_cache, idx, "constant-velocity")
    a = mini_cache.arrays
    for row, i in enumerate(idx[:50]):
        if a["index_in_scene"][i] == 0:
            assert not plans[row].any()
            continue
        previous = np.linalg.inv(a["lidar2global"][i]) @ a["lidar2global"][i - 1]
        step = -previous[:2, 3]
        np.testing.assert_allclose(plans[row], np.outer(np.arange(1, 13), step), atol=1e-9)


def test_predictions_file_equals_reference_planner(mini_cache, mini_cache_dir, tmp_path):
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))
    plans = reference_plans(mini_cache, idx, "constant-velocity")
    tokens = mini_cache.arrays["sample_token"][idx]
    order = np.random.default_rng(0).permutation(len(idx))  # any order is accepted
    np.savez(tmp_path / "cv.npz", sample_tokens=tokens[order], plans=plans[order])
    run = _eval("--cache", str(mini_cache_dir), "--predictions", str(tmp_path / "cv.npz"),
                "--out", str(tmp_path / "pred"))
    assert run.returncode == 0, run.stderr
    ref = _eval("--cache", str(mini_cache_dir), "--planner", "constant-velocity", "--out",
                str(tmp_path / "ref"))
    assert ref.returncode == 0
    a = json.loads((tmp_path / "pred" / "metrics.json").read_text())
    b = json.loads((tmp_path / "ref" / "metrics.json").read_text())
    assert a["per_step"] == b["per_step"] and a["reporting"] == b["reporting"]
    compare = _eval("compare", str(tmp_path / "pred"), str(tmp_path / "ref"), "--out",
                    str(tmp_path / "cmp"))
    assert compare.returncode == 0, compare.stderr
    assert (tmp_path / "cmp" / "comparison.png").is_file()


@pytest.mark.parametrize("problem, message", [
    ("nan", "1 plan\\(s\\) with NaN/inf"),
    ("shape", "plans have 6 steps, the 6 s protocol needs 12"),
    ("duplicate", "1 duplicate sample token"),
    ("unknown", "2 sample token\\(s\\) not in cache"),
    ("missing", "3 evaluated sample\\(s\\) have no plan"),
    ("keys", "missing array"),
])
def test_bad_predictions_are_refused(mini_cache, tmp_path, problem, message):
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))
    tokens = mini_cache.arrays["sample_token"][idx].astype("U40")
    plans = reference_plans(mini_cache, idx, "gt")
    arrays = {"sample_tokens": tokens, "plans": plans}
    if problem == "nan":
        plans[4, 3, 1] = np.nan
    elif problem == "shape":
        arrays["plans"] = plans[:, :6]
    elif problem == "duplicate":
        tokens[1] = tokens[0]
    elif problem == "unknown":
        arrays["sample_tokens"] = np.concatenate([tokens, ["nope1", "nope2"]])
        arrays["plans"] = np.concatenate([plans, plans[:2]])
    elif problem == "missing":
        arrays = {"sample_tokens": tokens[3:], "plans": plans[3:]}
    elif problem == "keys":
        arrays = {"tokens": tokens, "plans": plans}
    np.savez(tmp_path / "p.npz", **arrays)
    with pytest.raises(PredictionError, match=message):
        load_predictions(tmp_path / "p.npz", mini_cache, idx)


def test_failed_eval_writes_no_metrics(mini_cache_dir, tmp_path):
    np.savez(tmp_path / "p.npz", sample_tokens=np.array(["x"]), plans=np.zeros((1, 12, 2)))
    run = _eval("--cache", str(mini_cache_dir), "--predictions", str(tmp_path / "p.npz"),
                "--out", str(tmp_path / "out"))
    assert run.returncode == 2 and "not in cache" in run.stderr
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_reporting_styles_follow_their_definitions(mini_cache):
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("all"))
    _, summary = evaluate(mini_cache, idx, reference_plans(mini_cache, idx, "stationary"),
                          EvalConfig())
    l2 = np.asarray(summary["per_step"]["l2_m"])
    paper = summary["reporting"]["paper_per_horizon"]["l2_m"]
    momad = summary["reporting"]["momad_cumulative"]["l2_m"]
    assert paper["3s"] == pytest.approx(l2[5])
    assert paper["avg"] == pytest.approx(l2[1::2].mean())
    assert momad["3s"] == pytest.approx(l2[:6].mean())
    assert momad["avg"] == pytest.approx(np.mean([l2[:2].mean(), l2[:4].mean(), l2[:6].mean()]))


def test_pdms_lite_protocol_through_the_cli(mini_cache_dir, tmp_path):
    run = _eval("--cache", str(mini_cache_dir), "--planner", "gt", "--protocol", "pdms-lite",
                "--out", str(tmp_path / "lite"))
    assert run.returncode == 0, run.stderr
    assert "UNOFFICIAL" in run.stdout
    metrics = json.loads((tmp_path / "lite" / "pdm_lite_metrics.json").read_text())
    assert metrics["v1_lite"]["score"]["mean"] > 0.95
    assert not (tmp_path / "lite" / "metrics.json").exists()

    def keys(tree):
        if isinstance(tree, dict):
            for key, value in tree.items():
                yield key
                yield from keys(value)

    assert not [k for k in keys(metrics) if "pdms" in k.lower()]  # nothing is called PDMS


# -- MomAD-compatible TPC: global time order ---------------------------------------------------


def _upstream_tpc(dataroot: Path, scene_names: set[str],
                  plan_of_token: dict[str, np.ndarray], horizon: int = 12
                  ) -> dict[str, np.ndarray]:
    """SparseDrive/MomAD ``planning_eval``'s TPC loop, written from the raw tables.

    The split's infos are sorted by timestamp; a sample without a complete 12-step future is
    skipped before the previous plan is updated; the previous plan starts at zeros and is never
    reset.
    """
    tables = dataroot / "v1.0-mini"
    names = {s["token"]: s["name"] for s in json.loads((tables / "scene.json").read_text())}
    rows = json.loads((tables / "sample.json").read_text())
    by_token = {s["token"]: s for s in rows}

    def complete(sample: dict) -> bool:
        token = sample["token"]
        for _ in range(horizon):
            token = by_token[token]["next"]
            if not token:
                return False
        return True

    previous = np.zeros((horizon, 2))
    values = {}
    for sample in sorted((s for s in rows if names[s["scene_token"]] in scene_names),
                         key=lambda s: s["timestamp"]):
        if not complete(sample):
            continue
        plan = plan_of_token[sample["token"]]
        values[sample["token"]] = np.sqrt(((plan - previous) ** 2).sum(axis=-1))
        previous = plan
    return values


@pytest.mark.parametrize("order", ["all split", "scenes shuffled"])
def test_momad_tpc_equals_the_upstream_loop(mini_cache, dataroot, order):
    scenes = list(mini_cache.manifest["scenes"])
    if order == "all split":
        frames = mini_cache.split_indices("all")
    else:
        shuffled = [scenes[i] for i in np.random.default_rng(1).permutation(len(scenes))]
        frames = np.concatenate([mini_cache.scene_indices([s]) for s in shuffled])
    indices = evaluated_indices(mini_cache, frames)
    plans = reference_plans(mini_cache, indices, "constant-velocity")
    tokens = mini_cache.arrays["sample_token"][indices].astype(str)
    per, _ = evaluate(mini_cache, indices, plans, EvalConfig())
    expected = _upstream_tpc(dataroot, set(scenes), dict(zip(tokens, plans)))
    assert len(expected) == len(tokens) == 284
    np.testing.assert_allclose(per.tpc_momad_m, np.stack([expected[t] for t in tokens]),
                               atol=1e-12)
    # The scene list is not in time order: the array-order predecessor would differ.
    array_order = np.linalg.norm(plans - np.concatenate([np.zeros_like(plans[:1]), plans[:-1]]),
                                 axis=-1)
    assert np.abs(array_order - per.tpc_momad_m).max() > 0.01


# -- collision through evaluate() and the CLI against a shapely loop ---------------------------


def _shapely_collisions(arrays, plans: np.ndarray) -> np.ndarray:
    """(N, T) plan collides and the GT trajectory does not: the upstream rule, plain loops.

    Ego box 4.084 m along the heading x 1.85 m, centre 0.5 m ahead of the plan point along the
    heading; heading from central differences of [0, p_1 .. p_T] (last: backward), pi/2 for a
    plan that travels < 0.5 m from p_1 to p_T; GT boxes with >= 1 lidar point; touching counts.
    """
    from shapely.geometry import Polygon

    def rectangle(x, y, length, width, yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        return Polygon([(x + c * a - s * b, y + s * a + c * b)
                        for a, b in ((length / 2, width / 2), (-length / 2, width / 2),
                                     (-length / 2, -width / 2), (length / 2, -width / 2))])

    def ego_polygons(path):
        points = [np.zeros(2)] + list(path)
        polygons = []
        for h in range(1, len(points)):
            step = (points[h + 1] - points[h - 1] if h + 1 < len(points)
                    else points[h] - points[h - 1])
            yaw = np.arctan2(step[1], step[0])
            if np.hypot(*(path[-1] - path[0])) < 0.5:
                yaw = np.pi / 2
            x, y = points[h] + 0.5 * np.array([np.cos(yaw), np.sin(yaw)])
            polygons.append(rectangle(x, y, 4.084, 1.85, yaw))
        return polygons

    N, T = plans.shape[:2]
    out = np.zeros((N, T), dtype=bool)
    for i in range(N):
        mine, truth = ego_polygons(plans[i]), ego_polygons(arrays.gt_xy[i])
        for h in range(T):
            rows = range(arrays.box_offsets[i * T + h], arrays.box_offsets[i * T + h + 1])
            boxes = [rectangle(*arrays.boxes[r]) for r in rows
                     if arrays.box_num_lidar_pts[r] >= 1]
            hit = any(mine[h].intersects(b) for b in boxes)
            gt_hit = any(truth[h].intersects(b) for b in boxes)
            out[i, h] = hit and not gt_hit
    return out


def test_collisions_of_non_gt_planners_match_a_shapely_loop(mini_cache, mini_cache_dir,
                                                           tmp_path):
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))
    arrays = mini_cache.eval_arrays(idx)
    velocity = reference_plans(mini_cache, idx, "constant-velocity")
    planners = {"cv": velocity, "cv_right": velocity + np.array([1.2, 0.0]),
                "cv_left_slow": 0.6 * velocity - np.array([0.9, 0.0])}
    total = 0
    for name, plans in planners.items():
        expected = _shapely_collisions(arrays, plans)
        per, summary = evaluate(mini_cache, idx, plans, EvalConfig())
        np.testing.assert_array_equal(per.collision, expected, err_msg=name)
        np.testing.assert_allclose(summary["per_step"]["collision_rate"], expected.mean(axis=0))
        total += int(expected.sum())
    assert total > 20  # the planners do collide: the test can fail
    # Through the command line, from a predictions file.
    plans = planners["cv_right"]
    np.savez(tmp_path / "p.npz", sample_tokens=arrays.sample_tokens, plans=plans)
    run = _eval("--cache", str(mini_cache_dir), "--predictions", str(tmp_path / "p.npz"),
                "--out", str(tmp_path / "out"))
    assert run.returncode == 0, run.stderr
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    np.testing.assert_allclose(metrics["per_step"]["collision_rate"],
                               _shapely_collisions(arrays, plans).mean(axis=0))
