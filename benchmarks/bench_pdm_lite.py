"""Benchmark: pdm-lite (unofficial NAVSIM-style score) against its pre-vectorisation version.

    .venv/bin/python benchmarks/bench_pdm_lite.py [--cache DIR] [--planner constant-velocity]
                                                  [--repeats 3]

Both scorers run in this process on the same plans: the package's ``evaluate_pdm_lite`` and the
frozen reference ``tests/helpers/pdm_lite_reference.py`` (shapely per box pair, scipy filters
per call, boolean unions of the map). Printed, each with its ratio old / new:

* ``scene map``: building every scene's lane geometry (once per scene, so it amortises over the
  samples of a scene: 28 on the bundled data, ~50-80 per NAVSIM log);
* ``per sample``: scoring (plan + logged expert, both versions' terms), maps prebuilt;
* ``end to end``: ``evaluate_pdm_lite`` on every evaluable sample of the bundled data.

Each is the best of ``--repeats`` runs per side, the two sides alternating run by run so a
burst of load on a shared machine slows one run of each rather than every run of one. The
run also checks that both give the same terms (max absolute difference printed).
"""

from __future__ import annotations

import argparse
import gc
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "helpers"))  # the frozen reference of the tests


def _best(before, now, repeats: int) -> tuple[float, object, float, object]:  # noqa: ANN001
    """(best time, result) of ``before`` and of ``now``, the two run alternately: a burst of
    load on the shared machine then slows a run of each side, not all runs of one."""
    best, results = [np.inf, np.inf], [None, None]
    for _ in range(repeats):
        for side, function in enumerate((before, now)):
            gc.collect()  # neither side pays for the other's garbage
            start = time.perf_counter()
            results[side] = function()
            best[side] = min(best[side], time.perf_counter() - start)
    return best[0], results[0], best[1], results[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=None,
                        help="planning cache of the bundled data (default: built in a temp dir)")
    parser.add_argument("--planner", default="constant-velocity",
                        help="reference planner whose plans are scored")
    parser.add_argument("--repeats", type=int, default=3,
                        help="best of this many runs of each side, the sides alternating (the "
                             "machine is shared: the minimum is the least disturbed run)")
    args = parser.parse_args()

    import pdm_lite_reference as reference

    from stabledrive.data.cache import PlanningCache, build_cache
    from stabledrive.data.maps import LanesJsonMapSource
    from stabledrive.data.nuscenes import dataroot_from_env
    from stabledrive.evaluation import evaluated_indices, reference_plans
    from stabledrive.navsim import evaluate as fast
    from stabledrive.navsim.pdm_lite.score import PDMLiteConfig

    dataroot = dataroot_from_env()
    with tempfile.TemporaryDirectory() as tmp:
        cache_dir = args.cache or build_cache(dataroot, "v1.0-mini", Path(tmp) / "cache",
                                              show_progress=False)
        cache = PlanningCache.open(cache_dir)
        indices = evaluated_indices(cache, np.arange(len(cache.arrays["sample_token"])))
    plans = reference_plans(cache, indices, args.planner)
    source = LanesJsonMapSource(dataroot / "maps")
    cfg = PDMLiteConfig()
    scenes = sorted(set(cache.arrays["scene_name"][indices].tolist()))
    print(f"pdm-lite on {len(indices)} samples of {len(scenes)} scenes ({args.planner} plans), "
          f"best of {args.repeats}")

    def maps(module):  # noqa: ANN001, ANN202
        return lambda: {s: module.lane_geometry(source, s, cfg) for s in scenes}

    old_map_s, old_maps, new_map_s, new_maps = _best(maps(reference), maps(fast), args.repeats)

    a = cache.arrays
    agent_steps = cfg.num_steps + int(round(max(cfg.ttc_projections_s) / cfg.step_s))
    scene_of = a["scene_name"][indices].astype(str)

    def old_samples():  # noqa: ANN202 - the reference scores sample by sample
        return [reference._sample_terms(cache, int(i), plans[k].astype(np.float64),
                                        old_maps[scene_of[k]], agent_steps, cfg)
                for k, i in enumerate(indices)]

    def new_samples():  # noqa: ANN202 - today's scores a scene's samples together
        return [fast._scene_terms(cache, indices[scene_of == s], plans[scene_of == s]
                                  .astype(np.float64), new_maps[s], agent_steps, cfg)
                for s in scenes]

    old_sample_s, _, new_sample_s, _ = _best(old_samples, new_samples, args.repeats)
    old_total_s, (old, _), new_total_s, (new, _) = _best(
        lambda: reference.evaluate_pdm_lite_reference(cache, indices, plans, source, cfg),
        lambda: fast.evaluate_pdm_lite(cache, indices, plans, source, cfg,
                                       show_progress=False), args.repeats)

    difference = max(float(np.nanmax(np.abs(getattr(new, g)[n] - getattr(old, g)[n])))
                     for g in ("plan_terms_lite", "expert_terms_lite", "v1_lite", "v2_lite")
                     for n in getattr(new, g))
    rows = [("scene map (all scenes)", old_map_s, new_map_s),
            ("per sample (maps prebuilt)", old_sample_s / len(indices),
             new_sample_s / len(indices)),
            ("end to end", old_total_s, new_total_s)]
    print(f"{'':28} {'before [s]':>12} {'now [s]':>12} {'ratio':>8}")
    for name, before, now in rows:
        print(f"{name:28} {before:12.4f} {now:12.4f} {before / now:7.1f}x")
    print(f"max |now - before| over every term and sample: {difference:.3g}")


if __name__ == "__main__":
    main()
