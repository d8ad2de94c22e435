"""``stabledrive eval``: the MomAD protocol (6 s, or SparseDrive's 3 s) on a split, for
predictions (ours or SparseDrive/MomAD result pickles), references or checkpoints;
``stabledrive eval compare DIR ...``: several runs side by side."""

from __future__ import annotations

import argparse
import errno
import os
import fnmatch
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from stabledrive.config import EvalConfig
from stabledrive.evaluation.evaluate import (REFERENCE_PLANNERS, check_plans_against_cache,
                                             evaluate, evaluated_indices,
                                             load_predictions, reference_plans, select_plans)
from stabledrive.evaluation.reports import write_comparison, write_eval_report
from stabledrive.outputs import file_sha256
from stabledrive.evaluation.upstream import UPSTREAM_FORMATS

if TYPE_CHECKING:  # the cache imports torch: loaded by the handlers, not for --help
    from stabledrive.data.cache import PlanningCache

DESCRIPTION = """\
Evaluate the selected plans of a split with the MomAD protocol: L2, collision rate and TPC
(MomAD-compatible and aligned) at each whole second, in both reporting styles (StableDrive
paper: value at each horizon; MomAD/SparseDrive: cumulative mean). The horizon is 6 s (12
steps) by default, or --horizon-s 3 for SparseDrive's 3 s table: the samples evaluated are those
with a complete GT future over the horizon, and plans are cut to it.

Plans come from exactly one of:
  --predictions P.npz   your planner: sample_tokens (N,) strings, plans (N, T, 2) floats
                        (T >= the horizon's steps), the selected plan positions in each
                        sample's current LIDAR_TOP frame (x right, y forward, metres)
  --predictions R.pkl --format sparsedrive|momad --infos INFOS.pkl
                        the results pickle of SparseDrive's / MomAD's tools/test.py (--out, or
                        work_dir/results.pkl), named by the infos pickle it was run on
  --planner NAME        a reference planner: gt, constant-velocity, stationary
  --checkpoint CKPT     a stabledrive checkpoint, run sequentially (memory carried within
                        scenes, reset across them). A camera planner's checkpoint
                        (model.perception=camera) runs on the split's samples with all six
                        camera images, its perception state carried and reset like the memory,
                        and its detections (devkit mAP / NDS) and online map (Chamfer AP at
                        0.5 / 1.0 / 1.5 m) are scored on those samples too: DIR/detection.*,
                        map.*, and a perception block in metrics.json / metrics.md. A
                        perception-stage checkpoint (no planner) gets its detection and map
                        scored the same way, and no planning metrics

Writes DIR/metrics.json, metrics.md, per_sample.csv and curves.png.
`stabledrive eval compare --help`: one table and one plot of several runs.

Camera detection (with or without plans): --detections R.json scores a nuScenes detection
results file (official format, global frame) with the devkit's DetectionEval
(detection_cvpr_2019) on the split's samples that have all six camera images, and writes
DIR/detection.json and detection.md next to the planning metrics; --detection-figure [TOKEN]
adds the BEV + six-camera figure of one of those samples (default: the first).
"""

COMPARE_DESCRIPTION = """\
Put finished evaluation runs (directories with a metrics.json) side by side: one Markdown table
in both reporting styles, comparison.json and a per-step plot, written into --out. Runs of
different horizons (6 s, 3 s) get separate tables; repeated labels are told apart by their
directory. pdm-lite runs are not compared (read their pdm_lite_metrics.md).
"""
#: The files an evaluation run (or a comparison) writes into --out: what --overwrite clears.
RUN_FILES = ("metrics.json", "metrics.md", "per_sample.csv", "curves.png", "detection.json",
             "detection.md", "detection_results.json", "map.json", "map.md",
             "pdm_lite_metrics.json", "pdm_lite_metrics.md", "pdm_lite_per_sample.csv",
             "pdm_lite_terms.png", "comparison.md", "comparison.json", "comparison.png",
             "detections_*.png")
