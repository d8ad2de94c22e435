"""``stabledrive train``: train one stage of the protocol (SPEC §4), single process or torchrun."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from stabledrive.cli.config_options import add_config_option
from stabledrive.config import Perception, StableDriveConfig, resolve_config

if TYPE_CHECKING:  # torch and the training code load in the handler, not for --help
    from stabledrive.training.distributed import DistributedContext

#: ``--stage`` choices: ``training.run.TRAINABLE_STAGES`` and ``perception``, spelled here so
#: that ``--help`` needs no torch (tests/test_cli_help.py checks they agree).
STAGE_CHOICES = ("base", "smm-init", "smm", "msts", "momentum", "perception")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train", help="train a protocol stage (base, smm-init, smm, msts, momentum)",
        description="Train one stage of the StableDrive protocol on a planning cache and write "
                    "DIR/checkpoint.pt, DIR/config.json and DIR/train_log.csv. An existing "
                    "DIR/checkpoint.pt of the same config and stage is resumed exactly. "
                    "Stages: base (no memory, from scratch), smm-init (SMM added to a base "
                    "checkpoint; --steps 0 is the pure initialisation), smm (T0, SMM only), "
                    "msts (T1, SMM + scaffold), momentum (MomAD-style baseline from the base). "
                    "Under torchrun every rank trains its own scene segments with its own "
                    "memory; rank 0 writes. Camera stages (perception, and every stage "
                    "with model.perception=camera) train in DistributedDataParallel under "
                    "torchrun and take --set train.amp=bf16|fp16 (fp16: CUDA only). With a "
                    "camera preset (camera-smoke, nuscenes-full-camera: model.perception="
                    "camera) every stage trains the camera planner end to end on the samples "
                    "with images (perception losses kept; --init of base: a perception "
                    "checkpoint). The config is the preset, then --config FILE, then --set; "
                    "--config RUN/config.json reruns that run.")
    parser.add_argument("--stage", required=True,
                        choices=STAGE_CHOICES,
                        help="protocol stage to train (base, smm-init, smm, msts, momentum); "
                             "perception: the camera front end alone (detector + map head; "
                             "use --preset camera-smoke on a CPU), a checkpoint the camera "
                             "planner stages start from")
    parser.add_argument("--cache", type=Path, required=True, help="planning cache directory")
    parser.add_argument("--init", type=Path, default=None, metavar="CKPT",
                        help="checkpoint to start from (required except for base)")
    parser.add_argument("--steps", type=int, default=None,
                        help="optimiser steps (default: the preset's train.steps)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="output directory")
    parser.add_argument("--preset", default="mini-cpu",
                        help="config preset: mini-cpu, nuscenes-full (oracle planner); "
                             "camera-smoke, camera-learn (the perception learning check), "
                             "nuscenes-full-camera (the camera planner)")
    add_config_option(parser)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.FIELD=VALUE",
                        help="config override, e.g. model.history_frames=2 (repeatable; "
                             "after --config)")
    parser.add_argument("--split", default="mini_train", help="cache split to train on")
    parser.add_argument("--device", default=None, choices=["cpu", "cuda"],
                        help="default: cuda when available")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads per process (default: the preset's "
                             "train.num_threads; 0 = torch's choice; 1 is often fastest for "
                             "the small presets on a shared CPU)")
    parser.add_argument("--log-samples", action="store_true",
                        help="also write DIR/train_samples.csv (rank, row, token, memory "
                             "validity of every row and step)")
    parser.add_argument("--workers", type=int, default=0,
                        help="perception and camera planner stages: DataLoader workers "
                             "decoding the JPEGs (default 0)")
    parser.add_argument("--eval-split", default=None, metavar="SPLIT",
                        help="perception and camera planner stages: afterwards, score the "
                             "detector with the devkit on this split's samples with images "
                             "(a split or scene names; DIR/detection.md, .json)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_train)


def _check_cache_horizon(cache: Path, horizon_steps: int) -> None:
    """Name the override when the cache's horizon is not the config's (a 3 s cache, say)."""
    manifest = cache / "manifest.json"
    if not manifest.is_file():
        return  # opening the cache reports it
    built = json.loads(manifest.read_text()).get("data_config", {}).get("horizon_steps")
    if built is not None and built != horizon_steps:
        raise ValueError(f"{cache}: built with data.horizon_steps={built}, the config has "
                         f"{horizon_steps}; pass --set data.horizon_steps={built} (the model "
                         f"and evaluation horizons follow it)")


def run_train(args: argparse.Namespace) -> int:
    from stabledrive.checkpoint import Stage
    from stabledrive.training.distributed import shutdown_distributed
    from stabledrive.training.run import config_for_stage, train

    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps must be >= 0 (got {args.steps})")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be >= 1 (got {args.threads})")
    if args.workers < 0:
        raise ValueError(f"--workers must be >= 0 (got {args.workers})")
    overrides = list(args.overrides)
    if args.steps is not None:
        overrides.append(f"train.steps={args.steps}")
    perception = args.stage == Stage.PERCEPTION.value
    cfg = config_for_stage(resolve_config(args.preset, args.config), Stage(args.stage),
                           overrides)
    if args.eval_split and cfg.model.perception != Perception.CAMERA and not perception:
        raise ValueError("--eval-split scores a camera detector: it needs --stage perception "
                         "or --set model.perception=camera")
    if perception and args.init is not None:
        raise ValueError("--stage perception starts from its config (perception."
                         "backbone_weights), not from --init")
    if not perception:
        _check_cache_horizon(args.cache, cfg.data.horizon_steps)
    context = _start(args.stage, args, cfg)
    finished = False
    try:
        result = train(cfg, args.stage, args.cache, args.out, init=args.init, split=args.split,
                       context=context, show_progress=not args.no_progress,
                       log_samples=args.log_samples, num_workers=args.workers)
        if context.is_main:
            where = ""
            if perception:  # imported here: the front end needs torchvision
                from stabledrive.training.perception.loop import PerceptionTrainResult

                assert isinstance(result, PerceptionTrainResult)
                where = f" on {result.num_samples} samples with images"
            print(_result_line(args.stage, result, where))
            if args.eval_split:
                _score_detector(args, result.checkpoint, str(context.device), args.stage)
        finished = True
    finally:
        shutdown_distributed(context, wait=finished)
    return 0


def _start(stage: str, args: argparse.Namespace, cfg: StableDriveConfig) -> DistributedContext:
    """Set the thread count, join the torchrun group (if any) and, on rank 0, print one line:
    where the resolved config is saved, the ranks and the batch."""
    import torch

    from stabledrive.training.distributed import init_distributed

    threads = args.threads if args.threads is not None else cfg.train.num_threads
    if threads:
        torch.set_num_threads(threads)
    context = init_distributed(args.device)
    if context.is_main:
        overrides = f" + {', '.join(args.overrides)}" if args.overrides else ""
        print(f"train {stage}: preset {args.preset}{overrides}; resolved config -> "
              f"{args.out / 'config.json'}; {context.world_size} rank(s), backend "
              f"{context.backend}, device {context.device}, batch "
              f"{cfg.train.rows_per_rank(context.world_size)} per rank")
    return context


def _result_line(stage: str, result: Any, where: str = "") -> str:
    """The closing line of a training run (a `TrainResult` or `PerceptionTrainResult`)."""
    resumed = "" if result.resumed_from is None else f", resumed from step {result.resumed_from}"
    losses = ("no step taken" if result.first_loss is None else
              f"loss {result.first_loss:.4f} -> {result.last_loss:.4f}, "
              f"{result.samples_per_s:.2f} samples/s")
    return (f"train {stage}: step {result.step}{resumed}{where}; {losses}; "
            f"checkpoint {result.checkpoint}, log {result.log}")


def _score_detector(args: argparse.Namespace, checkpoint: Path, device: str, stage: str) -> None:
    """``--eval-split``: the checkpoint's detector on the split, scored with the devkit."""
    from stabledrive.evaluation.detector import evaluate_checkpoint

    scores = evaluate_checkpoint(checkpoint, args.cache, args.eval_split, args.out,
                                 device=device)
    report, loss = scores.detection, scores.loss
    map_part = ("map not scored (no map head)" if scores.map is None else
                f"map mAP {scores.map.mean_ap:.4f} ({args.out / 'map.md'})")
    print(f"train {stage}: detection on {args.eval_split} ({len(report.sample_tokens)} "
          f"samples with images, {report.num_gt_boxes} GT boxes): mAP {report.mean_ap:.4f}, "
          f"NDS {report.nds:.4f} (devkit DetectionEval, detection_cvpr_2019), mean detection "
          f"loss {loss['total']:.3f}; {args.out / 'detection.md'}; {map_part}")
