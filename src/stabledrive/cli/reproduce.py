"""``stabledrive reproduce``: the full protocol on a dataset, with tables and figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from stabledrive.config import get_preset, with_overrides
from stabledrive.data.nuscenes import dataroot_from_env

DESCRIPTION = """\
Run the whole StableDrive protocol and write the paper's tables and figures for the data at hand:
data build -> base planner -> SMM initialisation -> SMM-only T0 and SMM+MSTS T1 (same step
budget) -> retire (T1-off) -> fixed midpoint (StableDrive, alpha 0.5) -> baselines from the same
base (no-memory, MomAD-style momentum, SMM 2/4-frame) -> evaluation of every variant (main split,
LT subset, scene-level cross-validation) -> inference cost.

Stages that finished are not redone: rerun the same command to continue an interrupted job.
Presets: mini-cpu (bundled data, 2-core CPU, about 20 minutes), nuscenes-full (trainval, the
paper's hyper-parameters; GPUs).
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("reproduce", help="the full protocol end to end",
                                   description=DESCRIPTION,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="mini-cpu", help="mini-cpu | nuscenes-full")
    parser.add_argument("--out", type=Path, required=True, help="run directory RUN_DIR")
    parser.add_argument("--dataroot", type=Path, default=None,
                        help="nuScenes dataroot (default: the bundled data)")
    parser.add_argument("--version", default=None,
                        help="nuScenes version (default: v1.0-mini for mini-cpu, "
                             "v1.0-trainval for nuscenes-full)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.FIELD=VALUE",
                        help="override a config value, e.g. reproduce.cv_folds=0 (repeatable)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from stabledrive.reproduce import Reproduction

    cfg = with_overrides(get_preset(args.preset), args.overrides)
    version = args.version or ("v1.0-mini" if args.preset == "mini-cpu" else "v1.0-trainval")
    print("reproduce: resolved config\n" + cfg.to_json())
    summary = Reproduction(cfg, args.out, args.dataroot or dataroot_from_env(), version,
                           progress=not args.no_progress).run()
    print(f"reproduce: done -> {summary}")
    return 0
