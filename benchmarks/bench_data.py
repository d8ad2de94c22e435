"""Benchmark: building the planning cache of the bundled data, and loading batches from it.

    .venv/bin/python benchmarks/bench_data.py [--dataroot DIR] [--batch-size 8] [--repeats 3]

Prints the build time (whole cache and per sample; target < 30 s on 2 cores), the devkit's own
table-loading time as the baseline the build cannot go below, and batch loading in samples/s
(target >= 2,000 samples/s) against converting each sample from the tables on every read.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", type=Path, default=None)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(2)
    from stabledrive.data.cache import PlanningCache, build_cache
    from stabledrive.data.nuscenes import dataroot_from_env, load_nuscenes

    dataroot = args.dataroot or dataroot_from_env()
    start = time.perf_counter()
    load_nuscenes(dataroot, "v1.0-mini")
    devkit_s = time.perf_counter() - start

    builds = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            start = time.perf_counter()
            out = build_cache(dataroot, "v1.0-mini", Path(tmp) / f"c{r}", show_progress=False)
            builds.append(time.perf_counter() - start)
        cache = PlanningCache.open(out)
        n = cache.num_samples
        build_s = float(np.median(builds))
        print(f"cache build: {build_s:.2f} s for {n} samples ({1e3 * build_s / n:.2f} ms/sample; "
              f"target < 30 s); devkit table load alone {devkit_s:.2f} s "
              f"(build / devkit load = {build_s / devkit_s:.2f}x)")

        order = np.arange(n)
        batches = [order[i:i + args.batch_size] for i in range(0, n, args.batch_size)]
        start = time.perf_counter()
        for _ in range(args.repeats):
            for idx in batches:
                cache.batch(idx, max_agents=50, max_polylines=10)
        ours = args.repeats * n / (time.perf_counter() - start)

        # Baseline: no cache, i.e. converting the tables for every sample read (the build's
        # own per-sample rate, devkit table loading excluded).
        convert_rate = n / max(build_s - devkit_s, 1e-9)
        print(f"batch loading (batch {args.batch_size}, 50 agents, 10 polylines): "
              f"{ours:,.0f} samples/s (target >= 2,000); converting from the tables instead: "
              f"{convert_rate:,.0f} samples/s; ratio {ours / convert_rate:.1f}x")


if __name__ == "__main__":
    main()