#: The split evaluated when neither --split nor --subset names one.
DEFAULT_SPLIT = "mini_val"
#: The file name every training run gives its checkpoint: such a run is named by its folder.
GENERIC_CHECKPOINT_STEM = "checkpoint"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("eval", help="evaluate plans with the MomAD protocol",
                                   description=DESCRIPTION,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, help="planning cache (stabledrive data build)")
    parser.add_argument("--split", default=None, help=f"split to evaluate (default "
                        f"{DEFAULT_SPLIT}; 'all' for every sample; with --subset: the "
                        f"subset's)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--predictions", type=Path,
                        help="predictions .npz, or an upstream results .pkl with --format")
    source.add_argument("--planner", choices=REFERENCE_PLANNERS, help="reference planner")
    source.add_argument("--checkpoint", type=Path, help="stabledrive checkpoint")
    parser.add_argument("--format", default="npz", choices=("npz",) + UPSTREAM_FORMATS,
                        help="what --predictions is: npz (default) or the results pickle of "
                             "SparseDrive / MomAD (needs --infos)")
    parser.add_argument("--infos", type=Path, default=None, metavar="INFOS.pkl",
                        help="with --format sparsedrive|momad: the infos pickle the test ran on "
                             "(its ann_file, e.g. nuscenes_infos_val.pkl or _val_6s.pkl); "
                             "results are in its samples' timestamp order")
    parser.add_argument("--horizon-s", type=float, default=None, metavar="SECONDS",
                        help="evaluate over this many seconds (whole seconds, 3 .. the cache's "
                             "horizon; default: the cache's, 6 s). 3 = SparseDrive's protocol")
    parser.add_argument("--perception", default=None, choices=["oracle", "camera"],
                        help="with --checkpoint: the planner kind it must be (default: whatever "
                             "it is); a checkpoint of the other kind is refused")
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
    parser.add_argument("--no-sanity", action="store_true",
                        help="with --predictions: score plans that look like another frame "
                             "(x/y swapped, mirrored, rotated, global) or hold implausible "
                             "values (beyond 200 m in 6 s); refused by default")
    parser.add_argument("--name", default=None, help="run name in reports")
    parser.add_argument("--out", type=Path, default=None, help="output directory (required): "
                        "new or empty, or an earlier run's with --overwrite")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out holds an earlier evaluation run: remove its files first")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bars (they are off anyway when stderr is not a "
                             "terminal)")
    parser.set_defaults(func=run_eval)

    sub = parser.add_subparsers(dest="eval_command", metavar="{compare}")
    compare = sub.add_parser("compare", help="several evaluation runs side by side",
                             description=COMPARE_DESCRIPTION)
    compare.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR",
                         help="evaluation run directories (each with a metrics.json)")
    compare.add_argument("--names", nargs="+", default=None, metavar="NAME",
                         help="row labels, one per run (default: each run's name)")
    compare.add_argument("--out", type=Path, required=True, help="output directory (new or "
                         "empty, or an earlier comparison's with --overwrite)")
    compare.add_argument("--overwrite", action="store_true",
                         help="--out holds an earlier run or comparison: remove its files first")
    compare.set_defaults(func=run_compare)


def prepare_out(out: Path, overwrite: bool) -> list[Path]:
    """Refuse an ``--out`` that holds another run unless ``overwrite``; returns that run's files
    (:data:`RUN_FILES` and their temporaries), which `remove_previous_run` deletes once the new
    results are computed (a refused or failed evaluation leaves the old run as it was). Files no
    run writes are never removed: their presence is refused."""
    if not out.exists():
        return []
    if not out.is_dir():  # the CLI says "OUT: Not a directory", exit 2
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(out))
    entries = sorted(out.iterdir())

    def is_run_file(entry: Path) -> bool:
        name = entry.name.lstrip(".")  # ".metrics.json.x1y2": an interrupted run's temporary
        return entry.is_file() and any(fnmatch.fnmatch(name, pattern) or
                                       (entry.name.startswith(".") and
                                        fnmatch.fnmatch(name, pattern + ".*"))
                                       for pattern in RUN_FILES)

    others = [entry.name for entry in entries if not is_run_file(entry)]
    if others:
        raise ValueError(f"--out {out} holds {len(others)} file(s) that no evaluation run "
                         f"writes (e.g. {others[:3]}); choose a new or empty directory")
    if entries and not overwrite:
        raise ValueError(f"--out {out} holds another run ({', '.join(e.name for e in entries[:4])}"
                         f"{', ...' if len(entries) > 4 else ''}); pass --overwrite to replace "
                         f"it, or choose a new directory")
    return entries


