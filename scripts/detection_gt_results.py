"""Write the cached GT boxes of a split as a nuScenes detection results file (a sanity check
of the detection evaluation: GT scores AP 1 on every class present; ``--shift-x-m`` moves every
box sideways to see the score drop).

    python scripts/detection_gt_results.py --cache CACHE --split mini_val --out gt.json
    stabledrive eval --cache CACHE --detections gt.json --detection-figure --out DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import detection_targets
from stabledrive.evaluation.detection import detections_to_results, results_file


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--split", default="mini_val")
    parser.add_argument("--shift-x-m", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0, help="seeds the (distinct) scores")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    cache = PlanningCache.open(args.cache)
    indices = cache.split_indices(args.split)
    targets = detection_targets(cache, indices)
    center = targets.center.double().numpy().copy()
    center[..., 0] += args.shift_x_m
    # Distinct scores: the devkit interpolates TP errors over the score order.
    score = np.random.default_rng(args.seed).uniform(0.5, 1.0, targets.mask.shape)
    results = detections_to_results([str(t) for t in cache.arrays["sample_token"][indices]],
                                    cache.arrays["lidar2global"][indices], center,
                                    targets.size.numpy(), targets.yaw.numpy(),
                                    targets.velocity.numpy(), targets.label.numpy(), score,
                                    targets.mask.numpy())
    print(f"wrote {results_file(results, args.out)}: {int(targets.mask.sum())} boxes, "
          f"{len(results)} samples")


if __name__ == "__main__":
    main()
