"""Per-cycle cost of the planner variants on CPU: no memory, SMM (1, 2, 4 frames), momentum.

For the mini-cpu preset (D = 64) and the full model (D = 256), each variant runs steady-state
cycles on real samples of the bundled data with a valid memory (every row continues all its
previous cycles, so SMM takes its no-grouping path): latency at batch 1 and throughput at batch 8
(8 rows x 18 plan slots). Variants are timed round-robin, one cycle each per round, so machine
load drifts over all of them alike; the numbers are medians over rounds. Every ratio is against
the no-memory planner measured in the same run.

Columns:
- "cycle ms": one whole planner cycle (encoder, interaction, memory, heads, selection).
- "memory ms" and "overhead": the memory module's own forward alone on the same inputs, and that
  time as a share of the no-memory planner's cycle. This is the overhead the issue's target
  (SMM <= 5 % of the planner's cycle) is about; "target" says whether an SMM variant meets it.
  "cycle vs none" is the whole-cycle ratio, which also carries timing noise.
- "MFLOP" and "FLOP vs none": counted by ``torch.utils.flop_counter`` (matmuls and convolutions;
  it does not count ``scaled_dot_product_attention`` on CPU, so the planner's attention score
  products are missing and the memory's share is slightly overstated; nor elementwise work such
  as the scan's exponentials or the Mamba block's depthwise conv taps): a noise-free view of the
  overhead.
The planner here has no image backbone, so the memory is measured against a much smaller cycle
than a camera-based planner's.

    python benchmarks/bench_planner.py --cache /tmp/sdcache --repeats 40 [--threads 1]

--threads defaults to 1. The tensors are small (18 slots x D channels per row), so a second
thread has little to split, and on a 2-core machine shared with other work two OpenMP threads
wait for each other in barriers whenever the other core is busy: cycles then slow down by an
amount that depends on the neighbours' load (earlier runs saw 10x; in quieter runs two threads
were between 35 % slower and 15 % faster at D = 64). One thread keeps runs comparable with each
other; pass --threads 2 to measure a dedicated machine.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from stabledrive.config import MINI_CPU, MemoryKind, ModelConfig, replace
from stabledrive.data.cache import PlanningCache, build_cache
from stabledrive.data.nuscenes import dataroot_from_env
from stabledrive.models import Planner, training_anchors
from stabledrive.models.memory import clear_invalid_rows, history_validity

VARIANTS: list[tuple[str, MemoryKind, int]] = [
    ("none", MemoryKind.NONE, 1),
    ("smm-1", MemoryKind.SMM, 1),
    ("smm-2", MemoryKind.SMM, 2),
    ("smm-4", MemoryKind.SMM, 4),
    ("momentum-1", MemoryKind.MOMENTUM, 1),
]

#: The issue's target: SMM's memory module within this share of the no-memory planner's cycle.
SMM_OVERHEAD_TARGET = 0.05

MODELS: dict[str, ModelConfig] = {
    "mini-cpu (D=64)": MINI_CPU.model,
    "full (D=256)": ModelConfig(),
}


def _open_cache(path: str | None) -> PlanningCache:
    if path is not None:
        return PlanningCache.open(path)
    out = Path(tempfile.mkdtemp(prefix="bench_planner_")) / "cache"
    return PlanningCache.open(build_cache(dataroot_from_env(), "v1.0-mini", out,
                                          show_progress=False))


def _steady_state_inputs(planner: Planner, cache: PlanningCache, indices: np.ndarray,
                         history_frames: int):
    """Batch, command and a memory in which every row holds its previous cycles."""
    cfg = planner.cfg
    memory = planner.initial_memory(len(indices))
    with torch.no_grad():
        for back in range(history_frames, 0, -1):
            batch, targets = cache.batch(indices - back, cfg.max_agents, cfg.max_polylines)
            _, memory = planner(batch, memory, targets.command)
    batch, targets = cache.batch(indices, cfg.max_agents, cfg.max_polylines)
    return batch, targets.command, memory


def _memory_module_call(planner: Planner, batch, memory) -> Callable[[], object]:
    """The memory module's forward alone on this cycle's queries."""
    cfg = planner.cfg
    valid = history_validity(memory, batch)
    cleared = clear_invalid_rows(memory, valid)
    if not (bool(valid.all()) and bool(cleared.valid.all())):
        raise RuntimeError("benchmark rows must continue all their previous cycles")
    queries = torch.randn(batch.batch_size, cfg.num_commands, cfg.num_modes, cfg.d_model)
    return lambda: planner.memory(queries, cleared, valid)


def _count_flops(call: Callable[[], object]) -> int:
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        call()
    return counter.get_total_flops()


def _time_round_robin(calls: dict[str, Callable[[], object]], repeats: int, warmup: int
                      ) -> dict[str, float]:
    """Median seconds per call of each callable, timed one call each per round."""
    samples: dict[str, list[float]] = {name: [] for name in calls}
    with torch.no_grad():
        for round_index in range(warmup + repeats):
            for name, call in calls.items():
                start = time.perf_counter()
                call()
                elapsed = time.perf_counter() - start
                if round_index >= warmup:
                    samples[name].append(elapsed)
    return {name: statistics.median(values) for name, values in samples.items()}


def bench_model(label: str, model_cfg: ModelConfig, cache: PlanningCache, anchors: torch.Tensor,
                repeats: int, warmup: int) -> dict[str, float]:
    """Print the tables of one model size; returns SMM's overhead share per "batch/variant"."""
    # Rows that have 4 earlier samples in their scene, from different scenes where possible.
    scene_ids = cache.arrays["scene_id"]
    index_in_scene = cache.arrays["index_in_scene"]
    eligible = np.nonzero(index_in_scene >= 4)[0]
    first_per_scene = [eligible[scene_ids[eligible] == s][0] for s in np.unique(scene_ids)]
    rows_8 = np.asarray((first_per_scene * 8)[:8]) + np.arange(8) // len(first_per_scene)
    batches = {"batch 1": rows_8[:1], "batch 8": rows_8}

    planners, memory_params = {}, {}
    for name, kind, frames in VARIANTS:
        cfg = replace(model_cfg, memory=kind, history_frames=frames)
        torch.manual_seed(0)
        planners[name] = Planner(cfg, anchors).eval()
        memory_params[name] = sum(p.numel() for p in planners[name].memory.parameters())
    total_params = {name: sum(p.numel() for p in planner.parameters())
                    for name, planner in planners.items()}

    base_params = total_params["none"]
    print(f"\n## {label}: d_model {model_cfg.d_model}, blocks {model_cfg.num_blocks}, "
          f"agents {model_cfg.max_agents}, polylines {model_cfg.max_polylines}")
    print(f"{'variant':<12} {'params':>10} {'memory params':>14} {'memory vs base':>15}")
    for name in planners:
        print(f"{name:<12} {total_params[name]:>10,} {memory_params[name]:>14,} "
              f"{memory_params[name] / base_params:>14.1%}")

    smm_overheads: dict[str, float] = {}
    for batch_label, rows in batches.items():
        calls: dict[str, Callable[[], object]] = {}
        for name, planner in planners.items():
            batch, command, memory = _steady_state_inputs(planner, cache, rows,
                                                          planner.cfg.history_frames)
            calls[name] = (lambda p=planner, b=batch, m=memory, c=command: p(b, m, c))
            if name != "none":
                calls[f"{name}/memory"] = _memory_module_call(planner, batch, memory)
        flops = {name: _count_flops(call) for name, call in calls.items()}
        medians = _time_round_robin(calls, repeats, warmup)
        base = medians["none"]
        B = len(rows)
        print(f"\n{batch_label} ({B} rows x {model_cfg.num_commands * model_cfg.num_modes} "
              f"slots), median of {repeats} rounds; target: SMM overhead <= "
              f"{SMM_OVERHEAD_TARGET:.0%} of the no-memory cycle")
        print(f"{'variant':<12} {'cycle ms':>9} {'samples/s':>10} {'cycle vs none':>14} "
              f"{'memory ms':>10} {'overhead':>9} {'target':>8} {'MFLOP':>9} "
              f"{'FLOP vs none':>13}")
        for name, kind, _ in VARIANTS:
            cycle = medians[name]
            memory_ms = overhead = target = ""
            if name != "none":
                share = medians[f"{name}/memory"] / base
                memory_ms, overhead = f"{medians[name + '/memory'] * 1e3:.2f}", f"{share:.1%}"
                if kind == MemoryKind.SMM:
                    target = "met" if share <= SMM_OVERHEAD_TARGET else "not met"
                    smm_overheads[f"{batch_label}/{name}"] = share
            print(f"{name:<12} {cycle * 1e3:>9.2f} {B / cycle:>10.1f} {cycle / base:>13.3f}x "
                  f"{memory_ms:>10} {overhead:>9} {target:>8} {flops[name] / 1e6:>9.1f} "
                  f"{flops[name] / flops['none']:>12.3f}x")
    return smm_overheads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", help="a built planning cache (default: build the bundled "
                                        "data into a temporary folder)")
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (default 1: see the module docstring)")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cache = _open_cache(args.cache)
    anchors = training_anchors(cache, cache.split_indices("mini_train"), 6, seed=0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, cache {cache.root}")
    overheads = {}
    for label in args.models:
        shares = bench_model(label, MODELS[label], cache, anchors, args.repeats, args.warmup)
        overheads.update({f"{label} {key}": share for key, share in shares.items()})
    met = [key for key, share in overheads.items() if share <= SMM_OVERHEAD_TARGET]
    print(f"\nSMM overhead (memory module / no-memory cycle): "
          f"{min(overheads.values()):.1%} to {max(overheads.values()):.1%}; target <= "
          f"{SMM_OVERHEAD_TARGET:.0%} met in {len(met)} of {len(overheads)} settings"
          + (f" ({', '.join(met)})" if met else ""))


if __name__ == "__main__":
    main()
