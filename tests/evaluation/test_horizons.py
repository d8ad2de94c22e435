"""The 3 s protocol: ``eval --horizon-s 3`` on the 12-step cache, and 6-step data builds.

The reference is an independent loop written from SparseDrive's 3 s evaluator
(``projects/mmdet3d_plugin/datasets/evaluation/planning/planning_eval.py``, swc-17/SparseDrive
ec0225d: the sample loop L139-148, ``update`` L114-124, ``evaluate_coll`` L88-105,
``evaluate_single_coll`` L73-86, ``check_collision`` L13-33, ``get_yaw`` L35-53 and the table
L158-166) with MomAD's 3 s TPC (``planning_eval_roboAD.py``, modaxiansheng/MomAD 4023721:
``compute_Consist`` L115-121 and the previous plan of L155/L170): samples in timestamp order;
a sample counts only if its first 6 GT steps exist; everything per sample runs on the 6-step
plan and GT; shapely polygons; cumulative means and the 1-2-3 s average.
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from stabledrive.cli import main
from stabledrive.config import MINI_CPU, EvalConfig, with_overrides
from stabledrive.evaluation.evaluate import (compute_per_sample, evaluated_indices,
                                             reference_plans)
from stabledrive.metrics import collision_per_step

STEPS_3S = 6


def _cli(*args: str) -> subprocess.CompletedProcess:
    """``stabledrive ARGS`` in this process (a subprocess per call costs seconds of imports)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def _yaw(traj: np.ndarray) -> np.ndarray:
    """``get_yaw``: central differences on [0, p1..pT], backward at the end; pi/2 if static."""
    if np.linalg.norm(traj[-1] - traj[0]) < 0.5:
        return np.full(len(traj), np.pi / 2)
    padded = np.vstack([np.zeros((1, 2)), traj])
    yaw = np.zeros(len(traj))
    for t in range(len(traj)):
        ahead = padded[t + 2] if t + 2 < len(padded) else padded[t + 1]
        delta = ahead - padded[t]
        yaw[t] = np.arctan2(delta[1], delta[0])
    return yaw


def _polygon(x: float, y: float, length: float, width: float, yaw: float) -> Polygon:
    c, s = np.cos(yaw), np.sin(yaw)
    corners = [(x + c * dx - s * dy, y + s * dx + c * dy)
               for dx, dy in ((length / 2, width / 2), (-length / 2, width / 2),
                              (-length / 2, -width / 2), (length / 2, -width / 2))]
    return Polygon(corners)


def _collides(traj: np.ndarray, boxes_per_step: list[np.ndarray]) -> np.ndarray:
    """``evaluate_single_coll`` + ``check_collision`` (ego 4.084 x 1.85, +0.5 m along yaw)."""
    yaw = _yaw(traj)
    hits = np.zeros(len(traj), dtype=bool)
    for t, boxes in enumerate(boxes_per_step):
        x = traj[t, 0] + 0.5 * np.cos(yaw[t])
        y = traj[t, 1] + 0.5 * np.sin(yaw[t])
        ego = _polygon(x, y, 4.084, 1.85, yaw[t])
        hits[t] = any(ego.intersects(_polygon(*box)) for box in boxes)
    return hits