def remove_previous_run(entries: list[Path]) -> None:
    """Delete the previous run's files (`prepare_out`) just before the new run is written."""
    for entry in entries:
        entry.unlink(missing_ok=True)


def _is_perception_checkpoint(args: argparse.Namespace, ckpt: dict) -> bool:
    """Whether --checkpoint (loaded: ``ckpt``) is a perception-stage checkpoint (no planner);
    refuses the options that describe a planner's run."""
    from stabledrive.models.loading import is_perception_checkpoint

    if not is_perception_checkpoint(ckpt):
        return False
    planner_only = [flag for flag, given in (("--subset", args.subset),
                                             ("--scaffold-on", args.scaffold_on),
                                             ("--protocol pdms-lite", args.protocol != "momad-6s"),
                                             ("--perception oracle",
                                              args.perception == "oracle")) if given]
    if planner_only:
        raise ValueError(f"checkpoint {args.checkpoint} is a perception-stage checkpoint (no "
                         f"planner): {', '.join(planner_only)} describe a planner's run")
    return True


def _score_perception_checkpoint(args: argparse.Namespace, cache: PlanningCache,
                                 ckpt: dict) -> int:
    """A perception-stage checkpoint has no planner: its detector (devkit DetectionEval) and
    its map head (Chamfer AP; said when it has none) are scored on the split's samples with
    images, written to ``--out``."""
    from stabledrive.evaluation.detector import evaluate_checkpoint

    name = args.name or checkpoint_run_name(args.checkpoint)
    scores = evaluate_checkpoint(args.checkpoint, cache, args.split, args.out, name=name,
                                 ckpt=ckpt)
    report = scores.detection
    print(f"eval {name}: {args.checkpoint} is a perception-stage checkpoint (no planner, so "
          f"no planning metrics): detection on {args.split} ({len(report.sample_tokens)} "
          f"samples with images, {report.num_gt_boxes} GT boxes): mAP {report.mean_ap:.4f}, "
          f"NDS {report.nds:.4f}, mean detection loss {scores.loss['total']:.3f} | "
          f"{_map_line(scores.map)} -> {args.out / 'detection.md'}"
          f"{', map.md' if scores.map is not None else ''}")
    return 0


def _map_line(result: object) -> str:
    """The map part of a perception checkpoint's summary line."""
    from stabledrive.evaluation.detector import NO_MAP_HEAD
    from stabledrive.evaluation.map_ap import MapAPResult

    if result is None:
        return f"map {NO_MAP_HEAD}"
    assert isinstance(result, MapAPResult)
    per_class = ", ".join(f"{cls} {'n/a' if np.isnan(ap) else f'{ap:.4f}'}"
                          for cls, ap in zip(result.class_names, result.class_ap))
    return f"map mAP {result.mean_ap:.4f} ({per_class})"


def checkpoint_run_name(checkpoint: Path) -> str:
    """A checkpoint's run name: its file's stem (``runs/x.pt`` -> ``x``), or its folder's name
    for the generic ``checkpoint.pt`` a training run writes (``runs/smm/checkpoint.pt`` ->
    ``smm``)."""
    if checkpoint.stem == GENERIC_CHECKPOINT_STEM and checkpoint.parent.name:
        return checkpoint.parent.name
    return checkpoint.stem


def run_compare(args: argparse.Namespace) -> int:
    if args.names is not None and len(args.names) != len(args.runs):
        raise ValueError(f"--names gives {len(args.names)} labels for {len(args.runs)} runs")
    previous = prepare_out(args.out, args.overwrite)
    remove_previous_run(previous)
    print(write_comparison(args.runs, args.out, args.names))
    print(f"eval compare: wrote {args.out}/comparison.md, comparison.json, comparison.png")
    return 0


