"""``stabledrive cost``: inference cost of checkpoints (parameters, FLOPs, latency, memory)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from stabledrive.evaluation.cost import checkpoint_cost, cost_table
from stabledrive.data.cache import PlanningCache


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "cost", help="inference cost of checkpoints",
        description="Parameters, FLOPs (counted), median latency, FPS and peak memory of one "
                    "planning cycle (batch 1, valid memory) of each checkpoint, on real samples "
                    "of the cache. Name a variant with NAME=PATH; append :on to keep the MSTS "
                    "scaffold (T1-on).")
    parser.add_argument("checkpoints", nargs="+", metavar="[NAME=]CKPT[:on]",
                        help="checkpoints to measure; NAME= labels the row (default: the file "
                             "stem), :on keeps the MSTS scaffold at inference (T1-on)")
    parser.add_argument("--cache", type=Path, required=True,
                        help="planning cache the measured cycles read their samples from")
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
    parser.add_argument("--json", type=Path, default=None, help="also write the costs here")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    cache = PlanningCache.open(args.cache)
    frames = cache.split_indices(args.split)
    costs = []
    for item in args.checkpoints:
        name, _, path = item.rpartition("=")
        scaffold_on = path.endswith(":on")
        path = path[:-3] if scaffold_on else path
        costs.append(checkpoint_cost(name or Path(path).stem, cache, Path(path), frames,
                                     scaffold_on, args.device, args.warmup, args.repeats))
    print(cost_table(costs))
    if args.json:
        args.json.write_text(json.dumps([c.to_dict() for c in costs], indent=2))
    return 0
