"""Training throughput on CPU of the base, SMM-only and MSTS stages at a preset (mini-cpu).

Runs the real training loop (`stabledrive.training.run.train`) for a few steps per stage on a
planning cache, in a temporary directory: base from scratch, the SMM initialisation from it
(0 steps), then the SMM-only and the SMM + MSTS branches from that initialisation. Per stage it
reports the median and mean per-step throughput over the steps after a warm-up (checkpoint
writes are not part of a step), and MSTS's training-time overhead relative to SMM-only:
(median MSTS step time / median SMM step time - 1).

    python benchmarks/bench_training.py --cache /tmp/sdcache --steps 40
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from stabledrive.config import get_preset
from stabledrive.data.cache import PlanningCache
from stabledrive.training.step_log import read_log
from stage_runs import run_stage


def stage_throughput(log: Path, warmup: int) -> tuple[float, float]:
    """(median, mean) samples/s of the logged steps after ``warmup`` steps."""
    rate = read_log(log)["samples_per_s"][warmup:]
    if len(rate) == 0:
        raise ValueError(f"{log}: no steps after the {warmup} warm-up steps")
    return float(np.median(rate)), float(len(rate) / np.sum(1.0 / rate))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="planning cache directory")
    parser.add_argument("--preset", default="mini-cpu")
    parser.add_argument("--steps", type=int, default=40, help="steps per stage")
    parser.add_argument("--warmup", type=int, default=5, help="steps left out of the timing")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    preset = get_preset(args.preset)
    cache = PlanningCache.open(args.cache, expected=preset.data)
    print(f"training throughput, preset {args.preset} (d_model {preset.model.d_model}, batch "
          f"{preset.train.rows_per_rank(1)}), {args.steps} steps per stage "
          f"({args.warmup} warm-up), "
          f"{torch.get_num_threads()} CPU threads, torch {torch.__version__}")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)

        def run(stage: str, steps: int, name: str, init: Path | None) -> Path:
            return run_stage(preset, cache, root, stage, steps, name, init)

        base = run("base", args.steps, "base", None)
        results["base"] = stage_throughput(base / "train_log.csv", args.warmup)
        init = run("smm-init", 0, "init", base / "checkpoint.pt") / "checkpoint.pt"
        for stage in ("smm", "msts"):
            results[stage] = stage_throughput(run(stage, args.steps, stage, init)
                                              / "train_log.csv", args.warmup)

    print(f"{'stage':<8} {'median samples/s':>17} {'mean samples/s':>15} {'ms/step':>9}")
    for stage, (median, mean) in results.items():
        ms = 1000.0 * preset.train.rows_per_rank(1) / median
        print(f"{stage:<8} {median:>17.1f} {mean:>15.1f} {ms:>9.1f}")
    overhead = results["smm"][0] / results["msts"][0] - 1.0
    print(f"MSTS training-time overhead relative to SMM-only: {100 * overhead:+.1f}% per step "
          "(median step times)")


if __name__ == "__main__":
    main()