def upstream_3s_eval(cache, split: str, plan_of: dict[str, np.ndarray]) -> dict:
    """SparseDrive's 3 s ``planning_eval`` (+ MomAD's TPC) over a split, as a naive loop."""
    a = cache.arrays
    T = cache.data_config.horizon_steps
    offsets = np.concatenate([[0], np.cumsum(a["fut_box_counts"])])
    idx = cache.split_indices(split)
    order = idx[np.argsort(a["timestamp_us"][idx], kind="stable")]
    l2 = np.zeros(STEPS_3S)
    col = np.zeros(STEPS_3S)
    tpc = np.zeros(STEPS_3S)
    total = 0
    previous = np.zeros((STEPS_3S, 2))
    for i in order:
        if not a["ego_future_mask"][i, :STEPS_3S].all():
            continue  # incomplete GT: skipped before the previous plan moves on
        gt = a["ego_future_xy"][i, :STEPS_3S]
        plan = plan_of[str(a["sample_token"][i])][:STEPS_3S]
        boxes = []
        for t in range(STEPS_3S):
            rows = slice(offsets[i * T + t], offsets[i * T + t + 1])
            keep = a["fut_box_num_lidar_pts"][rows] > 0
            boxes.append(a["fut_boxes"][rows][keep])
        gt_hits = _collides(gt, boxes)
        col += _collides(plan, boxes) & ~gt_hits
        l2 += np.sqrt(((plan - gt) ** 2).sum(-1))
        tpc += np.sqrt(((plan - previous) ** 2).sum(-1))
        previous = plan
        total += 1

    def table(per_step: np.ndarray) -> dict[str, float]:
        cumulative = [per_step[: k + 1].mean() for k in range(STEPS_3S)]
        return {"1s": cumulative[1], "2s": cumulative[3], "3s": cumulative[5],
                "avg": (cumulative[1] + cumulative[3] + cumulative[5]) / 3}

    return {"num_samples": total, "per_step": {"l2_m": l2 / total, "collision_rate": col / total,
                                               "tpc_momad_m": tpc / total},
            "momad_cumulative": {"l2_m": table(l2 / total), "collision_rate": table(col / total),
                                 "tpc_momad_m": table(tpc / total)}}


def _noisy_plans(cache, indices: np.ndarray, seed: int = 3) -> np.ndarray:
    """12-step constant-velocity plans with a random walk on top: they collide now and then,
    and often enough the 6-step cut changes a static-yaw test or a heading."""
    plans = reference_plans(cache, indices, "constant-velocity")
    return plans + np.random.default_rng(seed).normal(0.0, 1.0, plans.shape).cumsum(axis=1)


def _write_plans(path: Path, cache, indices: np.ndarray, plans: np.ndarray) -> Path:
    np.savez(path, sample_tokens=cache.arrays["sample_token"][indices], plans=plans)
    return path


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.mark.slow
def test_3s_protocol_is_sparsedrives_loop(mini_cache, mini_cache_dir, tmp_path):
    split = mini_cache.split_indices("mini_val")
    plans = _noisy_plans(mini_cache, split)
    plan_of = dict(zip(mini_cache.arrays["sample_token"][split].tolist(), plans))
    reference = upstream_3s_eval(mini_cache, "mini_val", plan_of)
    assert reference["num_samples"] == 69  # more than the 6 s protocol's 57
    assert reference["per_step"]["collision_rate"].sum() > 0  # the collision rule is exercised
    for steps, name in ((12, "twelve"), (6, "six")):  # 12-step plans are cut; 6-step accepted
        path = _write_plans(tmp_path / f"{name}.npz", mini_cache, split, plans[:, :steps])
        run = _cli("eval", "--cache", str(mini_cache_dir), "--predictions", str(path),
                   "--horizon-s", "3", "--out", str(tmp_path / name))
        assert run.returncode == 0, run.stderr
        got = _metrics(tmp_path / name)
        assert got["num_samples"] == 69 and got["horizon_s"] == 3.0
        for metric, values in reference["per_step"].items():
            np.testing.assert_allclose(got["per_step"][metric], values, rtol=0, atol=1e-12)
            cumulative = got["reporting"]["momad_cumulative"][metric]
            for key, value in reference["momad_cumulative"][metric].items():
                assert cumulative[key] == pytest.approx(value, abs=1e-12), (metric, key)
        assert set(got["reporting"]["paper_per_horizon"]["l2_m"]) == {"1s", "2s", "3s", "avg"}
        aligned = got["reporting"]["momad_cumulative"]["tpc_aligned_m"]
        # The aligned TPC pairs our step h with the previous plan's h+1: 3 s needs 7 steps.
        assert (aligned["avg"] is None) == (steps == 6) and ("3s" in aligned) == (steps == 12)


@pytest.mark.slow
def test_per_sample_rules_run_on_the_cut_plan(mini_cache):
    """Cutting the 6 s per-sample values to 6 steps is not the 3 s protocol: the yaw of step 6
    (backward difference) and the static test see only 6 steps. The plans above show it."""
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"), 6)
    plans = _noisy_plans(mini_cache, idx)
    three = compute_per_sample(mini_cache.eval_arrays(idx, 6), plans, EvalConfig(horizon_steps=6),
                               mini_cache.arrays["scene_name"][idx])
    full = mini_cache.eval_arrays(idx)
    cut, _, _ = collision_per_step(plans, full.gt_xy, full.box_offsets, full.boxes,
                                   full.box_num_lidar_pts)
    assert (three.collision != cut[:, :6]).any()


