"""``stabledrive reproduce``: the full protocol on a dataset, with tables and figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from stabledrive.cli.config_options import add_config_option, version_override
from stabledrive.config import get_preset, resolve_config
from stabledrive.data.nuscenes import dataroot_from_env

DESCRIPTION = """\
Run the whole StableDrive protocol and write the paper's tables and figures for the data at hand:
data build -> base planner -> for each history length n of reproduce.history_frames (1; with
the history study 1, 2, 4): SMM initialisation (trained from the base) -> SMM-only T0 and
SMM+MSTS T1 (same step budget) -> retire (T1-off) -> fixed midpoint (StableDrive, alpha 0.5) ->
baselines from the same base (no-memory, MomAD-style momentum) -> evaluation of every variant
(main split, LT subset; scene-level cross-validation when reproduce.cv_folds > 0), each
comparison table with paired scene-bootstrap 95 % intervals against MomAD† and T0 -> inference
cost.

Stages that finished are not redone: rerun the same command to continue an interrupted job
(a training stage continues from its last checkpoint, every train.checkpoint_every steps).

Several processes, GPUs or nodes: start it with torch's launcher, e.g.
  torchrun --nproc_per_node 4 -m stabledrive reproduce --preset nuscenes-full --out RUN_DIR
  (multi-node: add --nnodes 2 --rdzv-backend c10d --rdzv-endpoint HOST:29500 on every node;
  RUN_DIR on a file system all nodes share). Every training stage is one DDP job over all
ranks (nccl on CUDA, gloo on CPU) with the preset's batch as the global batch (per rank =
global / ranks; an error if it does not divide); rank 0 builds the cache, writes every file and
alone runs the evaluation, cost and reports after training. See docs/reproduce.md.

Presets:
  mini-cpu       bundled data, 2-core CPU, the fast first run: the main fold only (every
                 variant, alpha sweep, LT, cost, paired intervals), no history study, no
                 cross-validation; every budget is ours (base 1000, SMM-init 200, branches
                 600). About 5 minutes on an idle 2-core machine (estimated from measured
                 stage times; see docs/reproduce.md).
  mini-cpu-full  mini-cpu plus the 2- and 4-frame history study, five-fold scene-level
                 cross-validation (folds 600 / 100 / 300 steps, each with its own history
                 study) and the seed study (the main comparison over training seeds 0, 1, 2,
                 tables/seed_spread): the whole protocol, 62 minutes measured on a shared
                 2-core machine (about 27 on an idle one, estimated).
  nuscenes-full  v1.0-trainval on GPUs. The paper's numbers: 11,720 updates per branch, total
                 batch 24 (per rank = 24 / world size; an error if it does not divide), AdamW
                 lr 1.5e-4, weight decay 1e-3, 500 warm-up updates, cosine, gradient clip 25.
                 Ours: base 23,440 and SMM-init 5,860 updates (the paper starts from a
                 SparseDrive stage-2 checkpoint and gives no SMM-init budget), cosine floor
                 1e-3, 4 segments per scene. (The camera front end's backbone lr x 0.1 does not
                 apply to the oracle planner.)
  camera-smoke   the camera planner (model.perception=camera, ResNet-18 at 352 x 128, random
                 init) on the bundled images: perception 200 steps -> base 100 -> SMM-init 20
                 -> branches 60 each, main pipeline only, no cross-validation; plus detection
                 mAP / NDS, map AP and the per-part cost. It trains and evaluates on scene-0916
                 (the only scene with all images), so train = eval frames: a smoke test of the
                 pipeline, not a result.
"""

#: The presets with a protocol (``reproduce``); ``camera-learn`` is the perception stage's only.
REPRODUCE_PRESETS = ("mini-cpu", "mini-cpu-full", "nuscenes-full", "camera-smoke",
                     "sparsedrive-smoke", "nuscenes-full-camera")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("reproduce", help="the full protocol end to end",
                                   description=DESCRIPTION,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="mini-cpu",
                        help=" | ".join(REPRODUCE_PRESETS))
    parser.add_argument("--out", type=Path, required=True, help="run directory RUN_DIR")
    parser.add_argument("--dataroot", type=Path, default=None,
                        help="nuScenes dataroot (default: the bundled data)")
    parser.add_argument("--version", default=None,
                        help="nuScenes version (default: the config's dataset.version: "
                             "v1.0-mini for mini-cpu, mini-cpu-full and camera-smoke, "
                             "v1.0-trainval for nuscenes-full and nuscenes-full-camera)")
    add_config_option(parser)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.FIELD=VALUE",
                        help="override a config value, e.g. reproduce.cv_folds=0 (repeatable; "
                             "after --config)")
    parser.add_argument("--init-from", type=Path, default=None, metavar="CKPT",
                        help="SparseDrive planner presets (perception.architecture="
                             "sparsedrive): the checkpoint the base stage starts from, e.g. "
                             "`stabledrive ckpt import --from sparsedrive "
                             "sparsedrive_stage2.pth --variant stage2-6s --out CKPT` (sets "
                             "reproduce.init_from)")
    parser.add_argument("--device", default=None, choices=["cpu", "cuda"],
                        help="where every stage trains, runs and is costed (under torchrun "
                             "each rank takes cuda:LOCAL_RANK; default: cuda when available)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


#: How long ranks wait at a barrier for the slowest one: ranks > 0 wait there while rank 0
#: alone builds the cache (minutes at trainval size, beyond torch's default timeout).
BARRIER_TIMEOUT_S = 4 * 3600


def run(args: argparse.Namespace) -> int:
    import datetime

    from stabledrive.reproduce import Reproduction
    from stabledrive.reproduce.run import global_batch_config
    from stabledrive.training.distributed import init_distributed, shutdown_distributed

    if args.preset not in REPRODUCE_PRESETS:
        get_preset(args.preset)  # an unknown name: the list of known presets
        raise ValueError(f"preset {args.preset!r} is not a protocol preset (it "
                         f"trains one stage: `stabledrive train --stage perception --preset "
                         f"{args.preset}`); reproduce takes {', '.join(REPRODUCE_PRESETS)}")
    changes = args.overrides + version_override(args.version)
    if args.init_from is not None:
        if not args.init_from.is_file():
            raise ValueError(f"--init-from {args.init_from}: no such file")
        changes = changes + [f"reproduce.init_from={args.init_from.resolve()}"]
    cfg = resolve_config(args.preset, args.config, changes)
    context = init_distributed(args.device,
                               datetime.timedelta(seconds=BARRIER_TIMEOUT_S))
    finished = False
    try:
        cfg = global_batch_config(cfg, context.world_size)
        if context.is_main:
            # The resolved config goes to RUN_DIR/config.json (`Reproduction.run`); stdout
            # names it.
            overrides = f" + {', '.join(changes)}" if changes else ""
            ranks = f" x {context.world_size} ranks" if context.world_size > 1 else ""
            print(f"reproduce: preset {args.preset}{overrides}; resolved config -> "
                  f"{args.out / 'config.json'}; device {context.device}{ranks}")
        summary = Reproduction(cfg, args.out, args.dataroot or dataroot_from_env(),
                               cfg.dataset.version, progress=not args.no_progress,
                               context=context).run()
        finished = True
    finally:
        # After an error the other ranks may never arrive: no barrier (`run` closes the
        # group itself when every rank finished training).
        shutdown_distributed(context, wait=finished)
    if context.is_main:
        print(f"reproduce: done -> {summary}")
    return 0
