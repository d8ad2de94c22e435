"""``stabledrive cost``: inference cost of checkpoints (parameters, FLOPs, latency, memory);
for a camera planner also per part (backbone+neck, detection, map, planner, memory) with each
part's share of the camera cycle."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from stabledrive.outputs import write_text


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "cost", help="inference cost of checkpoints",
        description="Parameters, FLOPs (counted), median latency, FPS and peak memory of one "
                    "planning cycle (batch 1, valid memory) of each checkpoint, on real samples "
                    "of the cache. Name a variant with NAME=PATH; append :on to keep the MSTS "
                    "scaffold (T1-on). A camera planner's checkpoint runs on the split's "
                    "samples with images and is also measured per part (backbone+neck, "
                    "detection, map, planner, memory), each with its share of the cycle's "
                    "parameters, FLOPs and latency (a few repeats suffice on a CPU: "
                    "--warmup 1 --repeats 3). An imported SparseDrive checkpoint (`ckpt import "
                    "--from sparsedrive`) is measured per part too (backbone, neck, detection, "
                    "map and motion-planning heads) on synthetic six-camera inputs of "
                    "--image-size; it needs no cache.")
    parser.add_argument("checkpoints", nargs="+", metavar="[NAME=]CKPT[:on]",
                        help="checkpoints to measure; NAME= labels the row (default: the file "
                             "stem), :on keeps the MSTS scaffold at inference (T1-on)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="planning cache the measured cycles read their samples from "
                             "(required unless every checkpoint is an imported SparseDrive)")
    parser.add_argument("--split", default="mini_val",
                        help="split the samples come from (default mini_val)")
    parser.add_argument("--device", default="cpu",
                        help="torch device to run on: cpu (default), cuda, cuda:1, ...")
    parser.add_argument("--warmup", type=int, default=10,
                        help="untimed cycles before timing (default 10)")
    parser.add_argument("--repeats", type=int, default=50,
                        help="timed cycles; latency = their median, FPS = 1 / median "
                             "(default 50)")
    parser.add_argument("--threads", type=int, default=0,
                        help="CPU threads for torch (0 = torch's default)")
    parser.add_argument("--image-size", default="704x256", metavar="WxH",
                        help="network input of an imported SparseDrive checkpoint (default "
                             "704x256, the paper's; smaller measures faster, and the table "
                             "says the size)")
    parser.add_argument("--json", type=Path, default=None, help="also write the costs here")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from stabledrive.data.cache import PlanningCache
    from stabledrive.evaluation.cost import CycleCost, checkpoint_cost, cost_report

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from stabledrive.config import Perception
    from stabledrive.evaluation.inference import camera_run_indices
    from stabledrive.evaluation.sparsedrive_cost import (is_sparsedrive_checkpoint,
                                                         sparsedrive_cycle_cost)
    from stabledrive.models.loading import checkpoint_perception, open_checkpoint

    if args.warmup < 0 or args.repeats < 1:
        raise ValueError(f"--warmup must be >= 0 and --repeats >= 1 (got {args.warmup}, "
                         f"{args.repeats})")
    image_size = parse_image_size(args.image_size)
    cache = None if args.cache is None else PlanningCache.open(args.cache)
    costs: list[CycleCost] = []
    for item in args.checkpoints:
        name, _, path = item.rpartition("=")
        scaffold_on = path.endswith(":on")
        path = path[:-3] if scaffold_on else path
        name = name or Path(path).stem
        loaded = open_checkpoint(Path(path))  # read once; the dict is passed down
        if is_sparsedrive_checkpoint(loaded):
            costs.append(sparsedrive_cycle_cost(name, loaded, image_size, args.device,
                                                args.warmup, args.repeats,
                                                source=f"checkpoint {path}"))
            continue
        if cache is None:
            raise ValueError(f"{path}: --cache is required for a StableDrive planner "
                             "checkpoint (only an imported SparseDrive one runs without)")
        frames = cache.split_indices(args.split)
        camera = checkpoint_perception(Path(path), loaded) == Perception.CAMERA
        runs_on = camera_run_indices(cache, frames, Path(path)) if camera else frames
        costs.append(checkpoint_cost(name, cache, Path(path), runs_on, scaffold_on,
                                     args.device, args.warmup, args.repeats, ckpt=loaded))
    print(cost_report(costs))
    if args.json:
        write_text(args.json, json.dumps([c.to_dict() for c in costs], indent=2))
    return 0


def parse_image_size(text: str) -> tuple[int, int]:
    """``--image-size`` ``WxH`` -> (width, height) [px], both positive multiples of 32."""
    width, _, height = text.lower().partition("x")
    if not (width.isdigit() and height.isdigit()) or int(width) % 32 or int(height) % 32 \
            or not (int(width) and int(height)):
        raise ValueError(f"--image-size must be WxH with positive multiples of 32 (the "
                         f"backbone's stride), e.g. 704x256; got {text!r}")
    return int(width), int(height)