@pytest.mark.slow
def test_six_step_build_equals_the_cut_of_twelve(mini_cache, mini_cache_dir, tmp_path):
    run = _cli("data", "build", "--out", str(tmp_path / "six"), "--set", "data.horizon_steps=6",
               "--no-progress")
    assert run.returncode == 0, run.stderr
    manifest = json.loads((tmp_path / "six" / "manifest.json").read_text())
    assert manifest["data_config"]["horizon_steps"] == 6
    for cache, extra, name in ((tmp_path / "six", [], "built"),
                               (mini_cache_dir, ["--horizon-s", "3"], "cut")):
        run = _cli("eval", "--cache", str(cache), "--planner", "constant-velocity", *extra,
                   "--out", str(tmp_path / name))
        assert run.returncode == 0, run.stderr
    built, cut = _metrics(tmp_path / "built"), _metrics(tmp_path / "cut")
    assert built["num_samples"] == cut["num_samples"] == 69
    for metric in ("l2_m", "collision_rate", "tpc_momad_m"):
        assert built["per_step"][metric] == pytest.approx(cut["per_step"][metric], abs=1e-9)
    gt = _cli("eval", "--cache", str(tmp_path / "six"), "--planner", "gt", "--out",
              str(tmp_path / "gt"))
    assert gt.returncode == 0 and max(_metrics(tmp_path / "gt")["per_step"]["l2_m"]) == 0.0
    refused = _cli("eval", "--cache", str(tmp_path / "six"), "--planner", "gt", "--horizon-s",
                   "6", "--out", str(tmp_path / "no"))
    assert refused.returncode == 2 and "from 3 to the cache's 3 s" in refused.stderr
    # A 3 s planner: the model's horizon follows data.horizon_steps; without it, one clear line.
    train = ["train", "--stage", "base", "--cache", str(tmp_path / "six"), "--steps", "2",
             "--threads", "1", "--no-progress"]
    refused = _cli(*train, "--out", str(tmp_path / "run_no"))
    assert refused.returncode == 2 and "pass --set data.horizon_steps=6" in refused.stderr
    trained = _cli(*train, "--set", "data.horizon_steps=6", "--out", str(tmp_path / "run"))
    assert trained.returncode == 0, trained.stderr
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["model"]["horizon_steps"] == config["eval"]["horizon_steps"] == 6
    run = _cli("eval", "--cache", str(tmp_path / "six"), "--checkpoint",
               str(tmp_path / "run" / "checkpoint.pt"), "--no-progress", "--out",
               str(tmp_path / "ckpt"))
    assert run.returncode == 0, run.stderr
    assert _metrics(tmp_path / "ckpt")["num_samples"] == 69


def test_data_horizon_carries_model_and_eval():
    cfg = with_overrides(MINI_CPU, ["data.horizon_steps=6"])
    assert (cfg.data.horizon_steps, cfg.model.horizon_steps, cfg.eval.horizon_steps) == (6, 6, 6)
    with pytest.raises(ValueError, match=r"model.horizon_steps \(12\) must equal "
                                         r"data.horizon_steps \(6\)"):
        with_overrides(MINI_CPU, ["data.horizon_steps=6", "model.horizon_steps=12"])
    with pytest.raises(ValueError, match=r"eval.horizon_steps \(12\) must be <= "):
        with_overrides(MINI_CPU, ["data.horizon_steps=6", "eval.horizon_steps=12"])
    assert with_overrides(MINI_CPU, ["eval.horizon_steps=6"]).model.horizon_steps == 12


def test_horizon_s_refusals(mini_cache_dir, tmp_path):
    for value, message in (("2.5", "whole seconds"), ("2", "from 3 to the cache's 6 s"),
                           ("7", "from 3 to the cache's 6 s")):
        run = _cli("eval", "--cache", str(mini_cache_dir), "--planner", "gt", "--horizon-s",
                   value, "--out", str(tmp_path / "x"))
        assert run.returncode == 2 and message in run.stderr, run.stderr
