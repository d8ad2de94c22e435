"""``stabledrive eval``: the MomAD 6 s protocol on a split, for predictions, references or
checkpoints; ``stabledrive eval compare DIR ...``: several runs side by side."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from stabledrive.config import EvalConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.evaluation.evaluate import (REFERENCE_PLANNERS, evaluate, evaluated_indices,
                                    file_sha256, load_predictions, reference_plans)
from stabledrive.evaluation.reports import write_comparison, write_eval_report

DESCRIPTION = """\
Evaluate the selected plans of a split with the MomAD 6 s protocol: L2, collision rate and TPC
(MomAD-compatible and aligned) at 1-6 s, in both reporting styles (StableDrive paper: value at
each horizon; MomAD: cumulative mean). Samples without a complete 12-step future are skipped.

Plans come from exactly one of:
  --predictions P.npz   your planner: sample_tokens (N,) strings, plans (N, 12, 2) floats, the
                        selected plan positions in each sample's current LIDAR_TOP frame
                        (x right, y forward, metres)
  --planner NAME        a reference planner: gt, constant-velocity, stationary
  --checkpoint CKPT     a stabledrive checkpoint, run sequentially (memory carried within
                        scenes, reset across them)

Writes DIR/metrics.json, metrics.md, per_sample.csv and curves.png.