def horizon_steps_of(args: argparse.Namespace, cache: PlanningCache) -> int:
    """The evaluated horizon in steps: --horizon-s, or the cache's."""
    step_s = cache.data_config.step_s
    available = cache.data_config.horizon_steps
    if args.horizon_s is None:
        return available
    steps = args.horizon_s / step_s
    if args.horizon_s != int(args.horizon_s) or not 3 <= args.horizon_s <= available * step_s:
        raise ValueError(f"--horizon-s must be whole seconds from 3 to the cache's "
                         f"{available * step_s:g} s, got {args.horizon_s:g}")
    return int(round(steps))


def _upstream_plans(args: argparse.Namespace, cache: PlanningCache, indices: np.ndarray,
                    horizon_steps: int, meta: dict[str, object]) -> np.ndarray:
    from stabledrive.evaluation.upstream import check_against_cache, load_upstream_plans

    if args.infos is None:
        raise ValueError(f"--format {args.format} needs --infos INFOS.pkl (the infos pickle "
                         f"the results were computed on)")
    upstream = load_upstream_plans(args.predictions, args.infos, args.format)
    check_against_cache(upstream, cache)
    meta.update({"predictions_format": args.format, "infos": str(args.infos),
                 "infos_sha256": file_sha256(args.infos),
                 "upstream_plan_steps": int(upstream.plans.shape[1])})
    plans = select_plans(upstream.sample_tokens, upstream.plans, cache, indices,
                         str(args.predictions), horizon_steps)
    if not args.no_sanity:
        check_plans_against_cache(plans, cache, indices, str(args.predictions), horizon_steps)
    return plans


