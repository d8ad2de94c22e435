"""Benchmark: the 6 s evaluation (L2, collision, both TPCs, summary) at nuScenes-val size.

    .venv/bin/python benchmarks/bench_eval.py [--cache DIR] [--samples 4219] \
        [--baseline-samples 200]

The bundled data's 284 evaluable samples (with their real future boxes) are tiled to
``--samples`` (4,219 = the nuScenes val size under the 6 s protocol). Target: under 2 s on 2 cores.
The baseline is a straightforward per-sample, per-box shapely loop written here (run on
``--baseline-samples`` samples and compared per sample); target ratio >= 20x.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def tile(arrays, plans, count):
    """Repeat evaluation arrays and plans to ``count`` samples (box offsets rebuilt)."""
    from stabledrive.data.cache import EvalArrays

    reps = int(np.ceil(count / len(plans)))
    T = plans.shape[1]
    counts = np.diff(arrays.box_offsets).reshape(len(plans), T)
    sample_rows = [np.arange(arrays.box_offsets[i * T], arrays.box_offsets[(i + 1) * T])
                   for i in range(len(plans))]
    order = np.tile(np.arange(len(plans)), reps)[:count]
    rows = np.concatenate([sample_rows[i] for i in order])
    box_counts = counts[order].reshape(-1)
    tiled = EvalArrays(
        sample_tokens=arrays.sample_tokens[order], scene_ids=arrays.scene_ids[order],
        gt_xy=arrays.gt_xy[order], gt_mask=arrays.gt_mask[order],
        box_offsets=np.concatenate([[0], np.cumsum(box_counts)]),
        boxes=arrays.boxes[rows], box_num_lidar_pts=arrays.box_num_lidar_pts[rows],
        lidar2global=arrays.lidar2global[order], continuous=arrays.continuous[order],
        # Each repetition later in time than the previous one, as another stretch of driving.
        timestamps_us=arrays.timestamps_us[order] + (np.arange(count) // len(plans)) * 10**12)
    return tiled, plans[order]


def shapely_collisions(arrays, plans, samples: int) -> np.ndarray:
    """The baseline: for each sample and step, build polygons and test every box in turn."""
    from shapely.geometry import Polygon

    def polygon(x, y, length, width, yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        corners = [(x + c * dl - s * dw, y + s * dl + c * dw)
                   for dl, dw in ((length / 2, width / 2), (-length / 2, width / 2),
                                  (-length / 2, -width / 2), (length / 2, -width / 2))]
        return Polygon(corners)

    def yaws(p):
        q = np.vstack([[0.0, 0.0], p])
        d = np.vstack([q[2:] - q[:-2], q[-1:] - q[-2:-1]])
        yaw = np.arctan2(d[:, 1], d[:, 0])
        return np.full(len(p), np.pi / 2) if np.linalg.norm(p[-1] - p[0]) < 0.5 else yaw

    T = plans.shape[1]
    out = np.zeros((samples, T), dtype=bool)
    for i in range(samples):
        plan_yaw, gt_yaw = yaws(plans[i]), yaws(arrays.gt_xy[i])
        for h in range(T):
            rows = range(arrays.box_offsets[i * T + h], arrays.box_offsets[i * T + h + 1])
            ego = polygon(plans[i, h, 0] + 0.5 * np.cos(plan_yaw[h]),
                          plans[i, h, 1] + 0.5 * np.sin(plan_yaw[h]), 4.084, 1.85, plan_yaw[h])
            gt = polygon(arrays.gt_xy[i, h, 0] + 0.5 * np.cos(gt_yaw[h]),
                         arrays.gt_xy[i, h, 1] + 0.5 * np.sin(gt_yaw[h]), 4.084, 1.85, gt_yaw[h])
            hit = gt_hit = False
            for r in rows:
                if arrays.box_num_lidar_pts[r] < 1:
                    continue
                box = polygon(*arrays.boxes[r])
                hit |= ego.intersects(box)
                gt_hit |= gt.intersects(box)
            out[i, h] = hit and not gt_hit
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=None, help="planning cache (default: "
                        "build one of the bundled data in a temporary folder)")
    parser.add_argument("--samples", type=int, default=4219)
    parser.add_argument("--baseline-samples", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    from stabledrive.config import EvalConfig
    from stabledrive.data.cache import PlanningCache, build_cache
    from stabledrive.data.nuscenes import dataroot_from_env
    from stabledrive.evaluation.evaluate import (compute_per_sample, evaluated_indices,
                                                 reference_plans,
                                        summarize)

    with tempfile.TemporaryDirectory() as tmp:
        root = args.cache or build_cache(dataroot_from_env(), "v1.0-mini", Path(tmp) / "c",
                                         show_progress=False)
        cache = PlanningCache.open(root)
        idx = evaluated_indices(cache, cache.split_indices("all"))
        plans = reference_plans(cache, idx, "constant-velocity")
        arrays, plans = tile(cache.eval_arrays(idx), plans, args.samples)
        names = cache.arrays["scene_name"][idx][np.arange(args.samples) % len(idx)]
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            per = compute_per_sample(arrays, plans, EvalConfig(), names)
            summarize(per)
            times.append(time.perf_counter() - start)
        ours = float(np.median(times))
        print(f"ours: {args.samples} samples, {len(arrays.boxes):,} future boxes: "
              f"{ours:.3f} s (median of {args.repeats}; target < 2 s)")

        n = min(args.baseline_samples, args.samples)
        start = time.perf_counter()
        reference = shapely_collisions(arrays, plans, n)
        baseline = time.perf_counter() - start
        agree = np.array_equal(reference, per.collision[:n])
        per_sample_ratio = (baseline / n) / (ours / args.samples)
        print(f"baseline (shapely loop, collision only): {baseline:.2f} s for {n} samples "
              f"-> {baseline / n * args.samples:.1f} s extrapolated to {args.samples}; "
              f"collisions agree: {agree}")
        print(f"ratio (baseline / ours, per sample): {per_sample_ratio:.0f}x (target >= 20x)")


if __name__ == "__main__":
    main()