Camera detection (with or without plans): --detections R.json scores a nuScenes detection
results file (official format, global frame) with the devkit's DetectionEval
(detection_cvpr_2019) on the split's samples that have all six camera images, and writes
DIR/detection.json and detection.md next to the planning metrics; --detection-figure [TOKEN]
adds the BEV + six-camera figure of one of those samples (default: the first).

  stabledrive eval compare DIR1 DIR2 ... --out DIR   one table and one plot of several runs
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("eval", help="evaluate plans with the 6 s protocol",
                                   description=DESCRIPTION,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("compare", nargs="*", metavar="compare DIR",
                        help="`compare` followed by evaluation run directories")
    parser.add_argument("--cache", type=Path, help="planning cache (stabledrive data build)")
    parser.add_argument("--split", default="mini_val", help="split to evaluate (default "
                        "mini_val; 'all' for every sample)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--predictions", type=Path, help="predictions .npz")
    source.add_argument("--planner", choices=REFERENCE_PLANNERS, help="reference planner")
    source.add_argument("--checkpoint", type=Path, help="stabledrive checkpoint")
    parser.add_argument("--scaffold-on", action="store_true",
                        help="with --checkpoint: keep the MSTS scaffold at inference (T1-on)")
    parser.add_argument("--subset", type=Path, default=None,
                        help="LT-nuScenes manifest (stabledrive data lt-curate): run over all "
                             "frames of its kept scenes, score its targets only")
    parser.add_argument("--protocol", default="momad-6s",
                        choices=["momad-6s", "pdms-lite", "pdm-lite"],
                        help="momad-6s (default): L2/collision/TPC; pdms-lite (= pdm-lite): an "
                             "UNOFFICIAL local approximation of the NAVSIM v1/v2 score structure "
                             "(docs/navsim.md); official NAVSIM numbers come only from NAVSIM")
    parser.add_argument("--track", action="store_true",
                        help="pdms-lite: follow the plan with a kinematic bicycle model first")
    parser.add_argument("--detections", type=Path, default=None,
                        help="nuScenes detection results JSON to score (mAP / NDS) on the "
                             "split's samples with all six camera images")
    parser.add_argument("--detection-figure", nargs="?", const="first", default=None,
                        metavar="TOKEN", help="with --detections: BEV + camera figure of this "
                                              "sample (default: the first with images)")
    parser.add_argument("--name", default=None, help="run name in reports")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.set_defaults(func=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    if args.compare:
        if args.compare[0] != "compare" or len(args.compare) < 2:
            raise ValueError("usage: stabledrive eval compare DIR1 [DIR2 ...] --out DIR")
        print(write_comparison([Path(d) for d in args.compare[1:]], args.out))
        print(f"eval compare: wrote {args.out}/comparison.md, comparison.json, comparison.png")
        return 0
    if args.cache is None:
        raise ValueError("--cache is required")
    sources = [s for s in (args.predictions, args.planner, args.checkpoint) if s]
    if args.detection_figure and not args.detections:
        raise ValueError("--detection-figure needs --detections")
    if args.detections and not sources:
        return _detection(args, PlanningCache.open(args.cache))
    if len(sources) != 1:
        raise ValueError("give exactly one of --predictions, --planner, --checkpoint")
    cache = PlanningCache.open(args.cache)
    cfg = EvalConfig()
    scored = None
    if args.subset:
        from stabledrive.data.lt import load_lt_manifest

        subset = load_lt_manifest(args.subset, cache)
        frames = np.asarray(subset.frame_indices, dtype=np.int64)
        targets = set(np.asarray(subset.target_indices, dtype=np.int64).tolist())
        indices = evaluated_indices(cache, frames)
        scored = np.asarray([i in targets for i in indices.tolist()])
        run_frames = frames
    else:
        run_frames = cache.split_indices(args.split)
        indices = evaluated_indices(cache, run_frames)
    meta: dict[str, object] = {"cache": str(cache.root), "split": args.split,
                               "subset": str(args.subset) if args.subset else None}
    if args.planner:
        plans = reference_plans(cache, indices, args.planner)
        name = args.name or args.planner
        meta["planner"] = args.planner
    elif args.predictions:
        plans = load_predictions(args.predictions, cache, indices)
        name = args.name or args.predictions.stem
        meta["predictions"] = str(args.predictions)
        meta["predictions_sha256"] = file_sha256(args.predictions)
    else:
        from stabledrive.evaluation.inference import plans_from_checkpoint

        plans = plans_from_checkpoint(cache, run_frames, indices, args.checkpoint,
                                      scaffold_on=args.scaffold_on)
        name = args.name or args.checkpoint.parent.name
        meta["checkpoint"] = str(args.checkpoint)
        meta["checkpoint_sha256"] = file_sha256(args.checkpoint)
    if args.protocol in ("pdms-lite", "pdm-lite"):
        return _pdm_lite(args, cache, indices, plans, name, meta)
    per, summary = evaluate(cache, indices, plans, cfg, scored=scored,
                            tpc_needs_predecessor=args.subset is not None)
    write_eval_report(args.out, name, per, summary, meta)
    paper = summary["reporting"]["paper_per_horizon"]
    print(f"eval {name}: {summary['num_samples']} samples | L2 avg {paper['l2_m']['avg']:.3f} m"
          f" | Col avg {100 * paper['collision_rate']['avg']:.3f} % | TPC avg "
          f"{paper['tpc_momad_m']['avg']:.3f} m (aligned {paper['tpc_aligned_m']['avg']:.3f} m)"
          f" -> {args.out}")
    return _detection(args, cache) if args.detections else 0


def _detection(args: argparse.Namespace, cache: PlanningCache) -> int:
    """Devkit mAP / NDS of a detection results file, beside the planning metrics."""
    from stabledrive.evaluation.detection import evaluate_detection_run

    name = args.name or args.detections.stem
    report = evaluate_detection_run(cache, args.detections, args.split, args.out, name,
                                    args.detection_figure)
    print(f"eval {name}: detection on {len(report.sample_tokens)} samples with images | "
          f"mAP {report.mean_ap:.4f} | NDS {report.nds:.4f} -> {args.out}/detection.json")
    return 0


def _pdm_lite(args: argparse.Namespace, cache: PlanningCache, indices: np.ndarray,
              plans: np.ndarray, name: str, meta: dict) -> int:
    """The unofficial NAVSIM-style score structure on our data (never called PDMS)."""
    if args.subset:
        raise ValueError("--protocol pdms-lite does not support --subset")
    from stabledrive.data.maps import LanesJsonMapSource
    from stabledrive.navsim.pdm_lite.score import PDMLiteConfig
    from stabledrive.navsim.evaluate import evaluate_pdm_lite, write_pdm_lite_report

    maps_dir = Path(cache.manifest["dataroot"]) / "maps"
    lane_source = LanesJsonMapSource(maps_dir) if maps_dir.is_dir() else None
    per, summary = evaluate_pdm_lite(cache, indices, plans, lane_source,
                                     PDMLiteConfig(track=args.track))
    meta["protocol"] = "pdm-lite (unofficial)"
    write_pdm_lite_report(args.out, name, per, summary, meta)
    v1, v2 = summary["v1_lite"]["score"], summary["v2_lite"]["score"]
    print(f"eval {name} [pdm-lite, UNOFFICIAL]: {summary['num_samples']} samples | v1_lite "
          f"{v1['mean']} ({v1['count']}) | v2_lite {v2['mean']} ({v2['count']}) -> {args.out}")
    return 0