def run_eval(args: argparse.Namespace) -> int:
    from stabledrive.data.cache import PlanningCache

    if args.cache is None:
        raise ValueError("--cache is required")
    if args.out is None:
        raise ValueError("--out is required")
    sources = [s for s in (args.predictions, args.planner, args.checkpoint) if s]
    if args.detection_figure and not args.detections:
        raise ValueError("--detection-figure needs --detections")
    subset_split = _subset_split(args)
    args.split = subset_split or args.split or DEFAULT_SPLIT
    if args.detections and not sources:
        cache = PlanningCache.open(args.cache)
        remove_previous_run(prepare_out(args.out, args.overwrite))
        return _detection(args, cache)
    if len(sources) != 1:
        raise ValueError("give exactly one of --predictions, --planner, --checkpoint")
    if args.format != "npz" and not args.predictions:
        raise ValueError(f"--format {args.format} describes --predictions; none was given")
    if args.predictions and args.format == "npz" and args.predictions.suffix in (".pkl",
                                                                                  ".pickle"):
        raise ValueError(f"{args.predictions}: a pickle; name its producer with --format "
                         f"{'|'.join(UPSTREAM_FORMATS)} and give --infos")
    if args.perception and not args.checkpoint:
        raise ValueError("--perception describes --checkpoint; none was given")
    if args.no_sanity and not args.predictions:
        raise ValueError("--no-sanity describes --predictions; none was given")
    pdm_lite = args.protocol in ("pdms-lite", "pdm-lite")
    # Before any planner runs (a camera checkpoint's run takes minutes).
    if pdm_lite and args.subset:
        raise ValueError("--protocol pdms-lite does not support --subset")
    if pdm_lite and args.horizon_s is not None:
        raise ValueError("--horizon-s applies to the momad-6s protocol, not pdms-lite")
    cache = PlanningCache.open(args.cache)
    horizon = horizon_steps_of(args, cache)
    cfg = EvalConfig(horizon_steps=horizon)
    previous = prepare_out(args.out, args.overwrite)
    ckpt = None
    if args.checkpoint is not None:
        from stabledrive.models.loading import open_checkpoint

        # Read once (weights_only): every step below takes this dict, messages name the file.
        ckpt = open_checkpoint(args.checkpoint)
        if _is_perception_checkpoint(args, ckpt):
            remove_previous_run(previous)
            return _score_perception_checkpoint(args, cache, ckpt)
    camera = ckpt is not None and _is_camera(args, ckpt)
    scored = None
    if args.subset:
        from stabledrive.data.lt import load_lt_manifest

        subset = load_lt_manifest(args.subset, cache)
        run_frames = np.asarray(subset.frame_indices, dtype=np.int64)
        targets = set(np.asarray(subset.target_indices, dtype=np.int64).tolist())
    else:
        run_frames = cache.split_indices(args.split)
    if camera:
        from stabledrive.evaluation.inference import camera_run_indices

        run_frames = camera_run_indices(cache, run_frames, args.checkpoint)
    indices = evaluated_indices(cache, run_frames, horizon)
    meta: dict[str, object] = {"cache": str(cache.root), "split": args.split,
                               "subset": str(args.subset) if args.subset else None}
    if args.subset:
        scored = np.asarray([i in targets for i in indices.tolist()])
        if camera:
            meta["subset_targets"] = _camera_subset_targets(args, int(scored.sum()),
                                                            len(targets))
    if args.planner:
        plans = reference_plans(cache, indices, args.planner)
        name = args.name or args.planner
        meta["planner"] = args.planner
    elif args.predictions:
        if args.format == "npz":
            plans = load_predictions(args.predictions, cache, indices, horizon,
                                     sanity=not args.no_sanity)
        else:
            plans = _upstream_plans(args, cache, indices, horizon, meta)
        name = args.name or args.predictions.stem
        meta["sanity_check"] = "skipped (--no-sanity)" if args.no_sanity else "passed"
        meta["predictions"] = str(args.predictions)
        meta["predictions_sha256"] = file_sha256(args.predictions)
    else:
        from stabledrive.evaluation.inference import plans_of_run, run_checkpoint

        name = args.name or checkpoint_run_name(args.checkpoint)
        result = run_checkpoint(cache, run_frames, args.checkpoint, args.scaffold_on,
                                progress=not args.no_progress, ckpt=ckpt)
        if camera:
            meta["camera_samples"] = (
                f"{len(run_frames)} samples with all six images (planned on these only; "
                + ("detection and map are scored by the momad-6s protocol's run)" if pdm_lite
                   else "perception scored on these too)"))
        plans = plans_of_run(result, indices)
        _warn_if_implausible(args, cache, indices, plans, horizon)
        meta["checkpoint"] = str(args.checkpoint)
        meta["checkpoint_sha256"] = file_sha256(args.checkpoint)
    # The new plans are in hand (loaded, sanity-checked or run): only now does the old run go.
    remove_previous_run(previous)
    if pdm_lite:
        return _pdm_lite(args, cache, indices, plans, name, meta)
    per, summary = evaluate(cache, indices, plans, cfg, scored=scored,
                            tpc_needs_predecessor=args.subset is not None)
    if camera:
        assert ckpt is not None
        summary["perception"] = _camera_perception(args, cache, result, name, ckpt)
    write_eval_report(args.out, name, per, summary, meta)
    paper = summary["reporting"]["paper_per_horizon"]
    print(f"eval {name} ({summary['horizon_s']:g} s): {summary['num_samples']} samples | L2 avg "
          f"{paper['l2_m']['avg']:.3f} m | Col avg {100 * paper['collision_rate']['avg']:.3f} % "
          f"| TPC avg {paper['tpc_momad_m']['avg']:.3f} m (aligned "
          f"{paper['tpc_aligned_m']['avg']:.3f} m) -> {args.out}")
    if camera:
        block = summary["perception"]
        print(f"eval {name}: perception on {block['num_samples']} samples with images | "
              f"detection mAP {block['detection']['mean_ap']:.4f} NDS "
              f"{block['detection']['nd_score']:.4f} | map mAP {block['map']['mean_ap']:.4f} "
              f"-> {args.out}/detection.json, map.json")
    return _detection(args, cache) if args.detections else 0


def _warn_if_implausible(args: argparse.Namespace, cache: PlanningCache, indices: np.ndarray,
                         plans: np.ndarray, horizon_steps: int) -> None:
    """The frame and plausibility check on a checkpoint's plans, as a warning only: the runner
    writes them in each sample's lidar frame itself, so a frame mistake cannot come from a
    file; what the check can still catch is a diverged model (values beyond reach), which is
    scored and shown as such rather than hidden."""
    import sys

    from stabledrive.evaluation.sanity import ImplausiblePlansError

    try:
        check_plans_against_cache(plans, cache, indices, f"plans of {args.checkpoint}",
                                  horizon_steps, hint="scored anyway: they come from the "
                                                      "checkpoint's own run")
    except ImplausiblePlansError as error:
        print(f"eval: warning: {error}", file=sys.stderr)


