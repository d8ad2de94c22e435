"""Per-step cost of an MSTS (T1) training step against an SMM-only (T0) step, same run, same batch.

Runs the real training loop (`stabledrive.training.run.train`) of a preset (mini-cpu) in a
temporary directory: a short base, the SMM initialisation from it (0 steps), then, in
``--rounds`` alternating rounds (so load on the machine hits both alike), an SMM-only branch
(``smm``, T0) and an SMM + MSTS branch (``msts``, T1) of ``--steps`` steps each from that
initialisation. A step's time is the loop's own (``train_log.csv``: batch, forward, loss,
backward, AdamW, log); the first ``--warmup`` steps of each branch are left out. It prints the
median ms per step of T0 and T1 and their ratio (issue #25's goal: T1 / T0 <= 1.5).

The script uses only the public training entry point, so the same file measures an older
checkout too (``PYTHONPATH=/path/to/old/src python benchmarks/bench_msts.py ...``).

    python benchmarks/bench_msts.py --cache /tmp/sdcache --steps 40 --rounds 3 --threads 1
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="planning cache directory")
    parser.add_argument("--preset", default="mini-cpu")
    parser.add_argument("--base-steps", type=int, default=50, help="steps of the short base")
    parser.add_argument("--steps", type=int, default=40, help="steps per branch and round")
    parser.add_argument("--rounds", type=int, default=3, help="alternating T0 / T1 rounds")
    parser.add_argument("--warmup", type=int, default=5, help="steps per branch not timed")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    preset = get_preset(args.preset)
    cache = PlanningCache.open(args.cache, expected=preset.data)
    batch = preset.train.rows_per_rank(1)
    milliseconds: dict[str, list[float]] = {"smm": [], "msts": []}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)

        def run(stage: str, steps: int, name: str, init: Path | None) -> Path:
            return run_stage(preset, cache, root, stage, steps, name, init)

        base = run("base", args.base_steps, "base", None) / "checkpoint.pt"
        init = run("smm-init", 0, "init", base) / "checkpoint.pt"
        for round_index in range(args.rounds):
            for stage in milliseconds:
                log = read_log(run(stage, args.steps, f"{stage}_{round_index}", init)
                               / "train_log.csv")
                rate = log["samples_per_s"][args.warmup:]  # samples/s of each step
                milliseconds[stage] += (1000.0 * batch / rate).tolist()
    median = {stage: float(np.median(values)) for stage, values in milliseconds.items()}
    print(f"MSTS step cost, preset {args.preset} (d_model {preset.model.d_model}, batch {batch}, "
          f"{preset.model.num_commands} commands x {preset.model.num_modes} modes), "
          f"{args.rounds} rounds x {args.steps - args.warmup} timed steps per branch, "
          f"{torch.get_num_threads()} threads, torch {torch.__version__}")
    print(f"{'branch':<10} {'median ms/step':>15}")
    for stage, label in (("smm", "T0 (smm)"), ("msts", "T1 (msts)")):
        print(f"{label:<10} {median[stage]:>15.1f}")
    print(f"T1 / T0 per-step cost: {median['msts'] / median['smm']:.2f}")


if __name__ == "__main__":
    main()