def _subset_split(args: argparse.Namespace) -> str | None:
    """The split an LT ``--subset`` was curated from (what is really scored), as a string; a
    ``--split`` that names another is refused."""
    if not args.subset:
        return None
    import json

    try:
        curated = json.loads(Path(args.subset).read_text()).get("split")
    except (OSError, ValueError, AttributeError):
        return None  # load_lt_manifest names what is wrong with the file
    if curated is None:
        return None
    split = curated if isinstance(curated, str) else "+".join(map(str, curated))
    if args.split is not None and args.split != split:
        raise ValueError(f"--split {args.split} but --subset {args.subset} was curated from "
                         f"split {split!r}, and the subset decides what is scored; drop --split")
    return split


def _is_camera(args: argparse.Namespace, ckpt: dict) -> bool:
    """Whether --checkpoint (loaded: ``ckpt``) is a camera planner; refuses a kind other than
    --perception's."""
    from stabledrive.config import Perception
    from stabledrive.models.loading import checkpoint_perception

    kind = checkpoint_perception(args.checkpoint, ckpt)
    if args.perception and kind.value != args.perception:
        what = ("an oracle planner (model.perception=oracle, no camera front end)"
                if kind == Perception.ORACLE else
                "a camera planner (model.perception=camera)")
        raise ValueError(f"checkpoint {args.checkpoint} is {what}; --perception "
                         f"{args.perception} needs a {args.perception} checkpoint")
    if kind == Perception.CAMERA and args.detections:
        raise ValueError(f"--detections with camera checkpoint {args.checkpoint}: its own "
                         "detections are scored (DIR/detection.json); score a results file "
                         "in a separate run")
    return kind == Perception.CAMERA


def _camera_subset_targets(args: argparse.Namespace, scored: int, total: int) -> str:
    """The report's line on the LT targets a camera checkpoint is scored on (only those with
    all six images); none is an error."""
    if scored == 0:
        raise ValueError(f"--subset {args.subset}: none of its {total} scored targets has all "
                         f"six camera images, so camera checkpoint {args.checkpoint} has "
                         "nothing to be scored on (curate a split whose scenes have images)")
    return (f"{scored} of the subset's {total} targets (the other {total - scored} are samples "
            "without all six camera images)")


def _camera_perception(args: argparse.Namespace, cache: PlanningCache, camera_run: object,
                       name: str, ckpt: dict) -> dict[str, object]:
    """Detection and map metrics of the camera run (of the checkpoint ``ckpt``), written beside
    the planning metrics."""
    from stabledrive.config import StableDriveConfig
    from stabledrive.evaluation.perception import evaluate_camera_perception
    from stabledrive.models.runner import RunResult

    assert isinstance(camera_run, RunResult)
    stale = args.out / "metrics.json"
    if stale.exists():
        stale.unlink()  # the directory is incomplete until the new metrics.json lands
    cfg = StableDriveConfig.from_dict(ckpt["config"])
    return evaluate_camera_perception(cache, camera_run, cfg.evaluated_map_head, args.out,
                                      name)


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
    from stabledrive.data.map_expansion import map_source_for_cache
    from stabledrive.navsim.pdm_lite.score import PDMLiteConfig
    from stabledrive.navsim.evaluate import evaluate_pdm_lite, write_pdm_lite_report

    per, summary = evaluate_pdm_lite(cache, indices, plans, map_source_for_cache(cache),
                                     PDMLiteConfig(track=args.track),
                                     show_progress=not args.no_progress)
    meta["protocol"] = "pdm-lite (unofficial)"
    write_pdm_lite_report(args.out, name, per, summary, meta)
    v1, v2 = summary["v1_lite"]["score"], summary["v2_lite"]["score"]
    print(f"eval {name} [pdm-lite, UNOFFICIAL]: {summary['num_samples']} samples | v1_lite "
          f"{v1['mean']} ({v1['count']}) | v2_lite {v2['mean']} ({v2['count']}) -> {args.out}")
    return 0
